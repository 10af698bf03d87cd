"""``corridor play``: a client loop. The environment runs here; each step sends the frame to a server
session and applies the action it answers: one HTTP request per step, or with ``--stream`` one
message per step on the session's WebSocket stream (no request per step)."""

from __future__ import annotations

import contextlib
import json
import logging
import time
from typing import Annotated, Optional

import typer

from services.cli.options import Episodes, TargetRtg, fail

app = typer.Typer()


@app.command("play")
def play(
    model: Annotated[str, typer.Option(help="a model the server lists at /v1/models")],
    url: Annotated[str, typer.Option(help="the server")] = "http://127.0.0.1:8000",
    token: Annotated[Optional[str], typer.Option(help="bearer token (read scope); default $CORRIDOR_TOKEN", envvar="CORRIDOR_TOKEN")] = None,
    episodes: Episodes = 1,
    seed: Annotated[int, typer.Option(help="engine seed of the first episode (episode k: seed + k)")] = 0,
    target_rtg: TargetRtg = "auto",
    wait: Annotated[float, typer.Option(help="seconds to wait for the server to be ready")] = 0.0,
    stream: Annotated[bool, typer.Option("--stream", help="step over the session's WebSocket stream instead of an HTTP request per step")] = False,
) -> None:
    """Play episodes here against a server: the environment runs locally, actions come from a session."""
    # lazy
    import httpx
    from websockets.exceptions import ConnectionClosed

    # lazy
    from workers.env import DeadlyCorridorEnv

    logging.getLogger("httpx").setLevel(logging.WARNING)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    deadline = time.time() + wait
    with httpx.Client(base_url=url, headers=headers, timeout=60) as client:
        while True:
            try:
                if client.get("/readyz").status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.time() > deadline:
                fail(f"no ready server at {url} (start one with `corridor serve`)")
            time.sleep(0.5)
        env = DeadlyCorridorEnv()
        try:
            for k in range(episodes):
                r = client.post("/v1/sessions", json={"model": model, "target_rtg": "auto" if target_rtg == "auto" else float(target_rtg)})
                if r.status_code != 201:
                    fail(f"{r.status_code}: {r.text[:500]}")
                sid = r.json()["id"]
                obs, _ = env.reset(seed=seed + k)
                total, steps, done, info = 0.0, 0, False, {}
                t0 = time.perf_counter()
                with _stepper(client, url, sid, headers, stream) as step:
                    reward = 0.0
                    while not done:
                        status, body = step(obs, reward)
                        if status != 200:
                            client.delete(f"/v1/sessions/{sid}")
                            fail(f"step {steps}: {status}: {str(body)[:500]}")
                        obs, reward, term, trunc, info = env.step(body["sub_actions"])
                        total += reward
                        steps += 1
                        done = term or trunc
                client.delete(f"/v1/sessions/{sid}")
                ms = (time.perf_counter() - t0) * 1000 / steps
                typer.echo(f"episode {k} (seed {seed + k}): return {total:.2f}, {steps} steps, {info.get('outcome', '?')}, "
                           f"{ms:.1f} ms per step (server + env)")
        except (httpx.HTTPError, ConnectionClosed, OSError) as exc:  # the server went away, or did not answer in 60 s
            fail(f"lost the server at {url} in episode {k}: {type(exc).__name__}: {exc}")
        finally:
            env.close()


@contextlib.contextmanager
def _stepper(client, url: str, sid: str, headers: dict, stream: bool):
    """``step(frame, reward) -> (status, body)`` for one session: an HTTP request per step, or one
    message each way on the session's WebSocket stream (its replies carry ``status`` only on errors)."""
    if not stream:
        def step(obs, reward):
            r = client.post(f"/v1/sessions/{sid}/step", params={"reward": reward}, content=obs.tobytes(),
                            headers={"content-type": "application/octet-stream"})
            return r.status_code, (r.json() if r.status_code == 200 else r.text)

        yield step
        return
    # lazy: only streams need it
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from services.sessions import encode_stream_step

    try:  # http(s)://host[/] -> ws(s)://host/v1/...: the URL as given, with or without its trailing slash
        ws = connect(f"{url.rstrip('/').replace('http', 'ws', 1)}/v1/sessions/{sid}/stream", additional_headers=headers, max_size=None)
    except InvalidStatus as exc:
        client.delete(f"/v1/sessions/{sid}")  # it would count against the token's sessions until it expired
        fail(f"stream refused: {exc.response.status_code}: {exc.response.body.decode(errors='replace')[:500]}")
    with ws:
        def step(obs, reward):
            ws.send(encode_stream_step(obs, reward))
            body = json.loads(ws.recv(timeout=60))
            return body.get("status", 200), body

        yield step
