"""The REST service end to end: the real `corridor serve` on a loopback port, embedded Ray, the real
environment, real HDF5 datasets and models, at tiny sizes."""

from __future__ import annotations

import base64
import signal
import time

import numpy as np
import pytest

from harness import OTHER_WRITE, READ, Server, module_client, module_server, wait_for
from services.policy_factory import DT

pytestmark = pytest.mark.timeout(900)

server = module_server()
api = module_client()


@pytest.fixture(scope="module")
def dataset(api):
    """A rollout job through the API: 2 workers (Ray actors) of the exported tiny expert."""
    r = api.post("/v1/rollouts", json={"dataset": "walk", "policy": "tiny-expert", "steps": 300, "workers": 2,
                                       "envs_per_worker": 2, "seed": 3, "shard_steps": 100})
    assert r.status_code == 202, r.text
    job = wait_for(api, f"/v1/rollouts/{r.json()['id']}")
    assert job["state"] == "succeeded", job
    return job


@pytest.fixture(scope="module")
def model(api, dataset):
    r = api.post("/v1/trainings", json={"dataset": "walk", "variant": "msat", "preset": "tiny", "seed": 1, "name": "tiny-msat"})
    assert r.status_code == 202, r.text
    job = wait_for(api, f"/v1/trainings/{r.json()['id']}")
    assert job["state"] == "succeeded", job
    return job


def test_health_auth_and_scopes(server):
    with server.client(None) as anon, server.client("not-a-token-at-all") as bad, server.client(READ) as reader:
        assert anon.get("/healthz").json() == {"status": "ok"}
        ready = anon.get("/readyz")
        assert ready.status_code == 200 and all(ready.json()["checks"].values())
        r = anon.get("/v1/models")
        assert r.status_code == 401 and "bearer token" in r.json()["detail"] and r.headers["www-authenticate"] == "Bearer"
        assert bad.get("/v1/models").status_code == 401 and bad.get("/v1/models").json()["detail"] == "unknown bearer token"
        assert {m["name"] for m in reader.get("/v1/models").raise_for_status().json()} >= {"tiny-expert", "random"}
        r = reader.post("/v1/rollouts", json={"dataset": "nope", "policy": "random", "steps": 10})
        assert r.status_code == 403 and "needs scope 'write'" in r.json()["detail"]
        assert reader.post("/v1/schedules", json={"model": "random", "interval_s": 60}).status_code == 403
        assert not (server.home / "datasets" / "nope").exists()
        assert "openapi" in anon.get("/openapi.json").json() and anon.get("/docs").status_code == 200


def test_a_job_and_a_schedule_belong_to_the_token_that_submitted_them(server):
    """Another write token may see them but neither cancel, continue nor delete them (403 naming why; its
    dashboard offers no such control); the owner may. A job that has ended is not cancelled again: 409 saying how it ended."""
    with server.client() as mine, server.client(OTHER_WRITE) as theirs:
        r = mine.post("/v1/rollouts", json={"dataset": "owned", "policy": "random", "steps": 60_000, "workers": 0,
                                            "envs_per_worker": 1, "shard_steps": 64})
        assert r.status_code == 202, r.text
        job = r.json()["id"]
        sched = mine.post("/v1/schedules", json={"model": "random", "cron": "0 3 * * *", "episodes": 2}).json()["id"]
        try:
            assert theirs.get(f"/v1/rollouts/{job}").status_code == 200  # visible to every token
            # the dashboard offers each token only the controls the API takes from it
            cancel, delete = f'data-cancel="/v1/rollouts/{job}"', f'data-delete="/v1/schedules/{sched}"'
            assert cancel in mine.get("/ui/fragments/jobs").text and delete in mine.get("/ui/fragments/schedules").text
            assert job in theirs.get("/ui/fragments/jobs").text and cancel not in theirs.get("/ui/fragments/jobs").text
            assert sched in theirs.get("/ui/fragments/schedules").text and delete not in theirs.get("/ui/fragments/schedules").text
            refused = theirs.delete(f"/v1/rollouts/{job}")
            assert refused.status_code == 403, refused.text
            assert refused.json()["detail"] == f"rollout job {job} was submitted with another token; only that token may cancel it"
            refused = theirs.delete(f"/v1/schedules/{sched}")
            assert refused.status_code == 403 and "only that token may delete it" in refused.json()["detail"]
            assert mine.get(f"/v1/schedules/{sched}").status_code == 200  # still there
            assert mine.get(f"/v1/rollouts/{job}").json()["state"] in ("queued", "running")
            assert mine.delete(f"/v1/rollouts/{job}").status_code == 200
            ended = wait_for(mine, f"/v1/rollouts/{job}")
            assert ended["state"] == "cancelled", ended
            again = mine.delete(f"/v1/rollouts/{job}")
            assert again.status_code == 409 and again.json()["detail"] == (f"rollout job {job} has ended (cancelled); "
                                                                           "only a queued or running job is cancelled")
            refused = theirs.post(f"/v1/rollouts/{job}/continue")
            assert refused.status_code == 403 and "only that token may continue it" in refused.json()["detail"]
        finally:
            mine.delete(f"/v1/rollouts/{job}")
            assert mine.delete(f"/v1/schedules/{sched}").status_code in (204, 404)


