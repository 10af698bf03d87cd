"""Serving latency: session steps through the real server on 127.0.0.1 vs the same step in process.

    python benchmarks/bench_serving.py --run runs/cpu_msat [--seconds 5] [--threads 1,2] [--repeats 1]

For each ``--threads`` value T it starts `corridor serve` (``CORRIDOR_TORCH_THREADS=T``) on a free
loopback port with a temporary home holding the given training run as a model, and measures, after a
warm-up that fills each context:
* the in-process step: what a session step computes, without HTTP (``act_together`` on one session,
  bf16 where the CPU runs it natively, T threads), in this process;
* a session step with 1 client (raw frames), its p50 against the in-process p50;
* 8 concurrent clients (one session each, in processes of their own so no client GIL is measured):
  failures, p50/p99 and total steps/s against one client's (their steps share forward passes), and
  the ceiling that the CPU they cost per step (server and clients) allows on this machine's cores;
* the same two over the session's WebSocket stream (one message per step, no HTTP request);
* 1 client while a neighbour process burns one core: p50/p99 (what a shared machine does to the
  threads setting);
* for the first T only: a base64 JSON step and a stateless /v1/act with a whole context.
Ratios are within this one run. With ``--repeats N`` the in-process step and the 1- and 8-client
configurations are measured N times in turn (a round each), and each figure is the median over the
rounds, a ratio the median of the rounds' own ratios: on a shared machine the same code's 1-client
stream step measured 5.4 to 7.7 ms from one run to the next in a day, and a ratio against one such
figure moves with it. Without --run, a tiny model is trained first (seconds).
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import multiprocessing as mp
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable, NamedTuple

import httpx
import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests" / "services"))  # the service tests' harness: its free_port
TOKEN = "bench-token-0123456789abcdef"
CLIENTS = 8

from harness import free_port  # noqa: E402 - after the path it is found on
from services.limits import machine_cores  # noqa: E402


def tiny_run(tmp: Path) -> Path:
    from datasets import TrajectoryDataset
    from training.config import preset_config
    from training.train import train
    from workers.rollout import RolloutConfig, roll_out

    data = tmp / "data"
    roll_out(RolloutConfig(out=data, steps=400, workers=0, envs_per_worker=2, seed=0))
    with TrajectoryDataset.open(data) as ds:
        train(preset_config("tiny", variant="msat"), ds, tmp / "run", progress=False)
    return tmp / "run"


def install_model(home: Path, run_dir: Path, name: str) -> dict:
    from services.catalog import Catalog

    cfg = Catalog(home).import_run(run_dir, name)
    return {"variant": cfg.model.variant, "pe": cfg.model.pe, "context_len": cfg.model.context_len, "n_layer": cfg.model.n_layer,
            "d_model": cfg.model.d_model}


def percentiles(xs: list[float]) -> tuple[float, float]:
    a = np.array(xs) * 1000
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def in_process(run_dir: Path, context: int, seconds: float, threads: int, bf16: bool) -> list[float]:
    """Step times of one session's computation in this process: act_together on one player, as the server does."""
    import torch

    from training.dt_player import DecisionTransformerPolicy, act_together
    from training.train import load_model

    torch.set_num_threads(threads)
    model, _ = load_model(run_dir / "model.pt")
    policy = DecisionTransformerPolicy(model, 1, 20.0, greedy=True)
    frames = np.random.default_rng(0).integers(0, 256, (64, 3, 72, 128), dtype=np.uint8)
    times, t_end, i = [], None, 0
    while t_end is None or time.perf_counter() < t_end:
        t0 = time.perf_counter()
        act_together([policy], frames[i % 64][None], bf16=bf16)
        policy.observe(0, 0.01)
        dt = time.perf_counter() - t0
        i += 1
        if i > context:
            times.append(dt)
            t_end = t_end or time.perf_counter() + seconds
    return times


