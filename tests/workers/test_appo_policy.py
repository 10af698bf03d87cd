"""The plain-torch policy computes what Sample Factory's own actor-critic computes, in every
precision it offers, and plays the same greedy actions wherever the rounding cannot decide them.

Tolerances, stated once (absolute, on logits, values and the GRU state after several recurrent steps):

* exact (fp32 eager): 1e-5, rounding-order noise only;
* fast in fp32 (channels-last, the normaliser folded): 1e-4;
* fast in bf16 (the default of ``--inference fast`` where the CPU runs bf16 natively): 0.03. Measured:
  0.002 on a randomly initialised Sample Factory model, 0.011 for the committed expert on its own
  frames; a wrong layout, a missing normaliser or a GRU gate mix-up gives errors of order 1.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import sample_factory_actor_critic
from datasets.schema import ACTION_NVEC
from workers.appo_policy import (
    AppoPolicyNet,
    BatchedAppoPolicy,
    FastAppoPolicyNet,
    PolicyInference,
    convert_sample_factory_state,
    resolve_inference,
)
from workers.policy_knobs import ActionMixing

TOLERANCE = {"exact": 1e-5, "fast-fp32": 1e-4, "fast-bf16": 0.03}


def _net_in(precision: str, net: AppoPolicyNet) -> torch.nn.Module:
    if precision == "exact":
        return net
    return FastAppoPolicyNet(net, torch.bfloat16 if precision == "fast-bf16" else torch.float32).eval()


@pytest.mark.parametrize("precision", sorted(TOLERANCE))
def test_logits_equal_sample_factory_actor_critic(precision):
    cfg, sf_model = sample_factory_actor_critic()
    net = AppoPolicyNet(rnn_size=cfg.rnn_size)
    net.load_state_dict(convert_sample_factory_state(sf_model.state_dict()))
    net.eval()
    ours = _net_in(precision, net)
    tol = TOLERANCE[precision]
    rng = np.random.default_rng(1)
    B = 5
    h_sf = torch.from_numpy(rng.normal(size=(B, cfg.rnn_size)).astype(np.float32))
    h_ours = h_sf.clone()
    with torch.no_grad():
        for _ in range(6):  # recurrent steps: errors carried in the GRU state must stay bounded
            obs = torch.from_numpy(rng.integers(0, 256, size=(B, 3, 72, 128), dtype=np.uint8))
            out = sf_model(sf_model.normalize_obs({"obs": obs}), h_sf)
            logits, value, h_ours = ours(obs, h_ours)
            h_sf = out["new_rnn_states"]
            assert logits.dtype == value.dtype == h_ours.dtype == torch.float32
            assert torch.allclose(logits, out["action_logits"], atol=tol), (logits - out["action_logits"]).abs().max()
            assert torch.allclose(value, out["values"], atol=tol), (value - out["values"]).abs().max()
            assert torch.allclose(h_ours, h_sf, atol=tol), (h_ours - h_sf).abs().max()
    assert logits.shape == (B, 11) and logits.std() > 0


def _greedy_margins(logits: np.ndarray) -> np.ndarray:
    """(T, 11) logits -> (T,) the smallest gap between the best and second-best logit of any sub-action."""
    bounds = np.cumsum((0, *ACTION_NVEC))
    gaps = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        top2 = np.sort(logits[:, a:b], axis=1)[:, -2:]
        gaps.append(top2[:, 1] - top2[:, 0])
    return np.min(gaps, axis=0)


def test_fast_inference_plays_the_exact_greedy_actions_wherever_rounding_cannot_decide():
    """A seeded greedy rollout of the committed expert (exact), replayed frame by frame through the
    bf16 fast path with its own GRU state: its logits stay within the bf16 tolerance, an action may
    differ only where the exact logits' top two are within twice it, and so the rollout's action
    distribution moves (total variation, per sub-action) by at most the share of such steps."""
    from workers.episodes import BatchedEpisodes, episode_seed
    from workers.policy_registry import PolicyRegistry

    tol = TOLERANCE["fast-bf16"]
    net, _ = PolicyRegistry().load_net("deadly-corridor-appo")
    exact = BatchedAppoPolicy(net, 4, ActionMixing(greedy=True), seed=0)
    fast = BatchedAppoPolicy(net, 4, ActionMixing(greedy=True), seed=0, inference=PolicyInference("fast", bf16=True))
    events: list[tuple] = []  # ("reset", env) and ("act", obs, envs, actions) in the rollout's order
    act, reset = exact.act, exact.reset

    def recording_act(obs, idx):
        actions = act(obs, idx)
        events.append(("act", obs.copy(), np.asarray(idx).copy(), actions))
        return actions

    def recording_reset(i):
        events.append(("reset", i))
        reset(i)

    exact.act, exact.reset = recording_act, recording_reset
    BatchedEpisodes(4, exact, lambda k: episode_seed(0, 0, k), record=False, max_episodes=8).run_to_end()
    # replay the same frames through both nets, each with its own GRU state, reset where the rollout's was
    h_exact, h_fast = torch.zeros(4, 512), torch.zeros(4, 512)
    logits_exact, logits_fast, played = [], [], []
    with torch.inference_mode():
        for event in events:
            if event[0] == "reset":
                h_exact[event[1]], h_fast[event[1]] = 0.0, 0.0
                continue
            _, obs, idx, actions = event
            o = torch.from_numpy(obs)
            le, _, he = exact.net(o, h_exact[idx])
            lf, _, hf = fast.net(o, h_fast[idx])
            logits_exact.append(le.numpy()), logits_fast.append(lf.numpy()), played.append(actions)
            h_exact[idx], h_fast[idx] = he, hf
    le, lf = np.concatenate(logits_exact), np.concatenate(logits_fast)
    assert len(le) > 200 and np.abs(lf - le).max() < tol, np.abs(lf - le).max()
    a_exact, a_fast = exact._sample_exact(torch.from_numpy(le)), fast._sample_fast(lf)
    assert np.array_equal(a_exact, np.concatenate(played)), "the replay reproduces the rollout's own actions"
    ambiguous = _greedy_margins(le) < 2 * tol
    differ = (a_exact != a_fast).any(axis=1)
    assert not (differ & ~ambiguous).any(), "an action flipped where the exact logits were decided by more than 2x the tolerance"
    for k, n in enumerate(ACTION_NVEC):
        p_exact = np.bincount(a_exact[:, k], minlength=n) / len(a_exact)
        p_fast = np.bincount(a_fast[:, k], minlength=n) / len(a_fast)
        assert 0.5 * np.abs(p_exact - p_fast).sum() <= ambiguous.mean(), (k, p_exact, p_fast, ambiguous.mean())


def test_gumbel_max_sampling_draws_the_softmax_distribution():
    """The fast path's sampler is a categorical draw with the same probabilities as torch.multinomial's."""
    logits = np.array([[0.3, -1.0, 1.2, 0.0, 0.0, 0.0, 2.0, -2.0, 0.5, 0.7, -0.7]], dtype=np.float32)
    net = AppoPolicyNet().eval()
    for temperature in (1.0, 0.5):
        fast = BatchedAppoPolicy(net, 1, ActionMixing(temperature=temperature), seed=5, inference=PolicyInference("fast"))
        draws = fast._sample_fast(np.repeat(logits, 40_000, axis=0))  # (40000, 4)
        bounds = np.cumsum((0, *ACTION_NVEC))
        for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
            expected = torch.softmax(torch.from_numpy(logits[0, a:b]) / temperature, 0).numpy()
            observed = np.bincount(draws[:, k], minlength=b - a) / len(draws)
            assert np.abs(observed - expected).max() < 0.01, (k, temperature, observed, expected)  # 4 sigma ~ 0.01
    again = BatchedAppoPolicy(net, 1, seed=5, inference=PolicyInference("fast"))._sample_fast(np.repeat(logits, 100, axis=0))
    assert np.array_equal(again, BatchedAppoPolicy(net, 1, seed=5, inference=PolicyInference("fast"))._sample_fast(np.repeat(logits, 100, axis=0)))


def test_inference_modes_are_checked_and_recorded_only_when_not_exact():
    assert PolicyInference().manifest_entry() is None  # exact datasets keep the manifest hashes they had
    fast = resolve_inference("fast")
    assert fast.manifest_entry()["mode"] == "fast" and fast.manifest_entry()["precision"] in ("bf16", "fp32")
    with pytest.raises(ValueError, match="unknown inference mode 'half'; choose one of exact, fast"):
        resolve_inference("half")
    with pytest.raises(ValueError, match="bf16 needs mode 'fast'"):
        PolicyInference("exact", bf16=True)


def test_batched_policy_actions_and_mixing():
    torch.manual_seed(0)
    net = AppoPolicyNet().eval()
    obs = np.random.default_rng(0).integers(0, 256, size=(4, 3, 72, 128), dtype=np.uint8)
    greedy = BatchedAppoPolicy(net, 4, ActionMixing(greedy=True))
    a1 = greedy.act(obs, np.arange(4))
    greedy.reset(0), greedy.reset(1), greedy.reset(2), greedy.reset(3)
    assert np.array_equal(a1, greedy.act(obs, np.arange(4))), "greedy from the same state is deterministic"
    assert a1.shape == (4, 4) and (a1 < np.array([3, 3, 3, 2])).all()
    assert not greedy.hidden.eq(0).all(), "the GRU state advances"
    sampled = [BatchedAppoPolicy(net, 4, ActionMixing(), seed=s).act(obs, np.arange(4)) for s in (1, 1, 2)]
    assert np.array_equal(sampled[0], sampled[1])
    noisy = BatchedAppoPolicy(net, 4, ActionMixing(greedy=True, epsilon=1.0), seed=3)
    draws = np.concatenate([noisy.act(obs, np.arange(4)) for _ in range(50)])
    assert len(np.unique(draws[:, 0])) == 3 and len(np.unique(draws[:, 3])) == 2
    with pytest.raises(ValueError, match="epsilon must be in"):
        ActionMixing(epsilon=1.5)
    for temperature in (0, -1.0, float("nan"), float("inf"), 100.5):  # NaN passed a `<= 0` check
        with pytest.raises(ValueError, match=r"temperature must be in \(0, 100\], got"):
            ActionMixing(temperature=temperature)
    assert ActionMixing(temperature=100).temperature == 100


def test_export_writes_weights_card_and_checksum(policy_registry):
    import json

    from datasets.writer import sha256_of
    from workers.policy_registry import PolicyRegistry

    reg = PolicyRegistry(policy_registry)
    assert reg.names() == ["tiny-expert"]
    card = reg.card("tiny-expert")
    policy = policy_registry / "tiny-expert" / "policy.pt"
    assert card["sha256"] == sha256_of(policy) and card["frames_trained"] == 1234 and card["train_step"] == 7
    ev = card["evaluation"]
    assert ev["episodes"] == 3 == len(ev["returns"]) == len(ev["seeds"]) and len(set(ev["seeds"])) == 3
    assert ev["return_mean"] == pytest.approx(np.mean(ev["returns"]))
    assert "corridor appo export" in card["command"]
    blob = torch.load(policy, weights_only=True)  # no optimizer, nothing but tensors and plain values
    assert set(blob) == {"state_dict", "meta"} and "optimizer" not in json.dumps(blob["meta"])
    assert policy.stat().st_size < 12.5e6
    assert "return" in (policy_registry / "tiny-expert" / "card.md").read_text()
    with pytest.raises(KeyError, match="unknown policy 'nope'.*tiny-expert"):
        reg.card("nope")
    with pytest.raises(ValueError, match="invalid policy name"):
        reg.card("../tiny-expert")


def test_export_names_a_damaged_experiment_file(tmp_path):
    """A Sample Factory experiment whose config.json or checkpoint is missing, not JSON, junk, empty or
    another torch file: one ValueError (FileNotFoundError when missing) naming the file, which
    `corridor appo export` prints as one line, rc 2 (they were JSON errors without the file, an
    UnpicklingError traceback, Click's bare "Aborted.")."""
    import json
    import re

    from workers.appo_policy import SUPPORTED_SF_CONFIG
    from workers.policy_registry import load_sample_factory_checkpoint

    (tmp_path / "exp" / "checkpoint_p0").mkdir(parents=True)
    config, ckpt = tmp_path / "exp" / "config.json", tmp_path / "exp" / "checkpoint_p0" / "c.pth"
    ckpt.write_text("junk")
    with pytest.raises(FileNotFoundError, match=re.escape(f"{config}: missing")):
        load_sample_factory_checkpoint(ckpt)
    config.write_text("{bad")
    with pytest.raises(ValueError, match=re.escape(f"{config}: not valid JSON")):
        load_sample_factory_checkpoint(ckpt)
    config.write_text(json.dumps(SUPPORTED_SF_CONFIG))
    for write, expected in ((lambda: ckpt.write_text("junk"), "not a torch file Sample Factory wrote (UnpicklingError"),
                            (lambda: ckpt.write_bytes(b""), "empty, or cut short"),
                            (lambda: torch.save({"weights": torch.zeros(2)}, ckpt),
                             "not a Sample Factory checkpoint (it has no model, env_steps, train_step)")):
        write()
        with pytest.raises(ValueError, match=re.escape(f"{ckpt}: {expected}")):
            load_sample_factory_checkpoint(ckpt)


def test_a_fast_rollout_records_its_inference_and_an_exact_one_records_none(tmp_path, policy_registry):
    """Through the real CLI: ``--inference fast`` lands in the manifest (the dataset says how its
    actions were computed); the default adds nothing, so every exact recipe keeps its manifest hash."""
    from conftest import run_cli
    from datasets.manifest import Manifest

    for mode in ("exact", "fast"):
        run_cli("rollout", "--policy", "tiny-expert", "--steps", 120, "--workers", 0, "--envs-per-worker", 2,
                "--inference", mode, "--out", tmp_path / mode, "--registry", policy_registry)
    assert "inference" not in Manifest.load(tmp_path / "exact").policy
    recorded = Manifest.load(tmp_path / "fast").policy["inference"]
    assert recorded["mode"] == "fast" and recorded["precision"] == ("bf16" if resolve_inference("fast").bf16 else "fp32")
    bad = run_cli("rollout", "--policy", "tiny-expert", "--steps", 10, "--inference", "turbo", "--out", tmp_path / "bad",
                  "--registry", policy_registry, check=False)
    refusal = " ".join(bad.stderr.replace("│", " ").split())  # typer's error box, unwrapped
    assert bad.returncode == 2 and "'--inference'" in refusal and "'turbo' is not one of 'exact', 'fast'" in refusal, bad.stderr
