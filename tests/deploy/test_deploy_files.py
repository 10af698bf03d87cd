"""Offline checks of deploy/: the Dockerfile, the Kubernetes/KubeRay manifests, the Ray
cluster-launcher config. No Docker, no cluster, no network.

Built-in Kubernetes kinds (and the pod templates inside the ray.io kinds) are validated against
the JSON schemas that ``kubernetes-validate`` ships, in strict mode; the ray.io CRDs are checked
structurally; RayJob entrypoints and the image's CMD are parsed by the real ``corridor`` command.
The Dockerfile is read by ``dockerfile-parse``, and the build context is what the Docker SDK's
``exclude_paths`` makes of the .dockerignore (Docker's rules, not gitignore's).
"""

from __future__ import annotations

import functools
import json
import re
import shlex
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
K8S = DEPLOY / "k8s"
DOCKERFILE = DEPLOY / "Dockerfile"
DOCKERIGNORE = DEPLOY / "Dockerfile.dockerignore"
LAUNCHER = DEPLOY / "ray-cluster.yaml"

# The oldest Kubernetes minor these manifests target; its schemas validate the built-in kinds
# (kubernetes-validate 1.37 ships the schemas of 1.25 ... 1.37).
K8S_VERSION = "1.32"
BUILTIN_KINDS = {"Deployment", "Service", "PersistentVolumeClaim", "Secret"}
RAY_KINDS = {"RayCluster", "RayJob"}
RAY_CLIENT_PORT = 10001
DATA_MOUNT = "/data"
# Ray's cluster token: every pod template reads RAY_AUTH_TOKEN from this Secret's key
RAY_TOKEN_SECRET, RAY_TOKEN_KEY = "corridor-ray-auth-token", "token"
# environment variables of the API pod that are not settings of the server (Ray reads them)
RAY_ENV = {"RAY_AUTH_TOKEN"}


# ----------------------------------------------------------------------------- loading


def yaml_files() -> list[Path]:
    return sorted(p for p in DEPLOY.rglob("*") if p.suffix in (".yaml", ".yml"))


@functools.lru_cache(maxsize=None)
def _parsed(path: Path) -> str:
    return json.dumps([doc for doc in yaml.safe_load_all(path.read_text()) if doc is not None])


def load_docs(path: Path) -> list:
    """The documents of a YAML file (a fresh copy each call: callers may modify it)."""
    return json.loads(_parsed(path))


def k8s_docs() -> list[tuple[Path, dict]]:
    return [(path, doc) for path in sorted(K8S.rglob("*.yaml")) for doc in load_docs(path)]


def the(kind: str, name: str | None = None) -> dict:
    found = [doc for _, doc in k8s_docs() if doc.get("kind") == kind and name in (None, doc["metadata"]["name"])]
    assert len(found) == 1, f"expected one {kind}{' ' + name if name else ''} under deploy/k8s, found {len(found)}"
    return found[0]


def doc_id(item) -> str:
    path, doc = item
    return f"{path.relative_to(DEPLOY)}:{doc.get('kind')}/{doc.get('metadata', {}).get('name')}"


def ray_cluster() -> dict:
    return the("RayCluster")


def rayjob(component: str) -> dict:
    jobs = [doc for _, doc in k8s_docs()
            if doc.get("kind") == "RayJob" and doc["metadata"].get("labels", {}).get("app.kubernetes.io/component") == component]
    assert len(jobs) == 1, f"expected one RayJob labelled app.kubernetes.io/component={component}, found {len(jobs)}"
    return jobs[0]


def api_deployment() -> dict:
    return the("Deployment")


def api_container() -> dict:
    containers = api_deployment()["spec"]["template"]["spec"]["containers"]
    assert len(containers) == 1, "the API pod runs one container"
    return containers[0]


def cluster_specs() -> list[tuple[str, dict]]:
    """Every RayCluster spec: the RayCluster's and each RayJob's own rayClusterSpec."""
    specs = [(f"RayCluster/{ray_cluster()['metadata']['name']}", ray_cluster()["spec"])]
    specs += [(f"RayJob/{doc['metadata']['name']}", doc["spec"]["rayClusterSpec"])
              for _, doc in k8s_docs() if doc.get("kind") == "RayJob" and "rayClusterSpec" in doc["spec"]]
    return specs


def groups(spec: dict) -> list[tuple[str, dict]]:
    return [("head", spec["headGroupSpec"])] + [(g.get("groupName", "?"), g) for g in spec["workerGroupSpecs"]]


def pod_specs() -> list[tuple[str, dict]]:
    """Every pod spec that runs the corridor image: Ray heads/workers and the API server."""
    pods = [(f"{where} group {name}", group["template"]["spec"]) for where, spec in cluster_specs() for name, group in groups(spec)]
    pods.append(("Deployment/" + api_deployment()["metadata"]["name"], api_deployment()["spec"]["template"]["spec"]))
    return pods


def submitter_templates() -> list[tuple[str, dict]]:
    """Each RayJob's submitterPodTemplate (the pod that runs `ray job submit`), where it has one."""
    return [(f"RayJob/{doc['metadata']['name']} submitter", doc["spec"]["submitterPodTemplate"])
            for _, doc in k8s_docs() if doc.get("kind") == "RayJob" and "submitterPodTemplate" in doc["spec"]]


def pod_specs_in(node, where: str = "") -> list[tuple[str, dict]]:
    """Every pod spec (a mapping with ``containers``) anywhere inside a manifest, with its path:
    found by walking the document, so a pod template added later is found too."""
    if isinstance(node, dict):
        if isinstance(node.get("containers"), list):
            return [(where, node)]
        return [found for key, value in node.items() for found in pod_specs_in(value, f"{where}.{key}")]
    if isinstance(node, list):
        return [found for i, value in enumerate(node) for found in pod_specs_in(value, f"{where}[{i}]")]
    return []