def test_rollout_job_writes_a_valid_dataset(api, dataset, server):
    from datasets import TrajectoryDataset, verify_dataset

    assert dataset["steps"] >= 300 and dataset["episodes"] >= 1 and dataset["mean_return"] is not None
    info = api.get("/v1/datasets/walk").raise_for_status().json()
    assert info["steps"] == dataset["steps"] and info["episodes"] == dataset["episodes"]
    assert info["provenance"]["policy"]["id"] == "tiny-expert" and info["path"] == "walk"  # no server paths leak
    path = server.home / "datasets" / "walk"
    assert verify_dataset(path).ok
    with TrajectoryDataset.open(path) as ds:
        assert ds.num_steps == dataset["steps"] and abs(float(ds.episode_returns.mean()) - dataset["mean_return"]) < 1e-4
    assert any(d["name"] == "walk" for d in api.get("/v1/datasets").json())
    assert dataset["id"] in {j["id"] for j in api.get("/v1/rollouts").json()}
    again = api.post("/v1/rollouts", json={"dataset": "walk", "policy": "random", "steps": 10})
    assert again.status_code == 409 and "already exists" in again.text


def test_a_rollout_asks_for_the_experts_inference_mode_and_its_dataset_records_it(api, dataset, server):
    """`inference` as the CLI's --inference: exact by default (nothing recorded, so recipes keep their
    hashes), fast recorded in the manifest; an unknown mode is a 422 naming the choices."""
    from datasets import TrajectoryDataset

    bad = api.post("/v1/rollouts", json={"dataset": "turbo", "policy": "tiny-expert", "steps": 10, "inference": "turbo"})
    assert bad.status_code == 422 and "inference" in bad.text and "'exact' or 'fast'" in bad.text, bad.text
    r = api.post("/v1/rollouts", json={"dataset": "quick", "policy": "tiny-expert", "steps": 60, "workers": 0,
                                       "envs_per_worker": 2, "seed": 3, "inference": "fast"})
    assert r.status_code == 202, r.text
    assert wait_for(api, f"/v1/rollouts/{r.json()['id']}")["state"] == "succeeded"
    with TrajectoryDataset.open(server.home / "datasets" / "quick") as ds:
        assert ds.manifest.policy["inference"]["mode"] == "fast"
    with TrajectoryDataset.open(server.home / "datasets" / "walk") as ds:  # the default: exact, not recorded
        assert "inference" not in ds.manifest.policy


