"""Training and playing Decision Transformers, through the real CLI on real expert data."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch

from conftest import run_cli, write_synthetic
from datasets import ContextWindowSampler, TrajectoryDataset
from training.config import VARIANTS, preset_config
from training.train import action_accuracy, load_model, train


def test_tiny_model_learns_the_expert_beyond_the_majority_class(expert_data, tmp_path):
    config = preset_config("tiny", variant="msat", epochs=1, learning_rate=3e-3)
    with TrajectoryDataset.open(expert_data / "train") as ds:
        metrics = train(config, ds, tmp_path / "run", progress=False)
    model, _ = load_model(tmp_path / "run" / "model.pt")
    with TrajectoryDataset.open(expert_data / "heldout") as held:
        sampler = ContextWindowSampler(held, config.model.context_len, 32, seed=0, in_memory=True)
        result = action_accuracy(model, sampler, batches=8, device=torch.device("cpu"))
    acc, majority = np.mean(result["accuracy"]), np.mean(result["majority"])
    assert metrics["loss"] < 3.0
    assert acc > majority + 0.08, (result, metrics)
    # provenance names the data, never a path of this machine
    data = json.loads((tmp_path / "run" / "data.json").read_text())
    assert data["dataset"] == "train" and len(data["manifest_sha256"]) == 64
    for record in ("data.json", "metrics.json"):
        assert str(tmp_path) not in (tmp_path / "run" / record).read_text()
        assert str(expert_data) not in (tmp_path / "run" / record).read_text()


def test_resume_refuses_another_config_and_continues_the_same(expert_data, tmp_path):
    out = tmp_path / "run"
    base = ["train", "--data", expert_data / "heldout", "--out", out, "--preset", "tiny", "--variant", "mat", "--max-timesteps", 400, "--eval-episodes", 0]
    run_cli(*base)
    first = json.loads((out / "metrics.json").read_text())["step"]
    proc = run_cli(*base, check=False)
    assert proc.returncode == 2 and "pass --resume" in proc.stderr
    proc = run_cli(*base, "--resume", "--batch-size", 8, check=False)
    assert proc.returncode == 2 and "different config" in proc.stderr and "batch_size" in proc.stderr
    run_cli(*base, "--resume", "--epochs", 2, check=False)  # epochs differ too: refused
    proc = run_cli("train", "--data", expert_data / "train", *base[3:], "--resume", check=False)  # the same config, other data
    assert proc.returncode == 2 and f"--resume on another dataset than {out / 'model.pt'} was trained on" in proc.stderr, proc.stderr
    saved = torch.load(out / "model.pt", weights_only=True)
    assert saved["state"]["step"] == first


def test_bad_training_names_are_refused(expert_data, tmp_path):
    proc = run_cli("train", "--data", expert_data / "heldout", "--out", tmp_path / "x", "--variant", "gato", "--preset", "tiny", check=False)
    refusal = " ".join(proc.stderr.replace("│", " ").split())  # typer's error box, unwrapped
    assert proc.returncode == 2 and "'gato' is not one of " + ", ".join(map(repr, VARIANTS)) in refusal, proc.stderr
    proc = run_cli("train", "--data", tmp_path / "nowhere", "--out", tmp_path / "y", "--preset", "tiny", check=False)
    assert proc.returncode == 1 and "manifest" in proc.stderr


def test_a_file_that_is_not_a_checkpoint_is_refused_naming_it(tmp_path):
    """A model.pt that is another file, an empty one or another torch file: one error naming the file and
    what it is, also for --resume before any data is read; through eval and models import, one line, rc 2,
    no traceback (an empty file was Click's bare "Aborted.")."""
    from training.train import check_run_directory

    cases = {"garbage": "not a torch file of tensors", "empty": "empty, or cut short", "tensors": "it has no 'config' entry",
             "text": "not a torch file of tensors", "short-text": "not a torch file of tensors"}
    for name in cases:
        (tmp_path / name).mkdir()
    (tmp_path / "garbage" / "model.pt").write_bytes(b"not a checkpoint")
    (tmp_path / "empty" / "model.pt").write_bytes(b"")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "tensors" / "model.pt")
    (tmp_path / "text" / "model.pt").write_text("junk\n")  # torch's unpickler: KeyError(174812789), a memo index
    (tmp_path / "short-text" / "model.pt").write_text("junk")  # struct.error
    expected = {name: f"{tmp_path / name / 'model.pt'}: not a checkpoint written by `corridor train` ({why})" for name, why in cases.items()}
    for name in cases:
        with pytest.raises(ValueError) as exc:
            load_model(tmp_path / name / "model.pt")
        assert str(exc.value) == expected[name]
        for variant in ("baseline", "grouped"):  # grouped: groups auto, its config known only with the data
            with pytest.raises(ValueError) as exc:
                check_run_directory(tmp_path / name, True, preset_config("tiny", variant=variant))
            assert str(exc.value) == expected[name], variant
    for args, name in ((("eval", "--model", tmp_path / "empty", "--episodes", "1"), "empty"),
                       (("models", "import", tmp_path / "garbage", "--name", "m", "--home", tmp_path / "home"), "garbage")):
        proc = run_cli(*args, check=False)
        assert proc.returncode == 2 and expected[name] in proc.stderr and "Traceback" not in proc.stderr, (args, proc.stderr)


