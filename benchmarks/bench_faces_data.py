"""Speed of building the Faces data and banks, and of fingerprinting a bank; prints the figures.

    python benchmarks/bench_faces_data.py

1. Generating the synthetic embeddings, fitting the robot's SVM and the ``svm-all`` cloud.
2. Building the 2,000-trace training bank from them (``generate_face_traces``).
3. ``TraceBank.digest()`` of that bank, beside a bare SHA-256 of the same tensor bytes (the floor).
4. Writing and reading the 100-trace test bank as a traces file.

Each figure is the best of ``--repeats`` runs; the load average is printed with them, since the
machine may be shared.
"""

from __future__ import annotations

import argparse
import hashlib
import tempfile
from pathlib import Path

from timing import best_of, load_average


def run(repeats: int) -> None:
    """Measure every figure (best of ``repeats``) and print one line each."""
    from offbench.envs.faces import (
        CloudSVM,
        FaceDataConfig,
        RobotModel,
        generate_face_embeddings,
        generate_face_traces,
    )
    from offbench.envs.traces import TraceBank

    print(f"before: {load_average()}")
    cfg = FaceDataConfig()
    data = generate_face_embeddings(cfg)
    robot = RobotModel.from_config(data, cfg)
    seconds = best_of(lambda: generate_face_embeddings(cfg), repeats)
    print(f"generate_face_embeddings (576 images): {seconds:.3f} s")
    seconds = best_of(lambda: RobotModel.from_config(data, cfg), repeats)
    print(f"RobotModel fit (220 images): {seconds:.3f} s")
    print(f"CloudSVM fit (288 images): {best_of(lambda: CloudSVM(data), repeats):.3f} s")

    def train_bank() -> TraceBank:
        return generate_face_traces(data, robot, split="train", num_traces=2000, seed=0)

    print(f"generate_face_traces, 2,000 x 80 steps: {best_of(train_bank, repeats):.3f} s")

    bank = train_bank()
    tensors = [bank.label, bank.robot_pred, bank.robot_conf, bank.cloud_pred, bank.cloud_conf,
               bank.features, bank.embedding, bank.trace_ids]
    size = sum(t.numel() * t.element_size() for t in tensors)

    def bare_sha256() -> str:
        h = hashlib.sha256()
        for t in tensors:
            h.update(t.contiguous().numpy().tobytes())
        return h.hexdigest()

    print(f"TraceBank.digest, 2,000-trace bank ({size / 1e6:.0f} MB): "
          f"{best_of(bank.digest, repeats):.3f} s (bare SHA-256 of the same bytes: "
          f"{best_of(bare_sha256, repeats):.3f} s)")

    test = generate_face_traces(data, robot, split="test", num_traces=100, seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "faces_test.parquet"
        seconds = best_of(lambda: test.to_parquet(path), repeats)
        print(f"TraceBank.to_parquet, 100 x 80 steps: {seconds:.3f} s")
        print(f"TraceBank.from_parquet, 100 x 80 steps: "
              f"{best_of(lambda: TraceBank.from_parquet(path), repeats):.3f} s")
    print(f"after: {load_average()}")



def main() -> None:
    """Parse the command line and run the benchmark on one torch thread (as a cell runs)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    from offbench.threads import torch_threads

    with torch_threads(1):
        run(args.repeats)


if __name__ == "__main__":
    main()
