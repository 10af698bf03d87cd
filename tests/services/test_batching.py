"""Micro-batched inference: concurrent session steps of one model share a forward pass and choose the
actions they would have chosen alone; a client that leaves mid-batch fails no one else. On the real
store, catalog and a trained tiny Decision Transformer; the disconnect through the real server."""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time

import numpy as np
import pytest

from harness import READ, Server
from services.batching import CoreSlots, MicroBatcher
from services.limits import machine_cores

STEPS = 14  # past the tiny model's context of 8: the window slides
SESSIONS = [dict(greedy=True, seed=0, target_rtg=4.0), dict(greedy=False, seed=1, target_rtg=4.0),
            dict(greedy=False, seed=2, target_rtg=1.0), dict(greedy=True, seed=3, target_rtg=None)]


@pytest.fixture(scope="module")
def home(tmp_path_factory, random_dataset):
    """A server home holding 'tiny-msat', trained here on the session's random dataset."""
    from datasets import TrajectoryDataset
    from services.catalog import Catalog
    from training.config import preset_config
    from training.train import train

    root = tmp_path_factory.mktemp("batching")
    with TrajectoryDataset.open(random_dataset) as ds:
        train(preset_config("tiny", variant="msat", epochs=1), ds, root / "run", progress=False)
    Catalog(root / "home").import_run(root / "run", "tiny-msat")
    return root / "home"


def _play(sessions, ids: list[str], together: bool) -> np.ndarray:
    """STEPS steps of every session on fixed frames and rewards: all at once (threads released together
    each step) or one after another. -> (sessions, STEPS, 4) actions."""
    rng = np.random.default_rng(7)
    frames = rng.integers(0, 256, (len(ids), STEPS, 3, 72, 128), dtype=np.uint8)
    rewards = rng.normal(size=(len(ids), STEPS)).round(2)
    actions = np.zeros((len(ids), STEPS, 4), np.int64)

    def one(k: int, t: int) -> None:
        actions[k, t] = sessions.step(ids[k], frames[k, t], float(rewards[k, t]))["sub_actions"]

    for t in range(STEPS):
        if together:
            threads = [threading.Thread(target=one, args=(k, t)) for k in range(len(ids))]
            for th in threads:
                th.start()
            for th in threads:
                th.join()
        else:
            for k in range(len(ids)):
                one(k, t)
    return actions


@pytest.mark.parametrize("bf16", [False, True])
def test_batched_and_unbatched_steps_choose_the_same_actions(home, tmp_path, policy_registry, bf16):
    from services.catalog import Catalog
    from services.sessions import Sessions
    from services.store import Store

    played = {}
    for together, wait in ((False, 0.0), (True, 0.5)):  # a long wait: every step's four requests form one batch
        sessions = Sessions(Catalog(home, policy_registry), Store(tmp_path / f"{together}.db"), ttl_s=600, max_sessions=8,
                            bf16=bf16, batch_wait_s=wait)
        ids = [sessions.open("tiny-msat", **kw).id for kw in SESSIONS]
        played[together] = _play(sessions, ids, together)
        counts = sessions.batching_counts()
        if together:
            assert counts["largest"] == len(SESSIONS) and counts["batches"] < STEPS * len(SESSIONS), counts
        else:
            assert counts["largest"] == 1, counts
    assert np.array_equal(played[True], played[False])
    assert len(np.unique(played[True].reshape(-1, 4), axis=0)) > 1, "the sessions play more than one action"