def quantity_bytes(value) -> float:
    """A Kubernetes memory quantity (e.g. 4Gi, 512M, 1e9) in bytes."""
    units = {"Ki": 2**10, "Mi": 2**20, "Gi": 2**30, "Ti": 2**40, "k": 1e3, "K": 1e3, "M": 1e6, "G": 1e9, "T": 1e12}
    match = re.fullmatch(r"([0-9.e+]+)([KMGT]i?|k)?", str(value))
    assert match, f"not a memory quantity: {value!r}"
    return float(match.group(1)) * units.get(match.group(2) or "", 1)


def corridor_command():
    import typer

    from services.cli import app

    return typer.main.get_command(app)


def parse_corridor(argv: list[str]):
    """Parse a `corridor ...` command line with the real command (typer's click, nothing run).

    Returns (subcommand path, parsed params); fails the test on an unknown subcommand, an unknown
    option, a missing required option or a value of the wrong type.
    """
    assert argv and argv[0] == "corridor", f"not a corridor command: {argv}"
    command, args, names = corridor_command(), argv[1:], []
    while hasattr(command, "commands"):  # a group (typer may vendor click: no isinstance checks)
        sub = command.commands.get(args[0]) if args else None
        if sub is None:
            pytest.fail(f"`{' '.join(argv)}`: no such subcommand; `corridor {' '.join(names)}` has {sorted(command.commands)}")
        names.append(args.pop(0))
        command = sub
    try:
        ctx = command.make_context("corridor " + " ".join(names), list(args))
    except Exception as exc:  # click's UsageError family: NoSuchOption, MissingParameter, BadParameter
        if not hasattr(exc, "format_message"):
            raise
        pytest.fail(f"`{' '.join(argv)}` is not accepted by the real CLI: {exc.format_message()}")
    return " ".join(names), ctx.params


def settings_env_names() -> set[str]:
    """Environment variable names of services.settings.Settings, derived from the class."""
    from services.settings import Settings

    prefix = Settings.model_config.get("env_prefix", "")
    return {(prefix + (field.alias or name)).upper() for name, field in Settings.model_fields.items()}


def readme_settings() -> set[str]:
    """The CORRIDOR_ names in the README's settings table (the rows after "Settings (")."""
    lines = (REPO / "README.md").read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("Settings ("))
    rows = []
    for line in lines[start + 1:]:
        if line.startswith("|"):
            rows.append(line)
        elif rows:
            break
    return set(re.findall(r"CORRIDOR_[A-Z0-9_]+", "\n".join(rows)))


def _corridor_argvs(line: str) -> list[list[str]]:
    """The `corridor ...` argv in one shell line (inside `ray job submit -- ...` or a quoted
    `ray exec '...'` too), up to a `|`, `&&`, `;` or `||`."""
    try:
        tokens = shlex.split(line, comments=True)
    except ValueError:  # not shell (an unbalanced quote in prose)
        return []
    for i, token in enumerate(tokens):
        if " " in token and token.startswith("corridor "):
            return _corridor_argvs(token)
        if token == "corridor" and i + 1 < len(tokens) and re.fullmatch(r"[a-z]+", tokens[i + 1]):
            argv = ["corridor"]
            for t in tokens[i + 1:]:
                if t in ("|", "&&", ";", "||"):
                    break
                argv.append(t)
            return [argv]
    return []


def corridor_commands_in(markdown: str) -> list[list[str]]:
    """Every `corridor ...` command line in a Markdown text, line continuations joined: all of
    those in fenced blocks, and those in inline code that have options (prose also names a
    command in inline code, e.g. "`corridor serve` runs everything")."""
    blocks = re.findall(r"```[a-z]*\n(.*?)```", markdown, flags=re.S)
    inline = re.findall(r"(?<!`)`([^`]+)`(?!`)", re.sub(r"```.*?```", "", markdown, flags=re.S))
    commands = []
    for chunk in blocks:
        for line in chunk.replace("\\\n", " ").splitlines():
            commands += _corridor_argvs(line)
    for chunk in inline:
        commands += [argv for argv in _corridor_argvs(chunk.replace("\n", " ")) if any(t.startswith("--") for t in argv)]
    return commands


# ----------------------------------------------------------------------------- YAML and schemas


def test_expected_files_exist():
    for rel in ("Dockerfile", "Dockerfile.dockerignore", "README.md", "ray-cluster.yaml", "k8s/raycluster.yaml",
                "k8s/pvc.yaml", "k8s/api.yaml", "k8s/rayjob-rollout.yaml", "k8s/rayjob-training.yaml"):
        assert (DEPLOY / rel).is_file(), f"deploy/{rel} is missing"


@pytest.mark.parametrize("path", yaml_files(), ids=lambda p: str(p.relative_to(DEPLOY)))
def test_every_yaml_parses(path):
    docs = load_docs(path)
    assert docs, f"{path} holds no document"
    for doc in docs:
        assert isinstance(doc, dict), f"{path}: a document is a {type(doc).__name__}, not a mapping"
        if K8S in path.parents:
            assert {"apiVersion", "kind", "metadata"} <= doc.keys(), f"{path}: not a Kubernetes object"
            assert doc["metadata"].get("name"), f"{path}: {doc['kind']} without metadata.name"


def test_every_kind_is_checked():
    kinds = {doc["kind"] for _, doc in k8s_docs()}
    assert kinds <= BUILTIN_KINDS | RAY_KINDS, f"kinds no test checks: {sorted(kinds - BUILTIN_KINDS - RAY_KINDS)}"
    assert {"Deployment", "Service", "PersistentVolumeClaim", "RayCluster", "RayJob"} <= kinds
    for _, doc in k8s_docs():
        if doc["kind"] in RAY_KINDS:
            assert doc["apiVersion"] == "ray.io/v1", f"{doc['kind']}/{doc['metadata']['name']}: apiVersion {doc['apiVersion']!r}"