def test_cancelled_rollout_keeps_whole_committed_episodes(api, server):
    from datasets import TrajectoryDataset, verify_dataset

    r = api.post("/v1/rollouts", json={"dataset": "long", "policy": "random", "steps": 60_000, "workers": 1,
                                       "envs_per_worker": 2, "shard_steps": 64})
    job_id = r.json()["id"]
    wait_for(api, f"/v1/rollouts/{job_id}", done=lambda b: b["steps"] > 0, timeout=120)
    assert api.delete(f"/v1/rollouts/{job_id}").status_code == 200
    job = wait_for(api, f"/v1/rollouts/{job_id}")
    assert job["state"] == "cancelled" and 0 < job["steps"] < 200_000
    path = server.home / "datasets" / "long"
    assert verify_dataset(path).ok
    with TrajectoryDataset.open(path) as ds:
        assert ds.num_steps == job["steps"]


def test_training_job_registers_its_model(api, model):
    assert model["model"] == "tiny-msat" and model["result"]["metrics"]["step"] == model["result"]["metrics"]["total_steps"]
    assert np.isfinite(model["progress"]["loss"])
    card = api.get("/v1/models/tiny-msat").raise_for_status().json()
    assert card["kind"] == "decision-transformer" and card["card"]["variant"] == "msat" and card["card"]["dataset"] == "walk"
    assert api.post("/v1/trainings", json={"dataset": "walk", "preset": "tiny", "name": "tiny-msat"}).status_code == 409


def test_evaluation_job_equals_local_evaluation(api, model, server):
    """Greedy play is deterministic: the server's result must be what `corridor eval` computes here."""
    from services.policy_factory import PolicySource
    from workers.evaluation import evaluate_parallel

    r = api.post("/v1/evaluations", json={"model": "tiny-msat", "episodes": 3, "seed": 5, "greedy": True, "target_rtg": 3.0})
    assert r.status_code == 202, r.text
    job = wait_for(api, f"/v1/evaluations/{r.json()['id']}")
    assert job["state"] == "succeeded", job
    res = job["result"]
    local = evaluate_parallel(PolicySource(DT, str(server.home / "models" / "tiny-msat"), 5, True, 3.0), 3, seed=5, num_envs=3)
    assert res["returns"] == pytest.approx(local.returns) and res["lengths"] == local.lengths and res["target_rtg"] == 3.0
    assert res["variant"] == "msat" and len(res["seeds"]) == 3
    history = api.get("/v1/models/tiny-msat/evaluations").json()
    assert job["id"] in [h["id"] for h in history]


def test_schedule_fires_once_per_slot_and_records_results(api, model):
    r = api.post("/v1/schedules", json={"latest_variant": "msat", "interval_s": 2, "episodes": 1, "seed": 2})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    body = wait_for(api, f"/v1/schedules/{sid}", done=lambda b: sum(run["state"] == "succeeded" for run in b["runs"]) >= 2, timeout=120)
    assert api.delete(f"/v1/schedules/{sid}").status_code == 204
    runs = [run for run in body["runs"] if run["state"] == "succeeded"]
    assert all(run["model"] == "tiny-msat" and run["result"]["episodes"] == 1 for run in runs)
    slots = [run["slot"] for run in body["runs"]]
    assert len(slots) == len(set(slots)), slots  # each slot fired at most once
    assert all(b - a >= 2 - 1e-6 for a, b in zip(sorted(slots), sorted(slots)[1:])), slots  # slots are interval_s apart
    fired_jobs = {run["job_id"] for run in body["runs"] if run["job_id"]}
    scheduled = [j for j in api.get("/v1/evaluations").json() if j["schedule_id"] == sid]
    # every recorded firing is one evaluation of this schedule (at most one more fired between the last read and the delete)
    assert fired_jobs <= {j["id"] for j in scheduled} and len(scheduled) - len(fired_jobs) <= 1
    def fired_by_it():
        return [j["id"] for j in api.get("/v1/evaluations").json() if j["schedule_id"] == sid]

    before = fired_by_it()
    # the control: a schedule of the same interval made after the delete; once it has run twice, slots of
    # the deleted one have come and gone too, and none may have fired
    control = api.post("/v1/schedules", json={"latest_variant": "msat", "interval_s": 2, "episodes": 1, "seed": 3}).json()["id"]
    wait_for(api, f"/v1/schedules/{control}", done=lambda b: sum(run["state"] == "succeeded" for run in b["runs"]) >= 2, timeout=120)
    assert api.delete(f"/v1/schedules/{control}").status_code == 204
    assert fired_by_it() == before and api.get(f"/v1/schedules/{sid}").status_code == 404
    evaluated = [h for h in api.get("/v1/models/tiny-msat/evaluations").json() if h["schedule_id"] == sid]
    assert len(evaluated) >= 2


