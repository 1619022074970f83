"""Run every model on every frame of a clip: the expensive half of a bank build (``video`` extra).

:func:`analyse_clip` decodes a clip with OpenCV (``cv2.VideoCapture``; its wheel bundles FFmpeg)
and returns one row per frame: the robot's, the trigger's, the cloud's and the voters' face counts
and best scores, per-model wall times, the free input features, the JPEG size the robot would
upload, and a small grey thumbnail (kept only in the build cache, never in a bank) from which
frame differences and the embedding are computed.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from offbench.envs.video.clips import Clip
from offbench.envs.video.detectors import (
    DlibCnnCloud,
    DlibHogVoter,
    FaceDetector,
    HaarRobot,
    HaarTrigger,
    YuNetVoter,
    require_cv2,
    to_working_frame,
)
from offbench.envs.video.frames import box_height_fraction, brightness, sharpness, thumbnail

__all__ = [
    "Models",
    "default_models",
    "decode_frames",
    "count_frames",
    "analyse_clip",
    "JPEG_QUALITY",
    "ANALYSIS_VERSION",
]

#: JPEG quality of the frame a cloud query uploads (its size is the query's payload).
JPEG_QUALITY = 90
#: Bumped whenever a per-frame measurement changes, so that stale build caches are not reused.
ANALYSIS_VERSION = 1
# The trigger's evidence (merged raw detections, 0..~30) mapped to [0, 1): a box merged from four
# raw detections, OpenCV's usual acceptance level, gives 0.63.
_TRIGGER_SCALE = 4.0


class Models:
    """The detectors a build runs, by role.

    Args:
        robot: the on-board model.
        trigger: the free always-on pass (features).
        cloud: the cloud model.
        voters: detectors that vote on the ground truth besides the cloud model.
    """

    def __init__(self, robot: FaceDetector, trigger: FaceDetector, cloud: FaceDetector, voters: list[FaceDetector]):
        self.robot = robot
        self.trigger = trigger
        self.cloud = cloud
        self.voters = list(voters)

    @property
    def voter_names(self) -> list[str]:
        """Names of every ground-truth voter: the cloud model first."""
        return [self.cloud.name] + [v.name for v in self.voters]

    def describe(self) -> dict[str, Any]:
        """Every model's description (versions, files, licences), by role."""
        return {
            "robot": self.robot.describe(),
            "trigger": self.trigger.describe(),
            "cloud": self.cloud.describe(),
            "voters": [v.describe() for v in self.voters],
        }


def default_models() -> Models:
    """Haar robot and trigger, dlib CNN cloud, dlib HOG and YuNet voters."""
    return Models(HaarRobot(), HaarTrigger(), DlibCnnCloud(), [DlibHogVoter(), YuNetVoter()])


@contextlib.contextmanager
def _native_stderr_kept() -> Iterator[list[str]]:
    """Keep what native code (FFmpeg inside OpenCV) prints on file descriptor 2 off the terminal.

    Yields a list that holds, once the block ends, the first line printed (FFmpeg's
    ``[mov,mp4,... @ 0x...]`` prefix removed), so that the one-line error can carry it. Where
    descriptor 2 cannot be redirected, nothing is kept and nothing changes.
    """
    said: list[str] = []
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):
        yield said
        return
    with tempfile.TemporaryFile() as log:
        os.dup2(log.fileno(), 2)
        try:
            yield said
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            log.seek(0)
            lines = [line.strip() for line in log.read(4096).decode("utf-8", "replace").splitlines() if line.strip()]
            if lines:
                said.append(re.sub(r"^\[[^\]]*@ 0x[0-9a-f]+\]\s*", "", lines[0]))


def _open_video(path: str | Path) -> Any:
    """An opened ``cv2.VideoCapture`` of a file, or a one-line ValueError with FFmpeg's reason."""
    cv2 = require_cv2()
    with _native_stderr_kept() as said:
        capture = cv2.VideoCapture(str(path))
        opened = capture.isOpened()
    if not opened:
        capture.release()
        reason = f" ({said[0]})" if said else ""
        raise ValueError(f"OpenCV cannot open the video {path}{reason}")
    return capture


def count_frames(path: str | Path, max_frames: int | None = None, first_frame: int = 0) -> int:
    """How many frames :func:`decode_frames` yields, found by demuxing the file (no model runs).

    A build counts every clip's frames before it analyses any, so that a clip that cannot be
    read, or a labels file naming frames a clip does not have, stops it before the slow part.

    Raises:
        ValueError: if OpenCV cannot open the file or it has no frame there.
    """
    capture = _open_video(path)
    count = 0
    try:
        for _ in range(first_frame):
            if not capture.grab():
                break
        while (max_frames is None or count < max_frames) and capture.grab():
            count += 1
    finally:
        capture.release()
    if count == 0:
        raise ValueError(f"the video {path} has no decodable frame")
    return count


def decode_frames(path: str | Path, max_frames: int | None = None, first_frame: int = 0):
    """Yield the BGR ``uint8`` frames of a video file in order, from ``first_frame`` on.

    Frames before ``first_frame`` are decoded and dropped (seeking is not frame-exact in every
    container).

    Raises:
        ValueError: if OpenCV cannot open the file or it has no frame there.
    """
    capture = _open_video(path)
    count = 0
    try:
        for _ in range(first_frame):
            if not capture.grab():
                break
        while max_frames is None or count < max_frames:
            ok, frame = capture.read()
            if not ok:
                break
            count += 1
            yield frame
    finally:
        capture.release()
    if count == 0:
        raise ValueError(f"the video {path} has no decodable frame")


