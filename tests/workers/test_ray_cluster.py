"""A real two-node Ray cluster on loopback: rollout actors spread over both nodes, the server's
jobs run there, and a node whose raylet is killed mid-rollout costs only uncommitted episodes.

Two ``ray start --block`` processes (a head and a worker node, each in its own session, with its own temp
dir, CPU count and ports) make the cluster; every test joins it by address, as a real deployment
does. Both nodes share this machine's disk, so this proves nothing about storage shared across
hosts (deploy/README.md, "What the tests prove").

Node addresses: Ray 2.61 swaps a "localhost" address (``127.0.0.1``, ``localhost``) for the
host's external IP, in ``ray start --node-ip-address`` and in every ``--address``/``ray.init``
address, unless ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``; and with that switch off ``ray start``
refuses to start a worker node ("Multi-node Ray clusters are not supported", scripts.py). So
the nodes take two other loopback addresses, ``127.0.0.2`` (head) and ``127.0.0.3`` (node B),
which Ray does not count as localhost and keeps as they are: the cluster, its drivers and the
server talk over loopback only (Linux routes all of 127.0.0.0/8 to ``lo``), it needs no network,
and the two nodes even have distinct addresses, as two hosts would. (Ray binds some listeners --
the GCS, the raylets -- to all interfaces whatever the node address; the cluster token guards
them, as on a real cluster.)
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from datasets import TrajectoryDataset, verify_dataset
from datasets.manifest import Manifest
from datasets.writer import sha256_of
from workers.policy_registry import PolicyRegistry
from workers.rollout import RolloutConfig, run
from workers.rollout_worker import STREAMS_PER_INCARNATION

from shard_files import committed, stream_of, worker_of  # tests/workers: the shards a test reads back

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "services"))
from harness import WRITE, Server, wait_for  # noqa: E402

pytestmark = [pytest.mark.cluster, pytest.mark.timeout(300)]

RAY = str(Path(sys.executable).with_name("ray"))
HEAD_IP, NODE_B_IP = "127.0.0.2", "127.0.0.3"
WORKER_PORTS = 40  # per node: its Ray workers and the drivers connected to it each take one
NODE_ENV = {
    # SIGTERM: tear the node down at once (the default first drains it for up to 30 s)
    "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0",
    # the GCS declares a node dead after 3 failed health checks 0.5 s apart (default 5 x 3 s)
    "RAY_health_check_period_ms": "500",
    "RAY_health_check_timeout_ms": "1000",
    "RAY_health_check_failure_threshold": "3",
    # a worker whose raylet is gone notices within 0.1 s (default 1 s) and exits
    "RAY_raylet_death_check_interval_milliseconds": "100",
}


def _free_port_block(n: int) -> list[int]:
    """n consecutive ports free on every interface, below the ephemeral range (32768+), so no
    socket of this machine takes one of them between now and Ray's bind."""
    for _ in range(200):
        base = random.randrange(20_000, 32_000 - n)
        try:
            for port in range(base, base + n):
                with socket.socket() as s:
                    s.bind(("0.0.0.0", port))
        except OSError:
            continue
        return list(range(base, base + n))
    raise RuntimeError(f"no {n} consecutive free ports")


def _node_port_flags(ports) -> list[str]:
    """Explicit, distinct ports for one node (Ray's defaults would collide with another Ray here)."""
    flags = {flag: next(ports) for flag in ("--node-manager-port", "--object-manager-port", "--dashboard-agent-listen-port",
                                             "--dashboard-agent-grpc-port", "--metrics-export-port", "--runtime-env-agent-port")}
    workers = [next(ports) for _ in range(WORKER_PORTS)]
    flags.update({"--min-worker-port": workers[0], "--max-worker-port": workers[-1]})
    return [x for flag, port in flags.items() for x in (flag, str(port))]


