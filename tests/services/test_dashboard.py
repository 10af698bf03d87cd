"""The dashboard in a real browser: Debian's Chromium, headless, driven by Playwright for Python,
against the real server on loopback with a tiny model, a recorded evaluation, an analysis and a
schedule: every page with each token kind (a screenshot of each, under CORRIDOR_SCREENSHOTS if
set), a replay that plays, a submit and its error, bad routes, log-out, no console errors, and
/docs and /redoc rendering with nothing from outside the server.

Skips (with the reason) where there is no Chromium or no Playwright: `apt-get install chromium`
and the project's test extras (`pip install -e .[test]`, which `make test` runs) provide them.
"""

from __future__ import annotations

import os
import re
import shutil
import time
from pathlib import Path

import pytest

from harness import READ, WRITE, module_server, wait_for

pytestmark = pytest.mark.timeout(600)
CHROMIUM = os.environ.get("CORRIDOR_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
SCREENSHOT = Path(__file__).resolve().parents[2] / "docs" / "dashboard.png"


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM:
        pytest.skip("no Chromium on this machine (apt-get install chromium, or set CORRIDOR_CHROMIUM)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="Playwright for Python is not installed (pip install -e .[test])")
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox"])
        yield browser
        browser.close()


bare_server = module_server()


@pytest.fixture(scope="module")
def server(bare_server):
    """The module's server with a dataset, a tiny M-SAT, a recorded evaluation and an analysis of it."""
    srv = bare_server
    with srv.client(WRITE) as api:
        assert api.post("/v1/schedules", json={"model": "random", "episodes": 1, "interval_s": 86400}).status_code == 201
        r = api.post("/v1/rollouts", json={"dataset": "walk", "policy": "tiny-expert", "steps": 300, "workers": 0, "seed": 1})
        assert wait_for(api, f"/v1/rollouts/{r.json()['id']}")["state"] == "succeeded"
        r = api.post("/v1/trainings", json={"dataset": "walk", "variant": "msat", "preset": "tiny", "name": "tiny-msat"})
        assert wait_for(api, f"/v1/trainings/{r.json()['id']}")["state"] == "succeeded"
        r = api.post("/v1/evaluations", json={"model": "tiny-msat", "episodes": 3, "record": 2})
        assert r.status_code == 202, r.text
        srv.evaluation = wait_for(api, f"/v1/evaluations/{r.json()['id']}")
        assert srv.evaluation["state"] == "succeeded", srv.evaluation
        r = api.post("/v1/analyses", json={"model": "tiny-msat", "episodes": 1})
        assert r.status_code == 202, r.text
        srv.analysis = wait_for(api, f"/v1/analyses/{r.json()['id']}")
        assert srv.analysis["state"] == "succeeded", srv.analysis
    return srv


def _enter(page, server, token):
    page.goto(f"{server.url}/ui")
    page.fill("#token", token)
    page.click("#token-form button")


def _pages(server) -> dict[str, str]:
    """Every dashboard page (hash route -> what it must show)."""
    return {"models": ".model[data-model='tiny-msat'] svg.chart.lines", "evaluations": "table.evaluations",
            f"evaluations/{server.evaluation['id']}": "svg.chart.histogram", "schedules": "table.schedules",
            "datasets": "table.datasets", "datasets/walk": "img.frames", "jobs": "table.jobs.rollouts",
            "attention": "table.analyses", f"attention/{server.analysis['id']}": "figure img"}


def _visit_every_page(page, server, token: str, shots: Path) -> None:
    """Each page renders what it must, with no write control for a read token; a screenshot of each."""
    for route, selector in _pages(server).items():
        page.goto(f"{server.url}/ui#{route}")
        page.wait_for_selector(selector)
        page.wait_for_function("[...document.querySelectorAll('[data-src]')].every(e => e.src && e.src.startsWith('blob:'))")
        ticks = page.locator("svg.chart text.tick").count()
        assert page.locator("svg.chart").count() == 0 or ticks >= 4, route  # axes carry tick values
        writes = page.locator("form[data-post], button[data-cancel], button[data-delete]").count()
        assert (writes == 0) if token == READ else True, route
        page.screenshot(path=str(shots / f"{'read' if token == READ else 'write'}-{route.replace('/', '-')}.png"), full_page=True)


@pytest.fixture(scope="module")
def shots(tmp_path_factory) -> Path:
    """Where the screenshots go: CORRIDOR_SCREENSHOTS if set (to look at them), else a temporary folder."""
    folder = Path(os.environ.get("CORRIDOR_SCREENSHOTS") or tmp_path_factory.mktemp("shots"))
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _console_errors(page) -> list[str]:
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    return errors


def test_every_page_with_a_write_token_then_a_replay_plays_a_submit_error_shows_and_log_out(browser, server, shots):
    page = browser.new_page(viewport={"width": 1100, "height": 900})
    requests, errors = [], _console_errors(page)
    page.on("request", lambda r: requests.append(r.url))
    _enter(page, server, WRITE)
    page.wait_for_selector(".model[data-model='tiny-msat']")
    assert page.evaluate("sessionStorage.getItem('corridor-token')") == WRITE
    _visit_every_page(page, server, WRITE, shots)
    # the replay plays: the browser parsed the MP4 and knows its length
    page.goto(f"{server.url}/ui#evaluations/{server.evaluation['id']}")
    page.wait_for_function("document.querySelectorAll('video').length == 2 && "
                           "[...document.querySelectorAll('video')].every(v => v.readyState >= 2)")
    assert page.locator("video").first.evaluate("v => v.duration") > 0
    page.locator("video").first.evaluate("v => { v.muted = true; return v.play(); }")
    page.wait_for_function("document.querySelector('video').currentTime > 0")
    page.screenshot(path=str(tmp := shots / "dashboard.png"), full_page=True)
    if os.environ.get("CORRIDOR_UPDATE_SCREENSHOT"):
        shutil.copy(tmp, SCREENSHOT)
    assert page.evaluate("fetch('/favicon.ico').then(r => r.status)") == 200
    assert errors == [], errors  # no console errors on any page
    assert not any(WRITE in url or READ in url for url in requests)  # a token never goes in a URL
    # what a user gets wrong is said in words: a submit over a limit, a taken name, a bad route, a missing job
    page.goto(f"{server.url}/ui#evaluations")
    page.wait_for_selector("form[data-post='/v1/evaluations'] select[name=model]")
    assert page.locator("select[name=model] option").all_inner_texts() == ["tiny-msat", "tiny-expert", "random"]
    page.fill("form[data-post='/v1/evaluations'] input[name=episodes]", "2")
    page.fill("form[data-post='/v1/evaluations'] input[name=record]", "3")  # each within its bounds, together not
    page.click("form[data-post='/v1/evaluations'] button")
    page.wait_for_selector("form[data-post='/v1/evaluations'] .error-box")
    said = page.inner_text("form[data-post='/v1/evaluations'] .error-box")
    assert "record" in said and "record 3 is more than the 2 episodes" in said and "{" not in said, said
    page.goto(f"{server.url}/ui#jobs")
    page.wait_for_selector("form.submit-rollout")
    page.fill("form.submit-rollout input[name=dataset]", "walk")
    page.click("form.submit-rollout button")
    page.wait_for_selector("form.submit-rollout .error-box")
    assert "already exists" in page.inner_text("form.submit-rollout .error-box")
    page.screenshot(path=str(shots / "write-submit-error.png"), full_page=True)
    # (each waits for its own words: until the new page is written the last one's error box is still there)
    page.goto(f"{server.url}/ui#nowhere")
    page.wait_for_selector("#main .error-box:has-text('There is no page')")
    page.goto(f"{server.url}/ui#models/../../../v1/models")  # a page's item, never a path of the server's (it showed /v1/models)
    page.wait_for_selector("#main .error-box:has-text('There is no page \"models/../')")
    page.goto(f"{server.url}/ui#evaluations/0123456789abcdef")
    page.wait_for_selector("#main .error-box:has-text('no evaluation job with that id')")
    page.goto(f"{server.url}/nowhere")
    assert "There is no page /nowhere" in page.inner_text("h1")  # a browser gets a page, not JSON
    page.screenshot(path=str(shots / "bad-route.png"), full_page=True)
    page.goto(f"{server.url}/ui")
    page.click("#logout")
    page.wait_for_selector("#token-form:not([hidden])")
    assert page.evaluate("sessionStorage.getItem('corridor-token')") is None and "logged out" in page.inner_text("#token-reason")
    page.close()


def test_every_page_with_a_read_token_has_no_controls_and_a_bad_token_is_asked_again(browser, server, shots):
    with server.client(WRITE) as api:  # something running, so a write token would see a cancel button
        r = api.post("/v1/evaluations", json={"model": "random", "episodes": 400})
        running = r.json()["id"]
        wait_for(api, f"/v1/evaluations/{running}", done=lambda b: b["state"] == "running", timeout=60)
    try:
        page = browser.new_page(viewport={"width": 1100, "height": 900})
        errors = _console_errors(page)
        _enter(page, server, READ)
        page.wait_for_selector(".model")
        _visit_every_page(page, server, READ, shots)
        page.goto(f"{server.url}/ui#evaluations/{running}")
        page.wait_for_selector(f"h2:has-text('evaluation {running}')")  # this page, not the last one's heading
        assert page.locator("button[data-cancel]").count() == 0
        assert errors == [], errors
        write_page = browser.new_page()
        _enter(write_page, server, WRITE)
        write_page.wait_for_selector(".model")
        write_page.goto(f"{server.url}/ui#evaluations/{running}")
        write_page.wait_for_selector("button[data-cancel]")  # the same page shows it to a write token
        write_page.close()
        page.evaluate("sessionStorage.setItem('corridor-token', 'not-a-token-0123456789')")
        page.goto(f"{server.url}/ui#models")  # the next fragment is refused: the page asks again
        page.wait_for_selector("#token-form:not([hidden])")
        assert "refused" in page.inner_text("#token-reason")
        page.close()
    finally:
        with server.client(WRITE) as api:
            api.delete(f"/v1/evaluations/{running}")


def test_a_page_left_while_it_loads_never_replaces_the_next_one(browser, server):
    """Moving on before a slow fragment arrives: the late fragment is dropped, and the page shown is
    the one asked for last. (The CI failure of an earlier version: under load the models fragment
    came after the evaluations one and overwrote it.) The browser holds the models answer back
    until the evaluations page is shown, then lets it through."""
    page = browser.new_page()
    held = []
    _enter(page, server, READ)
    page.wait_for_selector(".model")
    page.route("**/ui/fragments/models", held.append)
    page.goto(f"{server.url}/ui#models")  # a new hash: show() asks for the models fragment, held
    deadline = time.monotonic() + 30
    while not held and time.monotonic() < deadline:  # (moving on at once lets a loaded browser fold
        page.wait_for_timeout(50)                     # both hash changes into one show() of the last)
    assert len(held) == 1, "the models fragment was never asked for"
    page.goto(f"{server.url}/ui#evaluations")
    page.wait_for_selector("table.evaluations")
    with page.expect_response("**/ui/fragments/models"):
        held[0].continue_()
    page.wait_for_timeout(500)  # the page has read the late answer
    assert page.locator("table.evaluations").count() == 1 and page.locator(".model").count() == 0
    page.close()


def test_the_api_docs_render_the_operations_offline(browser, server, shots):
    page = browser.new_page(viewport={"width": 1100, "height": 900})
    errors, outside = _console_errors(page), []
    page.route("**/*", lambda route: (outside.append(route.request.url), route.abort()) if not route.request.url.startswith(server.url)
               else route.continue_())  # no internet: anything not from the server fails
    page.goto(f"{server.url}/docs")
    page.wait_for_selector(".opblock")
    assert page.locator(".opblock").count() >= 20  # every operation of /v1 (and the ops routes)
    assert page.locator(".opblock-summary-path", has_text="/v1/rollouts").count() >= 1
    page.screenshot(path=str(shots / "docs.png"))
    page.goto(f"{server.url}/redoc")
    page.wait_for_selector("[data-section-id*='operation/']", timeout=60_000)
    page.screenshot(path=str(shots / "redoc.png"))
    # ReDoc's bundle asks its CDN for the "powered by" logo of its side bar; offline only that is missing
    assert all(url.startswith("https://cdn.redoc.ly/redoc/logo") for url in outside), outside
    assert errors == ["Failed to load resource: net::ERR_FAILED"] * len(outside), errors
    page.close()


def test_the_pages_say_counts_and_intervals_in_words(server):
    """No browser needed. A rollout stops at the end of an episode, so it commits more steps than it
    was asked for: the jobs page says so rather than '340 written, 340 committed of 300 steps'. A
    schedule's interval reads 'every 1 day', not 'every 86400 s', and its runs count every firing. A
    dataset's return is its mean ± std, as an evaluation's is."""
    with server.client(READ) as api:
        walk = next(j for j in api.get("/v1/rollouts").json() if j["dataset"] == "walk")
        jobs, schedules = api.get("/ui/fragments/jobs").text, api.get("/ui/fragments/schedules").text
        datasets, walk_return = api.get("/ui/fragments/datasets").text, api.get("/v1/datasets/walk").json()["return"]
    assert walk["steps"] > walk["target_steps"] == 300, walk
    assert f"{walk['steps']} steps committed in {walk['episodes']} whole episodes (300 asked for)" in jobs, jobs
    assert "<td>every 1 day</td>" in schedules and "86400" not in schedules, schedules
    # a schedule's runs are all its firings, not the 100 its view lists: 120 past ones, written as the scheduler writes them
    from services.store import Store

    with server.client(WRITE) as api:
        busy = api.post("/v1/schedules", json={"model": "random", "episodes": 1, "interval_s": 86400}).json()
    store = Store(server.home / "corridor.db")
    for slot in range(1, 121):
        assert store.claim_fire(busy["id"], float(slot))
        store.record_fire(busy["id"], float(slot), job_id=None, model=None, detail="skipped: the job queue was full")
    with server.client(READ) as api:
        view = api.get(f"/v1/schedules/{busy['id']}").json()
        assert len(view["runs"]) == 100 and view["runs_total"] == 120  # the API lists the latest 100, and counts all
        assert len(api.get("/v1/evaluations", params={"limit": 1}).json()) == 1
        r = api.get("/v1/evaluations", params={"limit": 1001})
        assert r.status_code == 422 and "less than or equal to 1000" in r.text
        row = next(tr for tr in api.get("/ui/fragments/schedules").text.split("<tr>") if busy["id"] in tr)
    assert "<td>120</td>" in row, row
    with server.client(WRITE) as api:
        assert api.delete(f"/v1/schedules/{busy['id']}").status_code == 204
    assert f"<td>{walk_return['mean']:.2f} ± {walk_return['std']:.2f}</td>" in datasets, datasets  # as evaluations say it


def test_the_rollout_form_s_bounds_are_the_server_s(server):
    """No browser needed: the form's max on steps, workers, envs per worker and seed is the last value the API
    takes (one more is a 422), so the browser's own check and the server's agree."""
    with server.client(WRITE) as api:
        form = api.get("/ui/fragments/jobs").text
        bounds = {name: int(m) for name, m in re.findall(r'<input name="(steps|workers|envs_per_worker|seed)"[^>]* max="(\d+)"', form)}
        assert set(bounds) == {"steps", "workers", "envs_per_worker", "seed"}, form
        base = {"dataset": "never-made", "policy": "random", "steps": 1, "workers": 0, "envs_per_worker": 1, "seed": 0}
        for name, top in bounds.items():
            r = api.post("/v1/rollouts", json={**base, name: top + 1})
            assert r.status_code == 422 and name in r.text, (name, top, r.status_code, r.text)
    assert not (server.home / "datasets" / "never-made").exists()


def test_the_other_forms_bounds_are_the_server_s(server):
    """The evaluation, analysis and schedule forms' limits are the API's too: one past each is a 422 naming it."""
    def limits(fragment: str) -> dict[str, tuple[str, str]]:
        return {name: (lo, hi) for name, lo, hi in re.findall(r'<input name="(\w+)" type="number" value="[^"]*" min="([\d.]+)" max="(\d+)"',
                                                              api.get(f"/ui/fragments/{fragment}").text)}

    with server.client(WRITE) as api:
        before = len(api.get("/v1/evaluations").json()), len(api.get("/v1/analyses").json()), len(api.get("/v1/schedules").json())
        evaluation, analysis, schedule = limits("evaluations"), limits("attention"), limits("schedules")
        assert set(evaluation) == {"episodes", "record"} and set(analysis) == {"episodes"}, (evaluation, analysis)
        assert set(schedule) == {"interval_s", "episodes"}, schedule
        refused = [("/v1/evaluations", {"model": "random", "episodes": int(evaluation["episodes"][1]) + 1}, "episodes"),
                   ("/v1/evaluations", {"model": "random", "episodes": 20, "record": int(evaluation["record"][1]) + 1}, "record"),
                   ("/v1/analyses", {"model": "tiny-msat", "episodes": int(analysis["episodes"][1]) + 1}, "episodes"),
                   ("/v1/schedules", {"model": "random", "interval_s": float(schedule["interval_s"][0]) / 2}, "less than the minimum"),
                   ("/v1/schedules", {"model": "random", "interval_s": int(schedule["interval_s"][1]) + 1}, "interval_s"),
                   ("/v1/schedules", {"model": "random", "interval_s": 3600, "episodes": int(schedule["episodes"][1]) + 1}, "episodes")]
        for route, body, named in refused:
            r = api.post(route, json=body)
            assert r.status_code == 422 and named in r.text, (route, body, r.status_code, r.text)
        after = len(api.get("/v1/evaluations").json()), len(api.get("/v1/analyses").json()), len(api.get("/v1/schedules").json())
        assert after == before  # nothing was submitted


def test_an_interval_is_said_in_the_largest_whole_unit():
    from services.api.routes.ui import _every

    assert [_every(s) for s in (86400, 172800, 21600, 5400, 90, 45, 0.5)] == [
        "every 1 day", "every 2 days", "every 6 h", "every 90 min", "every 90 s", "every 45 s", "every 0.5 s"]


def test_bad_analysis_and_replay_requests_are_4xx_naming_the_problem(server):
    """No browser needed: the API behind the attention and replay pages."""
    with server.client(WRITE) as api:
        cases = [({"model": "nobody"}, "unknown model 'nobody'"),
                 ({"model": "random"}, "'random' is random: it has no attention"),
                 ({"model": "tiny-expert"}, "'tiny-expert' is appo: it has no attention"),
                 ({"model": "tiny-msat", "heatmap_steps": 20}, "heatmap_steps 20 is longer than 'tiny-msat''s context of 8 steps")]
        before = len(api.get("/v1/analyses").json())
        for body, expected in cases:
            r = api.post("/v1/analyses", json=body)
            assert r.status_code == 422 and expected in r.text, (body, r.status_code, r.text)
        assert len(api.get("/v1/analyses").json()) == before  # nothing was submitted
        analyses_dir = server.home / "analyses"
        assert len(list(analyses_dir.iterdir())) == 1  # only the fixture's analysis wrote anything
        r = api.post("/v1/evaluations", json={"model": "random", "episodes": 2, "record": 3})
        assert r.status_code == 422 and "record 3 is more than the 2 episodes" in r.text
        r = api.post("/v1/evaluations", json={"model": "random", "episodes": 1})
        plain = wait_for(api, f"/v1/evaluations/{r.json()['id']}")
        r = api.get(f"/v1/evaluations/{plain['id']}/episodes/0.mp4")
        assert r.status_code == 404 and "has no recordings (submit it with record > 0)" in r.text
        r = api.get(f"/v1/evaluations/{server.evaluation['id']}/episodes/2.mp4")
        assert r.status_code == 404 and "recorded episodes 0..1, not 2" in r.text
        r = api.post("/v1/evaluations", json={"model": "random", "episodes": 1, "record": 1})
        recorded = wait_for(api, f"/v1/evaluations/{r.json()['id']}")
        assert api.get(f"/v1/evaluations/{recorded['id']}/episodes/0.mp4").status_code == 200
        newest = max(server.home.glob("recordings/*"), key=lambda d: d.stat().st_mtime)  # this evaluation's
        (newest / recorded["result"]["recordings"][0]).unlink()  # gone from the disk: a 404 saying so, not a 500
        r = api.get(f"/v1/evaluations/{recorded['id']}/episodes/0.mp4")
        assert r.status_code == 404 and "no longer on the server's disk" in r.text
        assert api.get(f"/v1/analyses/{server.analysis['id']}/files/../../corridor.db").status_code in (404, 422)
        r = api.get(f"/v1/analyses/{server.analysis['id']}/files/..%2F..%2Fcorridor.db")  # reaches the route undecoded
        assert r.status_code == 404 and "has no file" in r.text
        assert api.get(f"/v1/analyses/{server.analysis['id']}/files/summary.json").json()["model"] == "tiny-msat"
    with server.client(READ) as api:
        assert api.post("/v1/analyses", json={"model": "tiny-msat"}).status_code == 403
        assert api.get(f"/v1/evaluations/{server.evaluation['id']}/episodes/0.mp4").headers["content-type"] == "video/mp4"
    with server.client(None) as anonymous:
        assert anonymous.get(f"/v1/evaluations/{server.evaluation['id']}/episodes/0.mp4").status_code == 401
        assert anonymous.get("/ui/fragments/models").status_code == 401
        page = anonymous.get("/ui")
        assert page.status_code == 200 and "tiny-msat" not in page.text  # the shell holds no data


def test_a_refresh_keeps_the_forms_as_the_user_left_them_and_updates_the_live_parts(browser, server):
    """While a job runs its page refreshes every second. The refresh replaces the tables (the rollout's
    progress moves) and leaves the forms alone: a half-typed name, a selection and a submit's error stay,
    and a dataset that appeared meanwhile is among the choices. The
    dataset-name pattern is one the browser compiles, so it checks it (an unescaped '-' made Chromium
    drop the pattern). The evaluations page refreshes itself too, until its evaluation is done."""
    page = browser.new_page(viewport={"width": 1100, "height": 900})
    errors = _console_errors(page)
    refreshes = []
    page.on("request", lambda r: refreshes.append(r.url) if r.url.endswith("/ui/fragments/jobs") else None)

    def wait_for_refreshes(n: int) -> None:
        goal, deadline = len(refreshes) + n, time.time() + 30
        while len(refreshes) < goal and time.time() < deadline:
            page.wait_for_timeout(100)
        assert len(refreshes) >= goal, f"{len(refreshes)} refreshes, wanted {goal}"

    with server.client(WRITE) as api:
        running = api.post("/v1/rollouts", json={"dataset": "long-walk", "policy": "random", "steps": 50_000, "workers": 0,
                                                 "envs_per_worker": 1}).json()
        try:
            _enter(page, server, WRITE)
            page.goto(f"{server.url}/ui#jobs")
            page.wait_for_selector("table.jobs.rollouts span[data-poll], [data-poll]", state="attached")
            # what a screen reader is told: which job a cancel button stops, how far a rollout has come
            assert page.get_by_role("button", name=f"cancel rollout {running['id']}").count() == 1
            assert page.get_by_role("progressbar", name="steps committed").count() >= 2  # walk's and this one's
            rollout = page.locator("form[data-post='/v1/rollouts']")
            name = rollout.locator("input[name=dataset]")
            name.fill("Bad Name")
            assert name.evaluate("i => i.checkValidity()") is False, "the browser does not check the name's pattern"
            name.fill("walk")  # taken: 409
            rollout.locator("button").click()
            rollout.locator(".error-box").wait_for()
            page.fill("form[data-post='/v1/trainings'] input[name=name]", "half-typ")
            train_on = page.locator("form[data-post='/v1/trainings'] select[name=dataset]")
            train_on.select_option("walk")
            shutil.copytree(server.home / "datasets" / "walk", server.home / "datasets" / "walk-copy")  # a new dataset
            before = page.inner_text("table.jobs.rollouts")
            page.wait_for_function("before => document.querySelector('table.jobs.rollouts').innerText !== before", arg=before,
                                   timeout=30_000)  # the progress moved: the live part was replaced
            wait_for_refreshes(2)
            assert "already exists" in rollout.locator(".error-box").inner_text()
            assert name.input_value() == "walk"
            assert page.input_value("form[data-post='/v1/trainings'] input[name=name]") == "half-typ"
            assert "walk-copy" in train_on.locator("option").all_inner_texts() and train_on.input_value() == "walk"
        finally:
            api.delete(f"/v1/rollouts/{running['id']}")
            wait_for(api, f"/v1/rollouts/{running['id']}")
    page.goto(f"{server.url}/ui#evaluations")
    evaluate = page.locator("form[data-post='/v1/evaluations']")
    evaluate.locator("select[name=model]").select_option("random")
    evaluate.locator("input[name=episodes]").fill("2")
    evaluate.locator("input[name=record]").fill("0")
    evaluate.locator("button").click()
    page.wait_for_selector("table.evaluations tr:has(td:text-is('random')) .state-succeeded", timeout=120_000)  # no reload
    assert errors == ["Failed to load resource: the server responded with a status of 409 (Conflict)"], errors  # the taken name
    page.close()
