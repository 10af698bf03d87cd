"""Every resource limit of services/limits.py on a real server with small limits: a request over a
limit is a 422 naming the limit and the setting that raises it; a full queue or session table is a
429 with Retry-After; a session is its opening token's (404 for any other). Also: a rollout's steps
written and committed, bodies Python's JSON parser gives up on, and the API docs served with no CDN."""

from __future__ import annotations

import re

import numpy as np
import pytest

from harness import READ, WRITE, module_server, wait_for

server = module_server(max_envs_per_request=4, max_rollout_workers=2, max_rollout_steps=50_000, max_eval_episodes=5,
                       max_schedules=1, max_sessions=3, max_sessions_per_token=2, max_running_jobs=1, max_queued_jobs=0)


def refused(r, field: str) -> str:
    assert r.status_code == 422, (r.status_code, r.text)
    msgs = [e["msg"] for e in r.json()["detail"] if e["loc"][-1] == field]
    assert msgs, r.json()
    return " ".join(msgs)


@pytest.mark.parametrize("request_, field, expected", [
    ({"workers": 2, "envs_per_worker": 3}, "envs_per_worker",
     "2 worker(s) x 3 envs_per_worker = 6 environments, more than the limit of 4 per request (settings: max_envs_per_request)"),
    ({"workers": 0, "envs_per_worker": 5}, "envs_per_worker", "1 worker(s) x 5 envs_per_worker = 5 environments"),
    ({"workers": 3, "envs_per_worker": 1}, "workers", "workers 3 is more than the limit of 2 (settings: max_rollout_workers)"),
    ({"steps": 50_001}, "steps", "steps 50001 is more than the limit of 50000 (settings: max_rollout_steps)"),
])
def test_a_rollout_over_a_limit_is_refused_naming_it_and_its_setting(server, request_, field, expected):
    with server.client() as api:
        body = {"dataset": "never", "policy": "random", "steps": 100, **request_}
        assert expected in refused(api.post("/v1/rollouts", json=body), field)
        assert api.get("/v1/rollouts").json() == []  # nothing was submitted
        doc = api.get("/openapi.json").json()["components"]["schemas"]["RolloutRequest"]["properties"]
        assert doc["envs_per_worker"]["maximum"] == 4 and "max_envs_per_request" in doc["envs_per_worker"]["description"]


def test_evaluations_and_schedules_are_bounded_and_schedules_counted(server):
    with server.client() as api:
        expected = "episodes 6 is more than the limit of 5 (settings: max_eval_episodes)"
        assert expected in refused(api.post("/v1/evaluations", json={"model": "random", "episodes": 6}), "episodes")
        assert expected in refused(api.post("/v1/schedules", json={"model": "random", "episodes": 6, "interval_s": 3600}),
                                   "episodes")
        first = api.post("/v1/schedules", json={"model": "random", "episodes": 1, "interval_s": 3600})
        assert first.status_code == 201, first.text
        try:
            r = api.post("/v1/schedules", json={"model": "random", "episodes": 1, "interval_s": 3600})
            assert r.status_code == 422 and "the limit is 1 (settings: max_schedules)" in r.text, r.text
        finally:
            assert api.delete(f"/v1/schedules/{first.json()['id']}").status_code == 204


