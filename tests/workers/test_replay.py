"""Episode replays (workers.replay): the text strip sits above the frame, where a browser's video
controls do not cover it, and a recorded episode decodes back to one video frame per step."""

from __future__ import annotations

import numpy as np

from datasets.schema import OBS_SHAPE
from workers.replay import SCALE, STRIP, annotate, write_video


def _frames(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, OBS_SHAPE, dtype=np.uint8) for _ in range(n)]


def test_the_text_strip_is_above_the_frame_and_the_frame_is_the_observation_scaled_up():
    frame = _frames(1)[0]
    image = annotate(frame, 7, (1, 2, 0, 1), 3.25)
    c, h, w = OBS_SHAPE
    assert image.shape == (STRIP + SCALE * h, SCALE * w, 3)
    scaled = np.repeat(np.repeat(frame.transpose(1, 2, 0), SCALE, axis=0), SCALE, axis=1)
    assert np.array_equal(image[STRIP:], scaled)  # the observation, untouched, below the strip
    strip = image[:STRIP]
    assert (strip > 0).mean() > 0.02  # the text is written in the strip (a black band otherwise)
    blank = annotate(frame, 7, (0, 0, 0, 0), 3.25)[:STRIP]
    assert not np.array_equal(strip, blank)  # and it says the actions: other sub-actions, other text


def test_a_recorded_episode_decodes_to_one_video_frame_per_step(tmp_path):
    import av

    frames = _frames(6)
    path = write_video(frames, [(0, 1, 2, 1)] * 6, [0.5] * 6, tmp_path / "episode_0.mp4")
    with av.open(str(path)) as container:
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(decoded) == 6
    c, h, w = OBS_SHAPE
    assert decoded[0].shape == (STRIP + SCALE * h, SCALE * w, 3)
    if path.suffix == ".mp4":  # faststart: the index (moov) before the frames (mdat), so a browser plays it while it loads
        boxes = _top_level_boxes(path.read_bytes())
        assert boxes.index("moov") < boxes.index("mdat"), boxes


def _top_level_boxes(data: bytes) -> list[str]:
    """The types of an MP4's top-level boxes, in file order (each box: 4-byte big-endian size, 4-byte type)."""
    boxes, at = [], 0
    while at + 8 <= len(data):
        size = int.from_bytes(data[at:at + 4], "big")
        boxes.append(data[at + 4:at + 8].decode("latin-1"))
        if size == 1:  # a 64-bit size follows the type
            size = int.from_bytes(data[at + 8:at + 16], "big")
        assert size >= 8, (boxes, size)  # 0 (to the end of the file) is not what the muxer writes here
        at += size
    return boxes