@dataclasses.dataclass
class Cluster:
    address: str  # the head's GCS
    head: subprocess.Popen  # `ray start --head --block`, leader of its own session and process group
    node_b: subprocess.Popen  # `ray start --address ... --block`, likewise
    head_id: str
    node_b_id: str
    root: Path  # the nodes' temp dirs and `ray start` logs

    def raylet_of(self, proc: subprocess.Popen) -> psutil.Process:
        found = [p for p in psutil.Process(proc.pid).children(recursive=True) if "raylet" in " ".join(p.cmdline())]
        assert len(found) == 1, found
        return found[0]


def _processes_of(leaders: list[int], seen: dict[int, psutil.Process]) -> dict[int, psutil.Process]:
    """The processes of our nodes: descendants of the `ray start` leaders and members of their
    sessions (each leader starts a session; a child whose parent died is reparented but keeps its
    session, and Ray's worker processes, which put themselves in process groups of their own)."""
    for pid in leaders:
        try:
            leader = psutil.Process(pid)
            seen.setdefault(pid, leader)
            for child in leader.children(recursive=True):
                seen.setdefault(child.pid, child)
        except psutil.NoSuchProcess:
            pass
    for p in psutil.process_iter():
        try:
            if os.getsid(p.pid) in leaders or os.getpgid(p.pid) in leaders:
                seen.setdefault(p.pid, p)
        except (OSError, psutil.Error):
            pass
    return seen


def _alive(processes) -> list[psutil.Process]:
    out = []
    for p in processes:
        try:  # is_running() compares start times: a reused PID is not ours
            if p.is_running() and p.status() != psutil.STATUS_ZOMBIE:
                out.append(p)
        except psutil.NoSuchProcess:
            pass
    return out


def _stop(procs: list[subprocess.Popen], grace: float = 20) -> list[psutil.Process]:
    """Stop our nodes by PID, never with `ray stop` (which stops every Ray of this user on the
    machine): SIGTERM to each `ray start` (it tears its node down), then SIGKILL to what is left
    of their process groups and to each process seen in their sessions. Returns what is still alive."""
    leaders = [p.pid for p in procs]
    seen = _processes_of(leaders, {})
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    deadline = time.time() + grace
    for proc in procs:
        try:
            proc.wait(max(deadline - time.time(), 0.1))
        except subprocess.TimeoutExpired:
            pass
    _processes_of(leaders, seen)
    for pgid in leaders:
        try:
            os.killpg(pgid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    for p in _alive(seen.values()):
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass
    for proc in procs:
        proc.wait(10)
    time.sleep(0.5)
    return _alive(_processes_of(leaders, seen).values())


def _ray_start(args: list[str], log: Path, **extra_env: str) -> subprocess.Popen:
    env = {**os.environ, **NODE_ENV, **extra_env}
    env.pop("RAY_ADDRESS", None)
    env.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)  # must stay on (Linux's default) for a worker node to join
    return subprocess.Popen([RAY, "start", *args, "--block"], env=env, stdout=open(log, "wb"), stderr=subprocess.STDOUT,
                            start_new_session=True)


