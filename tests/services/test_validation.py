"""What the API refuses, and that the document says so: the bounded training overrides, strict JSON
types, crons that never fire, the error responses of every route with their one schema, and error
bodies that conform to it. Against the real server (`corridor serve` on loopback); no job is started."""

from __future__ import annotations

import base64

import jsonschema
import pytest

from harness import READ, module_client, module_server

pytestmark = pytest.mark.timeout(300)

MAX_ROLLOUT_STEPS = 5000

server = module_server(datasets=("walk",), max_rollout_steps=MAX_ROLLOUT_STEPS)  # 'walk': a training request gets past its dataset
api = module_client()


@pytest.fixture(scope="module")
def openapi(api):
    return api.get("/openapi.json").raise_for_status().json()


def refused(r, *loc: str | int) -> list[str]:
    """A 422 whose detail names ``loc`` (after "body"); the messages of those items."""
    assert r.status_code == 422, (r.status_code, r.text)
    detail = r.json()["detail"]
    assert isinstance(detail, list), detail
    msgs = [item["msg"] for item in detail if item["loc"][1:1 + len(loc)] == list(loc)]
    assert msgs, (loc, detail)
    return msgs


def training(api, overrides: dict, **request):
    return api.post("/v1/trainings", json={"dataset": "walk", "preset": "tiny", **request, "overrides": overrides})


# --- 1. bounded training overrides --------------------------------------------------------------
OUT_OF_BOUNDS = [  # (field, value, what the message says)
    ("n_layer", 0, "greater than or equal to 1"), ("n_layer", 25, "less than or equal to 24"),
    ("n_layer", 10_000, "less than or equal to 24"),
    ("n_head", 0, "greater than or equal to 1"), ("n_head", 33, "less than or equal to 32"),
    ("d_model", 7, "greater than or equal to 8"), ("d_model", 1025, "less than or equal to 1024"),
    ("d_model", 65_536, "less than or equal to 1024"),
    ("context_len", 0, "greater than or equal to 1"), ("context_len", 201, "less than or equal to 200"),
    ("max_timestep", 0, "greater than or equal to 1"), ("max_timestep", 100_001, "less than or equal to 100000"),
    ("embd_pdrop", -0.1, "greater than or equal to 0"), ("embd_pdrop", 1.0, "less than 1"),
    ("resid_pdrop", -0.1, "greater than or equal to 0"), ("resid_pdrop", 1, "less than 1"),
    ("attn_pdrop", -0.1, "greater than or equal to 0"), ("attn_pdrop", 1.5, "less than 1"),
    ("batch_size", 0, "greater than or equal to 1"), ("batch_size", 4097, "less than or equal to 4096"),
    ("batch_size", 1e9, "less than or equal to 4096"),
    ("learning_rate", 0, "greater than 0"), ("learning_rate", -1e-3, "greater than 0"),
    ("learning_rate", 1.5, "less than or equal to 1"),
    ("weight_decay", -0.01, "greater than or equal to 0"), ("weight_decay", 1.01, "less than or equal to 1"),
    ("grad_clip", 0, "greater than 0"), ("grad_clip", 1001, "less than or equal to 1000"),
    ("warmup", -1, "greater than or equal to 0"), ("warmup", 10_000_001, "less than or equal to 10000000"),
    ("epochs", 0, "greater than or equal to 1"), ("epochs", 1001, "less than or equal to 1000"),
    ("max_timesteps", 0, "greater than or equal to 1"), ("max_timesteps", 100_000_001, "less than or equal to 100000000"),
    ("max_timesteps", 1e15, "less than or equal to 100000000"),
    ("warmup_unit", "hours", "'steps' or 'tokens'"), ("sampler_mode", "uniform", "'dt-atari' or 'episode'"),
    ("bf16", "yes", "'auto', 'on' or 'off'"),
]


@pytest.mark.parametrize("field,value,bound", OUT_OF_BOUNDS, ids=[f"{f}={v}" for f, v, _ in OUT_OF_BOUNDS])
def test_each_override_bound_is_refused_naming_the_field_and_the_bound(api, field, value, bound):
    msgs = refused(training(api, {field: value}), "overrides", field)
    assert any(bound in m for m in msgs), msgs


@pytest.mark.parametrize("field", ["learning_rate", "weight_decay", "grad_clip", "embd_pdrop", "batch_size", "n_layer"])
@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity"])
def test_nan_and_infinities_are_refused(api, field, token):
    r = api.post("/v1/trainings", content=f'{{"dataset": "walk", "overrides": {{"{field}": {token}}}}}',
                 headers={"content-type": "application/json"})
    assert any("finite" in m for m in refused(r, "overrides", field))


