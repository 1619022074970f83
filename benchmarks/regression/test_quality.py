"""The slow regression benchmark (run by hand, not in CI): the score of every learner after a fixed budget.

    python -m pytest benchmarks/regression/test_quality.py --benchmark-json=.benchmarks/slow.json
    python -m benchmarks.regression.compare .benchmarks/slow.json

Every learning algorithm of the registry is trained on Faces-v0 with seed 0 for its quality
budget (:data:`QUALITY_FRAMES` for the built-in learners, a plugin learner's quick budget,
``AlgoEntry.quick_frames``) and evaluated on the paper's protocol (2,000 paired episodes);
``quality_score[<algo>]`` is its score, the normalised mean return over those episodes.
The time limit is raised (``--time-limit 3600``) so that only the frame budget ends training.
Training is seeded, so on one machine the score is the same on every run (the compare table then
says ``same``); another machine (other float rounding, other library builds) can train a
different policy from the same seed, which is what the tolerances allow for. pytest-benchmark's
time of each cell (training and evaluation) is shown, not judged: it depends on the machine's
load, the frame budget does not.
"""

from __future__ import annotations

from pathlib import Path

import pytest

import offbench
from offbench.grid import quick_train
from offbench.registry import REFERENCE_IDS, algo_registry
from offbench.results import read_run

from .measure import load_average, record
from .metrics import Measurement, Tolerance

QUALITY_ENV = "Faces-v0"
QUALITY_SEED = 0
#: Training seconds allowed, far above what the quick budget needs (dqn, the slowest learner,
#: took about 500 s on a 2-core machine shared with eight other jobs): the learners' own 600 s cap
#: could otherwise cut a run short on a busy machine, and the score would then depend on the load.
TIME_LIMIT = 3600.0
#: Frames each built-in learner trains for here: their quick budgets before 2026-12-24. The quick
#: budgets are now short runs sized for the default benchmark's 20 minutes, at which the LSTM
#: learners' Faces-v0 score moves with the seed by up to 0.9 (a2c-lstm 700,000 frames: -0.447 /
#: 0.224 / 0.474), so no tolerance there could tell a regression from another machine's rounding;
#: at these budgets seeds 0-2 spread over at most 0.025 (docs/ci.md). A learner not named here
#: (a plugin) trains for its own quick budget.
QUALITY_FRAMES = {"a2c-lstm": 2_700_000, "dqn": 1_000_000, "ppo": 1_000_000, "ppo-lstm": 2_500_000}
#: Default tolerance of a new learner's baseline entry (docs/ci.md explains per-learner choices).
SCORE_TOLERANCE = Tolerance(absolute=0.1)


@pytest.fixture(scope="module")
def results_dir(tmp_path_factory) -> Path:
    """One results directory for every learner, with the references of the score run first."""
    out = tmp_path_factory.mktemp("quality")
    result = offbench.run(envs=[QUALITY_ENV], algos=list(REFERENCE_IDS), seeds=[QUALITY_SEED], out=out)
    assert result.ok, [o.error for o in result.failed]
    return out


def quality_frames(algo: str) -> int:
    """The frames ``algo`` trains for in this benchmark: :data:`QUALITY_FRAMES`, else its quick budget."""
    return QUALITY_FRAMES.get(algo) or quick_train(algo_registry.get(algo))["frames"]


@pytest.mark.parametrize("algo", [entry.id for entry in algo_registry.entries() if entry.learns])
def test_quality_score(benchmark, algo: str, results_dir: Path) -> None:
    """The score (normalised mean return) after the learner's quality budget, on a fixed env and seed."""
    benchmark.group = "quality"
    load_before = load_average()
    frames = quality_frames(algo)
    result = benchmark.pedantic(
        offbench.run,
        kwargs=dict(envs=[QUALITY_ENV], algos=[algo], seeds=[QUALITY_SEED], frames=frames, time_limit=TIME_LIMIT,
                    out=results_dir),
        rounds=1, iterations=1,
    )
    assert result.ok, [o.error for o in result.failed]
    outcome = next(o for o in result.outcomes if o.cell.algo == algo)
    run = read_run(outcome.run_dir)
    train, budget = run["train"], run["train_budget"]
    assert budget["frames"] == frames
    # Training stops at its time limit only once the limit has passed; a run cut short that way
    # would score what this machine managed to train, not what the frame budget gives.
    assert train["seconds"] < TIME_LIMIT, (
        f"{algo} hit the {TIME_LIMIT:.0f} s time limit after {train['frames']} frames: the score would "
        "depend on this machine's speed"
    )
    table = offbench.summary(result.episodes)
    row = table[table["algo"] == algo].iloc[0]
    record(benchmark, Measurement(
        name=f"quality_score[{algo}]", group="quality", value=round(float(row["score"]), 4),
        direction="higher", unit=f"normalised mean return on {QUALITY_ENV}, seed {QUALITY_SEED}, {frames:,} frames",
        tolerance=SCORE_TOLERANCE,
        detail={"env": QUALITY_ENV, "seed": QUALITY_SEED, "episodes": int(row["episodes"]),
                "mean_return": round(float(row["mean_return"]), 3), "train_frames": train["frames"],
                "train_s": train["seconds"], "frames_per_s": train["frames_per_s"],
                "figure": f"{train['frames']:,} frames in {train['seconds']:.0f} s",
                "load_average": {"before": load_before, "after": load_average()}},
    ))