def builtin_docs() -> list[tuple[Path, dict]]:
    """For parametrising at collection: a file that does not parse fails test_every_yaml_parses."""
    out = []
    for path in sorted(K8S.rglob("*.yaml")):
        try:
            docs = load_docs(path)
        except yaml.YAMLError:
            continue
        out += [(path, d) for d in docs if isinstance(d, dict) and d.get("kind") in BUILTIN_KINDS]
    return out


@pytest.mark.parametrize("item", builtin_docs(), ids=doc_id)
def test_builtin_kinds_validate_against_kubernetes_schema(item):
    import kubernetes_validate

    _, doc = item
    try:
        kubernetes_validate.validate(doc, K8S_VERSION, strict=True)
    except kubernetes_validate.ValidationError as exc:
        pytest.fail(f"{doc_id(item)} at {'.'.join(map(str, exc.path))}: {exc.message}")


def test_ray_pod_templates_validate_against_kubernetes_schema():
    import kubernetes_validate

    templates = [(f"{where} group {name}", group["template"]) for where, spec in cluster_specs() for name, group in groups(spec)]
    for where, template in templates + submitter_templates():
        wrapped = {"apiVersion": "v1", "kind": "PodTemplate", "metadata": {"name": "template"}, "template": template}
        try:
            kubernetes_validate.validate(wrapped, K8S_VERSION, strict=True)
        except kubernetes_validate.ValidationError as exc:
            pytest.fail(f"{where}: pod template at {'.'.join(map(str, exc.path))}: {exc.message}")


def test_the_validator_rejects_an_unknown_field():
    """Strict mode is on: a misspelt field is an error (so the schema tests above can fail)."""
    import kubernetes_validate

    doc = json.loads(json.dumps(api_deployment()))
    doc["spec"]["template"]["spec"]["containers"][0]["resource"] = {}
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(doc, K8S_VERSION, strict=True)


# ----------------------------------------------------------------------------- KubeRay


def check_cluster_spec(where: str, spec: dict) -> None:
    assert spec.get("rayVersion"), f"{where}: rayVersion is missing"
    head = spec.get("headGroupSpec")
    assert isinstance(head, dict), f"{where}: headGroupSpec is missing"
    workers = spec.get("workerGroupSpecs")
    assert isinstance(workers, list) and workers, f"{where}: workerGroupSpecs is missing or empty"
    names = [w.get("groupName") for w in workers]
    assert all(names) and len(set(names)) == len(names), f"{where}: worker groups need unique groupNames, got {names}"
    for w in workers:
        for key in ("replicas", "minReplicas", "maxReplicas"):
            assert isinstance(w.get(key), int), f"{where} group {w['groupName']}: {key} must be an integer"
        assert 0 <= w["minReplicas"] <= w["replicas"] <= w["maxReplicas"], (
            f"{where} group {w['groupName']}: need minReplicas <= replicas <= maxReplicas, got "
            f"{w['minReplicas']}, {w['replicas']}, {w['maxReplicas']}")
    images = set()
    for name, group in groups(spec):
        params = group.get("rayStartParams")
        assert isinstance(params, dict), f"{where} group {name}: rayStartParams is missing"
        bad = {k: v for k, v in params.items() if not isinstance(v, str)}
        assert not bad, f"{where} group {name}: rayStartParams values must be strings (map[string]string): {bad}"
        containers = group["template"]["spec"]["containers"]
        ray = containers[0]  # KubeRay runs Ray in the first container
        assert ray.get("image"), f"{where} group {name}: the Ray container has no image"
        resources = ray.get("resources", {})
        assert resources.get("limits") and resources.get("requests"), f"{where} group {name}: set resources.requests and .limits"
        assert "memory" in resources["limits"], f"{where} group {name}: no memory limit"
        assert "object-store-memory" in params, f"{where} group {name}: the object store is not capped (rayStartParams object-store-memory)"
        store = int(params["object-store-memory"])
        assert 75 * 2**20 <= store < quantity_bytes(resources["limits"]["memory"]) / 2, (
            f"{where} group {name}: object-store-memory {store} must be >= 75 MiB (Ray's minimum) and under half the memory limit")
        images |= {c["image"] for c in containers}
    assert len(images) == 1, f"{where}: every node of one Ray cluster needs the same image (same Ray, same Python), got {sorted(images)}"


def test_raycluster_structure():
    cluster = ray_cluster()
    check_cluster_spec("RayCluster/" + cluster["metadata"]["name"], cluster["spec"])
    spec = cluster["spec"]
    assert spec.get("enableInTreeAutoscaling") is True, "the CPU worker group should autoscale"
    assert any(w["maxReplicas"] > w["minReplicas"] for w in spec["workerGroupSpecs"]), "no worker group can scale"
    assert spec["headGroupSpec"]["rayStartParams"].get("num-cpus") == "0", "the head should schedule no rollout actors"
    head = spec["headGroupSpec"]["template"]["spec"]["containers"][0]
    ports = {p["containerPort"] for p in head.get("ports", [])}
    assert RAY_CLIENT_PORT in ports, "the head must expose the Ray client port the API server uses"


def test_rayjob_own_cluster_structure():
    own = [(where, spec) for where, spec in cluster_specs() if where.startswith("RayJob/")]
    assert own, "no RayJob brings its own rayClusterSpec"
    for where, spec in own:
        check_cluster_spec(where, spec)