def test_overrides_at_their_bounds_pass_validation(api):
    """At a bound, validation passes: the request stops at its taken name (409, 'random' is a model), so no job starts."""
    upper = {"n_layer": 24, "n_head": 32, "d_model": 1024, "context_len": 16, "max_timestep": 100_000, "embd_pdrop": 0.0,
             "resid_pdrop": 0.999, "attn_pdrop": 0, "batch_size": 4096, "learning_rate": 1, "weight_decay": 1, "grad_clip": 1000,
             "warmup": 10_000_000, "warmup_unit": "tokens", "epochs": 1000, "max_timesteps": 100_000_000, "sampler_mode": "episode",
             "in_memory": False, "bf16": "off"}
    lower = {"n_layer": 1, "n_head": 1, "d_model": 8, "context_len": 1, "max_timestep": 1, "batch_size": 1, "learning_rate": 1e-9,
             "weight_decay": 0, "grad_clip": 1e-6, "warmup": 0, "epochs": 1, "max_timesteps": 1}
    for overrides in (upper, lower, {"context_len": 200, "batch_size": 327}, {"n_layer": None, "bf16": None}):
        r = training(api, overrides, name="random")
        assert r.status_code == 409 and "already exists" in r.text, (overrides, r.text)


def test_overrides_are_checked_against_each_other_and_the_preset(api):
    assert any("not divisible by n_head 3" in m for m in refused(training(api, {"n_head": 3}), "overrides"))  # tiny: d_model 32
    msgs = refused(training(api, {"batch_size": 4096, "context_len": 200}), "overrides")
    assert any("4096 x 200" in m and "at most 65536" in m for m in msgs), msgs


def test_unknown_and_server_only_settings_are_refused_by_name(api):
    msg = " ".join(refused(training(api, {"nope": 1}), "overrides"))
    assert "unknown setting 'nope'" in msg and "n_layer" in msg and "learning_rate" in msg  # names the valid keys
    assert any("'device'" in m and "training_gpus" in m for m in refused(training(api, {"device": "cuda"}), "overrides"))
    for key in ("seed", "variant", "pe"):
        assert any("request field" in m for m in refused(training(api, {key: 1}), "overrides"))
    assert refused(training(api, {"betas": [0.9, 0.99]}), "overrides")
    assert refused(training(api, ["n_layer", 2]), "overrides")  # not an object


@pytest.mark.parametrize("field,value", [("n_layer", "4"), ("n_layer", True), ("n_layer", 2.5), ("batch_size", "64"),
                                         ("learning_rate", "0.1"), ("learning_rate", True), ("in_memory", 1),
                                         ("in_memory", "false"), ("warmup_unit", 1)])
def test_an_override_of_the_wrong_type_is_refused(api, field, value):
    assert refused(training(api, {field: value}), "overrides", field)


# --- 2. strict types everywhere --------------------------------------------------------------------
STRICT = [  # (route, body, the field the 422 names)
    ("/v1/rollouts", {"dataset": "x1", "policy": "random", "steps": "10"}, "steps"),
    ("/v1/rollouts", {"dataset": "x1", "policy": "random", "steps": 10, "greedy": "true"}, "greedy"),
    ("/v1/rollouts", {"dataset": "x1", "policy": "random", "steps": 10, "epsilon": False}, "epsilon"),
    ("/v1/rollouts", {"dataset": "x1", "policy": "random", "steps": 10, "workers": 1.5}, "workers"),
    ("/v1/rollouts", {"dataset": "x1", "policy": "random", "steps": 10, "episode_epsilons": [True]}, "episode_epsilons"),
    ("/v1/evaluations", {"model": "random", "target_rtg": True}, "target_rtg"),
    ("/v1/evaluations", {"model": "random", "seed": False}, "seed"),
    ("/v1/evaluations", {"model": "random", "episodes": "2"}, "episodes"),
    ("/v1/evaluations", {"model": "random", "greedy": 1}, "greedy"),
    ("/v1/trainings", {"dataset": "walk", "seed": "1"}, "seed"),
    ("/v1/schedules", {"model": "random", "interval_s": "60"}, "interval_s"),
    ("/v1/schedules", {"model": "random", "interval_s": True}, "interval_s"),
    ("/v1/sessions", {"model": "random", "target_rtg": "4"}, "target_rtg"),
    ("/v1/sessions", {"model": "random", "greedy": 0}, "greedy"),
    ("/v1/act", {"model": "random", "frames": ["AAAA"], "timestep": "0"}, "timestep"),
    ("/v1/act", {"model": "random", "frames": ["AAAA", "AAAA"], "actions": [[0, 0, 0, True]], "rewards": [0]}, "actions"),
]


