"""Inference routes: sessions that keep a playing client's context (open, step one frame, close), a
session's steps streamed over one WebSocket, and the stateless /v1/act, which answers a Decision
Transformer's action for a whole context. A session is its opening token's: for another token it
does not exist (404)."""

import base64
import binascii
from typing import Annotated, Optional

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request, WebSocket, WebSocketDisconnect
from pydantic import ValidationError

from datasets.schema import ACTION_NVEC, OBS_SHAPE
from services.api.deps import (Caller, CatalogDep, JobId, SessionsDep, SettingsDep, error_detail, errors, named_in, stream_caller,
                               unparsable_because)
from services.api.schemas import ActRequest, SessionRequest, StepRequest
from services.errors import Gone, Invalid, NotFound, ServiceError
from services.policy_factory import DT
from services.sessions import FRAME_BYTES, MAX_ABS_REWARD, STREAM_STEP_BYTES, action_json, decode_frame, decode_stream_step

router = APIRouter(tags=["inference"])


@router.post("/v1/sessions", status_code=201, responses=errors(401, 409, 413, 415, 422, 429))
def open_session(req: SessionRequest, settings: SettingsDep, sessions: SessionsDep, owner: Caller) -> dict:
    with named_in("model"):
        session = sessions.open(req.model, target_rtg=req.target_rtg, greedy=req.greedy, seed=req.seed, owner=owner)
    return {"id": session.id, "model": session.model, "target_rtg": session.target_rtg, "ttl_s": settings.session_ttl_s,
            "frame": {"bytes": FRAME_BYTES, "dtype": "uint8", "shape": list(OBS_SHAPE)},
            "stream": {"path": f"/v1/sessions/{session.id}/stream", "message_bytes": STREAM_STEP_BYTES,
                       "message": "the previous action's reward (little-endian float64), then the frame"}}


@router.get("/v1/sessions/{session_id}", responses=errors(401, 404, 422))
def get_session(session_id: JobId, sessions: SessionsDep, owner: Caller) -> dict:
    return sessions.record(session_id, owner)


step_body = {"requestBody": {"required": True, "content": {
    "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
    "application/json": {"schema": StepRequest.model_json_schema()}}}}


@router.post("/v1/sessions/{session_id}/step", openapi_extra=step_body,
             responses=errors(401, 404, 410, 413, 415, 422))
async def session_step(session_id: JobId, request: Request, sessions: SessionsDep, owner: Caller,
                       reward: Annotated[Optional[float], Query(description="reward of the previous action (raw frames only; default 0)",
                                                                allow_inf_nan=False, ge=-MAX_ABS_REWARD, le=MAX_ABS_REWARD)] = None) -> dict:
    """One frame in (raw 27,648 bytes as application/octet-stream, or base64 JSON), the action out."""
    sessions.get(session_id, owner)  # 404 (not this token's) or 410 before the frame is read
    body = await request.body()
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "application/octet-stream":
        frame, reward = decode_frame(body), reward or 0.0
    elif ctype == "application/json":
        if reward is not None:  # it would be ignored: a JSON step carries its reward in the body
            raise HTTPException(422, [{"loc": ["query", "reward"], "msg": "a base64 JSON step gives its reward in the body "
                                       "({'frame': ..., 'reward': ...}); the query's reward is for raw frames", "type": "value_error"}])
        try:
            step = StepRequest.model_validate_json(body)
        except ValidationError as exc:  # the same detail as every other 422: a list of where and what
            try:  # (decoded only once the body is refused: a good step's body is not read twice)
                body.decode("utf-8")
            except UnicodeDecodeError as bad:  # worded as every other route's body that is not UTF-8
                raise HTTPException(422, [{"loc": ["body"], "msg": unparsable_because(bad), "type": "json_invalid"}]) from None
            expected = "(expected {'frame': base64, 'reward': float})"
            raise HTTPException(422, [{"loc": ["body", *e["loc"]], "msg": f"{e['msg']} {expected}", "type": e["type"]}
                                      for e in exc.errors()]) from None
        frame, reward = decode_frame(_b64(step.frame, "frame")), step.reward
    else:
        raise HTTPException(415, "content-type must be application/octet-stream (raw frame) or application/json (base64 frame)")
    return await sessions.step_async(session_id, frame, reward, owner)


