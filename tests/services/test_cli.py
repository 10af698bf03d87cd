"""The command line as a user meets it: ``--help`` on every command (found by walking the real
Typer app, so a new command is covered without an edit here), and every flag the README's
"Command line" block documents is accepted by the command it is written under. A bad input is one
line, exit code 2, and found before any work starts."""

from __future__ import annotations

import json
import os
import re

import pytest

from conftest import REPO, run_cli


def command_tree():
    import typer

    from services.cli import app

    return typer.main.get_command(app)


def command_paths(command=None, path=()) -> list[tuple[str, ...]]:
    """Every command and group below the root, as the words a user types."""
    command = command_tree() if command is None else command
    paths = [path]
    for name, sub in sorted((getattr(command, "commands", None) or {}).items()):  # a group (typer vendors click)
        paths += command_paths(sub, path + (name,))
    return paths


def flags(command) -> set[str]:
    return {opt for p in command.params for opt in (*p.opts, *p.secondary_opts) if opt.startswith("--")} | {"--help"}


def documented_commands() -> list[tuple[str, list[str]]]:
    """(line, its words) for each `corridor ...` of the README's "Command line" block, continuation
    lines joined and `# comments` dropped."""
    text = (REPO / "README.md").read_text()
    section = text.split("\n## Command line\n", 1)[1]
    block = re.search(r"```\n(.*?)```", section, flags=re.S).group(1)
    commands: list[str] = []
    for line in block.splitlines():
        line = line.split(" #", 1)[0].rstrip()
        if line.startswith("corridor "):
            commands.append(line)
        elif line.strip() and not line.lstrip().startswith("#"):
            assert commands, f"README Command line block: {line!r} continues no command"
            commands[-1] += " " + line.strip()
    return [(line, line.split()) for line in commands]


def resolve(words: list[str]):
    """The command a documented line runs: subcommand words are followed as far as they go."""
    command, path = command_tree(), []
    for word in words[1:]:
        sub = (getattr(command, "commands", None) or {}).get(word)
        if sub is None:
            break
        command, path = sub, path + [word]
    return command, path


@pytest.mark.parametrize("path", command_paths(), ids=lambda p: " ".join(p) or "corridor")
def test_every_command_answers_help_with_each_of_its_flags(path):
    command = command_tree()
    for word in path:
        command = command.commands[word]
    proc = run_cli(*path, "--help", env={**os.environ, "COLUMNS": "200"})
    assert " ".join(("Usage: corridor", *path)) in proc.stdout, proc.stdout
    missing = sorted(flag for flag in flags(command) if flag not in proc.stdout)
    assert not missing, f"`corridor {' '.join(path)} --help` does not show {missing}"
    # every bool of the CLI is a flag: none is shown as taking a value (Typer 0.29 writes "--help <bool>")
    assert "<bool>" not in proc.stdout, proc.stdout


def test_the_walk_finds_every_command_group_and_leaf():
    paths = {" ".join(p) for p in command_paths()}
    # a few the README promises, so an empty walk cannot pass the test above
    assert {"rollout", "train", "eval", "dataset verify", "appo export", "attention compare", "experiment run",
            "serve", "models import", "play", "policies"} <= paths, sorted(paths)


def test_every_flag_the_readme_documents_is_accepted_by_its_command():
    documented = documented_commands()
    assert len(documented) >= 15, [line for line, _ in documented]
    for line, words in documented:
        command, path = resolve(words)
        assert path, f"README: {line!r} names no corridor command"
        written = set(re.findall(r"--[a-z0-9][a-z0-9-]*", line))
        unknown = sorted(written - flags(command))
        assert not unknown, f"README documents {unknown} for `corridor {' '.join(path)}`, which has no such flag ({line!r})"


def test_policies_names_a_registry_that_is_not_there(tmp_path):
    proc = run_cli("policies", "--registry", tmp_path / "nope", check=False)
    assert proc.returncode == 2 and f"{tmp_path / 'nope'}: no such policy registry" in proc.stderr, proc.stderr



def one_line_refusal(proc, *expected: str) -> None:
    """Exit code 2, no traceback, and each expected phrase in what it printed."""
    text = " ".join(proc.stderr.replace("│", " ").split())
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, (proc.returncode, proc.stderr[-3000:])
    for phrase in expected:
        assert phrase in text, (phrase, text)


def test_a_rollout_to_no_cluster_or_onto_a_dataset_is_refused_at_once_and_writes_nothing(tmp_path, random_dataset):
    from harness import free_port

    out = tmp_path / "d"
    address = f"127.0.0.1:{free_port()}"  # nothing listens there: Ray alone would retry for minutes
    proc = run_cli("rollout", "--steps", 50, "--workers", 1, "--address", address, "--out", out, check=False, timeout=60)
    one_line_refusal(proc, f"Ray address '{address}': nothing answers")
    assert not out.exists()  # no empty dataset left to refuse the next try
    one_line_refusal(run_cli("rollout", "--steps", 50, "--workers", 1, "--out", random_dataset, check=False, timeout=60),
                     "a dataset already exists here")  # before Ray is started for it


def test_a_training_into_a_finished_run_is_refused_before_its_data_is_read(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "model.pt").write_bytes(b"a run's checkpoint")
    # the data does not exist: the refusal names the run, so it came before the data was opened
    one_line_refusal(run_cli("train", "--data", tmp_path / "nowhere", "--out", run, "--preset", "tiny", check=False),
                     f"{run / 'model.pt'} already exists; pass --resume")
    one_line_refusal(run_cli("train", "--data", tmp_path / "nowhere", "--out", tmp_path / "new", "--preset", "tiny", "--resume",
                             check=False), "--resume given but")
    one_line_refusal(run_cli("train", "--data", tmp_path / "nowhere", "--out", tmp_path / "new", "--checkpoint-every", "-1",
                             check=False), "--checkpoint-every")


