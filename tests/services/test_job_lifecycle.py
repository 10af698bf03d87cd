"""The job queue and how jobs end, on a real server: max_running_jobs, 429 beyond max_queued_jobs,
cancelling queued and running jobs (a cancel once acknowledged is honoured and frees the name), a
failed job's root cause, broken files that must not take a listing down, and a server SIGTERM
during a training, which stops it cleanly and resumes it at the next start."""

from __future__ import annotations

import base64
import json
import shutil
import signal

import h5py
import pytest

from harness import WRITE, Server, module_client, module_server, wait_for

pytestmark = pytest.mark.timeout(900)

server = module_server(max_running_jobs=1, max_queued_jobs=2)
api = module_client()


@pytest.fixture(scope="module")
def data(api):
    r = api.post("/v1/rollouts", json={"dataset": "d1", "policy": "tiny-expert", "steps": 300, "workers": 0, "envs_per_worker": 2,
                                       "seed": 1, "shard_steps": 100})
    assert r.status_code == 202, r.text
    assert wait_for(api, f"/v1/rollouts/{r.json()['id']}")["state"] == "succeeded"
    return "d1"


def _evaluation(api, episodes=200):
    r = api.post("/v1/evaluations", json={"model": "random", "episodes": episodes})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def test_one_job_runs_at_a_time_the_queue_is_bounded_and_queued_jobs_cancel(api, data):
    a = _evaluation(api)
    wait_for(api, f"/v1/evaluations/{a}", done=lambda b: b["state"] == "running", timeout=60)
    b, c = _evaluation(api, 1), _evaluation(api, 1)
    r = api.post("/v1/evaluations", json={"model": "random", "episodes": 1})
    assert r.status_code == 429 and "1 running and 2 waiting (settings: max_running_jobs, max_queued_jobs)" in r.text, r.text
    assert int(r.headers["retry-after"]) > 0
    assert {api.get(f"/v1/evaluations/{j}").json()["state"] for j in (b, c)} == {"queued"}  # max_running_jobs=1
    cancelled = api.delete(f"/v1/evaluations/{b}").json()
    assert cancelled["state"] == "cancelled" and cancelled["error"] == "cancelled before it started"
    assert api.delete(f"/v1/evaluations/{a}").status_code == 200  # running: an evaluation is stopped
    assert wait_for(api, f"/v1/evaluations/{a}")["state"] == "cancelled"
    done = wait_for(api, f"/v1/evaluations/{c}")
    assert done["state"] == "succeeded" and done["result"]["episodes"] == 1
    again = api.get(f"/v1/evaluations/{b}").json()
    assert again["state"] == "cancelled" and again["started"] is None  # a cancelled queued job never starts


def test_a_training_cancelled_at_once_never_registers_and_frees_its_name(api, server, data):
    for i in range(4):
        r = api.post("/v1/trainings", json={"dataset": data, "variant": "mat", "preset": "tiny", "name": "hasty"})
        assert r.status_code == 202, (i, r.text)  # the name is free again after each cancel
        job_id = r.json()["id"]
        assert api.delete(f"/v1/trainings/{job_id}").status_code == 200
        job = wait_for(api, f"/v1/trainings/{job_id}")
        assert job["state"] == "cancelled" and job["model"] is None, job
        assert api.get("/v1/models/hasty").status_code == 404
        assert "hasty" not in [m["name"] for m in api.get("/v1/models").json()]
        assert not (server.home / "models" / "hasty").exists()


def test_a_resumed_training_cancelled_while_queued_frees_its_name(tmp_path, policy_registry):
    """In process (the app without its lifespan, so no job starts): a training the last server stop
    interrupted after a checkpoint is resumed as a queued job; cancelling that job frees the name as
    cancelling a running training does, and no later start resumes it."""
    import warnings

    with warnings.catch_warnings():  # Starlette's notice that it would rather drive httpx2: this test needs neither
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient

    from services.api.app import create_app, resume_trainings
    from services.settings import Settings

    home = tmp_path / "home"
    (home / "datasets" / "d").mkdir(parents=True)
    (home / "datasets" / "d" / "manifest.json").write_text("{}")  # enough for the name check: the job never runs
    app = create_app(Settings(home=home, tokens={WRITE: "write"}, policy_registry=policy_registry))
    store, catalog, jobs = app.state.store, app.state.catalog, app.state.jobs
    api = TestClient(app, headers={"Authorization": f"Bearer {WRITE}"})  # not entered: no lifespan
    body = {"dataset": "d", "preset": "tiny", "name": "x"}
    first = api.post("/v1/trainings", json=body).json()["id"]
    (home / "models" / "x").mkdir(parents=True)
    (home / "models" / "x" / "model.pt").write_bytes(b"its checkpoint")
    store.mark_interrupted()  # the server stopped while it trained
    resume_trainings(store, catalog, jobs)  # what the next start does
    resumed = store.job(first)["progress"]["resumed_by"]
    assert store.job(resumed)["state"] == "queued"
    cancelled = api.delete(f"/v1/trainings/{resumed}").json()
    assert cancelled["state"] == "cancelled" and cancelled["error"] == "cancelled before it started"
    assert not (home / "models" / "x").exists()
    assert api.get("/v1/models/x").status_code == 404
    r = api.post("/v1/trainings", json=body)
    assert r.status_code == 202, r.text  # the name is free again
    store.mark_interrupted()
    resume_trainings(store, catalog, jobs)  # a later start resumes neither
    assert store.jobs("training", state="queued") == []


