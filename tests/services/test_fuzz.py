"""Schemathesis against the live OpenAPI spec with every check it has, bounded in examples and time:
no 5xx and no traceback, every status, content type, header and body as documented, schema-invalid
requests refused, schema-valid ones accepted, deleted schedules gone, declared auth enforced, 405s
with a true Allow."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from conftest import run_cli
from harness import WRITE, Server

ST = str(Path(sys.executable).with_name("st"))

# The run's configuration (schemathesis.toml): what is excluded, exactly, and why.
CONFIG = """\
hooks = "{hooks}"

# Every check Schemathesis has (the default, named so that it stays so). Not `--checks all` on the
# command line: that would override the per-operation exclusions below. object_level_authorization
# needs two users who own resources (`[auth.wfc]` peers): that sessions, jobs and schedules are their
# token's is tested with two tokens in test_limits.py and test_server.py.
[checks]
enabled = true

# The routes that start real jobs (a rollout, a training, an evaluation, an analysis: a Ray actor
# that plays or trains for seconds to minutes) get schema-invalid requests only: a valid request
# there runs a job, so positive data would fill the 2 cores with jobs (a training override set to
# its bounds needs many GB). Their valid requests and their bounds are tested in test_validation.py
# and test_server.py. POST /v1/analyses, if this tree has it, is such a route too.
[[operations]]
include-name = ["POST /v1/rollouts", "POST /v1/trainings", "POST /v1/evaluations", "POST /v1/analyses"]
generation.mode = "negative"

# Names that exist, so valid session and /v1/act requests reach past the catalog (a drawn name
# rarely exists: those 422s are dropped by the hook below).
[dictionaries.models]
values = ["fz-msat", "tiny-expert", "random"]

[[operations]]
include-name = ["POST /v1/sessions", "POST /v1/act"]
parameters = {{ "body.model" = {{ dictionary = "models", probability = 0.9 }} }}

# DELETE /v1/sessions/{{id}} closes a session: its record (state "closed", steps, ended) stays
# readable by design, so use_after_free's premise (a DELETE removes, a GET then gets 404) does not
# hold there; a step on or a second close of a closed session is 410 Gone (documented), which the
# positive check does not expect by default.
[[operations]]
include-name = ["GET /v1/sessions/{{session_id}}"]
checks.use_after_free.enabled = false