def test_session_plays_a_whole_episode_like_local_play(server, model):
    """An episode played through the session API (raw frames) equals the same greedy policy played here."""
    from services.policy_factory import PolicySource
    from workers.env import DeadlyCorridorEnv

    with server.client(READ) as c:  # inference needs only the read scope
        r = c.post("/v1/sessions", json={"model": "tiny-msat", "target_rtg": 4.0, "greedy": True})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        env = DeadlyCorridorEnv()
        seed = 11
        obs, _ = env.reset(seed=seed)
        total, reward, steps, done = 0.0, 0.0, 0, False
        actions = []
        while not done:
            step = c.post(f"/v1/sessions/{sid}/step", params={"reward": reward}, content=obs.tobytes(),
                          headers={"content-type": "application/octet-stream"})
            assert step.status_code == 200, step.text
            body = step.json()
            assert body["step"] == steps and sum(body["buttons"].values()) <= 4
            action = np.array(body["sub_actions"])
            actions.append(action)
            obs, reward, term, trunc, _ = env.step(action)
            total += reward
            steps += 1
            done = term or trunc
        env.close()
        assert c.get(f"/v1/sessions/{sid}").json()["steps"] == steps
        assert c.delete(f"/v1/sessions/{sid}").json()["state"] == "closed"
        gone = c.post(f"/v1/sessions/{sid}/step", content=obs.tobytes(), headers={"content-type": "application/octet-stream"})
        assert gone.status_code == 410 and "closed" in gone.json()["detail"]
    # the same greedy policy, played here on the same engine seed: the same actions, the same return
    policy = PolicySource(DT, str(server.home / "models" / "tiny-msat"), 0, True, 4.0)(1)
    env = DeadlyCorridorEnv()
    obs, _ = env.reset(seed=seed)
    local_actions, local_total, done = [], 0.0, False
    policy.reset(0)
    while not done:
        action = policy.act(obs[None], np.array([0]))[0]
        local_actions.append(action)
        obs, reward, term, trunc, _ = env.step(action)
        policy.observe(0, reward)
        local_total += reward
        done = term or trunc
    env.close()
    assert steps > 1 and np.array_equal(np.array(actions), np.array(local_actions)) and total == pytest.approx(local_total)


