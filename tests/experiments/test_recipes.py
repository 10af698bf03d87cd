"""The recipe file is validated whole, at load: keys, types, combinations, seeds and overrides."""

from __future__ import annotations

import pytest

from conftest import run_cli
from experiments.recipes import RECIPES, experiments, load_recipes

REGIME = """
[regimes.r]
policy = "random"
steps = 10
workers = 0
envs_per_worker = 1
seed = 0
"""


def _write(tmp_path, experiment: str, regime: str = REGIME):
    path = tmp_path / "regimes.toml"
    path.write_text(regime + "\n[experiments.small]\nregime = \"r\"\n" + experiment)
    return path


@pytest.mark.parametrize("body, message", [
    ('combos = "baseline/standard"', "[experiments.small] combos: must be a list, got 'baseline/standard'"),
    ('combos = ["baseline/standard", "baseline/standard"]', "[experiments.small] combos: 'baseline/standard' is listed twice"),
    ('combos = ["b/standard"]', "[experiments.small] combos: 'b/standard': unknown variant 'b'; choose one of baseline"),
    ('combos = ["baseline"]', "[experiments.small] combos: 'baseline' is not a VARIANT/PE string; valid: VARIANT/PE with"),
    ('combos = []', "[experiments.small] combos: empty; valid: VARIANT/PE"),
    ('combos = ["baseline/standard"]\nseeds = 0', "[experiments.small] seeds: must be >= 1, got 0"),
    ('combos = ["baseline/standard"]\nseeds = "3"', "[experiments.small] seeds: must be an integer, got '3'"),
    ('combos = ["baseline/standard"]\nseed = 3', "[experiments.small] seed: unknown key; valid: regime, combos, seeds"),
    ('combos = ["baseline/standard"]\nextra_targets = 29', "[experiments.small] extra_targets: must be a list of finite numbers, got 29"),
    ('combos = ["baseline/standard"]\noverrides = { learning_rat = 0.1 }',
     "[experiments.small] overrides: unknown setting 'learning_rat'; settings are"),
    ('combos = ["baseline/standard"]\noverrides = { learning_rate = 5.0 }',
     "[experiments.small] overrides: learning_rate must be in (0, 1], got 5.0 (baseline/standard)"),
    ('combos = ["baseline/standard"]\noverrides = { seed = 1 }', "[experiments.small] overrides: 'seed' is set by the experiment's"),
    ("", "[experiments.small] combos: missing"),
])
def test_a_malformed_experiment_is_refused_naming_the_table_and_the_key(tmp_path, body, message):
    path = _write(tmp_path, body)
    with pytest.raises(ValueError) as info:
        experiments(path)
    assert str(info.value).startswith(f"{path} {message}"), str(info.value)


def test_a_regime_key_typo_an_unknown_regime_and_an_unknown_table_are_named(tmp_path):
    path = _write(tmp_path, 'combos = ["baseline/standard"]', REGIME.replace("steps =", "step ="))
    with pytest.raises(ValueError, match=r"\[regimes.r\] step: unknown key; valid: policy, steps, workers"):
        load_recipes(path)
    path = _write(tmp_path, 'combos = ["baseline/standard"]').read_text().replace('regime = "r"', 'regime = "q"')
    (tmp_path / "regimes.toml").write_text(path)
    with pytest.raises(ValueError, match=r"\[experiments.small\] regime: unknown regime 'q'; valid: r"):
        experiments(tmp_path / "regimes.toml")
    (tmp_path / "regimes.toml").write_text(REGIME + '\n[experiment.small]\nregime = "r"\n')
    with pytest.raises(ValueError, match=r"\[experiment\]: unknown table; valid: regimes, experiments"):
        experiments(tmp_path / "regimes.toml")


def test_the_committed_recipes_load():
    regimes, plans = load_recipes(RECIPES)
    assert set(regimes) == {"expert", "mixed", "small"} and set(plans) == {"expert", "mixed", "thesis-optim", "small"}
    assert dict(plans["thesis-optim"].overrides) == {"learning_rate": 5e-3, "warmup": 2000, "warmup_unit": "tokens"}


def test_the_cli_refuses_a_malformed_recipe_file_in_one_line(tmp_path):
    path = _write(tmp_path, 'combos = ["baseline/standard", "baseline/standard"]')
    proc = run_cli("experiment", "status", "--recipes", path, "--results", tmp_path / "results", check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert f"{path} [experiments.small] combos: 'baseline/standard' is listed twice" in proc.stderr