def test_a_cancelled_training_that_never_starts_is_killed_after_the_grace_and_frees_its_slot(tmp_path, policy_registry,
                                                                                             random_dataset):
    """A training whose actor waits for a GPU this cluster lacks never gets to stop itself: after
    job_cancel_grace_s the cancel kills it, so it ends cancelled and frees its name and its running slot."""
    shutil.copytree(random_dataset, tmp_path / "home" / "datasets" / "d")
    srv = Server(tmp_path / "home", policy_registry, training_gpus=1, job_cancel_grace_s=1).start()
    try:
        with srv.client(WRITE) as api:
            r = api.post("/v1/trainings", json={"dataset": "d", "preset": "tiny", "name": "waiting"})
            assert r.status_code == 202, r.text
            job = wait_for(api, f"/v1/trainings/{r.json()['id']}", done=lambda b: b["state"] == "running", timeout=30)
            assert api.delete(f"/v1/trainings/{job['id']}").status_code == 200
            job = wait_for(api, f"/v1/trainings/{job['id']}", timeout=30)
            assert job["state"] == "cancelled" and job["error"] == "cancelled: the job's process was stopped", job
            assert not (srv.home / "models" / "waiting").exists()
            assert 'corridor_jobs{kind="training",state="running"}' not in api.get("/metrics").text  # its slot is free
        assert "has not stopped: killing it" in srv.log.read_text()
    finally:
        srv.kill()


def test_a_failed_training_records_its_root_cause_relative_to_home_and_frees_its_name(api, server, data):
    bad = server.home / "datasets" / "d2"
    shutil.copytree(server.home / "datasets" / data, bad)
    shard = sorted(bad.glob("shard-*.h5"))[0]
    with h5py.File(shard, "r+") as f:  # same size, different bytes: caught by the checksum on open
        f["steps/reward"][0] += 1.0
    r = api.post("/v1/trainings", json={"dataset": "d2", "variant": "baseline", "preset": "tiny", "name": "doomed"})
    assert r.status_code == 202, r.text
    job = wait_for(api, f"/v1/trainings/{r.json()['id']}")
    assert job["state"] == "failed"
    assert job["error"].startswith(f"ShardError: datasets/d2/{shard.name}: checksum mismatch"), job["error"]
    assert str(server.home) not in json.dumps(job)
    assert api.get("/v1/models/doomed").status_code == 404 and not (server.home / "models" / "doomed").exists()
    r = api.post("/v1/trainings", json={"dataset": data, "variant": "baseline", "preset": "tiny", "name": "doomed"})
    assert r.status_code == 202, r.text  # the name is not blocked
    api.delete(f"/v1/trainings/{r.json()['id']}")
    wait_for(api, f"/v1/trainings/{r.json()['id']}")