BAD_OUTPUTS_AND_COUNTS = {  # {file}: a file; {run}: a training run's directory; each refused before any work
    "eval --workers 0": (("eval", "--model", "random", "--episodes", "1", "--workers", "0"), "'--workers': 0 is not in the range x>=1"),
    "train --checkpoint-every nan": (("train", "--data", "{tmp}/nowhere", "--out", "{tmp}/x", "--preset", "tiny", "--checkpoint-every",
                                      "nan"), "'--checkpoint-every': must be a finite number, got nan"),
    "eval --record-to FILE": (("eval", "--model", "random", "--episodes", "1", "--record", "1", "--record-to", "{file}"),
                              "--record-to {file}: a file, not a directory"),
    "attention --out FILE": (("attention", "--model", "{run}", "--out", "{file}"), "--out {file}: a file, not a directory"),
    "attention compare --out FILE": (("attention", "compare", "{run}", "--out", "{file}"), "--out {file}: a file, not a directory"),
    "models import --home FILE": (("models", "import", "{run}", "--name", "m", "--home", "{file}"),
                                  "--home {file}: cannot hold models, {file} is a file"),
    "rollout --out RUN": (("rollout", "--steps", "10", "--workers", "0", "--out", "{run}"),
                          "--out {run}: a training run (it holds model.pt), not a dataset"),
}


@pytest.mark.parametrize("case", sorted(BAD_OUTPUTS_AND_COUNTS))
def test_a_bad_output_or_count_is_one_line_before_any_work_and_writes_nothing(tmp_path, case):
    """They were tracebacks after the work (--record-to, attention --out, --home), a run's directory
    taken for a new dataset, or a NaN or a count below 1 taken as given."""
    (tmp_path / "a-file").write_text("kept")
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "model.pt").write_bytes(b"a run's checkpoint")
    places = {"tmp": tmp_path, "file": tmp_path / "a-file", "run": tmp_path / "run"}
    args, expected = BAD_OUTPUTS_AND_COUNTS[case]
    proc = run_cli(*(a.format(**places) for a in args), check=False)
    one_line_refusal(proc, expected.format(**places))
    assert proc.stdout == "" and (tmp_path / "a-file").read_text() == "kept"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file", "run"] and [p.name for p in (tmp_path / "run").iterdir()] == ["model.pt"]


def test_eval_refuses_a_target_for_an_unconditioned_model_and_an_output_it_cannot_write(tmp_path, policy_registry):
    one_line_refusal(run_cli("eval", "--model", "random", "--episodes", 1, "--target-rtg", "5", check=False),
                     "target_rtg applies to Decision Transformers only", "'random' is the uniform-random policy")
    one_line_refusal(run_cli("eval", "--model", "tiny-expert", "--registry", policy_registry, "--episodes", 1, "--target-rtg", "5",
                             check=False), "'tiny-expert' is an exported APPO policy")
    proc = run_cli("eval", "--model", "random", "--episodes", 1, "--out", tmp_path / "no" / "r.json", check=False)
    one_line_refusal(proc, f"--out {tmp_path / 'no' / 'r.json'}: its directory does not exist")
    assert proc.stdout == ""  # refused before any episode was played


def test_bad_server_settings_are_one_line_naming_the_variable_and_never_the_tokens(tmp_path):
    env = {**os.environ, "CORRIDOR_HOME": str(tmp_path)}
    one_line_refusal(run_cli("serve", check=False, env={**env, "CORRIDOR_PORT": "70000"}),
                     "bad settings: CORRIDOR_PORT: Input should be less than or equal to 65535 (got '70000')")
    one_line_refusal(run_cli("serve", "--port", 70000, check=False, env=env), "bad settings: --port:")
    from harness import free_port

    address = f"127.0.0.1:{free_port()}"
    one_line_refusal(run_cli("serve", check=False, env={**env, "CORRIDOR_RAY_ADDRESS": address}, timeout=60),
                     f"Ray address '{address}': nothing answers")
    secret = "a-secret-token-of-30-characters"
    for tokens, expected in ((secret, "CORRIDOR_TOKENS is not valid JSON"),
                             (json.dumps({secret: "admin"}), "CORRIDOR_TOKENS: Input should be 'read' or 'write'")):
        for args in (("serve",), ("models", "import", tmp_path, "--name", "x")):
            proc = run_cli(*args, check=False, env={**env, "CORRIDOR_TOKENS": tokens})
            one_line_refusal(proc, expected)
            assert secret not in proc.stderr + proc.stdout
    placeholder = "replace-me-with-a-random-ray-cluster-token"  # deploy/k8s/examples/secret-ray-auth-token.yaml's
    proc = run_cli("serve", check=False, env={**env, "RAY_AUTH_TOKEN": placeholder})
    one_line_refusal(proc, "bad settings: RAY_AUTH_TOKEN starts with 'replace-me', an example's placeholder")
    assert placeholder not in proc.stderr + proc.stdout


def test_policies_names_a_malformed_card(tmp_path):
    (tmp_path / "reg" / "broken").mkdir(parents=True)
    (tmp_path / "reg" / "broken" / "card.json").write_text("{not json")
    one_line_refusal(run_cli("policies", "--registry", tmp_path / "reg", check=False),
                     f"{tmp_path / 'reg' / 'broken' / 'card.json'}: unreadable policy card")
