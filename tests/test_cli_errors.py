"""Bad input through the CLI: one line on stderr, exit status 2, no traceback, nothing written.

One subprocess runs the whole table through ``offbench.cli.main`` (importing torch once instead of
once per case), recording each case's exit status and stderr. The cases of the newer surfaces
(links, Mahimahi traces, link examples, LIDAR scan directories, the video builder, the Ray
executor) are grouped by the class of defect they once showed (:data:`CLASSES`); a few valid
inputs of those surfaces that once failed must now run (:data:`SOUND_CASES`).
``benchmarks/bench_robustness.py`` counts every class from these tables, and
:func:`make_fixtures` writes the files they read.
"""

from __future__ import annotations

import importlib.util
import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

LONG = "x" * 300

# (case id, arguments, expected fragment of the one-line message). "{tmp}" is the test's tmp dir.
CASES = [
    ("empty-algo", ["run", "--algo", ""], "--algo is empty"),
    ("empty-seeds", ["run", "--seeds", ""], "--seeds is empty"),
    ("empty-env", ["run", "--env", ""], "--env is empty"),
    ("empty-fracs", ["run", "--budget-fracs", ""], "--budget-fracs is empty"),
    ("empty-out", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--out", ""], "--out is empty"),
    ("empty-item", ["run", "--env", "Faces-v0,", "--algo", "all-robot"], "empty item"),
    ("empty-grid", ["run", "{tmp}/empty.toml"], "missing key(s) envs, algos"),
    ("bool-text", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "initial_cloud_label=no"], "must be true or false, got 'no'"),
    ("alpha-nan", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "alpha=nan"], "'alpha' must be a finite number"),
    ("beta-inf", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "beta=inf"], "'beta' must be a finite number"),
    ("threshold-nan", ["run", "--env", "Faces-v0", "--algo", "threshold", "--algo-opt", "threshold.threshold=nan"], "'threshold' must be a finite number"),
    ("time-limit-nan", ["run", "--env", "Faces-v0", "--algo", "ppo", "--time-limit", "nan"], "--time-limit must be a finite number"),
    ("grid-bool-trials", ["run", "{tmp}/bool_trials.toml"], "protocol.trials' must be an integer"),
    ("grid-bool-fracs", ["run", "{tmp}/bool_fracs.toml"], "protocol.budget_fracs' must be a list"),
    ("step-zero", ["run", "--env", "Faces-v0", "--algo", "threshold", "--algo-opt", "threshold.step=0"], "'step' must be a finite number in (0, 1]"),
    ("lr-text", ["run", "--env", "Faces-v0", "--algo", "ppo", "--algo-opt", "ppo.lr=fast"], "'lr' must be"),
    ("num-traces-float", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "num_traces=10.7"], "'num_traces' must be an integer"),
    ("grid-frames-text", ["run", "{tmp}/frames_text.toml"], "train.frames' must be an integer"),
    ("dup-fracs", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--budget-fracs", "0.5,0.5"], "--budget-fracs lists 0.5 twice"),
    ("dup-env", ["run", "--env", "Faces-v0,Faces-v0", "--algo", "all-robot"], "--env lists Faces-v0 twice"),
    ("dup-seeds", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--seeds", "1,1"], "--seeds lists 1 twice"),
    ("dup-grid-seeds", ["run", "{tmp}/dup_seeds.toml"], "'seeds' lists 3 twice"),
    ("huge-grid", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--seeds", ",".join(map(str, range(1200)))], "1,201 cells"),
    ("huge-sweep", ["run", "--env", "Faces-v0", "--algo", "threshold", "--algo-opt", "threshold.step=0.0001"], "10,001 candidates"),
    ("out-file", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--out", "{tmp}/a_file"], "exists and is not a directory"),
    ("out-devnull", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--out", "/dev/null"], "exists and is not a directory"),
    ("out-long", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--out", "{tmp}/" + LONG], "File name too long"),
    ("opt-seed", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "seed="], "--env-opt seed= has no value"),
    ("opt-seed-value", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "seed=3"], "'seed' cannot be set as an option"),
    ("opt-num-envs", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "num_envs=4"], "'num_envs' cannot be set as an option"),
    ("opt-split", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "split=train"], "'split' cannot be set as an option"),
    ("opt-privileged", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "privileged=true"], "'privileged' cannot be set as an option"),
    ("alpha-text", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "alpha=abc"], "'alpha' must be a finite number"),
    ("reward-table", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "reward={a=1}"], "'reward' must be one of"),
    ("traces-placeholder", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "traces=t_{name}.parquet"], "has the placeholder {name}"),
    ("traces-attr", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "traces={split.__class__}.parquet"], "has the placeholder {split.__class__}"),
    ("report-out-file", ["report", "{tmp}/results", "--out", "{tmp}/a_file"], "is an existing file"),
    ("report-missing", ["report", "{tmp}/no_results"], "not found"),
    ("export-out-dir", ["traces", "export", "Faces-v0", "--out", "{tmp}"], "is a directory"),
    ("evaluate-missing", ["evaluate", "{tmp}/no_run"], "is not a run directory"),
    ("unknown-env", ["run", "--env", "Face-v0", "--algo", "all-robot"], "did you mean Faces-v0"),
    ("unknown-algo", ["run", "--env", "Faces-v0", "--algo", "orcale"], "did you mean oracle"),
    ("frac-range", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--budget-fracs", "0.5,1.5"], "budget fraction 1.5 is outside (0, 1]"),
    ("workers-zero", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--workers", "0"], "--workers must be an integer >= 1 or auto, got 0"),
    ("frames-zero", ["run", "--env", "Faces-v0", "--algo", "ppo", "--frames", "0"], "--frames must be >= 1"),
    ("too-many-traces", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--num-traces", "500"], "asks for 500"),
    ("unknown-flag", ["run", "--frobnicate"], "unrecognized arguments"),
    ("grid-unknown-key", ["run", "{tmp}/unknown_key.toml"], "unknown key(s) envz"),
    ("grid-missing", ["run", "{tmp}/missing.toml"], "grid file not found"),
    ("algo-opt-shape", ["run", "--env", "Faces-v0", "--algo", "threshold", "--algo-opt", "step=0.1"], "must look like ALGO.key=value"),
    ("algo-opt-stray", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--algo-opt", "ppo.lr=0.1"], "algo_options given for ppo"),
]

# ------------------------------------------------------------------ the newer surfaces
RUN = ["run", "--num-traces", "1", "--trials", "1"]
FACES = [*RUN, "--env", "Faces-v0", "--algo", "all-robot"]
LIDAR = [*RUN, "--env", "Lidar-v0", "--algo", "all-robot", "--env-opt", "horizon=4"]
VIDEO = ["traces", "build-video", "{tmp}/video/square.avi"]
# Without --quiet: the builder's progress ("analysing CLIP") says whether a model ran.
VIDEO_SMALL = ["--horizon", "3", "--segment", "1,3", "--block", "3", "--guard", "0", "--train", "2", "--val", "1",
               "--test", "1"]
#: What a command prints on stdout once work has started: a clip analysed, a run that ran.
WORK_MARKERS = ("analysing ", "finished in ")


def _net(spec: str) -> list[str]:
    return ["--env-opt", f"network={spec}"]


SILENTLY_WRONG = "accepted and silently wrong"
FAILED_LATE = "accepted, failing only after work started"
INTERNAL = "an internal error on valid input"
HANG = "a hang"
UNCLEAR = "an unclear one-liner"
SMALLER = "smaller"
#: Cases that were answered well before these surfaces were hardened (kept as guards).
EARLIER = "earlier cases"
#: The defect classes, in the order the benchmark's table lists them.
CLASS_ORDER = (SILENTLY_WRONG, FAILED_LATE, INTERNAL, HANG, UNCLEAR, SMALLER)

NEW_CASES = [
    # Accepted and silently wrong: a latency that overflowed the int64 arrival step made every
    # answer instant; a timeout of 2**63 - 1 steps wrapped around; intensities outside 0-255.
    ("link-latency-overflow", [*FACES, *_net('{name="constant", compute_seconds=1e300}')],
     "option 'compute_seconds' must be a finite number in [0, 3600]", SILENTLY_WRONG),
    ("link-downlink-overflow", [*FACES, *_net('{name="wifi", downlink_seconds=1e18}')],
     "option 'downlink_seconds' must be a finite number in [0, 3600]", SILENTLY_WRONG),
    ("link-timeout-wraps", [*FACES, *_net('{name="constant", timeout_steps=9223372036854775807, loss="gilbert-elliott"}')],
     "option 'timeout_steps' must be an integer in [1, 1000000]", SILENTLY_WRONG),
    ("lidar-intensity-range", [*LIDAR, "--env-opt", "scans={tmp}/lidar_intensity"],
     "intensity (column 4) must lie in [0, 255]", SILENTLY_WRONG),
    ("lidar-negative-intensity", [*LIDAR, "--env-opt", "scans={tmp}/lidar_negative"],
     "intensity (column 4) must lie in [0, 255]", SILENTLY_WRONG),
    ("lidar-millimetres", [*LIDAR, "--env-opt", "scans={tmp}/lidar_millimetres"],
     "beyond 10000 m (coordinates are metres)", SILENTLY_WRONG),
    # Accepted, failing only after work started: every cell failed (sigma**2 overflowing a float,
    # capacities overflowing the bytes per step, a million robots exhausting memory); the video
    # builder checked its labels, its output and its second clip after analysing the first.
    ("link-sigma-overflow", [*FACES, *_net('{name="markov", sigma=1e200}')],
     "option 'sigma' must be a finite number in [0, 10]", FAILED_LATE),
    ("link-mbps-overflow", [*FACES, *_net('{name="constant", mbps=1e308}')],
     "option 'mbps' must be a finite number in (0, 1000000]", FAILED_LATE),
    ("link-robots-memory", [*FACES, *_net('{name="shared", robots=1000000}')],
     "option 'robots' must be an integer in [1, 32]", FAILED_LATE),
    ("lidar-simulation-too-large", [*LIDAR, "--env-opt", "drive_steps=1000000000"],
     "ask for 40,000,000,000 simulated scans, more than 1,000,000", FAILED_LATE),
    ("video-labels-unknown-clip", [*VIDEO, "--labels", "{tmp}/video/labels_unknown.csv", "--out", "{tmp}/video/b.parquet",
                                   *VIDEO_SMALL], "clip 'nosuch' is not in this build", FAILED_LATE),
    ("video-labels-frame-range", [*VIDEO, "--labels", "{tmp}/video/labels_range.csv", "--out", "{tmp}/video/b.parquet",
                                  *VIDEO_SMALL], "has frames 0..11, the labels name frame 50", FAILED_LATE),
    ("video-out-directory", [*VIDEO, "--out", "{tmp}/video", *VIDEO_SMALL], "is a directory", FAILED_LATE),
    ("video-second-clip-unreadable", [*VIDEO, "{tmp}/video/broken.avi", "--out", "{tmp}/video/b.parquet", *VIDEO_SMALL],
     "clip 'broken': OpenCV cannot open the video", FAILED_LATE),
    ("video-cache-dir-file", [*VIDEO, "--cache-dir", "{tmp}/a_file", "--out", "{tmp}/video/b.parquet", *VIDEO_SMALL],
     "--cache-dir", FAILED_LATE),
    ("video-weights-unknown-clip", [*VIDEO, "--clip-weights", "nosuch=2", "--out", "{tmp}/video/b.parquet", *VIDEO_SMALL],
     "clip_weights name clips not in the build", FAILED_LATE),
    ("video-weights-nan", [*VIDEO, "--clip-weights", "square=nan", "--out", "{tmp}/video/b.parquet", *VIDEO_SMALL],
     "clip weights must be finite numbers >= 0", FAILED_LATE),
    ("video-seed-negative", [*VIDEO, "--out", "{tmp}/video/b.parquet", *VIDEO_SMALL, "--seed", "-1"],
     "seed must be an integer in [0, 2**64)", FAILED_LATE),
    ("video-no-traces", [*VIDEO, "--out", "{tmp}/video/b.parquet", *VIDEO_SMALL, "--train", "0", "--val", "0", "--test", "0"],
     "no traces requested", FAILED_LATE),
    ("video-bank-too-large", [*VIDEO, "--out", "{tmp}/video/b.parquet", *VIDEO_SMALL, "--train", "100000", "--horizon", "80"],
     "more than the 2,000,000 a bank may hold", FAILED_LATE),
    ("video-split-without-runs", [*VIDEO, "--out", "{tmp}/video/b.parquet", *VIDEO_SMALL, "--segment", "5,9"],
     "has no run of 5 or more frames in any clip", FAILED_LATE),
    # Internal errors on input that has a one-line answer.
    ("link-examples-seconds-huge", ["traces", "link-examples", "--out", "{tmp}/examples", "--seconds", "1e300"],
     "--seconds must be a number in (0, 3600]", INTERNAL),
    # A hang: Ray retried an address where nothing listens for minutes, silently.
    ("ray-nothing-listens", [*FACES, "--executor", "ray", "--address", "127.0.0.1:{free_port}"],
     "no Ray cluster answers at 127.0.0.1:", HANG),
    ("ray-address-shape", [*FACES, "--executor", "ray", "--address", "nowhere"],
     "--address must be auto or HOST:PORT", HANG),
    # Unclear one-liners: the file and line, the option, a message that does not contradict itself.
    ("mahimahi-unicode-digit", [*FACES, *_net('{name="trace", path="{tmp}/superscript.mahi"}')],
     "superscript.mahi, line 3: expected a whole number of ms >= 0", UNCLEAR),
    ("mahimahi-time-overflow", [*FACES, *_net('{name="trace", path="{tmp}/overflow.mahi"}')],
     "overflow.mahi, line 2: time 99999999999999999999999 ms is beyond the largest", UNCLEAR),
    ("link-timeout-beyond-64-bits", [*FACES, *_net('{name="constant", timeout_steps=1180591620717411303424}')],
     "option 'timeout_steps' must be an integer in [1, 1000000]", UNCLEAR),
    ("option-beyond-64-bits", [*LIDAR, "--env-opt", "data_seed=1180591620717411303424"],
     "option 'data_seed' must be an integer >= 0 that fits in 64 bits", UNCLEAR),
    ("seeds-beyond-64-bits", [*FACES, "--seeds", "18446744073709551616"], "--seeds must be integers in [0, 2**64)", UNCLEAR),
    ("link-examples-key-overflow", ["traces", "link-examples", "--out", "{tmp}/examples", "--key", str(2**70)],
     "--key must be an integer in [0, 2**63 - 1]", UNCLEAR),
    ("lidar-labels-mixed-unknown", [*LIDAR, "--env-opt", "scans={tmp}/lidar_mixed_unknown"],
     "labels.csv, line 4: column 'label' must be a class 0..3 or its name", UNCLEAR),
    ("lidar-labels-empty", [*LIDAR, "--env-opt", "scans={tmp}/lidar_empty"], "labels.csv is empty", UNCLEAR),
    ("lidar-labels-header-only", [*LIDAR, "--env-opt", "scans={tmp}/lidar_header_only"],
     "labels.csv has a header but no rows", UNCLEAR),
    ("lidar-labels-bad-speed", [*LIDAR, "--env-opt", "scans={tmp}/lidar_bad_speed"],
     "labels.csv, line 3: column 'speed' must be a number of m/s >= 0, got '-3'", UNCLEAR),
    ("lidar-labels-missing-cloud", [*LIDAR, "--env-opt", "scans={tmp}/lidar_missing_cloud"],
     "labels.csv, line 3: point cloud 'nope.npy' not found", UNCLEAR),
    ("lidar-scan-table-empty", [*LIDAR, "--env-opt", "scans={tmp}/empty_scans.csv"], "empty_scans.csv", EARLIER),
    ("video-labels-empty", [*VIDEO, "--labels", "{tmp}/video/labels_empty.csv", "--out", "{tmp}/video/b.parquet",
                            *VIDEO_SMALL], "labels_empty.csv is empty", UNCLEAR),
    ("video-labels-bad-line", [*VIDEO, "--labels", "{tmp}/video/labels_bad.csv", "--out", "{tmp}/video/b.parquet",
                               *VIDEO_SMALL], "labels_bad.csv, line 3: column 'label' must hold non-negative integers",
     UNCLEAR),
    # Smaller: FFmpeg's own log line came before offbench's message.
    ("video-ffmpeg-line", ["traces", "build-video", "{tmp}/video/broken.mp4", "--out", "{tmp}/video/b.parquet",
                           *VIDEO_SMALL], "(moov atom not found)", SMALLER),
]
CASES += [case[:3] for case in NEW_CASES]
#: The class of defect each case of the newer surfaces once showed (the others: earlier cases).
CLASSES = {case[0]: case[3] for case in NEW_CASES}

#: Valid input of the newer surfaces that once failed, and must run: (id, arguments, class).
SOUND_CASES = [
    ("mahimahi-long-period", [*FACES, *_net('{name="trace", path="{tmp}/long_period.mahi"}')], INTERNAL),
    ("lidar-labels-mixed", [*LIDAR, "--env-opt", "scans={tmp}/lidar_mixed"], UNCLEAR),
]

#: Cases that need an optional part: skipped where it is missing.
NEEDS = {name: "cv2" for name, *_ in NEW_CASES if name.startswith("video-")}
NEEDS.update({name: "ray" for name, *_ in NEW_CASES if name.startswith("ray-")})
#: Environment of every case: Ray's connection wait cut from 30 s to 2 s.
CASE_ENV = {"OFFBENCH_RAY_CONNECT_SECONDS": "2", "OFFBENCH_NO_REPORT": "1"}


GRIDS = {
    "empty.toml": "",
    "bool_trials.toml": 'envs = ["Faces-v0"]\nalgos = ["all-robot"]\n[protocol]\ntrials = true\n',
    "bool_fracs.toml": 'envs = ["Faces-v0"]\nalgos = ["all-robot"]\n[protocol]\nbudget_fracs = [true]\n',
    "frames_text.toml": 'envs = ["Faces-v0"]\nalgos = ["ppo"]\n[train]\nframes = "lots"\n',
    "dup_seeds.toml": 'envs = ["Faces-v0"]\nalgos = ["all-robot"]\nseeds = [3, 3]\n',
    "unknown_key.toml": 'envz = ["Faces-v0"]\nalgos = ["all-robot"]\n',
}

DRIVER = textwrap.dedent(
    """
    import contextlib, io, json, os, sys, tempfile, traceback
    from offbench.cli import main

    cases = json.loads(sys.argv[1])
    os.chdir(sys.argv[2])
    results = {}
    for name, args in cases:
        err, out = io.StringIO(), io.StringIO()
        # What native code (FFmpeg inside OpenCV) prints on descriptor 2 counts as stderr too.
        with tempfile.TemporaryFile() as native:
            saved = os.dup(2)
            os.dup2(native.fileno(), 2)
            try:
                with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
                    rc = main(args)
            except BaseException:
                rc, err = "escaped", io.StringIO(traceback.format_exc())
            finally:
                os.dup2(saved, 2)
                os.close(saved)
            native.seek(0)
            printed = native.read().decode("utf-8", "replace")
        results[name] = [rc, printed + err.getvalue(), out.getvalue()]
    print(json.dumps(results))
    """
)


def _point_clouds(directory: Path, *, intensity: float = 100.0, scale: float = 1.0) -> list[dict]:
    """Five short drives of random point clouds (two fit drives, then train, val, test)."""
    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    rows = []
    for drive, split in enumerate(["fit", "fit", "train", "val", "test"]):
        for t in range(12):
            n = 3000
            az, el, r = rng.uniform(-np.pi, np.pi, n), rng.uniform(-0.26, 0.26, n), rng.uniform(2, 30, n)
            points = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el),
                               np.full(n, intensity)], 1) * np.array([scale, scale, scale, 1.0])
            name = f"d{drive}_{t:02d}.npy"
            np.save(directory / name, points.astype(np.float32))
            rows.append({"drive": drive, "t": t, "split": split, "label": (t // 3) % 4, "speed": 1.5, "file": name})
    return rows


def _labels_csv(directory: Path, rows: list[dict]) -> None:
    lines = ["drive,t,split,label,speed,file"] + [",".join(str(r[k]) for k in r) for r in rows]
    (directory / "labels.csv").write_text("\n".join(lines) + "\n")


def _write_video(path: Path) -> None:
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (160, 120))
    for k in range(12):
        frame = np.full((120, 160, 3), 40 if k >= 6 else 120, dtype=np.uint8)
        cv2.rectangle(frame, (10 + 8 * k, 30), (50 + 8 * k, 70), (250, 250, 250), -1)
        writer.write(frame)
    writer.release()


def free_port() -> int:
    """A TCP port of this machine where nothing listens (one was bound and let go)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def have(part: str) -> bool:
    """Whether an optional part (``cv2``, ``ray``) is installed."""
    return importlib.util.find_spec(part) is not None


def make_fixtures(tmp: Path) -> dict[str, str]:
    """Write every file the cases read under ``tmp``; return the placeholders to fill in besides ``{tmp}``."""
    for name, text in GRIDS.items():
        (tmp / name).write_text(text)
    (tmp / "a_file").write_text("not a directory")
    (tmp / "results").mkdir(exist_ok=True)
    # Mahimahi traces: "²" passes str.isdigit(); a time beyond int64; a valid trace of a huge period.
    (tmp / "superscript.mahi").write_text("0\n5\n\u00b2\n10\n", encoding="utf-8")
    (tmp / "overflow.mahi").write_text("0\n99999999999999999999999\n")
    (tmp / "long_period.mahi").write_text("0\n1000000000000\n")
    # LIDAR point-cloud directories.
    for name, kwargs in {"lidar_intensity": {"intensity": 1e6}, "lidar_negative": {"intensity": -50.0},
                         "lidar_millimetres": {"scale": 1000.0}}.items():
        _labels_csv(tmp / name, _point_clouds(tmp / name, **kwargs))
    rows = _point_clouds(tmp / "lidar_mixed")
    names = ("none", "static", "pedestrian", "vehicle")
    mixed = [dict(r, label=names[r["label"]] if i % 2 else r["label"]) for i, r in enumerate(rows)]
    _labels_csv(tmp / "lidar_mixed", mixed)
    small = tmp / "lidar_small"
    small_rows = _point_clouds(small)[:3]
    for name, lines in {
        "lidar_mixed_unknown": ["0,0,test,0,1.5,d0_00.npy", "0,1,test,static,1.5,d0_01.npy", "0,2,test,tree,1.5,d0_02.npy"],
        "lidar_bad_speed": ["0,0,test,0,1.5,d0_00.npy", "0,1,test,0,-3,d0_01.npy"],
        "lidar_missing_cloud": ["0,0,test,0,1.5,d0_00.npy", "0,1,test,0,1.5,nope.npy"],
        "lidar_header_only": [],
    }.items():
        directory = tmp / name
        directory.mkdir(exist_ok=True)
        for row in small_rows:
            (directory / row["file"]).write_bytes((small / row["file"]).read_bytes())
        (directory / "labels.csv").write_text("\n".join(["drive,t,split,label,speed,file", *lines]) + "\n")
    (tmp / "lidar_empty").mkdir(exist_ok=True)
    (tmp / "lidar_empty" / "labels.csv").write_text("")
    (tmp / "empty_scans.csv").write_text("")
    # The video builder's inputs.
    video = tmp / "video"
    video.mkdir(exist_ok=True)
    if have("cv2"):
        _write_video(video / "square.avi")
    (video / "broken.avi").write_text("not a video at all")
    (video / "broken.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    (video / "labels_unknown.csv").write_text("clip,frame,label\nsquare,1,0\nnosuch,2,1\n")
    (video / "labels_range.csv").write_text("clip,frame,label\nsquare,50,1\n")
    (video / "labels_empty.csv").write_text("")
    (video / "labels_bad.csv").write_text("clip,frame,label\nsquare,1,0\nsquare,2,many\n")
    return {"{free_port}": str(free_port())}


def case_arguments(args: list[str], tmp: Path, fills: dict[str, str], name: str) -> list[str]:
    """A case's arguments with its placeholders filled in, and a fresh --out for a run that names none."""
    out = []
    for arg in args:
        arg = arg.replace("{tmp}", str(tmp))
        for key, value in fills.items():
            arg = arg.replace(key, value)
        out.append(arg)
    if out[0] == "run" and "--out" not in out and not out[1].endswith(".toml"):
        out += ["--out", str(tmp / "out" / name)]
    return out


def run_cases(cases: list[tuple[str, list[str]]], tmp: Path, timeout: float = 1800) -> dict[str, list]:
    """Run cases through ``offbench.cli.main`` in one subprocess: ``{id: [exit status, stderr]}``."""
    done = subprocess.run(
        [sys.executable, "-c", DRIVER, json.dumps(cases), str(tmp)], capture_output=True, text=True, timeout=timeout,
        env={**os.environ, **CASE_ENV},
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli_errors")
    fills = make_fixtures(tmp)
    runnable = [(name, args) for name, args, _ in CASES if have(NEEDS.get(name, "json"))]
    cases = [(name, case_arguments(args, tmp, fills, name)) for name, args in runnable]
    return tmp, run_cases(cases, tmp)


@pytest.mark.parametrize("name,args,fragment", CASES, ids=[c[0] for c in CASES])
def test_bad_input_gives_one_line_and_exit_2(outcomes, name, args, fragment):
    if not have(NEEDS.get(name, "json")):
        pytest.skip(f"needs {NEEDS[name]}")
    tmp, results = outcomes
    rc, stderr, stdout = results[name]
    lines = stderr.strip().splitlines()
    assert "Traceback" not in stderr, stderr
    assert rc == 2, (rc, stderr)
    assert len(lines) == 1 and lines[0].startswith("offbench: error:"), stderr
    assert fragment in lines[0], lines[0]
    # Refused before any work: no cell ran, no clip was analysed, nothing was written.
    assert not any(marker in stdout for marker in WORK_MARKERS), stdout[-2000:]
    assert not (tmp / "out" / name).exists()
    if name.startswith("video-"):
        assert not (tmp / "video" / "b.parquet").exists()


@pytest.mark.slow
def test_valid_input_of_the_newer_surfaces_runs(tmp_path):
    """Input that once failed (a trace of a long period, labels mixing numbers and names) runs."""
    fills = make_fixtures(tmp_path)
    cases = [(name, case_arguments(args, tmp_path, fills, name)) for name, args, _ in SOUND_CASES]
    results = run_cases(cases, tmp_path)
    for name, _ in cases:
        rc, stderr, _ = results[name]
        assert rc == 0 and "Traceback" not in stderr, (name, rc, stderr[-2000:])
        assert list((tmp_path / "out" / name).glob("*__all-robot__seed0*/run.json")), name