def test_a_run_goes_only_into_a_directory_of_its_own(tmp_path):
    """--out a file or a dataset: refused naming --out before any data is read (a run was written among a
    dataset's shards; a file failed after the data was checked, with "[Errno 17] File exists")."""
    from training.train import check_run_directory

    dataset = write_synthetic(tmp_path / "d", [[5]])
    before = sorted(p.name for p in dataset.iterdir())
    (tmp_path / "a-file").write_text("kept")
    for out, expected in ((dataset, f"--out {dataset}: a dataset (it holds manifest.json), not a run directory"),
                          (tmp_path / "a-file", f"--out {tmp_path / 'a-file'}: a file, not a directory")):
        for resume in (False, True):
            with pytest.raises(FileExistsError, match=re.escape(expected)):
                check_run_directory(out, resume, preset_config("tiny"))
    assert sorted(p.name for p in dataset.iterdir()) == before and (tmp_path / "a-file").read_text() == "kept"


def test_a_run_given_by_path_is_read_or_refused_naming_the_file(tmp_path):
    """eval and models import take a run or its model.pt; a damaged data.json ({bad, or {}: it was "no such
    model") and a path that is no run are named as such, never as a bad policy name."""
    from services.catalog import Catalog
    from services.policy_factory import resolve
    from training.models import DecisionTransformer
    from training.train import config_to_json

    config = preset_config("tiny", variant="msat")
    run = tmp_path / "run"
    run.mkdir()
    torch.save({"model": DecisionTransformer(config.model).state_dict(), "config": json.dumps(config_to_json(config))}, run / "model.pt")
    (run / "data.json").write_text(json.dumps({"dataset": "d", "episodes": 2, "steps": 30, "return": {"max": 1.5}}))
    assert Catalog(tmp_path / "home").import_run(run / "model.pt", "m").model.variant == "msat"  # its model.pt, as eval takes it
    assert (tmp_path / "home" / "models" / "m" / "model.pt").is_file()
    data = run / "data.json"
    for text, expected in (("{bad", f"{data}: not valid JSON"), ("{}", f"{data} lacks episodes, steps, return"),
                           ('{"episodes": 2, "steps": 30, "return": 1}', f"{data} lacks return.max")):
        data.write_text(text)
        for read in (lambda: resolve(str(run), seed=0, greedy=False, target_rtg="auto", registry=None),
                     lambda: Catalog(tmp_path / "home").import_run(run, "m2")):
            with pytest.raises(ValueError, match=re.escape(expected)):
                read()
    assert not (tmp_path / "home" / "models" / "m2").exists()
    dataset = write_synthetic(tmp_path / "d", [[5]])
    for model, expected in ((str(dataset), f"{dataset}: not a training run directory (no model.pt)"),
                            (str(tmp_path / "nowhere" / "run"), f"{tmp_path / 'nowhere' / 'run'}: no such directory")):
        with pytest.raises(ValueError, match=re.escape(expected)):
            resolve(model, seed=0, greedy=False, target_rtg="auto", registry=None)


