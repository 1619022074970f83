"""Build time of the ``Video-v0`` bank (needs the ``video`` extra and the bundled clips).

Runs the same build as the shipped bank (the four catalogue clips, the committed hand labels) into
a temporary file and prints the wall time of the per-frame models for each clip, of the trace
cutting and of the whole build, with the load average and a reference workload of the same run
(the machine is shared). With ``--cache-dir`` a second run times only the cutting. It also checks
that the result equals the shipped bank::

    python benchmarks/bench_video_build.py
    python benchmarks/bench_video_build.py --cache-dir /tmp/video-cache
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from bench_video_models import reference_ms


def main() -> None:
    """Build the default bank, time it, compare with the shipped one."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache-dir", help="reuse per-frame model outputs kept here")
    args = parser.parse_args()

    import cv2
    import torch

    from offbench.envs.video.bank import TraceCutting
    from offbench.envs.video.builder import build_video_bank
    from offbench.envs.video.clips import DEFAULT_CLIP_WEIGHTS, DEFAULT_CLIPS
    from offbench.envs.video.scenario import default_bank_path, load_bank

    cv2.setNumThreads(1)
    labels = default_bank_path().parent / "hand_labels.csv"
    before = reference_ms()
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        report = build_video_bank(
            DEFAULT_CLIPS,
            labels=labels,
            out=Path(tmp) / "bank.parquet",
            cache_dir=args.cache_dir,
            cutting=TraceCutting(clip_weights=DEFAULT_CLIP_WEIGHTS),
        )
        total = time.perf_counter() - started
        analysis = sum(report.analysis_seconds.values())
        shipped = load_bank()
        same = all(
            torch.equal(getattr(report.bank, name), getattr(shipped, name))
            for name in ("label", "robot_pred", "robot_conf", "cloud_pred", "cloud_conf", "features", "embedding")
        )
    after = reference_ms()
    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; reference workload "
          f"{before:.0f} ms before, {after:.0f} ms after")
    print("| stage | seconds |")
    print("| --- | --- |")
    for clip, seconds in report.analysis_seconds.items():
        frames = int((report.frames["clip"] == clip).sum())
        where = " (read from the cache)" if args.cache_dir else ""
        print(f"| models on {clip} ({frames} frames){where} | {seconds:.1f} |")
    print(f"| cutting, calibration, embedding, writing | {total - analysis:.1f} |")
    print(f"| whole build | {total:.1f} |")
    print(f"identical to the shipped bank: {same}")


if __name__ == "__main__":
    main()