[[operations]]
include-name = ["DELETE /v1/sessions/{{session_id}}", "POST /v1/sessions/{{session_id}}/step"]
checks.positive_data_acceptance.expected-statuses = ["2xx", "401", "403", "404", "409", "410", "429"]
"""

# positive_data_acceptance: a schema-valid request refused with 422 for what no JSON Schema can say
# (the server's state, a cron's grammar, a frame's exact size, lengths relative to each other or to
# the model) is not a defect; this hook drops exactly those failures, when every item of the 422
# detail is one of these (field, message) pairs. Any other refusal of valid data stays a failure.
HOOKS = r'''
import json
import re

import schemathesis
from schemathesis.openapi.checks import RejectedPositiveData

NOT_IN_A_SCHEMA = [
    (("body", "model"), r"unknown model |/v1/act takes a Decision Transformer"),  # the catalog's names and kinds
    (("body", "cron"), r"cron .* (does not parse|never fires)"),  # crontab grammar, Feb 31
    (("body",), r"frame: expected 27648 bytes"),  # a raw or base64 frame of another size
    (("body", "frame"), r"frame: not valid base64"),
    (("body", r"frames\[\d+\]"), r"frames\[\d+\]: not valid base64"),
    (("body", r"frames\[\d+\]"), r"frames\[\d+\]: expected 27648 bytes"),  # one of a context's frames, of another size
    (("body", "frames"), r"at most \d+ frames \(the model's context\)"),
    (("body", "actions"), r"give \d+ actions and \d+ rewards for \d+ frames"),
    (("body", "target_rtg"), r"target_rtg applies to Decision Transformers only"),  # the model's kind, again the catalog's
    (("query", "reward"), r"a base64 JSON step gives its reward in the body"),  # a query parameter for one content type
]


def _not_in_a_schema(item):
    loc = tuple(str(part) for part in item.get("loc", ()))
    return any(len(loc) == len(where) and all(re.fullmatch(w, part) for w, part in zip(where, loc))
               and re.match(msg, item.get("msg", "")) for where, msg in NOT_IN_A_SCHEMA)


@schemathesis.hook
def filter_failure(context, failure, case, response):
    if not isinstance(failure, RejectedPositiveData) or response.status_code != 422:
        return True
    try:
        detail = json.loads(response.content)["detail"]
    except (ValueError, KeyError, TypeError):
        return True
    return not (isinstance(detail, list) and detail and all(_not_in_a_schema(item) for item in detail))
'''


# the checks CONFIG names for some operations: they must be checks Schemathesis has
NAMED_IN_CONFIG = {"use_after_free", "positive_data_acceptance"}


def every_check(config: Path) -> list[str]:
    """The checks the run's configuration enables (by default, not per operation): every one that
    Schemathesis registers, however many that is in the installed version."""
    import schemathesis.specs.openapi.checks  # noqa: F401 - registers the OpenAPI checks
    from schemathesis.checks import CHECKS
    from schemathesis.config import SchemathesisConfig

    enabled = SchemathesisConfig.from_path(str(config)).projects.default.checks_config_for()
    names = CHECKS.get_all_names()
    disabled = [name for name in names if not enabled.get_by_name(name=name).enabled]
    assert names and not disabled, f"checks the configuration leaves off: {disabled}"
    return names


@pytest.mark.timeout(600)
def test_every_check_passes_on_generated_requests(tmp_path, policy_registry, random_dataset):
    """With a dataset and a Decision Transformer in the home, so sessions and /v1/act are reached too."""
    from datasets import TrajectoryDataset
    from training.config import preset_config
    from training.train import train

    home = tmp_path / "home"
    shutil.copytree(random_dataset, home / "datasets" / "fz")
    with TrajectoryDataset.open(random_dataset) as ds:
        train(preset_config("tiny", variant="msat", epochs=1), ds, tmp_path / "run", progress=False)
    run_cli("models", "import", tmp_path / "run", "--name", "fz-msat", "--home", home)
    # small limits, so a job that does start stays tiny; the defaults of the requests (workers 2,
    # episodes 10) within them; interval schedules never fire during the run
    srv = Server(home, policy_registry, max_rollout_steps=50, max_rollout_workers=2, max_eval_episodes=10, max_queued_jobs=2,
                 max_sessions=64, session_ttl_s=60, min_schedule_interval_s=3600).start()
    (tmp_path / "hooks.py").write_text(textwrap.dedent(HOOKS))
    (tmp_path / "schemathesis.toml").write_text(CONFIG.format(hooks=tmp_path / "hooks.py"))
    checks = every_check(tmp_path / "schemathesis.toml")
    assert NAMED_IN_CONFIG <= set(checks), (NAMED_IN_CONFIG, checks)  # the per-operation exclusions name real checks
    try:  # 20 examples per operation and phase: about 1,400 requests, 15-20 s on 2 cores
        proc = subprocess.run([ST, "run", f"{srv.url}/openapi.json", "-n", "20",
                               "-H", f"Authorization: Bearer {WRITE}", "--phases", "examples,coverage,fuzzing,stateful",
                               "--generation-database", "none", "--seed", "1", "--request-timeout", "30", "--continue-on-failure"],
                              capture_output=True, text=True, timeout=240, cwd=tmp_path)
    finally:
        srv.kill()
    out = proc.stdout + proc.stderr
    assert "Configuration:    " + str(tmp_path / "schemathesis.toml") in out, out[:3000]  # the exclusions above applied
    assert proc.returncode == 0, out[-6000:]
    counts = re.search(r"(\d+) generated, (\d+) passed", out)
    assert counts and int(counts[1]) == int(counts[2]) > 1000, out[-3000:]
    assert re.search(r"Scenarios:\s+[1-9]", out), out[:3000]  # the stateful phase ran (use_after_free, ensure_resource_availability)
    assert "failure" not in out.split("SUMMARY")[-1].lower().replace("filter_failure", ""), out[-3000:]
    log = srv.log.read_text()
    assert "Traceback" not in log, log[-4000:]