def test_a_session_streamed_over_a_websocket_steps_as_its_http_steps_do(server, model):
    """A session's steps over its WebSocket stream: the same actions as HTTP steps of an equal session
    given the same frames and rewards; a malformed message is answered with a 422 naming the message
    size, and the stream goes on; refusals before the upgrade carry the HTTP status and detail; a
    session ended meanwhile answers 410 and the server closes the stream; a client that leaves
    mid-step does not break the session."""
    import json
    import struct

    from websockets.exceptions import ConnectionClosed, InvalidStatus
    from websockets.sync.client import connect

    from harness import WRITE
    from workers.env import DeadlyCorridorEnv

    ws_url = server.url.replace("http://", "ws://")

    def stream(sid, token=READ):
        return connect(f"{ws_url}/v1/sessions/{sid}/stream", additional_headers={"Authorization": f"Bearer {token}"},
                       max_size=None, open_timeout=30)

    def message(reward, frame):
        return struct.pack("<d", reward) + frame.tobytes()

    with server.client(READ) as c:
        opened = c.post("/v1/sessions", json={"model": "tiny-msat", "target_rtg": 4.0, "greedy": True}).json()
        sid = opened["id"]
        assert opened["stream"]["path"] == f"/v1/sessions/{sid}/stream" and opened["stream"]["message_bytes"] == 8 + 3 * 72 * 128
        env = DeadlyCorridorEnv()
        obs, _ = env.reset(seed=5)
        frames, rewards, actions = [], [], []
        reward, done = 0.0, False
        with stream(sid) as ws:
            while not done and len(actions) < 40:
                ws.send(message(reward, obs))
                body = json.loads(ws.recv(timeout=60))
                assert body["step"] == len(actions), body
                frames.append(obs)
                rewards.append(reward)
                actions.append(body["sub_actions"])
                obs, reward, term, trunc, _ = env.step(np.array(body["sub_actions"]))
                done = term or trunc
            # malformed messages: answered, and the stream goes on from where it was
            ws.send("not a frame")
            text_reply = json.loads(ws.recv(timeout=30))
            assert text_reply["status"] == 422 and "27656 bytes" in text_reply["detail"][0]["msg"] and "text message" in text_reply["detail"][0]["msg"]
            ws.send(b"\0" * 100)
            short = json.loads(ws.recv(timeout=30))
            assert short["status"] == 422 and "got 100 bytes" in short["detail"][0]["msg"]
            ws.send(message(float("nan"), obs))
            nan = json.loads(ws.recv(timeout=30))
            assert nan["status"] == 422 and nan["detail"][0]["loc"] == ["body", "reward"]
            ws.send(message(reward, obs))
            assert json.loads(ws.recv(timeout=60))["step"] == len(actions)  # the bad messages took no step
        env.close()
        assert c.get(f"/v1/sessions/{sid}").json()["steps"] == len(actions) + 1
        # the same frames and rewards through HTTP steps of an equal session: the same actions
        twin = c.post("/v1/sessions", json={"model": "tiny-msat", "target_rtg": 4.0, "greedy": True}).json()["id"]
        for frame, r, action in zip(frames, rewards, actions):
            step = c.post(f"/v1/sessions/{twin}/step", params={"reward": r}, content=frame.tobytes(),
                          headers={"content-type": "application/octet-stream"})
            assert step.json()["sub_actions"] == action
        assert len(actions) > 5
        # refused before the upgrade, with the HTTP status and detail a step would get
        for token, status, words in [("nope", 401, "unknown bearer token"), (WRITE, 404, sid)]:
            with pytest.raises(InvalidStatus) as refused:
                stream(sid, token)
            assert refused.value.response.status_code == status and words in refused.value.response.body.decode()
        # a client that leaves with its step unanswered; the session goes on
        with stream(sid) as ws:
            ws.send(message(0.0, frames[0]))
        for _ in range(100):
            if c.get(f"/v1/sessions/{sid}").json()["steps"] == len(actions) + 2:
                break
            time.sleep(0.1)
        assert c.get(f"/v1/sessions/{sid}").json()["steps"] == len(actions) + 2
        # ended meanwhile: the step answers 410 and the server closes the stream
        with stream(sid) as ws:
            assert c.delete(f"/v1/sessions/{sid}").json()["state"] == "closed"
            ws.send(message(0.0, frames[0]))
            gone = json.loads(ws.recv(timeout=30))
            assert gone["status"] == 410 and "closed" in gone["detail"]
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=30)
            assert closed.value.rcvd.code == 1000
        with pytest.raises(InvalidStatus) as refused:
            stream(sid)
        assert refused.value.response.status_code == 410
        c.delete(f"/v1/sessions/{twin}")


