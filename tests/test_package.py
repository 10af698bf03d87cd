"""Packaging facts: the `datasets` name and the import direction (--help on every command: tests/services/test_cli.py)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO

PACKAGES = ("datasets", "hardware", "workers", "training", "experiments", "services")
# what each package may import from the project (STYLE.md: services -> training, workers -> datasets;
# the research code in experiments sits beside services, and nothing imports either; hardware, what
# the CPU runs natively, sits at the bottom beside datasets, for training and workers alike)
ALLOWED = {
    "datasets": {"datasets"},
    "hardware": {"hardware"},
    "workers": {"workers", "datasets", "hardware"},
    "training": {"training", "datasets", "hardware"},
    "experiments": {"experiments", "training", "workers", "datasets", "hardware"},
    "services": set(PACKAGES),
}
DATASETS_THIRD_PARTY = {"numpy", "h5py", "hdf5plugin"}


def test_import_datasets_is_this_project_not_hugging_face(tmp_path):
    # From an unrelated directory, so the repository root is not on sys.path by accident.
    code = "import datasets, sys; print(datasets.__file__); print(getattr(datasets, 'IS_CORRIDOR_DATASETS', False))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, check=True).stdout
    path, marker = out.split()
    assert Path(path).resolve() == (REPO / "datasets" / "__init__.py").resolve()
    assert marker == "True"


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", PACKAGES)
def test_import_direction(package):
    for path in (REPO / package).rglob("*.py"):
        project_imports = _imports(path) & set(PACKAGES)
        bad = project_imports - ALLOWED[package]
        assert not bad, f"{path.relative_to(REPO)} imports {sorted(bad)}; {package} may import only {sorted(ALLOWED[package])}"


def test_datasets_needs_only_numpy_and_h5py():
    stdlib = set(sys.stdlib_module_names)
    for path in (REPO / "datasets").rglob("*.py"):
        third_party = _imports(path) - stdlib - {"datasets", "__future__"}
        assert third_party <= DATASETS_THIRD_PARTY, f"{path.relative_to(REPO)} imports {sorted(third_party - DATASETS_THIRD_PARTY)}"


def test_a_request_is_validated_without_torch_or_ray():
    """What the CLI checks a rollout or evaluation request with (its config, the policy registry's
    cards) imports neither torch, Ray nor the environment (ViZDoom, Gymnasium), so a bad request is
    refused at once, not after ~2 s of imports."""
    code = ("import sys; from workers.rollout_config import RolloutConfig; from workers.policy_registry import PolicyRegistry; "
            "RolloutConfig.from_knobs(out='x', steps=10, policy='deadly-corridor-appo', episode_epsilons=(0.0, 1.0)); PolicyRegistry().names(); "
            "print(sorted(m for m in ('torch', 'ray', 'vizdoom', 'gymnasium') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True).stdout
    assert out.strip() == "[]", out


def test_a_rollout_actor_loads_neither_gymnasium_nor_opencv():
    """A rollout actor steps ``workers.doom`` engines: importing gymnasium would import its wrappers
    and through them OpenCV, ~27 MB of private memory in every actor that uses neither. What the
    actor's process imports (its class's module, and one engine stepped) is checked in a fresh
    interpreter; the gymnasium face, ``workers.env``, does load them."""
    code = ("import sys; from workers.rollout_worker import RolloutWorker; from workers.doom import DeadlyCorridor; "
            "env = DeadlyCorridor(); env.reset(seed=1); env.step((0, 1, 0, 1)); env.close(); "
            "print(sorted(m for m in ('gymnasium', 'cv2', 'workers.env') if m in sys.modules)); "
            "import workers.env; print(sorted(m for m in ('gymnasium', 'cv2') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True).stdout.split("\n")
    assert out[0] == "[]", out
    assert out[1] == "['cv2', 'gymnasium']", out  # the check would see them if they were loaded
