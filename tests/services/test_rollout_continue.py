"""Continuing an interrupted rollout (POST /v1/rollouts/{id}/continue) on a real server: a crash
mid-rollout, a restart, then the continuation adds whole episodes into the same dataset until the
request's steps are committed, keeping every committed shard byte for byte, with new seeds."""

from __future__ import annotations

import hashlib
import signal

from harness import READ, Server, wait_for


def _digests(folder) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.glob("shard-*.h5"))}


def test_an_interrupted_rollout_continues_into_its_dataset_keeping_what_it_committed(tmp_path, policy_registry):
    from datasets import TrajectoryDataset, verify_dataset

    srv = Server(tmp_path / "home", policy_registry).start()
    data = srv.home / "datasets" / "cont"
    try:
        with srv.client() as c:
            first = c.post("/v1/rollouts", json={"dataset": "cont", "policy": "random", "steps": 6000, "workers": 1,
                                                 "envs_per_worker": 2, "shard_steps": 64, "seed": 5}).json()
            wait_for(c, f"/v1/rollouts/{first['id']}", done=lambda b: b["steps"] > 0, timeout=120)
        srv.stop(signal.SIGKILL)  # a crash: the job is interrupted, its dataset recovered at the next start
        srv.start()
        with srv.client(READ) as c:
            assert c.post(f"/v1/rollouts/{first['id']}/continue").status_code == 403  # a write route
        with srv.client() as c:
            interrupted = c.get(f"/v1/rollouts/{first['id']}").json()
            assert interrupted["state"] == "interrupted" and 0 < interrupted["steps"] < 6000
            kept = _digests(data)
            with TrajectoryDataset.open(data) as ds:
                old_ids = set(ds.episode_ids.tolist())
            assert f'data-post="/v1/rollouts/{first["id"]}/continue"' in c.get("/ui/fragments/jobs").text  # the dashboard offers it
            r = c.post(f"/v1/rollouts/{first['id']}/continue")
            assert r.status_code == 202, r.text
            # behind it in the queue (one job runs at a time): a rollout cancelled before it started frees
            # its dataset's name, and another rollout then writes a dataset of that name
            small = {"policy": "random", "steps": 40, "workers": 0, "envs_per_worker": 2}
            unstarted = c.post("/v1/rollouts", json={"dataset": "taken", **small}).json()["id"]
            assert c.delete(f"/v1/rollouts/{unstarted}").json()["error"] == "cancelled before it started"
            writer = c.post("/v1/rollouts", json={"dataset": "taken", **small}).json()["id"]
            done = wait_for(c, f"/v1/rollouts/{r.json()['id']}")
            assert wait_for(c, f"/v1/rollouts/{writer}")["state"] == "succeeded"
            refused = c.post(f"/v1/rollouts/{unstarted}/continue")  # nothing of that dataset is the cancelled one's
            assert refused.status_code == 409 and f"dataset 'taken' is rollout {writer}'s" in refused.text, refused.text
            page = c.get("/ui/fragments/jobs").text  # and offers neither that one nor the one continued already
            assert f"/v1/rollouts/{unstarted}/continue" not in page and f"/v1/rollouts/{first['id']}/continue" not in page
            assert done["state"] == "succeeded" and done["dataset"] == "cont", done
            assert done["steps"] >= 6000 and done["steps_written"] >= done["steps"]
            again = c.post(f"/v1/rollouts/{first['id']}/continue")  # once only
            assert again.status_code == 409 and f"continued already, by job {done['id']}" in again.text
            finished = c.post(f"/v1/rollouts/{done['id']}/continue")  # a succeeded rollout has nothing to continue
            assert finished.status_code == 409 and "only an interrupted or cancelled rollout" in finished.text
            assert c.post("/v1/rollouts/0123456789abcdef/continue").status_code == 404
        after = _digests(data)
        assert {name: after[name] for name in kept} == kept  # every committed shard kept as it was
        assert len(after) > len(kept)
        assert verify_dataset(data).ok
        with TrajectoryDataset.open(data, verify_checksums=True) as ds:
            assert ds.num_steps == done["steps"] and len(ds.episode_lengths) == done["episodes"]
            assert old_ids < set(ds.episode_ids.tolist())  # the old episodes are all there, and new ones
            assert len(set(ds.episode_seeds.tolist())) == len(ds.episode_lengths)  # no episode played twice
    finally:
        srv.kill()