def test_every_pod_mounts_the_shared_claim_at_data():
    pvc = the("PersistentVolumeClaim")
    assert "ReadWriteMany" in pvc["spec"]["accessModes"], "datasets are written from several pods at once: ReadWriteMany"
    for where, pod in pod_specs():
        claims = {v["name"]: v["persistentVolumeClaim"]["claimName"] for v in pod.get("volumes", []) if "persistentVolumeClaim" in v}
        mounts = {m["mountPath"]: m["name"] for m in pod["containers"][0].get("volumeMounts", [])}
        assert DATA_MOUNT in mounts, f"{where}: nothing mounted at {DATA_MOUNT}"
        assert claims.get(mounts[DATA_MOUNT]) == pvc["metadata"]["name"], (
            f"{where}: {DATA_MOUNT} is not the claim {pvc['metadata']['name']!r}")


def test_pods_run_as_the_image_user():
    uid, gid = dockerfile_user()
    for where, pod in pod_specs() + [(where, template["spec"]) for where, template in submitter_templates()]:
        ctx = pod.get("securityContext", {})
        assert ctx.get("runAsNonRoot") is True, f"{where}: securityContext.runAsNonRoot must be true"
        assert ctx.get("runAsUser") == uid and ctx.get("runAsGroup") == gid, (
            f"{where}: runAsUser/runAsGroup {ctx.get('runAsUser')}/{ctx.get('runAsGroup')} differ from the image's USER {uid}:{gid}")
        for c in pod["containers"]:
            assert c.get("securityContext", {}).get("allowPrivilegeEscalation") is False, (
                f"{where} container {c['name']}: allowPrivilegeEscalation must be false")


def test_every_pod_has_the_ray_token_from_its_secret():
    """Ray 2.61's token authentication guards a real cluster: every pod template of every manifest
    (Ray heads and workers, the RayJobs' submitters, the API pod) reads RAY_AUTH_TOKEN from one
    Secret, and each RayJob names its submitter pod (KubeRay's default submitter has no token)."""
    from services.settings import PLACEHOLDER_TOKEN_PREFIX

    for _, doc in k8s_docs():
        if doc["kind"] == "RayJob" and doc["spec"].get("submissionMode", "K8sJobMode") == "K8sJobMode":
            assert "submitterPodTemplate" in doc["spec"], (
                f"RayJob/{doc['metadata']['name']}: no submitterPodTemplate, so its `ray job submit` pod has no RAY_AUTH_TOKEN")
    pods = [(f"{doc['kind']}/{doc['metadata']['name']}{where}", pod) for _, doc in k8s_docs() for where, pod in pod_specs_in(doc)]
    assert len(pods) >= len(pod_specs()) + len(submitter_templates()), "the walk missed pod templates"
    for where, pod in pods:
        for c in pod["containers"]:
            env = env_of(c).get("RAY_AUTH_TOKEN")
            assert env, f"{where} container {c['name']}: no RAY_AUTH_TOKEN"
            assert "value" not in env, f"{where} container {c['name']}: the Ray token must not be written into the manifest"
            assert env["valueFrom"]["secretKeyRef"] == {"name": RAY_TOKEN_SECRET, "key": RAY_TOKEN_KEY}, (
                f"{where} container {c['name']}: RAY_AUTH_TOKEN is not Secret {RAY_TOKEN_SECRET} key {RAY_TOKEN_KEY}")
    example = the("Secret", RAY_TOKEN_SECRET)
    assert example["stringData"][RAY_TOKEN_KEY].startswith(PLACEHOLDER_TOKEN_PREFIX), (
        f"the example Ray token is a placeholder: it starts with {PLACEHOLDER_TOKEN_PREFIX!r} as the others do")


def entrypoint(job: dict) -> list[str]:
    text = job["spec"].get("entrypoint")
    assert text, f"RayJob/{job['metadata']['name']} has no entrypoint"
    return shlex.split(text)


@pytest.mark.parametrize("component,command", [("rollout", "rollout"), ("training", "train")])
def test_rayjob_entrypoint_is_a_real_corridor_command(component, command):
    name, params = parse_corridor(entrypoint(rayjob(component)))
    assert name == command


def test_parse_corridor_rejects_what_the_cli_rejects():
    """The entrypoint check can fail: unknown subcommands, unknown options, missing required ones."""
    with pytest.raises(pytest.fail.Exception, match="no such subcommand"):
        parse_corridor(["corridor", "generate", "--steps", "10"])
    with pytest.raises(pytest.fail.Exception, match="not accepted"):
        parse_corridor(["corridor", "rollout", "--steps", "10", "--out", "/data/x", "--gpus", "1"])
    with pytest.raises(pytest.fail.Exception, match="not accepted"):
        parse_corridor(["corridor", "train", "--out", "/data/models/x"])  # --data is required


def test_rollout_job_runs_on_the_raycluster():
    job = rayjob("rollout")
    spec = job["spec"]
    assert "rayClusterSpec" not in spec, "the rollout job should use the long-lived RayCluster (clusterSelector)"
    assert spec.get("clusterSelector", {}).get("ray.io/cluster") == ray_cluster()["metadata"]["name"], (
        "clusterSelector ray.io/cluster must name the RayCluster in deploy/k8s/raycluster.yaml")
    assert not spec.get("shutdownAfterJobFinishes"), "KubeRay does not delete a selected cluster: shutdownAfterJobFinishes false"
    _, params = parse_corridor(entrypoint(job))
    assert params["address"], "without --address the rollout starts an embedded Ray inside the head pod"
    assert str(params["out"]).startswith(f"{DATA_MOUNT}/datasets/"), f"--out {params['out']} is not under /data/datasets"
    assert params["policy"] != "random", "the example rollout plays the committed expert"
    expert = REPO / "models" / "policies" / params["policy"]
    assert (expert / "policy.pt").is_file() and (expert / "card.json").is_file(), (
        f"--policy {params['policy']}: not a committed policy (the image copies models/policies)")