def test_training_settings_are_checked_before_any_data_is_read(tmp_path):
    """Bad evaluation counts, dropouts, betas, warmup or clip fail at once naming what is wrong (they failed
    after a whole epoch, or not at all); every hyperparameter has its flag."""
    for flag, value, expected in (("--eval-envs", "0", "'--eval-envs'"), ("--attn-pdrop", "1.5", "attn_pdrop must be in [0, 1), got 1.5")):
        proc = run_cli("train", "--data", tmp_path / "nowhere", "--out", tmp_path / "x", "--preset", "tiny", flag, value, check=False)
        refusal = " ".join(proc.stderr.replace("│", " ").split())
        assert proc.returncode == 2 and expected in refusal and "Traceback" not in proc.stderr, (flag, proc.stderr)
    for bad, expected in (({"betas": (0.9,)}, "betas must be two numbers in [0, 1)"), ({"warmup": -5}, "warmup must be >= 0, got -5"),
                          ({"grad_clip": 0.0}, "grad_clip must be > 0, got 0.0"), ({"weight_decay": 2.0}, "weight_decay must be in [0, 1], got 2.0"), ({"embd_pdrop": -0.1}, "embd_pdrop must be in [0, 1)")):
        with pytest.raises(ValueError, match=re.escape(expected)):
            preset_config("tiny", **bad)
    config = preset_config("tiny", embd_pdrop=0.2, weight_decay=0.0, grad_clip=5.0, betas=(0.8, 0.9), max_timestep=600, in_memory=False)
    assert (config.model.embd_pdrop, config.weight_decay, config.grad_clip, config.betas, config.model.max_timestep,
            config.in_memory) == (0.2, 0.0, 5.0, (0.8, 0.9), 600, False)


def test_eval_plays_a_trained_model_the_expert_and_random(expert_data, tmp_path, policy_registry):
    out = tmp_path / "run"
    trained = run_cli("train", "--data", expert_data / "heldout", "--out", out, "--preset", "tiny", "--variant", "msat",
                      "--max-timesteps", 400, "--eval-episodes", 2, "--eval-envs", 2)
    assert "epoch 1: return" in trained.stdout  # the per-epoch evaluation played the live model
    # stderr is a pipe, not a terminal: progress comes as whole lines, not a bar redrawn with carriage returns
    assert "\r" not in trained.stderr and max(map(len, trained.stderr.splitlines())) < 300, trained.stderr[-2000:]
    assert "step " in trained.stderr and "(100%)" in trained.stderr
    result = json.loads(run_cli("eval", "--model", out, "--episodes", 3, "--envs", 3, "--target-rtg", "auto").stdout)
    with TrajectoryDataset.open(expert_data / "heldout") as ds:
        assert result["target_rtg"] == pytest.approx(ds.episode_returns.max())
    assert result["episodes"] == 3 == len(result["returns"]) == len(result["seeds"])
    assert result["variant"] == "msat" and result["return_mean"] == pytest.approx(np.mean(result["returns"]))
    by_file = json.loads(run_cli("eval", "--model", out / "model.pt", "--episodes", 3, "--envs", 3, "--target-rtg", "auto").stdout)
    assert by_file["seeds"] == result["seeds"] and by_file["target_rtg"] == result["target_rtg"]
    expert = json.loads(run_cli("eval", "--model", "tiny-expert", "--episodes", 2, "--registry", policy_registry).stdout)
    floor = json.loads(run_cli("eval", "--model", "random", "--episodes", 2).stdout)
    assert expert["policy_id"] == "tiny-expert" and floor["policy_id"] == "random"
    assert expert["seeds"] == floor["seeds"], "every policy is judged on the same episodes"
    one = json.loads(run_cli("eval", "--model", "tiny-expert", "--greedy", "--episodes", 4, "--envs", 2, "--registry", policy_registry).stdout)
    two = json.loads(run_cli("eval", "--model", "tiny-expert", "--greedy", "--episodes", 4, "--envs", 2, "--workers", 2,
                             "--registry", policy_registry).stdout)
    assert one["seeds"] == two["seeds"] and one["returns"] == pytest.approx(two["returns"]), "parallel = sequential when greedy"
    proc = run_cli("eval", "--model", "nonexistent", "--episodes", 2, check=False)
    assert proc.returncode == 2 and "unknown policy 'nonexistent'" in proc.stderr


def _weights(path):
    return torch.load(path, weights_only=True)["model"]