def client_loop(url: str, context: int, seconds: float, start, transport: str = "raw", seed: int = 0) -> tuple[list[float], int, float, float]:
    """One client with its own session (``transport``: "raw" or "json" HTTP steps, or "stream" messages on its
    WebSocket): fill the context, wait for the others, then step for ``seconds``.
    -> (latencies of the good steps, failed steps, the seconds it stepped, the CPU seconds it used meanwhile)."""
    from websockets.sync.client import connect

    from services.sessions import encode_stream_step

    frames = np.random.default_rng(seed).integers(0, 256, (64, 3, 72, 128), dtype=np.uint8)
    times, failures = [], 0
    headers = {"Authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=url, headers=headers, timeout=30) as c, contextlib.ExitStack() as closing:
        sid = c.post("/v1/sessions", json={"model": "bench", "greedy": True}).raise_for_status().json()["id"]
        ws = closing.enter_context(connect(f"{url.replace('http', 'ws', 1)}/v1/sessions/{sid}/stream", additional_headers=headers,
                                           max_size=None)) if transport == "stream" else None

        def step(i) -> bool:
            if transport == "stream":
                ws.send(encode_stream_step(frames[i % 64], 0.01))
                return "status" not in json.loads(ws.recv(timeout=30))
            if transport == "raw":
                r = c.post(f"/v1/sessions/{sid}/step", params={"reward": 0.01}, content=frames[i % 64].tobytes(),
                           headers={"content-type": "application/octet-stream"})
            else:
                r = c.post(f"/v1/sessions/{sid}/step", json={"frame": base64.b64encode(frames[i % 64].tobytes()).decode(), "reward": 0.01})
            return r.status_code == 200

        for i in range(context + 1):  # fill the context
            assert step(i), "a warm-up step failed"
        start.wait()
        cpu_start = time.process_time()
        t_start = time.perf_counter()
        t_end = t_start + seconds
        i = 0
        while time.perf_counter() < t_end:
            t0 = time.perf_counter()
            try:
                ok = step(i)
            except (httpx.HTTPError, OSError, TimeoutError):
                ok = False
            if ok:
                times.append(time.perf_counter() - t0)
            else:
                failures += 1
            i += 1
        wall = time.perf_counter() - t_start
        cpu = time.process_time() - cpu_start
        closing.close()  # the stream, before its session
        c.delete(f"/v1/sessions/{sid}")
    return times, failures, wall, cpu


def _client_process(url, context, seconds, start, seed, transport, out) -> None:
    out.put(client_loop(url, context, seconds, start, transport, seed))


def clients(url: str, n: int, context: int, seconds: float, transport: str = "raw",
            server_pid: int | None = None) -> tuple[list[float], float, int, tuple[float, float], float]:
    """n clients at once (one: in this process; more: one process each) -> latencies, total steps/s, failures,
    where the CPU went (the server's and the clients' CPU ms per step while they stepped), and the
    steps/s that this machine's cores would allow at that CPU cost per step, all of them busy with it."""
    server = psutil.Process(server_pid) if server_pid else None
    marks: list[float] = []  # the server's CPU seconds when the clients start stepping, and when they have stopped

    def mark() -> None:
        marks.append(sum(server.cpu_times()[:2]) if server else float("nan"))

    if n == 1:
        results = [client_loop(url, context, seconds, threading.Barrier(1, action=mark), transport)]
    else:
        ctx = mp.get_context("spawn")
        start, out = ctx.Barrier(n + 1), ctx.Queue()
        procs = [ctx.Process(target=_client_process, args=(url, context, seconds, start, k, transport, out)) for k in range(n)]
        for p in procs:
            p.start()
        start.wait()
        mark()
        results = [out.get() for _ in procs]
        for p in procs:
            p.join()
    mark()  # (the clients' closing requests included: a handful)
    server_cpu = marks[1] - marks[0]
    times = [x for r in results for x in r[0]]
    steps = max(1, len(times))
    server_ms, client_ms = 1e3 * server_cpu / steps, 1e3 * sum(r[3] for r in results) / steps
    ceiling = machine_cores() * 1e3 / (server_ms + client_ms)  # the cores this benchmark, its server and clients may use
    return times, sum(len(r[0]) / r[2] for r in results), sum(r[1] for r in results), (server_ms, client_ms), ceiling


def cpu_note(cpu: tuple[float, float]) -> str:
    return f"CPU ms/step: server {cpu[0]:.2f}, clients {cpu[1]:.2f}"


def _burn(stop) -> None:
    while not stop.is_set():
        sum(range(10_000))


def start_server(home: Path, threads: int, log: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {**os.environ, "CORRIDOR_HOME": str(home), "CORRIDOR_PORT": str(port), "CORRIDOR_TOKENS": json.dumps({TOKEN: "read"}),
           "CORRIDOR_TORCH_THREADS": str(threads)}
    server = subprocess.Popen([str(Path(sys.executable).with_name("corridor")), "serve"], cwd=REPO, env=env, stdout=open(log, "ab"),
                              stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    deadline = time.time() + 120
    while time.time() < deadline:
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return server, url
        except httpx.HTTPError:
            time.sleep(0.3)
    stop_server(server)
    raise SystemExit(f"server not ready; see {log}")


def stop_server(server: subprocess.Popen) -> None:
    os.killpg(server.pid, signal.SIGTERM)
    try:
        server.wait(30)
    except subprocess.TimeoutExpired:
        os.killpg(server.pid, signal.SIGKILL)


class Run(NamedTuple):
    """One configuration's figures in one round: latencies' p50 and p99 (ms), total steps/s, failures,
    CPU ms a step (server, clients) and the steps/s the cores allow at that CPU."""

    p50: float
    p99: float
    rate: float
    failures: int = 0
    cpu: tuple[float, float] = (float("nan"), float("nan"))
    ceiling: float = float("nan")


def run_clients(url: str, n: int, K: int, seconds: float, transport: str, server_pid: int) -> Run:
    times, rate, failures, cpu, ceiling = clients(url, n, K, seconds, transport, server_pid)
    return Run(*percentiles(times), rate, failures, cpu, ceiling)


def measure(url: str, server_pid: int, run_dir: Path, K: int, seconds: float, threads: int, bf16: bool, extras: bool,
            repeats: int = 1) -> list[tuple]:
    rounds = []  # per round: the in-process step, then (1 client, 8 clients) per transport
    for _ in range(repeats):
        local = in_process(run_dir, K, seconds, threads, bf16)
        rounds.append({"local": Run(*percentiles(local), len(local) / sum(local)),
                       **{transport: (run_clients(url, 1, K, seconds, transport, server_pid),
                                      run_clients(url, CLIENTS, K, seconds, transport, server_pid))
                          for transport in ("raw", "stream")}})

    def median(figure: Callable[[dict], float]) -> float:  # of a figure over the rounds
        return float(np.median([figure(r) for r in rounds]))

    def cpu(key: str, which: int) -> tuple[float, float]:
        return median(lambda r: r[key][which].cpu[0]), median(lambda r: r[key][which].cpu[1])

    lp50 = median(lambda r: r["local"].p50)
    of = f" (medians of {repeats} rounds)" if repeats > 1 else ""
    rows = [(f"in-process step (act_together, {'bf16' if bf16 else 'fp32'}, {threads} thread(s)){of}", lp50,
             median(lambda r: r["local"].p99), median(lambda r: r["local"].rate), 1.0, "")]
    for key, name in (("raw", "session step, raw frame"), ("stream", "session stream (WebSocket), raw frame")):
        for which, label in ((0, "1 client"), (1, f"{CLIENTS} clients at once")):
            note = f"{sum(r[key][which].failures for r in rounds)} failed; "
            if which == 1:
                note += (f"{median(lambda r: r[key][1].rate / r[key][0].rate):.2f}x one client's steps/s (at this CPU per step "
                         f"the cores allow {median(lambda r: r[key][1].ceiling):.0f}, "
                         f"{median(lambda r: r[key][1].ceiling / r[key][0].rate):.2f}x); ")
            rows.append((f"{name}, {label}", median(lambda r: r[key][which].p50), median(lambda r: r[key][which].p99),
                         median(lambda r: r[key][which].rate), median(lambda r: r[key][which].p50 / r["local"].p50),
                         note + cpu_note(cpu(key, which))))
    stop = mp.get_context("spawn").Event()
    neighbour = mp.get_context("spawn").Process(target=_burn, args=(stop,))
    neighbour.start()
    try:
        busy, busy_rate, busy_fail, _, _ = clients(url, 1, K, seconds)
    finally:
        stop.set()
        neighbour.join()
    p50, p99 = percentiles(busy)
    rows.append(("session step, 1 client, a neighbour burning a core", p50, p99, busy_rate, p50 / lp50, f"{busy_fail} failed"))
    if extras:
        times, rate, _, _, _ = clients(url, 1, K, seconds, "json")
        p50, p99 = percentiles(times)
        rows.append(("session step, base64 JSON frame, 1 client", p50, p99, rate, p50 / lp50, ""))
        frames = np.random.default_rng(1).integers(0, 256, (K, 3, 72, 128), dtype=np.uint8)
        body = {"model": "bench", "frames": [base64.b64encode(f.tobytes()).decode() for f in frames],
                "actions": [[0, 0, 0, 0]] * (K - 1), "rewards": [0.0] * (K - 1)}
        act_times = []
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60) as c:
            t_end = time.perf_counter() + seconds
            while time.perf_counter() < t_end or len(act_times) < 3:
                t0 = time.perf_counter()
                c.post("/v1/act", json=body).raise_for_status()
                act_times.append(time.perf_counter() - t0)
        p50, p99 = percentiles(act_times)
        rows.append((f"stateless /v1/act, {K} base64 frames", p50, p99, len(act_times) / sum(act_times), p50 / lp50, ""))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, help="training run directory (model.pt, data.json); default: train a tiny one")
    ap.add_argument("--seconds", type=float, default=5.0, help="measured seconds per configuration (bounded)")
    ap.add_argument("--threads", default="1,2", help="comma-separated CORRIDOR_TORCH_THREADS values to compare")
    ap.add_argument("--repeats", type=int, default=1, help="rounds of the in-process, 1- and 8-client figures (bounded to 5): medians")
    args = ap.parse_args()
    from hardware import cpu_model, native_cpu_bf16

    seconds = min(args.seconds, 30.0)
    tmp = Path(tempfile.mkdtemp(prefix="corridor-bench-"))
    try:
        run_dir = args.run or tiny_run(tmp)
        home = tmp / "home"
        info = install_model(home, run_dir, "bench")
        K = info["context_len"]
        bf16, why = native_cpu_bf16()
        print(f"# serving benchmark: {cpu_model()}, {machine_cores()} cores ({why}); model {info} (run {run_dir})")
        for k, threads in enumerate(int(t) for t in args.threads.split(",")):
            server, url = start_server(home, threads, tmp / "server.log")
            try:
                rows = measure(url, server.pid, run_dir, K, seconds, threads, bf16, extras=k == 0,
                               repeats=max(1, min(args.repeats, 5)))
            finally:
                stop_server(server)
            print(f"\nCORRIDOR_TORCH_THREADS={threads}\n\n| path | p50 ms | p99 ms | steps/s | p50 / in-process p50 | |\n|---|---|---|---|---|---|")
            for name, p50, p99, rate, ratio, note in rows:
                print(f"| {name} | {p50:.2f} | {p99:.2f} | {rate:.0f} | {ratio:.2f} | {note} |")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