def test_corridor_play_plays_the_same_episode_over_http_and_over_the_stream(server, model):
    """`corridor play` (the client loop users run): the same greedy episode, step for step, whichever
    transport carries its steps."""
    import subprocess

    from harness import CORRIDOR

    outputs = {}
    for transport, url in (([], server.url), (["--stream"], server.url + "/")):  # a URL as a browser writes it, too
        run = subprocess.run([CORRIDOR, "play", "--url", url, "--token", READ, "--model", "tiny-msat", "--target-rtg", "4",
                              "--seed", "11", *transport], capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr[-2000:]
        outputs[tuple(transport)] = run.stdout.split(", ")[:3]  # "episode 0 (seed 11): return R", "N steps", outcome
    assert outputs[()] == outputs[("--stream",)] and outputs[()][0].startswith("episode 0 (seed 11): return"), outputs


def test_json_frames_act_and_bad_frames(server, model):
    g = np.random.default_rng(0)
    frame = g.integers(0, 256, (3, 72, 128), dtype=np.uint8)
    b64 = base64.b64encode(frame.tobytes()).decode()
    with server.client(READ) as c:
        sid = c.post("/v1/sessions", json={"model": "tiny-msat", "target_rtg": 4.0, "greedy": True}).json()["id"]
        first = c.post(f"/v1/sessions/{sid}/step", json={"frame": b64, "reward": 0.0})
        assert first.status_code == 200, first.text
        act = c.post("/v1/act", json={"model": "tiny-msat", "frames": [b64], "target_rtg": 4.0}).json()
        assert act["sub_actions"] == first.json()["sub_actions"]  # stateless and session paths agree
        cases = [
            (dict(content=b"\0" * 100, headers={"content-type": "application/octet-stream"}), 422, "expected 27648 bytes"),
            (dict(json={"frame": "###", "reward": 0}), 422, "not valid base64"),
            (dict(json={"frame": base64.b64encode(b"12").decode()}), 422, "expected 27648 bytes"),
            (dict(json={"reward": 0}), 422, "frame"),
            (dict(content=b"x", headers={"content-type": "text/plain"}), 415, "application/octet-stream"),
        ]
        for kw, status, text in cases:
            r = c.post(f"/v1/sessions/{sid}/step", **kw)
            assert r.status_code == status and text in r.text, (kw.get("headers"), r.status_code, r.text)
        assert c.post("/v1/sessions/0123456789abcdef/step", json={"frame": b64}).status_code == 404
        r = c.post("/v1/act", json={"model": "tiny-expert", "frames": [b64]})
        assert r.status_code == 422 and "Decision Transformer" in r.text
        r = c.post("/v1/act", json={"model": "tiny-msat", "frames": [b64, b64], "actions": [[0, 0, 0, 5]], "rewards": [0.0]})
        assert r.status_code == 422 and "actions[0] = [0, 0, 0, 5]: expected 4 sub-actions, in 0..2, 0..2, 0..2, 0..1" in r.text
        short = base64.b64encode(b"12").decode()
        r = c.post("/v1/act", json={"model": "tiny-msat", "frames": [b64, short], "actions": [[0, 0, 0, 1]], "rewards": [0.0]})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "frames[1]"], r.text
        assert "frames[1]: expected 27648 bytes" in r.text  # which of the context's frames