def test_a_run_stopped_midway_resumes_to_the_same_batches_and_weights(expert_data, tmp_path):
    """Run N steps straight; run k steps, stop, resume to N: the same loss at every step, the same weights.
    Dropout is on, so torch's RNG state has to come back too, not only the sampler's."""
    from training.train import read_curve

    config = preset_config("tiny", variant="msat", max_timesteps=800, epochs=2, embd_pdrop=0.1, resid_pdrop=0.1, attn_pdrop=0.2)
    with TrajectoryDataset.open(expert_data / "heldout") as ds:
        straight = train(config, ds, tmp_path / "straight", progress=False)
        calls = {"n": 0}

        def stop_after_17() -> bool:
            calls["n"] += 1
            return calls["n"] > 17

        stopped = train(config, ds, tmp_path / "split", progress=False, stop=stop_after_17)
        assert stopped["stopped"] and stopped["step"] == 17 and not (tmp_path / "split" / "metrics.json").exists()
        resumed = train(config, ds, tmp_path / "split", progress=False, resume=True)
    assert straight["total_steps"] == resumed["step"] == 100
    a, b = read_curve(tmp_path / "straight" / "losses.csv"), read_curve(tmp_path / "split" / "losses.csv")
    assert [r["step"] for r in a] == [r["step"] for r in b] == list(range(1, 101))
    np.testing.assert_allclose([r["loss"] for r in b], [r["loss"] for r in a], rtol=1e-4)
    wa, wb = _weights(tmp_path / "straight" / "model.pt"), _weights(tmp_path / "split" / "model.pt")
    for name in wa:
        torch.testing.assert_close(wb[name], wa[name], rtol=1e-4, atol=1e-5, msg=name)
    # a wrong resume (fresh sampler stream) would draw other batches: the curve would part at step 18
    assert abs(a[17]["loss"] - b[17]["loss"]) < 1e-3


def test_sigterm_checkpoints_and_resume_finishes_the_same_run(expert_data, tmp_path):
    """The real CLI: SIGTERM mid-run -> checkpoint, exit 143; --resume ends where a straight run ends.
    fp32, so that the comparison is of the resume and not of bf16 kernels' reduction order."""
    import signal
    import subprocess
    import time

    from conftest import CORRIDOR, REPO
    from training.train import read_curve

    args = ["train", "--data", expert_data / "heldout", "--preset", "tiny", "--variant", "mat", "--max-timesteps", 400,
            "--epochs", 3, "--eval-episodes", 0, "--checkpoint-every", 0, "--bf16", "off"]
    run_cli(*args, "--out", tmp_path / "straight")
    out = tmp_path / "split"
    proc = subprocess.Popen([*CORRIDOR, *map(str, args), "--out", str(out)], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (out / "losses.csv").exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)  # the first epoch's checkpoint is written: training is under way
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "stopped by SIGTERM at step" in err and "--resume" in err
    saved = torch.load(out / "model.pt", weights_only=True)
    assert 25 <= saved["state"]["step"] < 75 and not (out / "metrics.json").exists()
    run_cli(*args, "--out", out, "--resume")
    a, b = read_curve(tmp_path / "straight" / "losses.csv"), read_curve(out / "losses.csv")
    assert len(a) == len(b) == 75  # 3 epochs of 25 optimizer steps
    np.testing.assert_allclose([r["loss"] for r in b], [r["loss"] for r in a], rtol=1e-4)
    wa, wb = _weights(tmp_path / "straight" / "model.pt"), _weights(out / "model.pt")
    for name in wa:
        torch.testing.assert_close(wb[name], wa[name], rtol=1e-4, atol=1e-5, msg=name)


def test_a_checkpoint_gives_one_model_object_while_it_is_in_use(tmp_path):
    """load_model_cached: past its last 8 used, a model that something still holds (a session) is the
    same object again (sessions batch per model object); one that nothing holds is loaded anew."""
    import gc
    import weakref

    from training.models import DecisionTransformer
    from training.train import _LOADED_MAX, config_to_json, load_model_cached

    config = preset_config("tiny", variant="msat")
    model = DecisionTransformer(config.model)
    paths = []
    for k in range(_LOADED_MAX + 2):
        paths.append(tmp_path / f"m{k}" / "model.pt")
        paths[-1].parent.mkdir()
        torch.save({"model": model.state_dict(), "config": json.dumps(config_to_json(config))}, paths[-1])
    held, _ = load_model_cached(paths[0])
    forgotten = weakref.ref(load_model_cached(paths[1])[0])
    for path in paths[2:]:  # _LOADED_MAX more: both first ones drop out of the most recently used
        load_model_cached(path)
    gc.collect()
    assert load_model_cached(paths[0])[0] is held  # still held: the same object, not a second copy
    assert forgotten() is None  # held by nothing: not kept alive by the cache
    again, cfg = load_model_cached(paths[1])
    assert cfg.model == config.model and again is load_model_cached(paths[1])[0]


def test_a_cuda_device_is_refused_where_torch_cannot_run_cuda():
    from training.train import resolve_device

    if torch.cuda.is_available():  # a CUDA machine: the device is taken as asked
        assert resolve_device("cuda").type == "cuda"
    else:
        with pytest.raises(ValueError, match="device 'cuda', but this torch cannot run CUDA .*; use device 'cpu' or 'auto'"):
            resolve_device("cuda")
    assert resolve_device("cpu").type == "cpu"