@router.websocket("/v1/sessions/{session_id}/stream")
async def session_stream(websocket: WebSocket, session_id: str) -> None:
    """A session's steps over one WebSocket: what ``POST .../step`` answers, without an HTTP request
    per step (measured in ``benchmarks/bench_serving.py``).

    The handshake carries ``Authorization: Bearer <token>`` (the session's token); a missing or
    unknown token, or a session that is not this token's, or has ended, is refused before the
    upgrade with the HTTP status and body a step would get (401, 404, 410). Then each step is one
    binary message of ``STREAM_STEP_BYTES``: the previous action's reward as a little-endian
    float64, then the raw frame. Each is answered by one text message, the step's JSON, or
    ``{"status": 422, "detail": [...]}`` for a malformed message (the stream goes on: nothing of
    the session is lost); a session that ends meanwhile (closed, expired) answers its status and
    the server closes the stream (code 1000). Steps of one stream run one at a time, batched with
    other sessions' steps as HTTP steps are."""
    state = websocket.app.state
    owner = stream_caller(state.settings, websocket.headers)  # before accept: refused as an HTTP error
    state.sessions.get(session_id, owner)
    await websocket.accept()
    while True:
        message = await websocket.receive()
        if message["type"] == "websocket.disconnect":
            return
        try:
            frame, reward = decode_stream_step(message.get("bytes"))
            reply = await state.sessions.step_async(session_id, frame, reward, owner)
        except ServiceError as exc:
            reply = {"status": exc.status, "detail": error_detail(exc)}
            if isinstance(exc, (NotFound, Gone)):  # the session ended meanwhile: nothing more to step
                await _send(websocket, reply)
                await websocket.close(1000, f"session {session_id}: {exc.status}")
                return
        if not await _send(websocket, reply):
            return


async def _send(websocket: WebSocket, reply: dict) -> bool:
    """Send one reply; False when the client has gone (its step has still been taken)."""
    try:
        await websocket.send_json(reply)
        return True
    except (WebSocketDisconnect, OSError):
        return False


@router.delete("/v1/sessions/{session_id}", responses=errors(401, 404, 410, 422))
def close_session(session_id: JobId, sessions: SessionsDep, owner: Caller) -> dict:
    return sessions.close(session_id, owner=owner)


@router.post("/v1/act", responses=errors(401, 409, 413, 415, 422))
def act(req: ActRequest, catalog: CatalogDep, sessions: SessionsDep, owner: Caller) -> dict:
    """Stateless, for debugging: a Decision Transformer's action from a whole context (concurrent ones batched)."""
    # lazy: keeps start-up fast
    from training.dt_player import Context, resolve_target_rtg

    with named_in("model"):
        kind = catalog.model(req.model)["kind"]
    if kind != DT:
        raise Invalid(f"/v1/act takes a Decision Transformer; {req.model!r} is {kind}, not a Decision Transformer (use a session)",
                      field="model")
    dt, card = catalog.decision_transformer(req.model)
    K = dt.cfg.context_len
    n = len(req.frames)  # ActRequest checked the actions and rewards against it
    if n > K:
        raise Invalid(f"at most {K} frames (the model's context)", field="frames")
    frames = np.stack([decode_frame(_b64(f, f"frames[{i}]"), f"frames[{i}]") for i, f in enumerate(req.frames)])
    target, _ = resolve_target_rtg(req.target_rtg, float(card["data"]["return"]["max"]))
    context = Context(frames, np.array(req.actions, np.int64).reshape(n - 1, len(ACTION_NVEC)), np.array(req.rewards, np.float64),
                      target_rtg=target, timestep=req.timestep, greedy=req.greedy)
    chosen, probabilities = sessions.act(dt, context, client=owner)
    return {"model": req.model, "target_rtg": target, **action_json(chosen), "probabilities": probabilities}


def _b64(text: str, field: str) -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise Invalid(f"{field}: not valid base64", field=field) from None