def test_bad_input_names_the_field_and_the_choices(api):
    def detail(r):
        assert 400 <= r.status_code < 500, (r.status_code, r.text)
        return r.text

    from training.config import TOKENIZERS

    *others, last = map(repr, TOKENIZERS)  # the registry's variants, as a Literal names them
    assert f"{', '.join(others)} or {last}" in detail(api.post("/v1/trainings", json={"dataset": "walk", "variant": "gato"}))
    assert "standard" in detail(api.post("/v1/trainings", json={"dataset": "walk", "pe": "rope"}))
    text = detail(api.post("/v1/trainings", json={"dataset": "nothere", "preset": "tiny"}))
    assert "unknown dataset 'nothere'" in text and '"dataset"' in text
    assert "valid integer" in detail(api.post("/v1/trainings", json={"dataset": "walk", "overrides": {"n_layer": "x"}}))
    assert "unknown setting 'nope'" in detail(api.post("/v1/trainings", json={"dataset": "walk", "overrides": {"nope": 1}}))
    text = detail(api.post("/v1/evaluations", json={"model": "nobody"}))
    assert "unknown model 'nobody'" in text and "tiny-expert" in text
    text = detail(api.post("/v1/rollouts", json={"dataset": "x1", "policy": "nobody", "steps": 10}))
    assert "unknown policy 'nobody'" in text and "random" in text
    for bad in ("../etc", "a/b", "..", "A"):
        r = api.post("/v1/rollouts", json={"dataset": bad, "policy": "random", "steps": 10})
        assert r.status_code == 422 and "pattern" in r.text and r.json()["detail"][0]["loc"] == ["body", "dataset"]
    assert api.get("/v1/datasets/..%2F..%2Fetc").status_code in (404, 422)
    assert api.get("/v1/models/%2E%2E").status_code in (404, 422)
    text = detail(api.post("/v1/schedules", json={"model": "random", "cron": "61 * * * *"}))
    assert '"cron"' in text and "minute hour day month weekday" in text
    assert "exactly one of cron and interval_s" in detail(api.post("/v1/schedules", json={"model": "random"}))
    assert "exactly one of model and latest_variant" in detail(api.post("/v1/schedules", json={"interval_s": 5}))
    r = api.post("/v1/evaluations", content=b"{" + b" " * (5 * 1024 * 1024) + b"}", headers={"content-type": "application/json"})
    assert r.status_code == 413 and "max_body_bytes" in r.text

    def chunked():  # no content-length: the limit applies while the body is read
        for _ in range(6):
            yield b" " * (1024 * 1024)

    r = api.post("/v1/evaluations", content=chunked(), headers={"content-type": "application/json"})
    assert r.status_code == 413 and "max_body_bytes" in r.text
    assert "greater than or equal to 1" in detail(api.post("/v1/trainings", json={"dataset": "walk", "overrides": {"n_head": 0}}))
    for bad in ("NaN", "Infinity", "1e39"):  # JSON extensions Python accepts; never a 5xx
        r = api.post("/v1/sessions", content=f'{{"model": "random", "target_rtg": {bad}}}', headers={"content-type": "application/json"})
        assert r.status_code == 422 and "target_rtg" in r.text, (bad, r.status_code, r.text)
    assert api.post("/v1/rollouts", content=b"not json", headers={"content-type": "application/json"}).status_code == 422
    assert api.get("/v1/rollouts/not-an-id").status_code == 422 and api.get("/v1/rollouts/0123456789abcdef").status_code == 404


def test_metrics_are_prometheus_text(server, dataset):
    with server.client(None) as c:
        c.get("/healthz")
        text = c.get("/metrics").text
    assert 'corridor_http_request_duration_seconds_count{method="GET",route="/healthz",status="200"}' in text
    assert 'corridor_jobs{kind="rollout",state="succeeded"}' in text and "corridor_sessions_open" in text


