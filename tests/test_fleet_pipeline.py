"""Lidar-Fleet-v0 through the pipeline: registry, offbench run, resume, the fleet table, the bound,
the fleet leaderboard, and clear errors when the kinds of scenario and policy do not match."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from offbench.cli import main
from offbench.evaluation import EvalProtocol
from offbench.fleet_eval import FLEET_TABLE_COLUMNS, fleet_link_keys, fleet_schedule
from offbench.fleet_scores import FEASIBLE_LABEL, FleetScoreError, fleet_leaderboard
from offbench.fleets import algos_for, fleet_algo_registry, get_algo_entry, is_fleet
from offbench.registry import UnknownIdError, algo_registry

#: A tiny LIDAR fleet: 3 test traces of 20 steps, 2 robots.
TINY = {"drives": {"fit": 3, "train": 1, "val": 1, "test": 1}, "drive_steps": 60, "horizon": 20, "eval_stride": 20}
POLICIES = ["all-robot", "stream", "staggered", "periodic", "on-change", "budget-aware"]


def _grid(tmp_path, algos, out="r", seeds=(0, 1)) -> str:
    drives = ", ".join(f"{k} = {v}" for k, v in TINY["drives"].items())
    text = (
        f'envs = ["Lidar-Fleet-v0"]\nalgos = {json.dumps(algos)}\nseeds = {list(seeds)}\nout = "{tmp_path / out}"\n'
        "[protocol]\nnum_traces = 3\nbudget_fracs = [0.2, 1.0]\ntrials = 1\n"
        f"[env_options]\nrobots = 2\ndrive_steps = 60\nhorizon = 20\neval_stride = 20\ndrives = {{ {drives} }}\n"
    )
    path = tmp_path / "fleet.toml"
    path.write_text(text)
    return str(path)


@pytest.fixture(scope="module")
def fleet_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fleet")
    grid = _grid(tmp, POLICIES)
    assert main(["run", grid, "--quiet", "--no-report"]) == 0
    return tmp, grid


def _tables(root) -> pd.DataFrame:
    return pd.concat([pd.read_parquet(p) for p in sorted((root / "r").glob("*/episodes.parquet"))], ignore_index=True)


def test_fleet_kinds_live_in_their_own_registries() -> None:
    assert is_fleet("Lidar-Fleet-v0") and not is_fleet("Lidar-Shared-v0")
    assert algos_for("Lidar-Fleet-v0") is fleet_algo_registry and algos_for("Lidar-v0") is algo_registry
    assert {"all-robot", "bound", "staggered", "mappo", "ippo", "calibrated"} <= set(fleet_algo_registry.ids())
    # The same id means the robot alone on one kind and the robots alone on the other.
    assert get_algo_entry("Lidar-Fleet-v0", "all-robot") is not get_algo_entry("Lidar-v0", "all-robot")
    with pytest.raises(UnknownIdError, match="single-robot policy and Lidar-Fleet-v0 is a fleet"):
        get_algo_entry("Lidar-Fleet-v0", "dqn")
    with pytest.raises(UnknownIdError, match="fleet policy and Lidar-v0 is a single-robot"):
        get_algo_entry("Lidar-v0", "staggered")


def test_fleet_schedule_gives_every_robot_its_own_trace() -> None:
    protocol = EvalProtocol(num_traces=12, budget_fracs=(0.2, 0.5), trials=2)
    rows, fleets, fracs, budgets = fleet_schedule(protocol, robots=4, horizon=80)
    assert rows.shape == (24, 4)
    assert all(len(set(r)) == 4 for r in rows.tolist())  # no two robots of a fleet share a trace
    for i in range(4):  # every trace once per robot position and budget
        for b in (0.2, 0.5):
            assert sorted(rows[fracs == b, i].tolist()) == list(range(12))
    assert set(budgets.tolist()) == {16, 40}
    keys = fleet_link_keys(fleets, 0)
    assert bool((keys[0::2] == keys[1::2]).all())  # the same link for every budget of a fleet
    assert not bool((keys == fleet_link_keys(fleets, 1)).any())  # another trial, another link


def test_run_writes_robot_episode_tables_with_the_references(fleet_run) -> None:
    tmp, _ = fleet_run
    table = _tables(tmp)
    assert list(table.columns) == list(FLEET_TABLE_COLUMNS)
    assert set(table["algo"]) == {*POLICIES, "bound"}
    for _run_id, rows in table.groupby("run_id"):
        assert len(rows) == 3 * 2 * 2  # fleet episodes x robots
        assert all(sorted(r) == [0, 1] for r in rows.groupby("fleet_episode")["robot"].apply(list))
        assert (rows["decisions"] == 20).all()
        assert (rows["cloud_queries"] <= rows["budget"]).all()
        assert (rows["masked_actions"] == 0).all()
    bound = table[table["algo"] == "bound"]
    assert bound["fleet_bound"].notna().all() and table.loc[table["algo"] != "bound", "fleet_bound"].isna().all()


def test_no_fleet_policy_is_above_the_bound_on_any_fleet_episode(fleet_run) -> None:
    table = _tables(fleet_run[0])
    bound = table[table["algo"] == "bound"].groupby("fleet_episode")["fleet_bound"].first()
    fleet = table.groupby(["run_id", "fleet_episode"])["return"].sum().reset_index()
    assert (fleet["return"].to_numpy() <= bound.reindex(fleet["fleet_episode"]).to_numpy() + 1e-6).all()


def test_a_rerun_resumes_and_the_same_seed_gives_the_same_tables(fleet_run, tmp_path) -> None:
    tmp, grid = fleet_run
    before = _tables(tmp)
    assert main(["run", grid, "--quiet", "--no-report"]) == 0  # every cell skipped
    pd.testing.assert_frame_equal(before, _tables(tmp))
    fresh = _grid(tmp_path, ["periodic", "on-change"], seeds=(0,))
    assert main(["run", fresh, "--quiet", "--no-report"]) == 0
    again = _tables(tmp_path)
    for algo in ("periodic", "on-change", "all-robot", "bound"):
        a = before[(before["algo"] == algo) & (before["seed"] == 0)].drop(columns="run_id").reset_index(drop=True)
        b = again[again["algo"] == algo].drop(columns="run_id").reset_index(drop=True)
        pd.testing.assert_frame_equal(a, b)


def test_the_report_has_a_fleet_leaderboard_between_all_robot_and_the_bound(fleet_run) -> None:
    tmp, _ = fleet_run
    out = tmp / "report"
    assert main(["report", str(tmp / "r"), "--out", str(out)]) == 0
    text = (out / "leaderboard.md").read_text()
    assert "## Fleets" in text and FEASIBLE_LABEL in text and "staggered" in text
    [block] = fleet_leaderboard(_tables(tmp), reps=200)
    # Each robot's answer delays, for the policies whose robots received answers.
    assert "| policy | robot 0 | robot 1 |" in text
    assert list(block.robot_delays.columns) == [0, 1] and "stream" in block.robot_delays.index
    assert "all-robot" not in block.robot_delays.index and (block.robot_delays.dropna(how="all") >= 0).all().all()
    rows = block.table.set_index("algo")
    assert rows.loc["all-robot", "iqm"] == pytest.approx(0.0) and rows.loc["bound", "iqm"] == 1.0
    # The order of the scores is the order of mean fleet returns.
    scored = block.table.dropna(subset=["iqm"])
    assert list(scored.sort_values("iqm", ascending=False)["algo"]) == list(
        scored.sort_values("mean_fleet_return", ascending=False)["algo"])
    assert rows.loc[FEASIBLE_LABEL, "iqm"] <= 1.0



def test_a_scenario_at_several_fleet_sizes_gets_a_scaling_figure(fleet_run, tmp_path) -> None:
    """The same grid at 3 robots beside the 2-robot runs: two blocks, each scored against its own
    references, and one scaling table and figure over the fleet sizes."""
    import shutil

    from offbench.report.fleet import scaling_groups

    tmp, grid = fleet_run
    shutil.copytree(tmp / "r", tmp_path / "r")
    assert main(["run", grid, "--out", str(tmp_path / "r"), "--env-opt", "robots=3", "--seeds", "0",
                 "--algo", "all-robot,bound,staggered", "--quiet", "--no-report"]) == 0
    blocks = fleet_leaderboard(_tables(tmp_path), reps=100)
    assert sorted(int(b.table["robots"].max()) for b in blocks) == [2, 3]
    [group] = scaling_groups(blocks)
    assert sorted(set(group.scores["robots"])) == [2, 3] and group.env_id == "Lidar-Fleet-v0"
    staggered = group.scores[group.scores["algo"] == "staggered"]
    assert len(staggered) == 2 and staggered["mean_robot_return"].notna().all()
    out = tmp_path / "report"
    assert main(["report", str(tmp_path / "r"), "--out", str(out)]) == 0
    text = (out / "leaderboard.md").read_text()
    assert "by fleet size" in text and "| policy | 2 robots | 3 robots |" in text
    figure = out / f"{group.slug}.png"
    assert figure.read_bytes()[:4] == b"\x89PNG" and figure.name in text

def _fake(returns: dict[str, list[float]], bound: list[float]) -> pd.DataFrame:
    rows = []
    for algo, values in returns.items():
        for episode, value in enumerate(values):
            for robot in (0, 1):
                rows.append({"run_id": algo, "env_id": "Lidar-Fleet-v0", "env_config": "", "protocol": "p",
                             "algo": algo, "seed": 0, "fleet_episode": episode, "robot": robot,
                             "return": value / 2, "cloud_answers": robot, "cloud_queries": 1, "lost_requests": 0,
                             "mean_cloud_delay": 1.0, "decisions": 10,
                             "fleet_bound": bound[episode] if algo == "bound" else np.nan})
    return pd.DataFrame(rows)


def test_the_leaderboard_refuses_a_policy_above_the_bound_and_missing_references() -> None:
    with pytest.raises(FleetScoreError, match="above its bound"):
        fleet_leaderboard(_fake({"all-robot": [-10, -10], "bound": [-2, -2], "x": [-1, -5]}, [-1.5, -1]), reps=50)
    with pytest.raises(FleetScoreError, match="no bound runs"):
        fleet_leaderboard(_fake({"all-robot": [-10, -10], "x": [-1, -5]}, [0, 0]), reps=50)


def test_the_fleet_score_keeps_the_order_of_mean_returns() -> None:
    # x gains little on one episode and loses much on the other: its mean is below all-robot's,
    # so its score is below 0 even though it beats all-robot on one episode of two.
    frame = _fake({"all-robot": [-10, -100], "bound": [-5, -5], "x": [-9, -120], "y": [-8, -90]}, [0, 0])
    rows = fleet_leaderboard(frame, reps=50)[0].table.set_index("algo")
    assert rows.loc["x", "iqm"] == pytest.approx((-64.5 - -55) / (0 - -55))
    assert rows.loc["y", "iqm"] > 0 > rows.loc["x", "iqm"]


@pytest.mark.parametrize("args, fragment", [
    (["--env", "Lidar-Fleet-v0", "--algo", "dqn"], "dqn' is a single-robot policy"),
    (["--env", "Lidar-v0", "--algo", "mappo"], "mappo' is a fleet policy"),
    (["--env", "Lidar-Fleet-v0", "--algo", "all-robot", "--env-opt", "robots=1"], "robots"),
    (["--env", "Lidar-Fleet-v0", "--algo", "mappo", "--algo-opt", "mappo.epochs=zero"], "epochs"),
])
def test_mismatched_kinds_and_bad_options_are_refused_in_one_line(tmp_path, capsys, args, fragment) -> None:
    assert main(["run", *args, "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and "Traceback" not in err and len(err.splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_a_fleet_learner_trains_and_is_evaluated_through_the_pipeline(tmp_path) -> None:
    grid = _grid(tmp_path, ["mappo"], seeds=(0,))
    opts = ["--algo-opt", "mappo.frames=64", "--algo-opt", "mappo.num_envs=2", "--algo-opt", "mappo.rollout=8"]
    assert main(["run", grid, "--quiet", "--no-report", *opts]) == 0
    [run_dir] = [p for p in (tmp_path / "r").iterdir() if "mappo" in p.name]
    run = json.loads((run_dir / "run.json").read_text())
    assert run["status"] == "ok" and run["train"]["frames"] >= 64
    assert (run_dir / "policy.pt").exists()
    curve = pd.read_csv(run_dir / "train.csv")
    assert {"frames", "mean_return"} <= set(curve.columns) and len(curve) >= 1
    from offbench.pipeline import reevaluate

    new, stored = reevaluate(run_dir)
    pd.testing.assert_frame_equal(new.reset_index(drop=True), stored.reset_index(drop=True), check_like=True)


def test_a_grid_files_options_for_a_policy_left_out_by_algo_do_not_apply(tmp_path, capsys) -> None:
    """benchmarks/grids/fleet.toml gives mappo's studied settings; `--algo staggered` on it runs
    staggered alone, while an option given on the command line for a policy not run is refused."""
    grid = _grid(tmp_path, ["all-robot", "bound", "staggered", "mappo"], seeds=(0,))
    with open(grid, "a") as handle:
        handle.write("[algo_options.mappo]\nlr = 0.0005\n")
    assert main(["run", grid, "--algo", "staggered", "--quiet", "--no-report"]) == 0
    assert not any("mappo" in p.name for p in (tmp_path / "r").iterdir())
    capsys.readouterr()
    assert main(["run", grid, "--algo", "staggered", "--algo-opt", "mappo.lr=0.001", "--quiet", "--no-report"]) == 2
    assert "algo_options given for mappo, which the grid does not run" in capsys.readouterr().err