def test_a_broken_manifest_or_card_does_not_take_a_listing_down(api, server, data):
    home = server.home
    broken = home / "datasets" / "nulls"
    broken.mkdir()
    manifest = json.loads((home / "datasets" / data / "manifest.json").read_text())
    (broken / "manifest.json").write_text(json.dumps({**manifest, "shards": None}))
    gappy = home / "datasets" / "gappy"  # a shard gone: listed as skipped, named relative to the home
    shutil.copytree(home / "datasets" / data, gappy)
    gone = sorted(gappy.glob("shard-*.h5"))[1]
    gone.unlink()
    (home / "models" / "garbled").mkdir()
    (home / "models" / "garbled" / "card.json").write_text("{not json")
    (home / "models" / "hollow").mkdir()
    (home / "models" / "hollow" / "card.json").write_text(json.dumps({"kind": "decision-transformer"}))
    try:
        r = api.get("/v1/datasets")
        assert r.status_code == 200
        listed = {d["name"]: d for d in r.json()}
        assert listed[data]["steps"] >= 300  # the good one stands
        assert "datasets/nulls/manifest.json: malformed manifest" in listed["nulls"]["error"]
        r = api.get("/v1/datasets/nulls")
        assert r.status_code == 409 and "datasets/nulls/manifest.json" in r.json()["detail"]
        r = api.get("/v1/datasets/gappy")
        assert r.status_code == 200 and r.json()["skipped_shards"] == [f"datasets/gappy/{gone.name}: missing: listed in the "
                                                                       "manifest but not on disk"], r.text
        r = api.get("/v1/models")
        assert r.status_code == 200
        models = {m["name"]: m for m in r.json()}
        assert "models/garbled/card.json: unreadable model card" in models["garbled"]["error"]
        assert "models/hollow/card.json: malformed model card" in models["hollow"]["error"]
        assert "card" in models["tiny-expert"] and "random" in models
        for name in ("garbled", "hollow"):
            r = api.get(f"/v1/models/{name}")
            assert r.status_code == 409 and f"models/{name}/card.json" in r.json()["detail"], r.text
            r = api.post("/v1/evaluations", json={"model": name})
            assert r.status_code == 409 and f"models/{name}/card.json" in r.text, r.text
        card = {"variant": "msat", "pe": "standard", "data": {"return": {"max": 1.0}}, "registered": 1}
        frame = base64.b64encode(bytes(27_648)).decode()
        (home / "models" / "hollow" / "card.json").write_text(json.dumps(card))
        for damage in ("not a checkpoint", "missing"):  # a good card over a model.pt that is not one, then over none
            (home / "models" / "hollow" / "model.pt").write_bytes(b"not a checkpoint")
            if damage == "missing":
                (home / "models" / "hollow" / "model.pt").unlink()
            for route, request in (("/v1/sessions", {"model": "hollow"}), ("/v1/analyses", {"model": "hollow"}),
                                   ("/v1/act", {"model": "hollow", "frames": [frame], "actions": []})):
                r = api.post(route, json=request)
                why = "not a checkpoint written by `corridor train`" if damage != "missing" else "missing"
                assert r.status_code == 409 and f"model 'hollow' cannot be loaded: models/hollow/model.pt: {why}" in r.text, (route, r.text)
        from datasets import DatasetWriter

        DatasetWriter.create(home / "datasets" / "empty", env={}, policy={"id": "random"}, seeds={})  # a rollout just begun
        r = api.get("/ui/fragments/datasets/empty")
        assert r.status_code == 200 and "no episodes yet" in r.text and "nan" not in r.text, r.text
        for text in (api.get("/v1/datasets").text, api.get("/v1/models").text, api.get("/v1/datasets/nulls").text,
                     api.get("/v1/datasets/gappy").text):
            assert str(home) not in text  # no server path in a response
    finally:
        shutil.rmtree(broken)
        shutil.rmtree(gappy)
        shutil.rmtree(home / "datasets" / "empty", ignore_errors=True)
        shutil.rmtree(home / "models" / "garbled")
        shutil.rmtree(home / "models" / "hollow")


def test_a_server_sigterm_stops_a_training_cleanly_and_the_next_start_resumes_it(tmp_path, policy_registry, random_dataset):
    shutil.copytree(random_dataset, tmp_path / "home" / "datasets" / "d")  # 900 steps: 56 optimizer steps an epoch, one epoch
    srv = Server(tmp_path / "home", policy_registry).start()
    try:
        with srv.client(WRITE) as api:
            r = api.post("/v1/trainings", json={"dataset": "d", "variant": "msat", "preset": "tiny", "name": "patient",
                                                "overrides": {"epochs": 1}})
            assert r.status_code == 202, r.text
            first = r.json()["id"]
            wait_for(api, f"/v1/trainings/{first}", done=lambda b: (b["progress"] or {}).get("step", 0) >= 3, timeout=180)
        srv.stop(signal.SIGTERM)
        assert (srv.home / "models" / "patient" / "model.pt").is_file()  # the checkpoint written on the way out
        srv.start()
        with srv.client(WRITE) as api:
            old = api.get(f"/v1/trainings/{first}").json()
            assert old["state"] == "interrupted" and "stopped cleanly" in old["error"], old
            stopped_at = old["result"]["metrics"]["step"]
            assert 3 <= stopped_at < old["result"]["metrics"]["total_steps"]
            resumed = old["progress"]["resumed_by"]
            job = wait_for(api, f"/v1/trainings/{resumed}", timeout=400)
            assert job["state"] == "succeeded" and job["model"] == "patient", job
            metrics = job["result"]["metrics"]
            assert metrics["step"] == metrics["total_steps"] > stopped_at
            assert api.get("/v1/models/patient").status_code == 200
    finally:
        srv.kill()