def test_restart_keeps_jobs_and_schedules_and_marks_the_running_job_interrupted(tmp_path, policy_registry):
    from datasets import verify_dataset

    srv = Server(tmp_path / "home", policy_registry).start()
    try:
        with srv.client() as c:
            done = c.post("/v1/rollouts", json={"dataset": "small", "policy": "random", "steps": 40, "workers": 0,
                                                "envs_per_worker": 2}).json()
            assert wait_for(c, f"/v1/rollouts/{done['id']}")["state"] == "succeeded"
            sched = c.post("/v1/schedules", json={"model": "random", "cron": "0 3 * * *", "episodes": 2}).json()
            long = c.post("/v1/rollouts", json={"dataset": "crash", "policy": "random", "steps": 60_000, "workers": 0,
                                                "envs_per_worker": 2, "shard_steps": 64}).json()
            wait_for(c, f"/v1/rollouts/{long['id']}", done=lambda b: b["steps"] > 0, timeout=120)
        srv.stop(signal.SIGKILL)  # a crash: no shutdown code runs
        srv.start()
        with srv.client(READ) as c:
            jobs = {j["id"]: j for j in c.get("/v1/rollouts").json()}
            assert jobs[done["id"]]["state"] == "succeeded" and jobs[done["id"]]["steps"] >= 40
            assert jobs[long["id"]]["state"] == "interrupted" and "server stopped" in jobs[long["id"]]["error"]
            crashed = jobs[long["id"]]
            assert [s["id"] for s in c.get("/v1/schedules").json()] == [sched["id"]]
            assert c.get(f"/v1/schedules/{sched['id']}").json()["next_run"] is not None
        report = verify_dataset(srv.home / "datasets" / "crash")  # committed shards intact, temporaries cleared
        assert report.ok, report
        from datasets import TrajectoryDataset

        with TrajectoryDataset.open(srv.home / "datasets" / "crash") as ds:  # the job reports what the dataset holds
            assert ds.num_steps == crashed["steps"] > 0 and len(ds.episode_lengths) == crashed["episodes"]
        with srv.client() as c:
            third = c.post("/v1/rollouts", json={"dataset": "graceful", "policy": "random", "steps": 60_000, "workers": 0,
                                                 "envs_per_worker": 2, "shard_steps": 64}).json()
            wait_for(c, f"/v1/rollouts/{third['id']}", done=lambda b: b["steps"] > 0, timeout=120)
        proc = srv.proc
        srv.stop(signal.SIGTERM)  # graceful: uvicorn's shutdown and the lifespan's run
        log = srv.log.read_text()  # uvicorn re-raises the signal once it has shut down: -15
        assert proc.returncode in (0, -signal.SIGTERM) and "Application shutdown complete" in log and "Traceback" not in log
        srv.start()
        with srv.client(READ) as c:
            assert c.get(f"/v1/rollouts/{long['id']}").json()["state"] == "interrupted"
            job = c.get(f"/v1/rollouts/{third['id']}").json()
            assert job["state"] == "interrupted" and "shut down" in job["error"]
            assert len(c.get("/v1/rollouts").json()) == 3
        assert "stopped cleanly" in job["error"] and verify_dataset(srv.home / "datasets" / "graceful").ok
        with TrajectoryDataset.open(srv.home / "datasets" / "graceful") as ds:
            assert ds.num_steps == job["steps"] > 0
    finally:
        srv.kill()


def test_a_killed_job_process_fails_that_job_only(api, server):
    import os

    import psutil

    r = api.post("/v1/rollouts", json={"dataset": "doomed", "policy": "random", "steps": 60_000, "workers": 0,
                                       "envs_per_worker": 2, "shard_steps": 64})
    job_id = r.json()["id"]
    wait_for(api, f"/v1/rollouts/{job_id}", done=lambda b: b["steps"] > 0, timeout=120)
    server_proc = psutil.Process(server.proc.pid)
    actors = [p for p in server_proc.children(recursive=True) if "JobActor" in " ".join(p.cmdline())]
    assert len(actors) == 1, [p.cmdline() for p in server_proc.children(recursive=True)]
    os.kill(actors[0].pid, 9)
    job = wait_for(api, f"/v1/rollouts/{job_id}", timeout=60)
    assert job["state"] == "failed" and "process died" in job["error"]
    from datasets import TrajectoryDataset, verify_dataset

    path = server.home / "datasets" / "doomed"  # what was committed (or closed) stays, half-written shards go
    job = wait_for(api, f"/v1/rollouts/{job_id}", done=lambda b: "recovered_shards" in (b["progress"] or {}), timeout=30)
    assert verify_dataset(path).ok
    with TrajectoryDataset.open(path) as ds:
        assert ds.num_steps == job["progress"]["steps"] > 0
    assert api.get("/readyz").status_code == 200  # the server is still there and takes the next job
    again = api.post("/v1/evaluations", json={"model": "random", "episodes": 1}).json()
    assert wait_for(api, f"/v1/evaluations/{again['id']}")["state"] == "succeeded"
