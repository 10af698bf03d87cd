"""`corridor attention` end to end on a tiny trained model: the files, their numbers, the errors."""

from __future__ import annotations

import json
import re
import struct

import numpy as np
import pytest

from conftest import run_cli
from training.config import preset_config


@pytest.fixture(scope="module")
def tiny_runs(random_dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("attn")
    for variant in ("baseline", "msat"):
        run_cli("train", "--data", random_dataset, "--out", root / variant, "--preset", "tiny", "--variant", variant,
                "--eval-episodes", "0", "--epochs", "1")
    return root


def test_attention_writes_the_numbers_and_figures_of_each_episode(tiny_runs, tmp_path):
    out = tmp_path / "a"
    proc = run_cli("attention", "--model", tiny_runs / "msat", "--episodes", "2", "--seed", "3", "--heatmap-steps", "2",
                   "--out", out)
    assert "rollout by token type" in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["variant"] == "msat" and summary["types"] == ["rtg", "state", "a1", "a2", "a3", "a4"]
    assert len(summary["episodes"]) == 2 and summary["episodes"][0]["engine_seed"] != summary["episodes"][1]["engine_seed"]
    for k, ep in enumerate(summary["episodes"]):
        folder = out / f"episode_{k:03d}"
        for png in ("value_contributions.png", "rollout.png", "heatmaps.png"):
            assert (folder / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        width, height = struct.unpack(">II", (folder / "heatmaps.png").read_bytes()[16:24])
        assert width >= 600 and height >= 600, (width, height)  # 4 panels, a colour bar and a legend, readable
        a = json.loads((folder / "analysis.json").read_text())
        vc, roll = np.array(a["value_contributions"]["values"]), np.array(a["rollout"]["values"])
        n = ep["length"]
        assert vc.shape == (n, 2, 6) and roll.shape == (n, 6)  # tiny: 2 layers
        assert np.allclose(vc.sum(-1), 1.0, atol=1e-3) and np.allclose(roll.sum(-1), 1.0, atol=1e-3)
        # at the first step the context is [r_0, s_0]: nothing can come from an action token
        assert np.allclose(vc[0, :, 2:], 0.0) and np.allclose(roll[0, 2:], 0.0)
        maps = np.array(a["heatmaps"]["values"])
        labels = a["heatmaps"]["labels"]
        assert maps.shape == (2, 2, len(labels), len(labels)) and len(labels) == 2 * 6 - 4
        assert labels[0] == f"r_{n - 2}" and labels[-1] == f"s_{n - 1}" and labels[2] == f"a1_{n - 2}"
        assert np.allclose(np.triu(maps, 1), 0.0)  # causal
    # the same episodes as `corridor eval --seed 3`
    ev = json.loads(run_cli("eval", "--model", tiny_runs / "msat", "--episodes", "2", "--seed", "3", "--greedy").stdout)
    assert ev["seeds"] == [ep["engine_seed"] for ep in summary["episodes"]]
    assert np.allclose(ev["returns"], [ep["return"] for ep in summary["episodes"]], atol=1e-4)

    other = tmp_path / "b"
    run_cli("attention", "--model", tiny_runs / "baseline" / "model.pt", "--episodes", "1", "--out", other)
    assert json.loads((other / "summary.json").read_text())["types"] == ["rtg", "state", "a"]
    run_cli("attention", "compare", out, other, "--out", tmp_path / "c")
    result = json.loads((tmp_path / "c" / "compare.json").read_text())
    assert set(result["models"]) == {"msat", "baseline"} and result["groups"] == ["rtg", "state", "actions"]
    for m in result["models"].values():
        assert np.isclose(sum(m["rollout"]), 1.0, atol=1e-3)
    assert (tmp_path / "c" / "compare_rollout.png").is_file() and (tmp_path / "c" / "compare_value_contributions.png").is_file()


def test_attention_refuses_what_it_cannot_analyse_and_writes_nothing(tiny_runs, tmp_path, policy_registry):
    cases = [
        (["--model", "random"], "'random' is random: it has no attention"),
        (["--model", "tiny-expert", "--registry", policy_registry], "'tiny-expert' is appo: it has no attention"),
        (["--model", "nobody", "--home", tmp_path / "home"], "unknown model 'nobody'"),
        (["--model", tiny_runs / "msat", "--heatmap-steps", "99"], "heatmap-steps 99 is longer than the model's context of 8 steps"),
        (["--model", tiny_runs / "msat", "--episodes", "0"], "episodes must be >= 1"),
    ]
    for args, expected in cases:
        out = tmp_path / "never"
        proc = run_cli("attention", *args, "--out", out, check=False)
        assert proc.returncode == 2 and expected in proc.stderr, (args, proc.stderr)
        assert "Traceback" not in proc.stderr and not out.exists()
    proc = run_cli("attention", "compare", tmp_path, "--out", tmp_path / "c", check=False)
    assert proc.returncode == 2 and "not an analysis directory" in proc.stderr


def test_eval_records_the_first_episodes_as_videos_of_what_was_seen(tiny_runs, tmp_path):
    import av

    from workers.env import DeadlyCorridorEnv
    from workers.replay import STRIP

    videos = tmp_path / "replays"
    result = json.loads(run_cli("eval", "--model", tiny_runs / "msat", "--episodes", "3", "--seed", "1", "--record", "2",
                                "--record-to", videos).stdout)
    assert result["recordings"] == [str(videos / "episode_0.mp4"), str(videos / "episode_1.mp4")]
    env = DeadlyCorridorEnv()
    try:
        for k in range(2):
            with av.open(str(videos / f"episode_{k}.mp4")) as container:
                stream = container.streams.video[0]
                assert stream.codec_context.name == "h264" and (stream.width, stream.height) == (512, 328)
                frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
            assert len(frames) == result["lengths"][k]  # one video frame per step
            first, _ = env.reset(seed=result["seeds"][k])  # the episode's own first observation, scaled up 4x
            seen = np.repeat(np.repeat(np.transpose(first, (1, 2, 0)), 4, 0), 4, 1).astype(np.float64)
            assert np.abs(frames[0][STRIP:].astype(np.float64) - seen).mean() < 8  # H.264 is lossy, not another frame
            assert frames[0][:STRIP].mean() < 60  # the dark text strip above it
    finally:
        env.close()
    proc = run_cli("eval", "--model", "random", "--episodes", "2", "--record", "3", "--record-to", tmp_path / "x", check=False)
    assert proc.returncode == 2 and "--record must be between 0 and the 2 episodes" in proc.stderr
    assert not (tmp_path / "x").exists()


def test_compare_names_a_summary_that_is_damaged(tmp_path):
    from training.attention_figures import SUMMARY, compare

    for name, text, why in (("cut", "{", "not valid JSON"), ("empty", "{}", "lacks model, variant, pe, types, value_contributions, rollout")):
        (tmp_path / name).mkdir()
        (tmp_path / name / SUMMARY).write_text(text)
        with pytest.raises(ValueError, match=re.escape(f"{tmp_path / name / SUMMARY}: {why}")):
            compare([tmp_path / name], tmp_path / "out")
    assert not (tmp_path / "out").exists()
    (tmp_path / "a-file").write_text("kept")
    (tmp_path / "written").mkdir()
    (tmp_path / "written" / "compare.json").write_text("kept")  # an earlier comparison: never overwritten
    for out, why in ((tmp_path / "a-file", "a file, not a directory"), (tmp_path / "written", "not empty")):
        with pytest.raises(FileExistsError, match=re.escape(f"--out {out}: {why}; choose a new --out")):
            compare([tmp_path / "cut"], out)  # before any summary is read
    assert (tmp_path / "a-file").read_text() == "kept" and (tmp_path / "written" / "compare.json").read_text() == "kept"


def test_a_model_trained_on_episode_windows_is_refused_before_any_episode_is_played(tmp_path):
    """The analysis recomputes each step's attention on the dt-atari context (unpadded, the first
    timestep); a model trained on episode windows is played on other inputs (training.dt_player),
    so its figures would describe a pass it never made: refused, naming why and what trains one."""
    from training.attention_figures import AttentionConfig, analyse
    from training.models import DecisionTransformer
    from training.train import make_optimizer, save_checkpoint

    config = preset_config("tiny", variant="msat", sampler_mode="episode")
    model = DecisionTransformer(config.model)
    (tmp_path / "run").mkdir()
    save_checkpoint(tmp_path / "run" / "model.pt", model, make_optimizer(model, config), config, {"step": 0})
    played = []
    with pytest.raises(ValueError, match="trained on episode windows; the attention analysis reads dt-atari contexts only"):
        analyse(AttentionConfig(tmp_path / "run", "ep", tmp_path / "out", 1.0), lambda *a, **k: played.append(a))
    assert played == [] and not (tmp_path / "out").exists()