def _wait(condition, what: str, procs, root: Path, timeout: float = 60) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        for proc in procs:
            if proc.poll() is not None:
                logs = "\n".join(f"--- {p.name}\n{p.read_text()[-2000:]}" for p in sorted(root.glob("*.log")))
                raise AssertionError(f"`ray start` exited {proc.returncode} while waiting for {what}\n{logs}")
        if condition():
            return
        time.sleep(0.3)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    import ray

    root = tmp_path_factory.mktemp("cluster")
    ports = iter(_free_port_block(2 + 2 * (6 + WORKER_PORTS) + 2))
    gcs_port, client_port = next(ports), next(ports)
    address = f"{HEAD_IP}:{gcs_port}"
    common = ["--num-cpus", "1", "--object-store-memory", str(128 * 1024**2), "--disable-usage-stats",
              "--include-log-monitor", "false"]
    head = _ray_start(["--head", "--node-ip-address", HEAD_IP, "--port", str(gcs_port), "--ray-client-server-port",
                       str(client_port), "--include-dashboard", "false", "--temp-dir", str(root / "head"),
                       *_node_port_flags(ports), *common], root / "head.log",
                      # the head's autoscaler monitor and dashboard process export metrics on fixed ports unless told
                      AUTOSCALER_METRIC_PORT=str(next(ports)), DASHBOARD_METRIC_PORT=str(next(ports)))
    procs = [head]
    try:
        # the head writes its address file once its GCS and raylet are up
        _wait(lambda: (root / "head" / "ray_current_cluster").is_file(), "the head", procs, root)
        # a worker node takes its own --temp-dir in Ray 2.61 ("Can be specified per node")
        node_b = _ray_start(["--address", address, "--node-ip-address", NODE_B_IP, "--resources", json.dumps({"node_b": 1}),
                             "--temp-dir", str(root / "node_b"), *_node_port_flags(ports), *common], root / "node_b.log")
        procs.append(node_b)
        ray.init(address=address, logging_level="WARNING", log_to_driver=False)
        try:
            _wait(lambda: sum(n["Alive"] for n in ray.nodes()) == 2, "2 alive nodes", procs, root)
            by_ip = {n["NodeManagerAddress"]: n for n in ray.nodes() if n["Alive"]}
            assert set(by_ip) == {HEAD_IP, NODE_B_IP}, by_ip
            assert by_ip[NODE_B_IP]["Resources"].get("node_b") == 1
            assert ray.cluster_resources()["CPU"] == 2
            c = Cluster(address, head, node_b, by_ip[HEAD_IP]["NodeID"], by_ip[NODE_B_IP]["NodeID"], root)
        finally:
            ray.shutdown()  # each test joins by address itself
        yield c
    finally:
        left = _stop(procs)
        assert not left, f"Ray processes of this cluster still alive after teardown: {left}"


def test_rollout_actors_are_spread_over_both_nodes(cluster, tmp_path, policy_registry):
    # each actor asks min(1, cluster CPUs / workers) = 1 CPU and each node has 1: one actor per node.
    # The exported policy's weights reach node B as a Ray object (the coordinator ray.put()s them), not as a file.
    out = tmp_path / "d"
    result = run(RolloutConfig(out=out, steps=600, policy="tiny-expert", workers=2, envs_per_worker=2, shard_steps=100,
                               address=cluster.address), registry=PolicyRegistry(policy_registry))
    assert sorted(result.worker_nodes) == [0, 1]
    assert set(result.worker_nodes.values()) == {cluster.head_id, cluster.node_b_id}, (result.worker_nodes, cluster)
    assert result.restarts == 0 and result.lost_steps == 0 and result.steps >= 600
    report = verify_dataset(out)
    assert report.ok, report.problems
    assert report.steps == result.steps
    with TrajectoryDataset.open(out) as ds:
        assert {worker_of(e.file) for e in ds.manifest.shards} == {0, 1}  # both nodes' shards committed
        assert set(ds.episode_policy_ids) == {"tiny-expert"}


def test_the_server_runs_its_jobs_on_the_cluster(cluster, tmp_path, policy_registry):
    import ray
    from ray._private.state import jobs as ray_jobs  # the GCS job table (the public state API needs the dashboard)

    server = Server(tmp_path / "home", policy_registry, ray_address=cluster.address).start()
    try:
        # joined the cluster: no embedded Ray in the server's process tree
        started = {p.name() for p in psutil.Process(server.proc.pid).children(recursive=True)}
        assert not started & {"gcs_server", "raylet"}, started
        with server.client(WRITE) as api:
            r = api.post("/v1/rollouts", json={"dataset": "on-cluster", "policy": "tiny-expert", "steps": 300, "workers": 2,
                                               "envs_per_worker": 2, "seed": 4, "shard_steps": 100})
            assert r.status_code == 202, r.text
            e = api.post("/v1/evaluations", json={"model": "random", "episodes": 2, "seed": 1})
            assert e.status_code == 202, e.text
            rollout = wait_for(api, f"/v1/rollouts/{r.json()['id']}", timeout=180)
            evaluation = wait_for(api, f"/v1/evaluations/{e.json()['id']}", timeout=180)
        assert rollout["state"] == "succeeded", rollout
        assert evaluation["state"] == "succeeded", evaluation
        assert len(evaluation["result"]["returns"]) == 2
        path = server.home / "datasets" / "on-cluster"
        report = verify_dataset(path)
        assert report.ok, report.problems
        assert report.steps == rollout["steps"] >= 300
        ray.init(address=cluster.address, logging_level="WARNING", log_to_driver=False)
        try:  # the cluster's GCS knows the server as one of its drivers
            assert server.proc.pid in {j["DriverPid"] for j in ray_jobs()}
        finally:
            ray.shutdown()
    finally:
        server.stop()


