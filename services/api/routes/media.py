"""Media the dashboard shows: an evaluation's episode replays (MP4) and a strip of a dataset's frames
(PNG). Read scope, like the JSON they belong to; names and indices are validated, never paths."""

from pathlib import Path as FilePath
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Path, Query
from fastapi.responses import FileResponse, Response

from datasets.names import NAME_PATTERN
from services.api.deps import CatalogDep, JobId, Read, StoreDep, errors, reading
from services.errors import Conflict, NotFound
from services.store import ACTIVE
from workers.replay import MEDIA_TYPES

router = APIRouter()


@router.get("/v1/evaluations/{job_id}/episodes/{k}.mp4", dependencies=Read, tags=["evaluations"],
            responses={**errors(401, 404, 422), 200: {"content": {"video/mp4": {}, "image/gif": {}}, "description": "the video"}},
            response_class=FileResponse)
def evaluation_replay(job_id: JobId, k: Annotated[int, Path(ge=0, le=1000)], store: StoreDep) -> FileResponse:
    """Episode ``k``'s replay of an evaluation submitted with ``record`` (H.264 MP4; GIF where no encoder was there)."""
    job = store.job(job_id, "evaluation")
    if job is None:
        raise NotFound("no evaluation job with that id")
    names = (job["result"] or {}).get("recordings") or []
    if not names:
        reason = "it has not finished" if job["state"] in ACTIVE else "submit it with record > 0"
        raise NotFound(f"evaluation {job_id} has no recordings ({reason})")
    if k >= len(names):
        raise NotFound(f"evaluation {job_id} recorded episodes 0..{len(names) - 1}, not {k}")
    path = FilePath(job["params"]["recordings_dir"]) / names[k]
    if not path.is_file():
        raise NotFound(f"evaluation {job_id}'s recording of episode {k} is no longer on the server's disk")
    return FileResponse(path, media_type=MEDIA_TYPES.get(path.suffix, "application/octet-stream"))


@router.get("/v1/datasets/{name}/frames.png", dependencies=Read, tags=["datasets"],
            responses={**errors(401, 404, 409, 422), 200: {"content": {"image/png": {}}, "description": "a strip of frames"}},
            response_class=Response)
def dataset_frames(name: Annotated[str, Path(pattern=NAME_PATTERN)], catalog: CatalogDep,
                   n: Annotated[int, Query(ge=1, le=16, description="frames, spread over the dataset")] = 8) -> Response:
    """``n`` observations spread evenly over the dataset's steps, side by side, as a PNG."""
    # lazy: keeps start-up fast
    import cv2

    with reading("dataset", name), catalog.open_dataset(name) as ds:
        if ds.num_steps == 0:
            raise Conflict(f"dataset {name!r} has no steps")
        picks = np.linspace(0, ds.num_steps - 1, n).astype(int)
        frames = [ds.read("obs", int(i), int(i) + 1)[0] for i in picks]
    strip = np.concatenate([np.transpose(f, (1, 2, 0)) for f in frames], axis=1)  # (72, 128 n, 3) RGB
    ok, png = cv2.imencode(".png", strip[:, :, ::-1])
    return Response(png.tobytes(), media_type="image/png")