def test_training_job_gets_a_gpu():
    job = rayjob("training")
    spec = job["spec"]
    assert spec.get("shutdownAfterJobFinishes") is True, "the training job's own cluster should go when the job ends"
    assert spec.get("entrypointNumGpus", 0) >= 1, "corridor train runs in the driver: reserve a GPU for the entrypoint"
    gpu_groups = [w["groupName"] for w in spec["rayClusterSpec"]["workerGroupSpecs"]
                  if int(w["template"]["spec"]["containers"][0]["resources"].get("limits", {}).get("nvidia.com/gpu", 0)) >= 1]
    assert gpu_groups, "no worker group has an nvidia.com/gpu limit"
    _, params = parse_corridor(entrypoint(job))
    # a run folder, not the server's models/ (its catalog lists only folders with a card.json, and
    # `corridor models import` refuses a model folder that exists): the deploy README imports it
    assert str(params["out"]).startswith(f"{DATA_MOUNT}/runs/"), f"--out {params['out']} is not under /data/runs"
    imports = [parse_corridor(argv)[1] for argv in corridor_commands_in((DEPLOY / "README.md").read_text())
               if argv[1:3] == ["models", "import"]]
    assert any(str(i["run"]) == str(params["out"]) and str(i["home"]) == DATA_MOUNT and i["name"] == Path(params["out"]).name
               for i in imports), f"deploy/README.md shows no `corridor models import {params['out']} --name ... --home /data`"
    _, rollout = parse_corridor(entrypoint(rayjob("rollout")))
    assert params["data"] == rollout["out"], "the training example should train on the dataset the rollout example writes"
    from training.config import preset_config

    preset_config(params["preset"], variant=params["variant"], pe=params["pe"], seed=params["seed"])  # raises for bad names


# ----------------------------------------------------------------------------- the API server


def test_api_deployment_has_one_replica_and_recreates():
    spec = api_deployment()["spec"]
    assert spec["replicas"] == 1, "the scheduler fires each schedule once only with one replica"
    assert spec.get("strategy", {}).get("type") == "Recreate", "a rolling update would run two servers side by side"


def test_api_probes():
    c = api_container()
    ports = {p.get("name"): p["containerPort"] for p in c["ports"]}

    def target(probe):
        get = c[probe]["httpGet"]
        return get["path"], ports.get(get["port"], get["port"])

    assert target("livenessProbe") == ("/healthz", 8000)
    assert target("readinessProbe") == ("/readyz", 8000)
    if "startupProbe" in c:  # gates liveness: it asks the same question
        assert target("startupProbe") == ("/healthz", 8000)


def env_of(container: dict) -> dict[str, dict]:
    return {e["name"]: e for e in container.get("env", [])}


def test_api_env_names_are_documented_settings():
    names = set(env_of(api_container())) - RAY_ENV
    assert names, "the API container sets no environment"
    assert all(n.startswith("CORRIDOR_") for n in names), f"not CORRIDOR_ settings: {sorted(n for n in names if not n.startswith('CORRIDOR_'))}"
    documented = readme_settings()
    assert names <= documented, f"not in the README's settings table: {sorted(names - documented)}"


def test_the_readme_settings_table_is_the_settings_class():
    documented, fields = readme_settings(), settings_env_names()
    assert documented == fields, (f"documented but not settings: {sorted(documented - fields)}; "
                                  f"settings the README does not document: {sorted(fields - documented)}")


def test_every_corridor_command_in_deploy_readme_is_accepted_by_the_cli():
    commands = corridor_commands_in((DEPLOY / "README.md").read_text())
    found = {" ".join(argv[:2]) for argv in commands}
    # the ones the README is known to show: a change that drops them should be noticed
    assert {"corridor rollout", "corridor train", "corridor dataset"} <= found and len(commands) >= 4, found
    for argv in commands:
        parse_corridor(argv)


def test_the_command_scanner_finds_continued_quoted_and_inline_commands():
    text = ("```bash\nray job submit -- \\\n  corridor train --data /d \\\n  --out /o  # note\n"
            "ray exec c.yaml 'corridor dataset info /d'\n```\n"
            "Run `docker run img:tag\ncorridor rollout --steps 3 --out /x` or `corridor:cpu`; `corridor serve` serves.\n")
    assert corridor_commands_in(text) == [["corridor", "train", "--data", "/d", "--out", "/o"],
                                          ["corridor", "dataset", "info", "/d"],
                                          ["corridor", "rollout", "--steps", "3", "--out", "/x"]]


def test_env_names_are_settings_fields():
    fields = settings_env_names()
    names = (set(env_of(api_container())) - RAY_ENV) | {k for k in dockerfile_env() if k.startswith("CORRIDOR_")}
    assert names <= fields, f"not fields of services.settings.Settings: {sorted(names - fields)}"


def test_api_env_values():
    env = env_of(api_container())
    assert env["CORRIDOR_HOME"]["value"] == DATA_MOUNT
    host_svc = f"{ray_cluster()['metadata']['name']}-head-svc"
    assert env["CORRIDOR_RAY_ADDRESS"]["value"] == f"ray://{host_svc}:{RAY_CLIENT_PORT}", (
        f"CORRIDOR_RAY_ADDRESS should be KubeRay's head Service ray://{host_svc}:{RAY_CLIENT_PORT}")
    assert "value" not in env["CORRIDOR_TOKENS"], "tokens must not be written into the manifest"
    ref = env["CORRIDOR_TOKENS"]["valueFrom"]["secretKeyRef"]
    secret = the("Secret", ref["name"])
    assert ref["key"] in secret.get("stringData", {}) | secret.get("data", {}), f"Secret {ref['name']} has no key {ref['key']!r}"
    port = int(env["CORRIDOR_PORT"]["value"]) if "CORRIDOR_PORT" in env else 8000
    assert port in {p["containerPort"] for p in api_container()["ports"]}