def test_a_dead_node_s_worker_is_replaced_on_the_survivor_losing_nothing_committed(cluster, tmp_path):
    """Node B's raylet is SIGKILLed once both workers have committed shards (runs last: node B
    stays dead). Its worker is replaced on the head node, with the rest of its quota.

    The head has 1 CPU, held by the surviving worker, so the replacement (1 CPU) is pending
    until the survivor has played its quota and the coordinator kills it, which frees the CPU;
    then it runs. The job takes as long as on one node, and the coordinator needs no change
    (fractional CPUs or a bigger head would also let Ray pack both first actors on the head)."""
    out = tmp_path / "d"
    raylet = cluster.raylet_of(cluster.node_b)
    before_kill: dict[str, str] = {}
    at_kill: dict = {}

    def kill_node_b(progress):
        if at_kill or set(progress.worker_nodes.values()) != {cluster.head_id, cluster.node_b_id}:
            return
        shards = Manifest.load(out).shards
        if {worker_of(e.file) for e in shards} == {0, 1}:
            raylet.send_signal(signal.SIGKILL)
            before_kill.update({e.file: sha256_of(out / e.file) for e in shards})
            victim = next(w for w, node in progress.worker_nodes.items() if node == cluster.node_b_id)
            at_kill.update(victim=victim, time=time.time(), victim_steps=sum(e.steps for e in shards if worker_of(e.file) == victim))

    started = time.time()
    result = run(RolloutConfig(out=out, steps=3000, workers=2, envs_per_worker=2, seed=1, shard_steps=100,
                               address=cluster.address), on_progress=kill_node_b)
    assert at_kill, "node B was never killed"
    victim = at_kill["victim"]
    assert result.restarts >= 1
    assert result.worker_nodes[victim] == cluster.head_id  # the replacement ran on the survivor
    assert result.steps >= 3000 and result.steps_written == result.steps
    report = verify_dataset(out)
    assert report.ok, report.problems
    assert report.steps == result.steps
    after = committed(out)
    for file, digest in before_kill.items():  # every shard committed before the kill, byte for byte
        assert after.get(file) == digest, file
    # the job's report counts the lost steps (whole episodes of the dead worker's open shard), and
    # they are out of steps_written: what the workers wrote and the coordinator committed agree
    assert result.to_json()["lost_steps"] == result.lost_steps >= 0
    with TrajectoryDataset.open(out) as ds:
        assert ds.num_steps == result.steps and len(set(ds.episode_ids.tolist())) == ds.num_episodes
        assert len(set(ds.episode_seeds.tolist())) == ds.num_episodes  # the replacement plays new episodes
        assert any(stream_of(e.file) >= STREAMS_PER_INCARNATION and worker_of(e.file) == victim
                   for e in ds.manifest.shards)  # the replacement's shards
    print(f"node B killed {at_kill['time'] - started:.1f} s in, rollout done {time.time() - at_kill['time']:.1f} s later, "
          f"(worker {victim} had {at_kill['victim_steps']} of {result.target_steps // 2} steps committed), "
          f"{result.lost_steps} steps lost, {result.adopted_shards} shards adopted")
