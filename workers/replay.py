"""Episode replays: a recorded episode as a video, with what the policy did beside each frame.

The frames are the observations the policy saw (128 x 72), scaled up 4x nearest-neighbour, with a
strip above: the step, the four sub-actions (turn, move, strafe, attack) and the running return.
Above, not underneath: a browser draws a ``<video>``'s controls over its bottom ~40 pixels whenever
the video is paused or hovered, just when a person reads the strip (the dashboard's screenshot
showed it half hidden); there they cover the game's status bar instead. H.264 in MP4 through
PyAV, whose wheel ships libx264 (browsers play it in a ``<video>``); where no H.264 encoder is
there, an animated GIF (written by PyAV's gif encoder).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SCALE = 4
STRIP = 40  # pixels above the frame for the text
FPS = 9  # frameskip 4 at 35 tics/s: about real time
TURN, MOVE, STRAFE, ATTACK = ("-", "left", "right"), ("-", "fwd", "back"), ("-", "left", "right"), ("-", "FIRE")
MEDIA_TYPES = {".mp4": "video/mp4", ".gif": "image/gif"}


def _h264_available() -> bool:
    import av

    try:
        av.codec.Codec("libx264", "w")
        return True
    except Exception:  # noqa: BLE001 - av raises its own UnknownCodecError
        return False


def video_suffix() -> str:
    """``.mp4`` where an H.264 encoder is there, else ``.gif``."""
    return ".mp4" if _h264_available() else ".gif"


def annotate(frame_chw: np.ndarray, step: int, action, running_return: float) -> np.ndarray:
    """(strip + H*4, W*4, 3) RGB image of one step: the text strip, then the frame."""
    import cv2

    rgb = np.ascontiguousarray(np.transpose(frame_chw, (1, 2, 0)))
    big = np.repeat(np.repeat(rgb, SCALE, axis=0), SCALE, axis=1)
    strip = np.zeros((STRIP, big.shape[1], 3), np.uint8)
    t, m, s, a = (int(x) for x in action)
    cv2.putText(strip, f"step {step:3d}   return {running_return:7.2f}", (6, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(strip, f"turn {TURN[t]:5s} move {MOVE[m]:4s} strafe {STRAFE[s]:5s} attack {ATTACK[a]}", (6, 33),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 220, 120), 1, cv2.LINE_AA)
    return np.concatenate([strip, big], axis=0)


def write_video(obs: list[np.ndarray], actions: list, rewards: list[float], path: Path) -> Path:
    """Write one episode; ``path``'s suffix is replaced by the one :func:`video_suffix` picks."""
    import av

    path = Path(path).with_suffix(video_suffix())
    tmp = path.with_name(f".{path.name}.tmp")
    running = np.cumsum(np.asarray(rewards, np.float64))
    images = [annotate(o, i, a, running[i]) for i, (o, a) in enumerate(zip(obs, actions))]
    h, w = images[0].shape[:2]
    mp4 = path.suffix == ".mp4"
    # faststart is the muxer's (the index before the frames: a browser plays while it downloads), not the encoder's
    with av.open(str(tmp), mode="w", format="mp4" if mp4 else "gif", options={"movflags": "+faststart"} if mp4 else {}) as container:
        if mp4:
            stream = container.add_stream("libx264", rate=FPS)
            stream.pix_fmt = "yuv420p"
            stream.options = {"crf": "23", "preset": "veryfast"}
        else:
            stream = container.add_stream("gif", rate=FPS)
            stream.pix_fmt = "rgb8"
        stream.width, stream.height = w, h
        for image in images:
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    tmp.replace(path)
    return path


def write_recordings(recordings: list, directory: Path) -> list[str]:
    """``episode_<k>.mp4`` for each recorded episode (EpisodeBuffer); returns the file names."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    return [write_video(ep.obs, ep.actions, ep.rewards, directory / f"episode_{k}").name for k, ep in enumerate(recordings)]
