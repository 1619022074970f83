"""Contact sheets of the frames whose label a person should check (``video`` extra).

Where the ground-truth voters disagree, someone has to look. :func:`write_review_sheets` draws each
listed frame with every model's boxes and the votes, twelve frames per PNG, so a labels file can
be written by eye (the bundled hand labels were made this way).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from offbench.atomic import atomic_write_bytes
from offbench.envs.video.analysis import decode_frames
from offbench.envs.video.clips import Clip
from offbench.envs.video.detectors import require_cv2, to_working_frame

__all__ = ["write_review_sheets", "MODEL_COLOURS"]

#: BGR colour of each model's boxes on a sheet.
MODEL_COLOURS = {
    "haar": (0, 0, 255),
    "trigger": (0, 165, 255),
    "dlib_cnn": (0, 255, 0),
    "dlib_hog": (255, 0, 0),
    "yunet": (255, 0, 255),
}
_TILE_WIDTH = 400
_PER_SHEET = 12
_COLUMNS = 3


def _tile(frame: np.ndarray, boxes: dict[str, list[list[float]]], caption: str) -> np.ndarray:
    cv2 = require_cv2()
    work = to_working_frame(frame).copy()
    for name, found in boxes.items():
        if name == "trigger":
            continue
        colour = MODEL_COLOURS.get(name, (255, 255, 255))
        for x, y, w, h in found:
            cv2.rectangle(work, (int(x), int(y)), (int(x + w), int(y + h)), colour, 2)
    scale = _TILE_WIDTH / work.shape[1]
    tile = cv2.resize(work, (_TILE_WIDTH, max(1, int(round(work.shape[0] * scale)))))
    band = np.zeros((22, _TILE_WIDTH, 3), dtype=np.uint8)
    cv2.putText(band, caption, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return np.vstack([band, tile])


def write_review_sheets(frames: pd.DataFrame, clips: list[Clip], out_dir: str | Path, voters: list[str]) -> list[Path]:
    """Write PNG contact sheets of the given frames (boxes: green CNN, blue HOG, magenta YuNet, red Haar).

    Args:
        frames: rows with ``clip``, ``frame``, ``boxes`` (JSON) and ``<voter>_count``.
        clips: the clips the rows refer to.
        out_dir: where the sheets go (``review-<clip>-<n>.png``).
        voters: names of the voting models (their counts go into each caption).

    Returns:
        The files written.
    """
    cv2 = require_cv2()
    out_dir = Path(out_dir)
    by_name = {c.name: c for c in clips}
    written: list[Path] = []
    for clip_name, rows in frames.groupby("clip", sort=True):
        wanted = {int(r.frame): r for r in rows.itertuples(index=False)}
        clip = by_name[str(clip_name)]
        tiles = []
        for index, frame in enumerate(decode_frames(clip.path, clip.max_frames, clip.first_frame), start=clip.first_frame):
            row = wanted.get(index)
            if row is None:
                continue
            votes = " ".join(f"{v.removeprefix('dlib_')}={int(getattr(row, f'{v}_count'))}" for v in voters)
            tiles.append(_tile(frame, json.loads(row.boxes), f"{clip_name} #{index}  {votes}"))
        for sheet, start in enumerate(range(0, len(tiles), _PER_SHEET)):
            chunk = tiles[start : start + _PER_SHEET]
            height = max(t.shape[0] for t in chunk)
            padded = [np.pad(t, ((0, height - t.shape[0]), (0, 0), (0, 0))) for t in chunk]
            while len(padded) % _COLUMNS:
                padded.append(np.zeros_like(padded[0]))
            grid = np.vstack([np.hstack(padded[i : i + _COLUMNS]) for i in range(0, len(padded), _COLUMNS)])
            ok, png = cv2.imencode(".png", grid)
            if not ok:
                raise ValueError("OpenCV could not encode a review sheet as PNG")
            path = out_dir / f"review-{clip_name}-{sheet:02d}.png"
            atomic_write_bytes(path, png.tobytes())
            written.append(path)
    return written
