"""Build a recorded-video trace bank from clips: ``offbench traces build-video``.

:func:`build_video_bank` runs the whole build: every model on every frame of every clip
(:mod:`.analysis`, needs the ``video`` extra), the ground truth from the voters and a labels file
(:mod:`.labels`), then splits, confidences, embedding and traces (:mod:`.bank`), and writes the
bank in offbench's traces format with its provenance: the clips and frame ranges of every trace,
the version and file digest of every model, the licence of every input. The shipped bank of
``Video-v0`` is exactly::

    offbench traces build-video carphone bikes bigbuckbunny vtest --clip-weights carphone=2 \\
        --labels envs/video/data/hand_labels.csv --out envs/video/data/video_v0.parquet

:func:`register_cli` adds that subcommand to the ``offbench traces`` parser.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from offbench.envs.video.clips import DEFAULT_CLIPS, Clip, ClipNotFound, resolve_clip
from offbench.errors import one_line

# The CLI builds its parser with register_cli on every command; numpy, pandas and torch are
# imported only when a build runs.
if TYPE_CHECKING:
    import pandas as pd

    from offbench.envs.traces import TraceBank
    from offbench.envs.video.bank import SplitLayout, TraceCutting

__all__ = ["VideoBuildError", "BuildReport", "build_video_bank", "register_cli", "LABEL_METHOD"]

#: How the ground truth is made, as recorded in every bank.
LABEL_METHOD = (
    "label = number of faces at least 1/8 of the frame height tall (0, 1, 2+); three strong "
    "detectors vote (dlib MMOD CNN, dlib HOG upsampled once, YuNet): where all three agree that "
    "is the label, otherwise the labels file decides (hand-checked frames), and frames nobody "
    "checked take the majority vote and are counted as unchecked"
)


class VideoBuildError(ValueError):
    """A video bank build that cannot run (bad input, or the ``video`` extra is missing)."""


@dataclass
class BuildReport:
    """What a build did.

    Attributes:
        path: the bank file written.
        bank: the bank.
        frames: the labelled frames table (one row per analysed frame, without thumbnails).
        disputed: frames where the voters disagreed, with their label and its source.
        seconds: wall time of the whole build.
        analysis_seconds: wall time of the per-frame models per clip (0 when read from the cache).
        review_sheets: contact sheets written for unchecked disputed frames.
    """

    path: Path
    bank: TraceBank
    frames: pd.DataFrame
    disputed: pd.DataFrame
    seconds: float
    analysis_seconds: dict[str, float]
    review_sheets: list[Path]

    @property
    def unchecked(self) -> int:
        """Disputed frames that no labels file covered (their label is the majority vote)."""
        return int((self.frames["label_source"] == "majority").sum())

    def summary(self) -> str:
        """A few lines for the terminal."""
        stats = self.bank.provenance.get("statistics", {})
        lines = [
            f"wrote {self.bank.num_traces} traces x {self.bank.horizon} steps to {self.path} "
            f"({self.path.stat().st_size / 1024:.0f} KiB) in {self.seconds:.1f} s",
            f"frames: {len(self.frames)} from {self.frames['clip'].nunique()} clip(s); "
            f"voters disagreed on {len(self.disputed)}, of which {self.unchecked} are unchecked",
        ]
        for split, s in stats.items():
            shares = ", ".join(f"{x:.2f}" for x in s["class_share"])
            lines.append(
                f"  {split:<5} {s['traces']:>4} traces  classes [{shares}]  robot accuracy "
                f"{s['robot_accuracy']:.3f}  cloud accuracy {s['cloud_accuracy']:.3f}"
            )
        if self.review_sheets:
            lines.append(f"review sheets of unchecked frames: {self.review_sheets[0].parent}/")
        return "\n".join(lines)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _timing(frames: pd.DataFrame, names: list[str]) -> dict[str, dict[str, float]]:
    import numpy as np

    out = {}
    for name in names:
        ms = frames[f"{name}_ms"].to_numpy(np.float64)
        out[name] = {"mean_ms": float(ms.mean()), "median_ms": float(np.median(ms)), "frames": int(len(ms))}
    return out


def _check_labels(labels: pd.DataFrame, ranges: Mapping[str, tuple[int, int]], source: str) -> None:
    """Every label names a clip of the build and a frame it has (``ranges``: first and last frame)."""
    for row in labels.itertuples(index=False):
        if row.clip not in ranges:
            raise VideoBuildError(f"{source}: clip {row.clip!r} is not in this build (clips: {', '.join(ranges)})")
        first, last = ranges[row.clip]
        if not first <= row.frame <= last:
            raise VideoBuildError(
                f"{source}: clip {row.clip!r} has frames {first}..{last}, the labels name frame {row.frame}"
            )


def _check_output(out: Path, cache_dir: str | Path | None, review_dir: str | Path | None) -> None:
    """The bank file and the directories a build writes can be written, before anything runs."""
    if out.is_dir():
        raise VideoBuildError(f"--out {out} is a directory; give a file name such as {out / 'video_bank.parquet'}")
    for parent in (out.parent, *out.parent.parents):
        if parent.exists():
            if not parent.is_dir():
                raise VideoBuildError(f"--out {out}: {parent} is not a directory")
            break
    for flag, directory in (("--cache-dir", cache_dir), ("--review-dir", review_dir)):
        if directory is not None and Path(directory).exists() and not Path(directory).is_dir():
            raise VideoBuildError(f"{flag} {directory} exists and is not a directory")


def _frame_ranges(clips: Sequence[Clip], say: Callable[[str], None]) -> dict[str, tuple[int, int]]:
    """Open every clip and count its frames (no model runs): its first and last frame."""
    from offbench.envs.video.analysis import count_frames
    from offbench.envs.video.detectors import VideoExtraMissing

    ranges = {}
    for clip in clips:
        try:
            count = count_frames(clip.path, clip.max_frames, clip.first_frame)
        except VideoExtraMissing as exc:
            raise VideoBuildError(str(exc)) from None
        except ValueError as exc:
            raise VideoBuildError(f"clip {clip.name!r}: {exc}") from None
        ranges[clip.name] = (clip.first_frame, clip.first_frame + count - 1)
    say(f"{len(clips)} clip(s), {sum(b - a + 1 for a, b in ranges.values())} frames")
    return ranges


def build_video_bank(
    videos: Sequence[str | Path | Clip] = DEFAULT_CLIPS,
    labels: str | Path | None = None,
    out: str | Path = "video_bank.parquet",
    *,
    cache_dir: str | Path | None = None,
    review_dir: str | Path | None = None,
    layout: SplitLayout | None = None,
    cutting: TraceCutting | None = None,
    models: Any = None,
    progress: Callable[[str], None] | None = None,
) -> BuildReport:
    """Build a trace bank from video clips and write it in the traces format.

    Args:
        videos: clips: names from the catalogue (``carphone``, ``bikes``, ``bigbuckbunny``,
            ``vtest``), paths of video files, or :class:`Clip` objects (which carry a licence).
        labels: a labels file (``clip,frame,label[,note]``; the clip is the catalogue name or the
            video file's stem) whose labels win over the detectors' vote.
        out: the bank file to write.
        cache_dir: keep each clip's per-frame measurements here and reuse them (the models are the
            slow part; the cache is keyed on the clip file, the frame cap and the models).
        review_dir: write contact sheets of the disputed frames that no label covers here.
        layout: how frames are split (default :class:`SplitLayout`).
        cutting: how traces are cut (default :class:`TraceCutting`).
        models: the detectors (default :func:`.analysis.default_models`).
        progress: called with one line of progress text at a time.

    Returns:
        A :class:`BuildReport`.

    Every argument is checked, and every clip opened and its frames counted, before any model
    runs: a bad labels file, an unreadable clip, an output that cannot be written or a cutting the
    clips cannot give stops the build in the first seconds.

    Raises:
        VideoBuildError: for an unknown clip, a missing or unreadable file, a bad labels file
            (or one naming a clip or frame the build does not have), a clip name used twice, an
            output that is a directory, a cutting the clips cannot give, or a missing ``video``
            extra (one line each).
    """
    started = time.perf_counter()
    say = progress or (lambda text: None)
    try:
        clips = [resolve_clip(v) for v in videos]
    except ClipNotFound as exc:
        raise VideoBuildError(str(exc)) from None
    if not clips:
        raise VideoBuildError("no video given")
    names = [c.name for c in clips]
    if len(set(names)) != len(names):
        raise VideoBuildError(f"two clips share a name: {names}; rename a file or pass Clip objects")
    _check_output(Path(out), cache_dir, review_dir)
    # Imported after the checks that need none of them (pandas and torch take seconds to import).
    import pandas as pd

    from offbench.atomic import atomic_write_text
    from offbench.envs.video.bank import SplitLayout, TraceCutting, assemble_bank, check_cutting
    from offbench.envs.video.labels import ground_truth, read_labels

    label_table = None
    if labels is not None:
        try:
            label_table = read_labels(labels)
        except ValueError as exc:
            raise VideoBuildError(str(exc)) from None
    ranges = _frame_ranges(clips, say)
    if label_table is not None:
        _check_labels(label_table, ranges, str(labels))
    try:
        check_cutting({name: b - a + 1 for name, (a, b) in ranges.items()}, layout or SplitLayout(),
                      cutting or TraceCutting())
    except ValueError as exc:
        raise VideoBuildError(str(exc)) from None
    try:
        from offbench.envs.video.analysis import analyse_clip_cached, default_models
        from offbench.envs.video.detectors import VideoExtraMissing

        models = models or default_models()
    except ImportError as exc:
        raise VideoBuildError(one_line(exc, kind=False)) from None

    tables, seconds, fps = [], {}, {}
    for clip in clips:
        say(f"analysing {clip.name} ({clip.path.name})")
        clip_started = time.perf_counter()
        try:
            table = analyse_clip_cached(
                clip, models, cache_dir, progress=lambda name, n: say(f"  {name}: {n} frames")
            )
        except VideoExtraMissing as exc:
            raise VideoBuildError(str(exc)) from None
        seconds[clip.name] = time.perf_counter() - clip_started
        fps[clip.name] = float(table.attrs.get("fps", 0.0))
        tables.append(table)
    frames = pd.concat(tables, ignore_index=True)
    if label_table is not None:
        # Counted again on the frames analysed (a frame that demuxed but did not decode is missing).
        analysed = frames.groupby("clip")["frame"].agg(["min", "max"])
        _check_labels(label_table, {str(c): (int(r["min"]), int(r["max"])) for c, r in analysed.iterrows()}, str(labels))
    voter_columns = [f"{name}_count" for name in models.voter_names]
    frames = ground_truth(frames, voter_columns, label_table)
    disputed_mask = frames[voter_columns].clip(upper=2).nunique(axis=1) > 1
    disputed = frames.loc[disputed_mask, ["clip", "frame", *voter_columns, "label", "label_source"]]

    model_names = [models.robot.name, models.trigger.name, models.cloud.name, *(v.name for v in models.voters)]
    sources = frames["label_source"].value_counts().to_dict()
    provenance: dict[str, Any] = {
        "builder": "offbench.envs.video.builder.build_video_bank",
        "offbench_version": _offbench_version(),
        "contents": "derived numbers only (detector outputs, features, an 8-d embedding of a 32x24 "
        "thumbnail); no pixels",
        "clips": [
            {
                **c.to_dict(),
                "fps": fps[c.name],
                "frame_range": [c.first_frame, c.first_frame + int((frames["clip"] == c.name).sum()) - 1],
            }
            for c in clips
        ],
        "models": models.describe(),
        "label_method": LABEL_METHOD,
        "labels_file": None
        if labels is None
        else {"name": Path(labels).name, "sha256": _sha256(Path(labels)), "rows": int(len(label_table))},
        "label_sources": {str(k): int(v) for k, v in sources.items()},
        "disputed_frames": int(len(disputed)),
        "model_time_per_frame": _timing(frames, model_names),
        "jpeg_quality": _jpeg_quality(),
    }
    bank = assemble_bank(
        frames,
        layout=layout,
        cutting=cutting,
        robot=models.robot.name,
        cloud=models.cloud.name,
        provenance=provenance,
    )
    out = Path(out)
    bank.to_parquet(out)
    sheets: list[Path] = []
    if review_dir is not None:
        unchecked = frames[disputed_mask & (frames["label_source"] == "majority")]
        if len(unchecked):
            from offbench.envs.video.review import write_review_sheets

            sheets = write_review_sheets(unchecked, clips, review_dir, models.voter_names)
            listing = unchecked[["clip", "frame", *voter_columns, "label"]].to_csv(index=False)
            atomic_write_text(Path(review_dir) / "unchecked.csv", listing)
    kept = frames.drop(columns=["thumb"])
    return BuildReport(out, bank, kept, disputed, time.perf_counter() - started, seconds, sheets)


def _offbench_version() -> str:
    from offbench import __version__

    return __version__


def _jpeg_quality() -> int:
    from offbench.envs.video.analysis import JPEG_QUALITY

    return JPEG_QUALITY


# ------------------------------------------------------------------------------ CLI
def _split_sizes(args: Any) -> Mapping[str, int] | None:
    sizes = {k: getattr(args, k) for k in ("train", "val", "test") if getattr(args, k) is not None}
    for name, value in sizes.items():
        if value < 0:
            raise VideoBuildError(f"--{name} must be >= 0, got {value}")
    return sizes or None


def _segment(text: str) -> tuple[int, int]:
    try:
        low, high = (int(v) for v in text.split(","))
    except ValueError:
        raise VideoBuildError(f"--segment must look like SHORTEST,LONGEST (e.g. 8,24), got {text!r}") from None
    return low, high


def _clip_weights(text: str | None) -> dict[str, float] | None:
    if not text:
        return None
    weights = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        try:
            weights[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise VideoBuildError(f"--clip-weights must look like NAME=WEIGHT,... (e.g. carphone=2,vtest=1), got {text!r}")
    return weights


def _cmd_build_video(args: Any) -> int:
    from offbench.envs.video.bank import SplitLayout, TraceCutting

    try:
        layout = SplitLayout(block=args.block, guard=args.guard)
        cutting = TraceCutting(
            horizon=args.horizon,
            sizes=_split_sizes(args),
            segment=_segment(args.segment),
            clip_weights=_clip_weights(args.clip_weights),
            seed=args.seed,
        )
    except VideoBuildError:
        raise
    except ValueError as exc:
        raise VideoBuildError(str(exc)) from None
    report = build_video_bank(
        args.videos,
        labels=args.labels,
        out=args.out,
        cache_dir=args.cache_dir,
        review_dir=args.review_dir,
        layout=layout,
        cutting=cutting,
        progress=None if args.quiet else print,
    )
    print(report.summary())
    return 0


def register_cli(subparsers: Any) -> Any:
    """Add ``build-video`` to the ``offbench traces`` subcommands.

    Args:
        subparsers: the object ``add_subparsers()`` returned for ``offbench traces``.

    Returns:
        The new subparser (its ``func`` default runs the build and returns the exit status).
    """
    parser = subparsers.add_parser(
        "build-video",
        help="build a trace bank from video clips with real detectors (needs the video extra)",
        description="Run the robot model (Haar faces), the cloud model (dlib CNN) and the ground-truth "
        "voters on every frame, then cut train/val/test traces from disjoint frame ranges and write "
        "them in the traces format. VIDEO is a catalogue clip (carphone, bikes, bigbuckbunny, vtest) "
        "or a video file. Replay the result with --env-opt traces=BANK.parquet on Video-v0.",
    )
    parser.add_argument("videos", nargs="+", metavar="VIDEO", help="catalogue clip name or video file")
    parser.add_argument("--labels", metavar="LABELS.csv", help="labels file: clip,frame,label[,note]; wins over the vote")
    parser.add_argument("--out", required=True, metavar="BANK.parquet", help="the bank file to write")
    parser.add_argument("--cache-dir", help="reuse per-frame model outputs kept here")
    parser.add_argument("--review-dir", help="write contact sheets of disputed, unlabelled frames here")
    parser.add_argument("--seed", type=int, default=0, help="seed of the trace cutting (default: 0)")
    parser.add_argument("--horizon", type=int, default=80, help="steps per trace T (default: 80)")
    parser.add_argument("--segment", default="8,24", help="shortest,longest run of frames in a trace (default: 8,24)")
    parser.add_argument("--clip-weights", metavar="NAME=W,...", help="relative chance of each clip per segment (default: equal)")
    parser.add_argument("--block", type=int, default=30, help="frames per split block (default: 30)")
    parser.add_argument("--guard", type=int, default=3, help="frames dropped at both ends of a block (default: 3)")
    parser.add_argument("--train", type=int, help="training traces (default: 300)")
    parser.add_argument("--val", type=int, help="validation traces (default: 100)")
    parser.add_argument("--test", type=int, help="test traces (default: 100)")
    parser.add_argument("--quiet", action="store_true", help="print only the summary")
    parser.set_defaults(func=_cmd_build_video)
    return parser