def test_sessions_opened_at_once_share_one_model_and_so_their_forward_passes(home, tmp_path, policy_registry):
    """Sessions batch per model object; sessions opened on several threads at once (the server's
    threadpool) had each loaded their own copy of a model not loaded before, and never shared a pass."""
    from services.catalog import Catalog
    from services.sessions import Sessions
    from services.store import Store

    name = "tiny-msat-opened-at-once"  # a checkpoint path that nothing in this process has loaded yet
    Catalog(home).import_run(home.parent / "run", name)
    sessions = Sessions(Catalog(home, policy_registry), Store(tmp_path / "s.db"), ttl_s=600, max_sessions=8, batch_wait_s=0.5)
    opened_at_once = threading.Barrier(6)
    ids: list[str] = []

    def open_one(seed: int) -> None:
        opened_at_once.wait()
        ids.append(sessions.open(name, greedy=False, seed=seed, target_rtg=4.0).id)

    threads = [threading.Thread(target=open_one, args=(k,)) for k in range(6)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert len(ids) == 6 and len({id(sessions.get(sid).policy.model) for sid in ids}) == 1
    _play(sessions, ids, together=True)
    assert sessions.batching_counts()["largest"] == 6, sessions.batching_counts()


def test_clients_stepping_together_split_evenly_over_the_batches_that_may_run_at_once():
    """With room for two batches side by side, four clients stepping together make two batches of
    two that run at the same time (each batch waits at a barrier for the other, so one batch of
    four, or two batches one after the other, would fail here), not one batch of four on one core."""
    sizes, barrier, together = [], threading.Barrier(2, timeout=20), threading.Event()

    def run(items):
        sizes.append(len(items))
        if together.is_set():
            barrier.wait()
        return [i.upper() for i in items]

    batcher = MicroBatcher(run, max_wait_s=0.0, concurrency=2)
    for k in range(4):  # each client seen once (active), alone
        assert batcher.submit("a", client=k) == "A"
    assert sizes == [1, 1, 1, 1]
    together.set()
    batcher.max_wait_s = 10.0  # long: only the share, not the clock, may close a batch
    answers = [None] * 4

    def step(k):
        answers[k] = batcher.submit("bc"[k % 2], client=k)

    threads = [threading.Thread(target=step, args=(k,)) for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=30)
    assert answers == ["B", "C", "B", "C"] and sizes[4:] == [2, 2] and batcher.largest == 2


def test_a_leader_does_not_wait_for_a_client_answered_after_its_request_came():
    """Client a is answered while b's request waits behind a's batch: a had its step of this round,
    so b's batch starts at once instead of waiting the whole (here 60 s) wait for a's next step."""
    release, started, sizes = threading.Event(), threading.Event(), []

    def run(items):
        sizes.append(len(items))
        if items == ["a"]:
            started.set()
            assert release.wait(20)
        return [i.upper() for i in items]

    batcher = MicroBatcher(run, max_wait_s=60.0)
    answers = {}
    a = threading.Thread(target=lambda: answers.update(a=batcher.submit("a", client="a")))
    a.start()  # the only client seen: its batch starts at once
    assert started.wait(20)
    b = threading.Thread(target=lambda: answers.update(b=batcher.submit("b", client="b")))
    b.start()
    while batcher.waiting < 1:  # b's request is queued behind a's running batch
        time.sleep(0.01)
    release.set()
    a.join(20)
    b.join(20)
    assert not b.is_alive(), "b's batch waited for a, answered after b's request came"
    assert answers == {"a": "A", "b": "B"} and sizes == [1, 1]


def test_batches_of_two_batchers_hold_cores_of_their_own_and_threads_get_theirs_back(machine_cpus):
    """Two batchers (two models) share the server's core slots: a lone client's batches run on the
    first slot's core; while one batch holds it, the other batcher's batch runs on the second core;
    each leader's thread has its own cores again afterwards."""
    cpus, own = machine_cpus, os.sched_getaffinity(0)  # own: this worker's share (tests/conftest.py)
    if len(cpus) < 2:
        pytest.fail(f"this test needs 2 usable cores, the run has {cpus}")
    slots = CoreSlots([frozenset(cpus[:1]), frozenset(cpus[1:2])])
    seen, release, started = {}, threading.Event(), threading.Event()

    def run(items):
        seen.setdefault(items[0], []).append(os.sched_getaffinity(0))
        if items == ["hold"]:
            started.set()
            assert release.wait(20)
        return list(items)

    first, second = MicroBatcher(run, max_wait_s=0.0, slots=slots), MicroBatcher(run, max_wait_s=0.0, slots=slots)
    for _ in range(3):
        assert first.submit("lone", client="a") == "lone"
    assert seen["lone"] == [{cpus[0]}] * 3 and os.sched_getaffinity(0) == own
    holder = threading.Thread(target=first.submit, args=("hold",), kwargs={"client": "a"})
    holder.start()
    assert started.wait(20)
    assert second.submit("beside", client="b") == "beside"  # the first core is held: the second
    release.set()
    holder.join(20)
    assert seen["hold"] == [{cpus[0]}] and seen["beside"] == [{cpus[1]}] and os.sched_getaffinity(0) == own


def test_a_failing_request_fails_only_itself_and_the_batcher_goes_on():
    def run(items):
        if "boom" in items:
            raise RuntimeError("the forward pass failed")
        return [ValueError(f"bad {i}") if i == "bad" else i.upper() for i in items]

    batcher = MicroBatcher(run, max_wait_s=0.0)
    assert batcher.submit("a", client=1) == "A"
    with pytest.raises(ValueError, match="bad bad"):
        batcher.submit("bad", client=2)
    with pytest.raises(RuntimeError, match="the forward pass failed"):
        batcher.submit("boom", client=3)
    assert batcher.submit("b", client=1) == "B" and batcher.batches == 4


@pytest.fixture(scope="module")
def server(home, tmp_path_factory, policy_registry):
    # the longest wait (settings' bound), so the steps below share a batch; and one batch at a time (torch threads
    # on every core leave none for a second batch), or three active clients would split over two batches of 1-2
    srv = Server(home, policy_registry, batch_wait_ms=1000, torch_threads=machine_cores()).start()
    yield srv
    srv.kill()


def _raw_step(port: int, session: str, frame: bytes) -> socket.socket:
    """A whole step request on a socket of its own; the caller hangs up without reading the answer."""
    head = (f"POST /v1/sessions/{session}/step?reward=0 HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {READ}\r\n"
            f"Content-Type: application/octet-stream\r\nContent-Length: {len(frame)}\r\n\r\n").encode()
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall(head + frame)
    return s


def test_a_client_that_disconnects_mid_batch_does_not_fail_the_others(server):
    frame = np.random.default_rng(0).integers(0, 256, (3, 72, 128), dtype=np.uint8).tobytes()
    with server.client(READ) as c, contextlib.ExitStack() as stack:
        ids = [c.post("/v1/sessions", json={"model": "tiny-msat", "greedy": True}).raise_for_status().json()["id"] for _ in range(3)]
        results: dict[str, object] = {}
        # one connected client per session, made before any step: less to do between the rounds
        own = {sid: stack.enter_context(server.client(READ)) for sid in ids}
        for sid in ids:
            own[sid].get("/healthz").raise_for_status()

        def step(sid: str) -> None:
            results[sid] = own[sid].post(f"/v1/sessions/{sid}/step", content=frame, headers={"content-type": "application/octet-stream"})

        def together(sids) -> None:
            threads = [threading.Thread(target=step, args=(sid,)) for sid in sids]
            for th in threads:
                th.start()
            for th in threads:
                th.join()

        # The leaving step's leader expects the other two if they were answered in the last second (a
        # client counts as active for 1 s after its answer), which a loaded machine can stretch past.
        # So the round is repeated until the three steps did share one forward pass (seen in the
        # batch counters); every round checks that the disconnect failed no one.
        shared = False
        for attempt in range(5):
            together(ids)  # a step of each, at once: the batcher now expects all three clients again
            assert all(results[sid].status_code == 200 for sid in ids)
            before = {w: _metric(c, w) for w in ("batches", "requests")}
            leaving = _raw_step(server.port, ids[0], frame)
            deadline = time.monotonic() + 30
            while _metric(c, "waiting") < 1:  # until its step is queued: it leads the batch and waits for the others
                if _metric(c, "requests") > before["requests"]:
                    break  # it was answered alone, having expected no one (or waited out the 1 s): another round
                assert time.monotonic() < deadline, "the step never reached the batcher"
                time.sleep(0.02)  # polling back to back starves the server's handling of that very request
            leaving.close()  # the client goes away mid-batch
            together(ids[1:])
            for sid in ids[1:]:
                assert results[sid].status_code == 200, results[sid].text
                assert results[sid].json()["step"] == 2 * attempt + 1
            after = {w: _metric(c, w) for w in ("batches", "requests")}
            if after["requests"] - before["requests"] == 3 and after["batches"] - before["batches"] == 1:
                shared = True
                break
        assert shared, "in 5 rounds the three steps never shared one forward pass"
        again = c.post(f"/v1/sessions/{ids[0]}/step", content=frame, headers={"content-type": "application/octet-stream"})
        assert again.status_code == 200 and again.json()["step"] == 2 * attempt + 2, again.text  # its step was taken
        assert c.get("/readyz").status_code == 200


def test_a_client_that_hangs_up_while_sending_its_frame_leaves_no_error_behind(server):
    """Half a frame, then the socket closes: the step is not taken (the short body is refused like
    any wrong-sized frame), nothing is logged as a server error (no traceback, no 5xx), and the
    session steps on."""
    frame = np.random.default_rng(1).integers(0, 256, (3, 72, 128), dtype=np.uint8).tobytes()
    with server.client(READ) as c:
        sid = c.post("/v1/sessions", json={"model": "tiny-msat", "greedy": True}).raise_for_status().json()["id"]
        log_before = server.log.read_text()
        errors_before = _errors_5xx(c)
        half = _raw_step(server.port, sid, b"")  # the head says 27,648 bytes ...
        half.sendall(frame[: len(frame) // 2])  # ... half of them arrive
        time.sleep(0.5)
        half.close()
        deadline = time.monotonic() + 10
        while f"POST /v1/sessions/{sid}/step" not in server.log.read_text()[len(log_before):]:  # answered (to no one)
            assert time.monotonic() < deadline, server.log.read_text()[len(log_before):]
            time.sleep(0.05)
        new_log = server.log.read_text()[len(log_before):]
        assert "Traceback" not in new_log and "Exception in ASGI application" not in new_log, new_log
        assert _errors_5xx(c) == errors_before
        r = c.post(f"/v1/sessions/{sid}/step", content=frame, headers={"content-type": "application/octet-stream"})
        assert r.status_code == 200 and r.json()["step"] == 0, r.text  # its first step: the half one was never taken


def _errors_5xx(client) -> float:
    return sum(float(line.split()[-1]) for line in client.get("/metrics").text.splitlines()
               if line.startswith("corridor_http_request_duration_seconds_count") and 'status="5' in line)


def _metric(client, what: str) -> int:
    for line in client.get("/metrics").text.splitlines():
        if line.startswith(f'corridor_inference_batches{{what="{what}"}}'):
            return int(float(line.split()[-1]))
    raise AssertionError("no corridor_inference_batches in /metrics")