def test_example_tokens_have_the_settings_shape_and_the_server_refuses_them(monkeypatch):
    from pydantic import TypeAdapter

    from services.settings import PLACEHOLDER_TOKEN_PREFIX, Settings, load_settings

    ref = env_of(api_container())["CORRIDOR_TOKENS"]["valueFrom"]["secretKeyRef"]
    text = the("Secret", ref["name"])["stringData"][ref["key"]]
    tokens = json.loads(text)
    assert isinstance(tokens, dict) and tokens
    # the structure of the setting (token -> "read" | "write"), as the server's settings declare it
    assert TypeAdapter(Settings.model_fields["tokens"].annotation).validate_python(tokens) == tokens
    assert all(len(t) >= 16 for t in tokens), "tokens need at least 16 characters"
    # placeholders, all with the one prefix, which the server refuses: one line naming the setting, no token in it
    assert all(t.startswith(PLACEHOLDER_TOKEN_PREFIX) for t in tokens), f"a placeholder does not start with {PLACEHOLDER_TOKEN_PREFIX!r}"
    # with the placeholder replaced, the same tokens are taken
    replaced = {"0" * len(PLACEHOLDER_TOKEN_PREFIX) + t[len(PLACEHOLDER_TOKEN_PREFIX):]: scope for t, scope in tokens.items()}
    assert Settings(tokens=replaced).tokens == replaced
    monkeypatch.setenv("CORRIDOR_TOKENS", text)
    with pytest.raises(ValueError) as refused:
        load_settings()
    message = str(refused.value)
    assert message.startswith("bad settings: CORRIDOR_TOKENS: ") and "replace it" in message and "\n" not in message, message
    assert not any(t in message for t in tokens), "the refusal echoes a token"


def test_api_pod_hardening():
    pod = api_deployment()["spec"]["template"]["spec"]
    assert pod.get("enableServiceLinks") is False, "service links would inject CORRIDOR_*_PORT variables"
    assert pod["securityContext"].get("runAsUser", 0) != 0


def test_api_service():
    svc = the("Service")
    labels = api_deployment()["spec"]["template"]["metadata"]["labels"]
    assert svc["spec"].get("type", "ClusterIP") == "ClusterIP"
    assert svc["spec"]["selector"].items() <= labels.items(), "the Service selects no API pod"
    (port,) = svc["spec"]["ports"]
    assert port["port"] == 8000
    names = {p.get("name"): p["containerPort"] for p in api_container()["ports"]}
    assert names.get(port["targetPort"], port["targetPort"]) == 8000
    assert svc["metadata"]["name"] != "corridor", "a Service named corridor would inject CORRIDOR_PORT=tcp://... into pods"


def test_all_corridor_clusters_and_the_api_share_ray():
    """The Ray client in the API pod needs the RayCluster's Ray and Python: the same image."""
    api_image = api_container()["image"]
    images = {c["image"] for _, g in groups(ray_cluster()["spec"]) for c in g["template"]["spec"]["containers"]}
    assert images == {api_image}, f"API image {api_image} differs from the RayCluster's {sorted(images)}"


# ----------------------------------------------------------------------------- cluster launcher


def test_cluster_launcher_config():
    (cfg,) = load_docs(LAUNCHER)
    assert cfg.get("cluster_name")
    assert cfg.get("provider", {}).get("type"), "provider.type is missing"
    types = cfg.get("available_node_types")
    assert isinstance(types, dict) and types, "available_node_types is missing"
    assert cfg.get("head_node_type") in types, f"head_node_type {cfg.get('head_node_type')!r} is not one of {sorted(types)}"
    for name, node in types.items():
        assert "node_config" in node and "resources" in node, f"node type {name}: node_config and resources are required"
        if name != cfg["head_node_type"]:
            assert 0 <= node["min_workers"] <= node["max_workers"] <= cfg["max_workers"], f"node type {name}: worker bounds"
    assert cfg.get("docker", {}).get("image"), "docker.image is missing"
    for key, start in (("head_start_ray_commands", "ray start --head"), ("worker_start_ray_commands", "ray start --address")):
        commands = " ".join(cfg.get(key, []))
        assert start in commands, f"{key} does not run `{start}`"
        assert re.search(r"--object-store-memory[= ]\d+", commands), f"{key}: the object store is not capped"
    assert cfg.get("setup_commands"), "setup_commands is missing"
    mounts = cfg.get("file_mounts")
    assert isinstance(mounts, dict), "file_mounts is missing"
    for remote, local in mounts.items():
        assert (REPO / local).exists(), f"file_mounts {remote}: {local} does not exist (paths are relative to the repo root)"


# ----------------------------------------------------------------------------- Dockerfile


@functools.lru_cache(maxsize=None)
def dockerfile_instructions() -> tuple[tuple[str, str], ...]:
    """(INSTRUCTION, arguments) as dockerfile-parse reads deploy/Dockerfile: continuation lines
    joined, comments and parser directives left out, no variable substituted."""
    from dockerfile_parse import DockerfileParser

    parser = DockerfileParser(path=str(DOCKERFILE), env_replace=False)
    return tuple((item["instruction"], item["value"]) for item in parser.structure if item["instruction"] != "COMMENT")


def instruction(name: str) -> list[str]:
    return [args for instr, args in dockerfile_instructions() if instr == name]


def dockerfile_args() -> dict[str, str | None]:
    """Every ARG, before the FROM too (dockerfile-parse's ``args`` are the last stage's only)."""
    args = {}
    for text in instruction("ARG"):
        key, sep, value = text.partition("=")
        args[key] = value.strip('"') if sep else None
    return args


def dockerfile_env() -> dict[str, str]:
    from dockerfile_parse import DockerfileParser

    return DockerfileParser(path=str(DOCKERFILE), env_replace=False).envs