def test_a_full_job_queue_is_429_with_retry_after_naming_the_settings(server):
    with server.client() as api:
        # 50k steps: ~35 s of play, so it still runs when the schedule below fires; cancelled at the end
        running = api.post("/v1/rollouts", json={"dataset": "busy", "policy": "random", "steps": 50_000, "workers": 0,
                                                 "envs_per_worker": 1})
        assert running.status_code == 202, running.text
        try:
            r = api.post("/v1/evaluations", json={"model": "random", "episodes": 1})
            assert r.status_code == 429 and int(r.headers["retry-after"]) > 0, (r.status_code, r.headers)
            assert "settings: max_running_jobs, max_queued_jobs" in r.json()["detail"]
            # progress: steps written by the worker are reported before any is committed (one 20k-step shard)
            job = wait_for(api, f"/v1/rollouts/{running.json()['id']}", done=lambda b: b["steps_written"] > 0 or b["state"] not in ("queued", "running"))
            assert job["state"] == "running" and job["steps"] == 0 < job["steps_written"] <= job["target_steps"] == 50_000, job
            page = api.get("/ui/fragments/jobs").text  # the jobs page says the same in words (a shard may commit meanwhile)
            assert re.search(r"\b\d+ of 50000 steps written, \d+ committed, \d+ episodes", page), page
            # a schedule firing meets the same admission rule: skipped and recorded as such, nothing queued
            sid = api.post("/v1/schedules", json={"model": "random", "episodes": 1, "interval_s": 1}).json()["id"]
            try:
                fired = wait_for(api, f"/v1/schedules/{sid}", done=lambda b: len(b["runs"]) >= 1, timeout=30)
            finally:
                assert api.delete(f"/v1/schedules/{sid}").status_code == 204
            assert fired["runs"][0]["state"] == "skipped" and fired["runs"][0]["detail"] == "skipped: the job queue was full", fired
            assert api.get("/v1/evaluations").json() == []
        finally:
            api.delete(f"/v1/rollouts/{running.json()['id']}")
            wait_for(api, f"/v1/rollouts/{running.json()['id']}")


def test_sessions_belong_to_their_token_and_each_token_has_a_cap(server):
    frame = np.zeros((3, 72, 128), np.uint8).tobytes()
    raw = {"content-type": "application/octet-stream"}
    with server.client(WRITE) as mine, server.client(READ) as theirs:
        opened = [mine.post("/v1/sessions", json={"model": "random"}) for _ in range(2)]
        assert all(r.status_code == 201 for r in opened), [r.text for r in opened]
        sid = opened[0].json()["id"]
        try:
            over = mine.post("/v1/sessions", json={"model": "random"})
            assert over.status_code == 429 and int(over.headers["retry-after"]) > 0
            assert "the limit per token is 2 (settings: max_sessions_per_token)" in over.json()["detail"]
            # another token: the session does not exist for it (read, step, end)
            assert theirs.get(f"/v1/sessions/{sid}").status_code == 404
            assert theirs.post(f"/v1/sessions/{sid}/step", content=frame, headers=raw).status_code == 404
            assert theirs.delete(f"/v1/sessions/{sid}").status_code == 404
            assert mine.post(f"/v1/sessions/{sid}/step", content=frame, headers=raw).json()["step"] == 0  # still the owner's
            assert mine.get(f"/v1/sessions/{sid}").json()["steps"] == 1
            # the other token has its own cap, and all tokens together max_sessions
            own = theirs.post("/v1/sessions", json={"model": "random"})
            assert own.status_code == 201, own.text
            full = theirs.post("/v1/sessions", json={"model": "random"})
            assert full.status_code == 429 and "the limit is 3 (settings: max_sessions)" in full.json()["detail"]
            assert int(full.headers["retry-after"]) > 0
            assert theirs.delete(f"/v1/sessions/{own.json()['id']}").json()["state"] == "closed"
            assert mine.get(f"/v1/sessions/{own.json()['id']}").status_code == 404  # closed, and still not mine
        finally:
            for r in opened:
                mine.delete(f"/v1/sessions/{r.json()['id']}")