@pytest.mark.parametrize("route,body,field", STRICT, ids=[f"{r}:{f}" for r, _, f in STRICT])
def test_no_coercion_between_json_types(api, route, body, field):
    assert refused(api.post(route, json=body), field)


def test_an_integer_stands_for_a_number_and_an_integral_number_for_an_integer(server):
    with server.client(READ) as c:
        r = c.post("/v1/sessions", json={"model": "random", "seed": 3.0})
        assert r.status_code == 201, r.text
        assert c.delete(f"/v1/sessions/{r.json()['id']}").status_code == 200
        assert refused(c.post("/v1/sessions", json={"model": "random", "seed": 3.5}), "seed")
    with server.client() as c:
        r = c.post("/v1/schedules", json={"model": "random", "interval_s": 3600, "episodes": 2.0})
        assert r.status_code == 201, r.text
        body = r.json()
        assert (body["interval_s"], body["episodes"]) == (3600.0, 2) and isinstance(body["episodes"], int)
        assert c.delete(f"/v1/schedules/{body['id']}").status_code == 204

    with server.client() as c:  # 1e9 is the integer 10**9: past max_rollout_steps, refused by the route, not as a type
        assert any("max_rollout_steps" in m for m in refused(c.post("/v1/rollouts", json={"dataset": "x2", "policy": "random",
                                                                                         "steps": 1e9}), "steps"))


def test_a_json_body_sent_as_another_content_type_is_a_415_naming_json(api):
    """FastAPI leaves a body of another content type unparsed (``curl -d`` sends form data); the request is
    not "not an object" (the 422 it would get) but of the wrong type."""
    body = '{"dataset": "x4", "policy": "random", "steps": 40}'
    for ctype in ("application/x-www-form-urlencoded", "text/plain"):
        r = api.post("/v1/rollouts", content=body, headers={"content-type": ctype})
        assert (r.status_code, r.json()) == (415, {"detail": f"content-type must be application/json (got '{ctype}')"})
    r = api.post("/v1/sessions", content='{"model": "random"}')
    assert (r.status_code, r.json()) == (415, {"detail": "content-type must be application/json (got none)"})
    assert refused(api.post("/v1/rollouts", content="", headers={"content-type": "text/plain"}))  # no body at all: missing


def test_a_request_without_a_valid_token_is_refused_before_its_body_is_read(server):
    with server.client(None) as anon, server.client("not-a-token-at-all") as bad:
        r = anon.post("/v1/rollouts", content="{", headers={"content-type": "application/json"})  # not JSON: no 422 for it
        assert r.status_code == 401 and "bearer token" in r.json()["detail"] and r.headers["www-authenticate"] == "Bearer"
        r = bad.post("/v1/trainings", content=b"0" * (4 * 2**20 + 1), headers={"content-type": "application/json"})
        assert (r.status_code, r.json()) == (401, {"detail": "unknown bearer token"})  # before the body's size, too


@pytest.mark.parametrize("model, what", [("random", "the uniform-random policy"), ("tiny-expert", "an exported APPO policy")])
def test_target_rtg_is_refused_for_a_model_that_takes_none(api, model, what):
    expected = [f"target_rtg applies to Decision Transformers only, and {model!r} is {what} (leave target_rtg out, or 'auto')"]
    for route, body in (("/v1/sessions", {}), ("/v1/evaluations", {"episodes": 1}), ("/v1/schedules", {"episodes": 1, "cron": "0 3 * * *"})):
        assert refused(api.post(route, json={"model": model, "target_rtg": 5, **body}), "target_rtg") == expected, route
    assert api.get("/v1/evaluations").json() == [] and api.get("/v1/schedules").json() == []


def test_an_unknown_models_evaluations_are_a_404_naming_the_models(api):
    r = api.get("/v1/models/nosuch/evaluations")
    assert r.status_code == 404 and r.json()["detail"].startswith("unknown model 'nosuch'; models: ")
    assert api.get("/v1/models/random/evaluations").json() == []


