"""Seed sharing (offbench.sharing): a seed-invariant policy runs once per grid, its other seeds copy
its table, and the tables are the ones running every seed gives."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from offbench.cells import Cell
from offbench.checking import check_cells
from offbench.contract import AlgoEntry, RegistrationError
from offbench.evaluation import EvalProtocol
from offbench.pipeline import run_grid
from offbench.registry import algo_registry, env_registry
from offbench.sharing import plan_sharing

LIDAR_TINY = {"drives": {"fit": 3, "train": 1, "val": 1, "test": 1}, "drive_steps": 60, "horizon": 20, "eval_stride": 20}
FACES_SMALL = {"num_traces": 40, "horizon": 40}
SMALL = {"Faces-v0": FACES_SMALL, "Faces-Staged-v0": FACES_SMALL, "Video-v0": {}, "Lidar-v0": LIDAR_TINY,
         "Lidar-Shared-v0": LIDAR_TINY}
BUILTIN_ENVS = sorted(e.id for e in env_registry.entries() if env_registry.source(e.id).builtin)
BUILTIN_ALGOS = [e for e in algo_registry.entries() if algo_registry.source(e.id).builtin]
INVARIANT = sorted(e.id for e in BUILTIN_ALGOS if e.seed_invariant)
PROTOCOL = EvalProtocol(num_traces=3, budget_fracs=(0.2, 1.0), trials=2)


@pytest.fixture(scope="module", autouse=True)
def cache(tmp_path_factory):
    """A cache directory of this module's own for the small LIDAR banks."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("OFFBENCH_CACHE_DIR", str(tmp_path_factory.mktemp("sharing-cache")))
        yield


def _cells(env_id, algos, seeds, **algo_options):
    return check_cells([Cell(env_id, a, seed=s, env_options=SMALL[env_id], algo_options=algo_options.get(a, {}),
                             protocol=PROTOCOL) for a in algos for s in seeds])


def _tables(outcomes):
    return pd.concat([pd.read_parquet(o.run_dir / "episodes.parquet") for o in outcomes], ignore_index=True)


def test_every_fixed_builtin_policy_but_random_declares_it_and_no_learner_does():
    learners = {e.id for e in BUILTIN_ALGOS if e.learns}
    stochastic = {e.id for e in BUILTIN_ALGOS if e.stochastic}
    assert stochastic == {"random"}
    assert set(INVARIANT) == {e.id for e in BUILTIN_ALGOS} - learners - stochastic
    assert "oracle" in INVARIANT and "calibrated" in INVARIANT


def test_a_learner_or_a_stochastic_policy_cannot_claim_it():
    with pytest.raises(RegistrationError, match="stochastic"):
        AlgoEntry(id="x", description="", build=lambda ctx: None, stochastic=True, reseed=lambda p, s: None,
                  seed_invariant=True)
    with pytest.raises(RegistrationError, match="learns"):
        AlgoEntry(id="x", description="", build=lambda ctx: None, train=lambda *a: {}, seed_invariant=True)
    with pytest.raises(RegistrationError, match="True or False"):
        AlgoEntry(id="x", description="", build=lambda ctx: None, seed_invariant="yes")


@pytest.mark.parametrize("env_id", BUILTIN_ENVS)
def test_the_claim_holds_on_every_scenario(env_id, tmp_path):
    """Every seed-invariant built-in policy, run on seeds 0 and 5 (no sharing), gives the same table
    but for its run id and seed: the claim that lets a grid copy it."""
    outcomes = run_grid(_cells(env_id, INVARIANT, (0, 5)), tmp_path, share_seeds=False)
    assert all(o.status == "ok" for o in outcomes), [o.error for o in outcomes if o.status != "ok"]
    assert not any(o.shared_from for o in outcomes)
    for algo in INVARIANT:
        first, second = (pd.read_parquet(o.run_dir / "episodes.parquet").drop(columns=["run_id", "seed"])
                         for o in outcomes if o.cell.algo == algo)
        pd.testing.assert_frame_equal(first, second, obj=f"{algo} on {env_id}")


def test_the_plan_groups_by_everything_but_the_seed():
    cells = [
        Cell("Faces-v0", "threshold", seed=2), Cell("Faces-v0", "threshold", seed=1),
        Cell("Faces-v0", "threshold", seed=3, algo_options={"step": 0.1}),
        Cell("Faces-v0", "threshold", seed=4, algo_options={"step": 0.1}),
        Cell("Faces-Staged-v0", "threshold", seed=3),
        Cell("Faces-v0", "random", seed=1), Cell("Faces-v0", "random", seed=2),
        Cell("Faces-v0", "ppo", seed=1), Cell("Faces-v0", "ppo", seed=2),
        Cell("Faces-v0", "no-such-policy", seed=1), Cell("Faces-v0", "no-such-policy", seed=2),
    ]
    # The lowest seed of a group is its source; other options, another env, a stochastic policy,
    # a learner and an unknown id are never copied.
    assert plan_sharing(cells) == {0: 1, 3: 2}