def dockerfile_user() -> tuple[int, int]:
    users = instruction("USER")
    assert users, "the Dockerfile sets no USER (the image would run as root)"
    user, _, group = users[-1].partition(":")
    assert user.isdigit() and (not group or group.isdigit()), f"USER {users[-1]}: use a numeric uid:gid (runAsNonRoot checks it)"
    assert int(user) != 0, "USER is root"
    return int(user), int(group or user)


def copies() -> list[tuple[list[str], str]]:
    """(sources, absolute destination) of each COPY/ADD from the build context."""
    out, workdir = [], "/"
    for instr, args in dockerfile_instructions():
        if instr == "WORKDIR":
            workdir = str(Path(workdir) / args)
        if instr not in ("COPY", "ADD"):
            continue
        tokens = json.loads(args) if args.startswith("[") else shlex.split(args)
        if any(t.startswith("--from") for t in tokens):
            continue
        tokens = [t for t in tokens if not t.startswith("--")]
        *sources, dest = tokens
        out.append((sources, str(Path(workdir) / dest)))
    return out


def dockerignore_patterns() -> list[str]:
    lines = [ln.strip() for ln in DOCKERIGNORE.read_text().splitlines()]
    return [ln for ln in lines if ln and not ln.startswith("#")]


def build_context(root: Path) -> set[str]:
    """The files and folders under ``root`` that `docker build -f deploy/Dockerfile` sends as its
    context: Docker's ignore rules as the Docker SDK applies them (``exclude_paths``, what its own
    builds send) to deploy/Dockerfile.dockerignore. Paths relative to ``root``, '/'-separated."""
    from docker.utils.build import exclude_paths

    return exclude_paths(str(root), dockerignore_patterns(), dockerfile=str(DOCKERFILE.relative_to(REPO)))


def test_dockerfile_copy_sources_exist_and_are_not_ignored():
    found = copies()
    assert found, "the Dockerfile copies nothing"
    context = build_context(REPO)
    for sources, _ in found:
        for source in sources:
            matches = [p for p in REPO.glob(source)] if any(ch in source for ch in "*?[") else [REPO / source]
            assert matches and all(m.exists() for m in matches), f"COPY {source}: not in the repository"
            for match in matches:
                files = [match] if match.is_file() else [f for f in match.rglob("*") if f.is_file()]
                for f in files:
                    rel = f.relative_to(REPO).as_posix()
                    if "__pycache__" in f.parts or f.suffix == ".pyc":
                        continue
                    assert rel in context, f"COPY {source}: {rel} is excluded by deploy/Dockerfile.dockerignore"


def setuptools_config() -> dict:
    """pyproject.toml's [tool.setuptools] table."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib

    return tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]


def pyproject_packages() -> list[str]:
    """The top-level packages that pyproject.toml's [tool.setuptools.packages.find] include installs."""
    include = setuptools_config()["packages"]["find"]["include"]
    packages = []
    for pattern in include:
        name = pattern.removesuffix("*")
        assert re.fullmatch(r"[a-z_]+", name), f"packages.find include {pattern!r}: expected NAME* (a top-level package and its subpackages)"
        assert (REPO / name / "__init__.py").is_file(), f"packages.find include {pattern!r}: {name}/ is not a package"
        packages.append(name)
    return packages


def test_package_data_globs_match_files():
    """What the image's non-editable install carries besides modules: every package-data glob of
    pyproject.toml names files that exist (one that matches nothing hides a missing file)."""
    data = setuptools_config().get("package-data", {})
    for package, patterns in data.items():
        assert package in pyproject_packages(), f"package-data {package}: not a package pyproject.toml installs"
        for pattern in patterns:
            assert any(p.is_file() for p in (REPO / package).glob(pattern)), f"package-data {package}: {pattern!r} matches no file"


def test_dockerfile_copies_the_project_and_the_expert():
    sources = {s.rstrip("/") for srcs, _ in copies() for s in srcs}
    packages = pyproject_packages()
    for needed in ("pyproject.toml", *packages, "models/policies"):
        assert needed in sources, f"the image does not COPY {needed}"
    # the dependency layer installs against an empty placeholder of every package, then removes them
    (placeholder,) = [run for run in instruction("RUN") if '__init__.py"' in run and "touch" in run]
    loop = re.search(r"for p in ([^;]+); do", placeholder)
    assert loop and sorted(loop.group(1).split()) == sorted(packages), (
        f"the placeholder step makes {loop.group(1).split() if loop else None}, pyproject.toml installs {packages}")
    removed = re.search(r"rm -rf ([^;&]+)", placeholder)
    assert removed and set(packages) <= set(removed.group(1).split()), "the placeholder step leaves a placeholder package behind"
    (registry_dest,) = [dest for srcs, dest in copies() if "models/policies" in {s.rstrip("/") for s in srcs}]
    assert dockerfile_env().get("CORRIDOR_POLICY_REGISTRY") == registry_dest.rstrip("/"), (
        "CORRIDOR_POLICY_REGISTRY must point at where models/policies is copied (the install is not editable)")


def test_dockerignore_excludes_local_state(tmp_path):
    local = (".git/HEAD", ".venv/bin/python", "runs/demo/model.pt", "data/x.h5", "var/corridor.db", "train_dir/exp/config.json",
             "__pycache__/x.pyc", "workers/__pycache__/env.cpython-311.pyc", "corridor.egg-info/PKG-INFO", "_vizdoom.ini")
    project = ("datasets/__init__.py", "models/policies/deadly-corridor-appo/policy.pt", "pyproject.toml", "workers/data/x.py")
    for rel in local + project:  # a tree holding both, and what a build of it would send
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("")
    context = build_context(tmp_path)
    for rel in local:
        assert rel not in context, f"{rel} would be sent to the build context"
    for rel in project:
        assert rel in context, f"{rel} is excluded from the build context"