def test_a_json_step_takes_its_reward_in_the_body_not_the_query(api):
    sid = api.post("/v1/sessions", json={"model": "random"}).json()["id"]
    try:
        step = {"frame": base64.b64encode(bytes(27648)).decode(), "reward": 0.5}
        msgs = refused(api.post(f"/v1/sessions/{sid}/step", params={"reward": 1.0}, json=step), "reward")
        assert msgs == ["a base64 JSON step gives its reward in the body ({'frame': ..., 'reward': ...}); the query's reward is for raw frames"]
        assert api.post(f"/v1/sessions/{sid}/step", json=step).json()["step"] == 0
    finally:
        api.delete(f"/v1/sessions/{sid}")


def test_a_model_validators_message_reads_as_every_other(api):
    assert refused(api.post("/v1/schedules", json={"cron": "0 3 * * *"})) == ["give exactly one of model and latest_variant"]
    for bad in ("AUTO", "5", None, 1e9):  # one error at the field, not one per member of the union at pydantic's tags
        r = api.post("/v1/sessions", json={"model": "random", "target_rtg": bad})
        assert r.status_code == 422 and r.json()["detail"] == [{"loc": ["body", "target_rtg"], "msg": "a number in [-10000, 10000], "
                                                                "or 'auto'", "type": "value_error"}], (bad, r.text)


def test_a_rollout_beyond_the_settings_is_refused_and_documented(api, openapi):
    msgs = refused(api.post("/v1/rollouts", json={"dataset": "x3", "policy": "random", "steps": MAX_ROLLOUT_STEPS + 1}), "steps")
    assert any("max_rollout_steps" in m for m in msgs)
    assert openapi["components"]["schemas"]["RolloutRequest"]["properties"]["steps"]["maximum"] == MAX_ROLLOUT_STEPS


def test_a_cron_that_never_fires_is_refused_on_cron(api):
    for never in ("0 0 31 2 *", "0 0 30 2 *", "0 0 31 4,6,9,11 *", "0 12 29 2 mon"):  # Feb 29 on a Monday: 2044
        msgs = refused(api.post("/v1/schedules", json={"model": "random", "cron": never}), "cron")
        assert any("never fires" in m for m in msgs), (never, msgs)
    for fires in ("0 0 28 2 *", "0 0 29 2 *", "0 0 31 1,2 *"):
        r = api.post("/v1/schedules", json={"model": "random", "cron": fires, "episodes": 1})
        assert r.status_code == 201, (fires, r.text)
        assert r.json()["next_run"] is not None
        assert api.delete(f"/v1/schedules/{r.json()['id']}").status_code == 204


# --- 3. the documented error responses, one schema ---------------------------------------------
ERRORS = {  # representative routes: what each can answer besides its success
    ("post", "/v1/trainings"): {"401", "403", "409", "413", "415", "422", "429"},
    ("post", "/v1/rollouts"): {"401", "403", "409", "413", "415", "422", "429"},
    ("post", "/v1/sessions"): {"401", "409", "413", "415", "422", "429"},
    ("delete", "/v1/rollouts/{job_id}"): {"401", "403", "404", "409", "422"},
    ("get", "/v1/models/{name}/evaluations"): {"401", "404", "409", "422"},
    ("post", "/v1/sessions/{session_id}/step"): {"401", "404", "410", "413", "415", "422"},
    ("delete", "/v1/schedules/{schedule_id}"): {"401", "403", "404", "422"},
    ("get", "/v1/models/{name}"): {"401", "404", "409", "422"},
    ("get", "/v1/datasets"): {"401"},
    ("get", "/v1/rollouts/{job_id}"): {"401", "404", "422"},
}


def test_the_document_lists_each_routes_errors_with_the_one_error_schema(openapi):
    ref = {"$ref": "#/components/schemas/ErrorResponse"}
    for (method, path), statuses in ERRORS.items():
        responses = openapi["paths"][path][method]["responses"]
        errors = {s for s in responses if s[0] in "45"}
        assert errors == statuses, (method, path, errors)
        for status in errors:
            assert responses[status]["content"]["application/json"]["schema"] == ref, (method, path, status)
    every = [r for ops in openapi["paths"].values() for op in ops.values() for s, r in op["responses"].items() if s[0] == "4"]
    assert every and all(r["content"]["application/json"]["schema"] == ref for r in every)
    schemas = openapi["components"]["schemas"]
    assert "HTTPValidationError" not in schemas  # FastAPI's own 422 body is not documented anywhere
    detail = schemas["ErrorResponse"]["properties"]["detail"]["anyOf"]
    assert {"type": "string"} in detail and {"type": "array", "items": {"$ref": "#/components/schemas/ValidationItem"}} in detail
    overrides = schemas["TrainingOverrides"]
    assert overrides["additionalProperties"] is False
    n_layer = next(s for s in overrides["properties"]["n_layer"]["anyOf"] if s.get("type") == "integer")
    assert (n_layer["minimum"], n_layer["maximum"]) == (1, 24)
    dropout = next(s for s in overrides["properties"]["attn_pdrop"]["anyOf"] if s.get("type") == "number")
    assert (dropout["minimum"], dropout["exclusiveMaximum"]) == (0, 1)
    assert "device" not in overrides["properties"]
    assert schemas["TrainingRequest"]["properties"]["overrides"]["$ref"] == "#/components/schemas/TrainingOverrides"