def test_a_grid_runs_it_once_and_its_tables_are_those_of_running_every_seed(tmp_path):
    algos, seeds = ("all-robot", "threshold", "oracle", "random"), (0, 1, 2)
    shared = run_grid(_cells("Faces-v0", algos, seeds), tmp_path / "shared", workers=2)
    every = run_grid(_cells("Faces-v0", algos, seeds), tmp_path / "every", share_seeds=False)
    assert all(o.status == "ok" for o in shared + every)
    pd.testing.assert_frame_equal(_tables(shared), _tables(every))
    for outcome in shared:
        run = json.loads((outcome.run_dir / "run.json").read_text())
        if outcome.cell.algo == "random" or outcome.cell.seed == 0:
            assert outcome.shared_from is None and "shared_from" not in run
        else:
            source = f"Faces-v0__{outcome.cell.algo}__seed0__"
            assert outcome.shared_from.startswith(source) and run["shared_from"]["run_id"] == outcome.shared_from
            assert run["config"]["seed"] == outcome.cell.seed and run["run_id"] == outcome.cell.run_id
            assert "train_s" not in run["timings"] and "eval_s" not in run["timings"]


def test_resume_skips_copies_and_recopies_a_damaged_one(tmp_path):
    cells = _cells("Faces-v0", ("threshold",), (0, 1, 2))
    first = run_grid(cells, tmp_path)
    assert [o.status for o in first] == ["ok", "ok", "ok"]
    assert [o.status for o in run_grid(cells, tmp_path)] == ["skipped"] * 3
    damaged = first[2].run_dir / "episodes.parquet"
    table = pd.read_parquet(damaged)
    table.loc[0, "return"] += 1.0
    table.to_parquet(damaged)
    again = run_grid(cells, tmp_path)
    assert [o.status for o in again] == ["skipped", "skipped", "ok"] and again[2].shared_from
    pd.testing.assert_frame_equal(pd.read_parquet(damaged).drop(columns=["run_id", "seed"]),
                                  pd.read_parquet(first[0].run_dir / "episodes.parquet").drop(columns=["run_id", "seed"]))


def test_a_failed_source_fails_its_copies_with_the_reason(tmp_path):
    # Unchecked cells with an out-of-range option: the source fails in its own run.
    cells = [Cell("Faces-v0", "threshold", seed=s, env_options=FACES_SMALL, algo_options={"threshold": 5.0},
                  protocol=PROTOCOL) for s in (0, 1)]
    source, copy = run_grid(cells, tmp_path)
    assert source.status == "failed" and "threshold" in source.error
    assert copy.status == "failed" and "seed 0's cell" in copy.error and "failed" in copy.error


def test_the_claim_check_tells_a_seeded_policy_apart(tmp_path):
    """The comparison above can fail: ``random`` (seeded by the cell) gives other tables on seeds 0 and 5."""
    outcomes = run_grid(_cells("Faces-v0", ("random",), (0, 5)), tmp_path, share_seeds=False)
    first, second = (pd.read_parquet(o.run_dir / "episodes.parquet").drop(columns=["run_id", "seed"]) for o in outcomes)
    assert not first.equals(second)


def test_the_cli_copies_by_default_and_runs_every_seed_with_no_share_seeds(tmp_path, capsys):
    from offbench.cli import main

    args = ["run", "--env", "Faces-v0", "--algo", "threshold", "--seeds", "0,1", "--num-traces", "2", "--trials", "1",
            "--budget-fracs", "0.5", "--workers", "1", "--no-report"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    out = capsys.readouterr().out
    assert out.count("copied from Faces-v0__threshold__seed0") == 1
    assert main([*args, "--out", str(tmp_path / "b"), "--no-share-seeds"]) == 0
    out = capsys.readouterr().out
    assert "copied from" not in out and out.count("Faces-v0__threshold__seed1") == 1
    tables = [pd.read_parquet(next((tmp_path / d).glob("Faces-v0__threshold__seed1*/episodes.parquet"))) for d in "ab"]
    pd.testing.assert_frame_equal(*tables)
    # The report counts a copy as a run of the tables, not as a run's time.
    assert main(["report", str(tmp_path / "a")]) == 0
    holdings = (tmp_path / "a" / "report" / "README.md").read_text()
    assert "- 4 finished runs," in holdings and "the wall times of the 3 runs add up to" in holdings
    assert "1 more run copied the table of a policy's first seed" in holdings


def test_share_seeds_must_be_a_bool(tmp_path):
    from offbench import api
    from offbench.grid import GridError

    with pytest.raises(GridError, match="share_seeds must be True or False"):
        api.run(envs=["Faces-v0"], algos=["threshold"], out=tmp_path, share_seeds="no")