def _fps(path: Path) -> float:
    cv2 = require_cv2()
    capture = cv2.VideoCapture(str(path))
    try:
        fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
    finally:
        capture.release()
    return fps if math.isfinite(fps) and fps > 0 else 0.0


def analyse_clip(
    clip: Clip,
    models: Models,
    *,
    progress: Callable[[str, int], None] | None = None,
) -> pd.DataFrame:
    """One row per frame of ``clip`` with every model's output and the input features.

    Columns: ``clip, frame, width, height, payload_bytes``; per model ``<name>_count``,
    ``<name>_score`` (best box score, 0 without a box) and ``<name>_ms``; ``robot_box`` (tallest
    robot box over the frame height); the features ``sharpness``, ``brightness``,
    ``trigger_conf``, ``trigger_box``; ``thumb`` (the grey thumbnail as bytes) and
    ``boxes`` (JSON of every model's boxes, for reviewing disputed frames).

    Args:
        clip: the clip to analyse.
        models: the detectors to run.
        progress: called as ``progress(clip_name, frames_done)`` every 25 frames.
    """
    cv2 = require_cv2()
    rows: list[dict[str, Any]] = []
    for index, frame in enumerate(decode_frames(clip.path, clip.max_frames, clip.first_frame), start=clip.first_frame):
        work = to_working_frame(frame)
        gray = cv2.cvtColor(work, cv2.COLOR_BGR2GRAY)
        ok, jpeg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise ValueError(f"OpenCV could not encode frame {index} of {clip.name} as JPEG")
        row: dict[str, Any] = {
            "clip": clip.name,
            "frame": index,
            "width": int(frame.shape[1]),
            "height": int(frame.shape[0]),
            "payload_bytes": int(jpeg.size),
            "sharpness": sharpness(gray),
            "brightness": brightness(gray),
        }
        boxes: dict[str, list[list[float]]] = {}
        for model in (models.robot, models.trigger, models.cloud, *models.voters):
            found = model.detect(work)
            row[f"{model.name}_count"] = found.count
            row[f"{model.name}_score"] = found.best_score
            row[f"{model.name}_ms"] = 1000.0 * found.seconds
            boxes[model.name] = np.round(found.boxes, 1).tolist()
            if model is models.trigger:
                row["trigger_conf"] = 1.0 - math.exp(-found.best_score / _TRIGGER_SCALE)
                row["trigger_box"] = box_height_fraction(found.boxes, work.shape[0])
            if model is models.robot:
                row["robot_box"] = box_height_fraction(found.boxes, work.shape[0])
        row["thumb"] = np.clip(np.rint(thumbnail(gray)), 0, 255).astype(np.uint8).tobytes()
        row["boxes"] = json.dumps(boxes)
        rows.append(row)
        if progress is not None and len(rows) % 25 == 0:
            progress(clip.name, len(rows))
    table = pd.DataFrame(rows)
    table.attrs["fps"] = _fps(clip.path)
    return table


def _file_digest(path: Path) -> str:
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def analyse_clip_cached(
    clip: Clip,
    models: Models,
    cache_dir: str | Path | None,
    *,
    progress: Callable[[str, int], None] | None = None,
) -> pd.DataFrame:
    """:func:`analyse_clip`, reusing a cached table of the same clip file, frame cap and models.

    The cache file's name holds the clip file's SHA-256, the frame cap and
    :data:`ANALYSIS_VERSION`; its metadata holds the models' descriptions, which must match.
    """
    if cache_dir is None:
        return analyse_clip(clip, models, progress=progress)
    path = _cache_path(clip, cache_dir)
    described = json.dumps(models.describe(), sort_keys=True)
    if path.exists():
        import pyarrow.parquet as pq

        table = pq.read_table(path)
        meta = table.schema.metadata or {}
        if meta.get(b"models") == described.encode():
            frame = table.to_pandas()
            frame.attrs["fps"] = float(meta.get(b"fps", b"0"))
            return frame
    frame = analyse_clip(clip, models, progress=progress)
    write_cache(clip, models, cache_dir, frame)
    return frame


def _cache_path(clip: Clip, cache_dir: str | Path) -> Path:
    frames = f"{clip.first_frame}+{clip.max_frames or 'all'}"
    key = f"{clip.name}-{_file_digest(clip.path)[:16]}-{frames}-a{ANALYSIS_VERSION}"
    return Path(cache_dir) / f"{key}.parquet"


def write_cache(clip: Clip, models: Models, cache_dir: str | Path, frame: pd.DataFrame) -> Path:
    """Keep a clip's frames table in the build cache (what :func:`analyse_clip_cached` reads)."""
    from offbench.atomic import atomic_write

    described = json.dumps(models.describe(), sort_keys=True)

    def write(tmp: Path) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pandas(frame, preserve_index=False)
        meta = dict(table.schema.metadata or {})
        meta[b"models"] = described.encode()
        meta[b"fps"] = str(frame.attrs.get("fps", 0.0)).encode()
        pq.write_table(table.replace_schema_metadata(meta), tmp)

    return atomic_write(_cache_path(clip, cache_dir), write)
