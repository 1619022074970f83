"""Per-frame time of every model of the video scenario (needs the ``video`` extra).

Runs the robot model (Haar), the free trigger pass, the cloud model (dlib CNN) and the two
ground-truth voters on the first frames of each bundled clip, one OpenCV thread, and prints the
median and mean milliseconds per frame. The machine is shared, so it also times a fixed reference
workload (sorting a million floats five times, one thread) before and after, and prints the load
average, so that figures from a busy machine can be read against a quiet one::

    python benchmarks/bench_video_models.py --frames 20
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def reference_ms(repeats: int = 5) -> float:
    """Milliseconds of a fixed single-threaded numpy workload (the yardstick of this run)."""
    values = np.random.default_rng(0).random(1_000_000)
    started = time.perf_counter()
    for _ in range(repeats):
        np.sort(values, kind="quicksort")
    return 1000.0 * (time.perf_counter() - started)


def main() -> None:
    """Time each model per frame on each clip and print a Markdown table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="frames per clip (default: 20)")
    parser.add_argument("--clips", default="carphone,bikes,bigbuckbunny,vtest")
    args = parser.parse_args()

    import cv2

    from offbench.envs.video.analysis import decode_frames, default_models
    from offbench.envs.video.clips import bundled_clip
    from offbench.envs.video.detectors import to_working_frame

    cv2.setNumThreads(1)
    models = default_models()
    roster = [models.robot, models.trigger, models.cloud, *models.voters]
    before = reference_ms()
    rows = []
    for name in args.clips.split(","):
        clip = bundled_clip(name)
        frames = [to_working_frame(f) for f in decode_frames(clip.path, args.frames)]
        for model in roster:
            model.detect(frames[0])  # first call loads and allocates
            times = [model.detect(f).seconds * 1000.0 for f in frames]
            rows.append((name, f"{frames[0].shape[1]}x{frames[0].shape[0]}", model.name, model.role,
                         float(np.median(times)), float(np.mean(times)), len(times)))
    after = reference_ms()
    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; reference workload "
          f"{before:.0f} ms before, {after:.0f} ms after")
    print("| clip | working frame | model | role | median ms/frame | mean ms/frame | frames |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for clip, size, model, role, median, mean, count in rows:
        print(f"| {clip} | {size} | {model} | {role} | {median:.1f} | {mean:.1f} | {count} |")


if __name__ == "__main__":
    main()