def test_dockerfile_base_image_and_torch():
    args = dockerfile_args()
    first_from = next(i for i, (instr, _) in enumerate(dockerfile_instructions()) if instr == "FROM")
    before = [a for instr, a in dockerfile_instructions()[:first_from] if instr == "ARG"]
    assert any(a.split("=")[0] == "BASE_IMAGE" for a in before), "declare ARG BASE_IMAGE before FROM"
    assert args.get("BASE_IMAGE"), "ARG BASE_IMAGE needs a (CPU) default"
    assert re.search(r"\$\{?BASE_IMAGE\}?", instruction("FROM")[0]), "FROM does not use BASE_IMAGE"
    pins = constraint_pins()
    assert args.get("TORCH_VERSION") == pins["torch"], f"TORCH_VERSION {args.get('TORCH_VERSION')} != constraints-cpu.txt's {pins['torch']}"
    assert args.get("TORCH_INDEX_URL") == "https://download.pytorch.org/whl/cpu", "the default build takes torch's CPU wheels"
    runs = " ".join(instruction("RUN"))
    assert re.search(r"--index-url\s+\"?\$\{?TORCH_INDEX_URL\}?", runs) and re.search(r"torch==\$\{?TORCH_VERSION\}?", runs), (
        "no RUN installs torch==${TORCH_VERSION} from ${TORCH_INDEX_URL}")


def constraint_pins() -> dict[str, str]:
    """name -> version of each `name==version` line of constraints-cpu.txt."""
    lines = (REPO / "constraints-cpu.txt").read_text().splitlines()
    return dict(line.strip().split("==") for line in lines if "==" in line and not line.startswith("#"))


def ray_version_of_image(image: str) -> str | None:
    """The Ray version an image reference carries, if any: the tag of a `.../ray` image
    (rayproject/ray:2.61.0-py311) or a `ray2.61.0` / `ray-2.61.0` part of any tag."""
    repository, _, tag = image.rpartition(":") if ":" in image.rsplit("/", 1)[-1] else (image, "", "")
    found = (re.match(r"(\d+\.\d+\.\d+)", tag) if repository.rsplit("/", 1)[-1] == "ray"
             else re.search(r"ray-?(\d+\.\d+\.\d+)", tag))
    return found.group(1) if found else None


def test_ray_version_of_image_reads_the_tags_that_carry_one():
    assert ray_version_of_image("rayproject/ray:2.60.0-py311-cpu") == "2.60.0"
    assert ray_version_of_image("registry.example.com:5000/corridor:cuda-ray2.59.1") == "2.59.1"
    assert ray_version_of_image("registry.example.com/corridor:cpu") is None
    assert ray_version_of_image("registry.example.com:5000/corridor") is None


def test_ray_is_pinned_alike_in_the_constraints_the_image_and_every_manifest():
    """One Ray everywhere: constraints-cpu.txt, the image's RAY_VERSION (installed as a constraint),
    every RayCluster spec's rayVersion and every image tag that names a Ray version."""
    ray = constraint_pins().get("ray")
    assert ray, "constraints-cpu.txt does not pin ray"
    assert dockerfile_args().get("RAY_VERSION") == ray, f"RAY_VERSION {dockerfile_args().get('RAY_VERSION')} != constraints-cpu.txt's {ray}"
    (deps,) = [run for run in instruction("RUN") if re.search(r"pip install -c \S+ \.", run)]
    pin_file = re.search(r"pip install -c (\S+) \.", deps).group(1)
    assert re.search(rf"ray==\$\{{?RAY_VERSION\}}?\"? >>? {re.escape(pin_file)}", deps), (
        f"the dependency install's constraints {pin_file} do not pin ray==${{RAY_VERSION}}")
    for where, spec in cluster_specs():
        assert spec["rayVersion"] == ray, f"{where}: rayVersion {spec['rayVersion']} != the image's Ray {ray}"
    images = {c["image"] for _, doc in k8s_docs() for _, pod in pod_specs_in(doc) for c in pod["containers"]}
    (launcher,) = load_docs(LAUNCHER)
    images |= {launcher["docker"]["image"]} | {node.get("docker", {}).get("worker_image") for node in
                                                launcher["available_node_types"].values()} - {None}
    for image in sorted(images):
        assert ray_version_of_image(image) in (None, ray), f"image {image} names Ray {ray_version_of_image(image)}, not {ray}"


def test_dockerfile_runtime_settings():
    env = dockerfile_env()
    assert env.get("CORRIDOR_HOST") == "0.0.0.0", "the container must listen beyond its loopback: ENV CORRIDOR_HOST=0.0.0.0"
    assert env.get("CORRIDOR_HOME") == DATA_MOUNT
    exposed = {p.split("/")[0] for text in instruction("EXPOSE") for p in text.split()}
    assert str(env.get("CORRIDOR_PORT", 8000)) in exposed, f"EXPOSE {sorted(exposed)} does not include the server port"
    dockerfile_user()


def test_dockerfile_cmd_runs_corridor_serve():
    def argv(text: str) -> list[str]:
        return json.loads(text) if text.startswith("[") else shlex.split(text)

    entry = instruction("ENTRYPOINT")
    cmd = instruction("CMD")
    assert cmd or entry, "the Dockerfile has no CMD or ENTRYPOINT"
    command = (argv(entry[-1]) if entry else []) + (argv(cmd[-1]) if cmd else [])
    if command[:2] in (["sh", "-c"], ["/bin/sh", "-c"]):
        command = shlex.split(command[2])
    assert command[:2] == ["corridor", "serve"], f"the image runs {command}, not `corridor serve`"
    _, params = parse_corridor(command)
    assert params.get("host") in (None, "0.0.0.0"), "the CMD pins a loopback host; leave it to CORRIDOR_HOST"