def _conforms(openapi, body) -> None:
    jsonschema.validate(body, {"$ref": "#/components/schemas/ErrorResponse", "components": openapi["components"]})


def test_the_session_steps_422_bodies_conform_to_the_documented_schema(server, openapi):
    with server.client(READ) as c:
        sid = c.post("/v1/sessions", json={"model": "random"}).raise_for_status().json()["id"]
        cases = [dict(content=b"\0" * 100, headers={"content-type": "application/octet-stream"}),
                 dict(json={"frame": "###"}), dict(json={"frame": base64.b64encode(b"12").decode()}), dict(json={"reward": 0}),
                 dict(json={"frame": "AAAA", "reward": "x"}), dict(content=b"{not json", headers={"content-type": "application/json"})]
        for kw in cases:
            r = c.post(f"/v1/sessions/{sid}/step", **kw)
            assert r.status_code == 422, (kw, r.text)
            _conforms(openapi, r.json())
            assert isinstance(r.json()["detail"], list) and r.json()["detail"][0]["loc"][0] == "body", r.text
        for r, status in [(c.post(f"/v1/sessions/{sid}/step", content=b"x", headers={"content-type": "text/plain"}), 415),
                          (c.post("/v1/sessions/0123456789abcdef/step", content=b"\0" * 27648,
                                  headers={"content-type": "application/octet-stream"}), 404)]:
            assert r.status_code == status, r.text
            _conforms(openapi, r.json())
        assert c.delete(f"/v1/sessions/{sid}").status_code == 200
        r = c.post(f"/v1/sessions/{sid}/step", content=b"\0" * 27648, headers={"content-type": "application/octet-stream"})
        assert r.status_code == 410 and "410" in openapi["paths"]["/v1/sessions/{session_id}/step"]["post"]["responses"]
        _conforms(openapi, r.json())


def test_other_error_bodies_conform_and_405_lists_every_method(server, api, openapi):
    with server.client(None) as anon, server.client(READ) as reader:
        for r in (anon.get("/v1/models"), reader.delete("/v1/rollouts/0123456789abcdef"), api.get("/v1/datasets/nothere"),
                  api.post("/v1/evaluations", content=b"{" + b" " * (5 * 1024 * 1024) + b"}", headers={"content-type": "application/json"}),
                  api.post("/v1/trainings", json={"dataset": "walk", "overrides": {"n_layer": 0}})):
            assert r.status_code in (401, 403, 404, 413, 422), r.text
            _conforms(openapi, r.json())
    r = api.post("/v1/sessions", content=b'{"model": "\xff"}', headers={"content-type": "application/json"})  # not UTF-8
    assert r.status_code == 422 and r.json()["detail"][0]["type"] == "json_invalid", r.text
    not_utf8 = r.json()["detail"][0]["msg"]
    sid = api.post("/v1/sessions", json={"model": "random"}).json()["id"]  # a step's JSON body is read by its route: the same words
    r = api.post(f"/v1/sessions/{sid}/step", content=b'{"frame": "\xff"}', headers={"content-type": "application/json"})
    assert (r.status_code, r.json()["detail"]) == (422, [{"loc": ["body"], "msg": not_utf8, "type": "json_invalid"}]), r.text
    assert not_utf8 == "the body is not valid JSON (not UTF-8 text)"
    api.delete(f"/v1/sessions/{sid}")
    for path, methods in (("/v1/rollouts", {"GET", "POST"}), ("/v1/schedules/0123456789abcdef", {"GET", "DELETE"})):
        r = api.request("PATCH", path)
        assert r.status_code == 405 and methods <= {m.strip() for m in r.headers["allow"].split(",")}, (path, r.headers)