@pytest.mark.parametrize("body, expected", [
    (b'{"model": "random", "seed": ' + b"7" * 5000 + b"}", "an integer with more than 4300 digits"),
    (b'{"model": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", "nested too deeply"),
    (b'{"model": "\xff"}', "not UTF-8"),
])
def test_bodies_the_json_parser_gives_up_on_say_why(server, body, expected):
    with server.client() as api:
        r = api.post("/v1/sessions", content=body, headers={"content-type": "application/json"})
        assert r.status_code == 422 and r.json()["detail"][0]["type"] == "json_invalid", r.text
        assert expected in r.json()["detail"][0]["msg"], r.text


def test_the_api_docs_load_their_assets_from_the_server(server):
    with server.client(None) as anonymous:
        for page, assets in (("/docs", ("swagger-ui-bundle.js", "swagger-ui.css")), ("/redoc", ("redoc.standalone.js",))):
            html = anonymous.get(page).text
            assert "cdn." not in html and "googleapis" not in html, html
            for asset in assets:
                assert f"/static-offline-docs/{asset}" in html
                r = anonymous.get(f"/static-offline-docs/{asset}")
                assert r.status_code == 200 and len(r.content) > 100_000, (asset, r.status_code)
        assert anonymous.get("/favicon.ico").status_code == 200


def test_the_machine_based_defaults_fit_the_machine_and_evaluations_fit_the_request_limit():
    from pydantic import ValidationError

    from services import limits
    from services.settings import Settings

    workers, envs = limits.default_max_rollout_workers(), limits.default_max_envs_per_request()
    assert workers >= 1 and 1 <= envs <= limits.ENVS_PER_CORE * limits.machine_cores()
    # the largest request the defaults allow takes at most half the memory, at the measured costs
    assert workers * limits.WORKER_MB + envs * limits.ENGINE_MB <= limits.machine_memory_mb() * limits.REQUEST_MEMORY_SHARE
    settings = Settings()
    assert (settings.max_rollout_workers, settings.max_envs_per_request) == (workers, envs)
    with pytest.raises(ValidationError, match="eval_workers 5 is more than max_envs_per_request 4"):
        Settings(eval_workers=5, max_envs_per_request=4)


def test_cgroup_v2_limits_are_read_from_their_files(tmp_path):
    """cpu.max and memory.max as the kernel writes them, in a cgroup root of our own: a quota rounds
    up to whole cores, "max" is no limit, a missing or malformed file is no limit, and the tightest
    of the process's cgroup and its parents binds."""
    from services import limits

    assert limits.cgroup_cpu_limit(tmp_path) is None and limits.cgroup_memory_limit_mb(tmp_path) is None  # no files
    (tmp_path / "cpu.max").write_text("max 100000\n")
    (tmp_path / "memory.max").write_text("max\n")
    assert limits.cgroup_cpu_limit(tmp_path) is None and limits.cgroup_memory_limit_mb(tmp_path) is None
    (tmp_path / "cpu.max").write_text("150000 100000\n")  # 1.5 cores
    (tmp_path / "memory.max").write_text(f"{3 * 2**30}\n")
    assert limits.cgroup_cpu_limit(tmp_path) == 2 and limits.cgroup_memory_limit_mb(tmp_path) == 3072
    (tmp_path / "cpu.max").write_text("50000 100000\n")  # half a core still runs on one
    assert limits.cgroup_cpu_limit(tmp_path) == 1
    (tmp_path / "cpu.max").write_text("garbage\n")
    assert limits.cgroup_cpu_limit(tmp_path) is None
    # this process's own cgroup below the root (from /proc/self/cgroup), with a tighter limit than the root's
    own = next(line[3:] for line in open("/proc/self/cgroup").read().splitlines() if line.startswith("0::")).strip("/")
    if own:
        (tmp_path / own).mkdir(parents=True)
        (tmp_path / own / "memory.max").write_text(f"{2**30}\n")
        assert limits.cgroup_memory_limit_mb(tmp_path) == 1024
    # the machine's cores and memory are the tighter of the machine's and the cgroup's
    (tmp_path / "cpu.max").write_text("100000 100000\n")
    assert limits.machine_cores(tmp_path) == 1
    assert limits.machine_memory_mb(tmp_path) == min(limits.machine_memory_mb(tmp_path / "none"), 1024 if own else 3072)


def test_without_a_cgroup_limit_the_machine_is_its_affinity_and_physical_memory(tmp_path):
    """On this machine, with the real /sys/fs/cgroup: what the CPU affinity and physical memory give
    when no cgroup v2 limit is there (as on this project's machines), else within the limit found."""
    import os

    from services import limits

    affinity = len(os.sched_getaffinity(0))
    physical = int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**20)
    assert limits.machine_cores(tmp_path) == affinity and limits.machine_memory_mb(tmp_path) == physical  # an empty root
    quota, memory = limits.cgroup_cpu_limit(), limits.cgroup_memory_limit_mb()
    assert limits.machine_cores() == (affinity if quota is None else min(affinity, quota))
    assert limits.machine_memory_mb() == (physical if memory is None else min(physical, memory))
    assert sum(map(len, limits.inference_slots(1))) == limits.machine_cores()
