"""``offbench report`` and ``load_results``: the leaderboard's numbers, the blocks, what is left out,
masked actions, training budgets, learning curves, link scenarios, the page, and bad input."""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
import sys
import zlib
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from offbench import __version__
from offbench.cli import main
from offbench.evaluation import EvalProtocol
from offbench.pipeline import Cell, run_grid
from offbench.report import ReportError, write_report
from offbench.report.analysis import analyse
from offbench.report.curves import SeedCurve, aggregate_curves, read_curve
from offbench.report.document import NOTHING_LEFT_OUT
from offbench.report.links import capacity_of, link_summary
from offbench.results import ResultsError, load_episodes, load_results
from offbench.scores import summary_table
from offbench.stats import interquartile_mean

TINY = EvalProtocol(num_traces=4, budget_fracs=(0.2, 1.0), trials=2)
ENVS = ("Faces-v0", "Faces-Staged-v0")
SEEDS = {"random": (0, 1), "all-cloud": (0, 1), "all-robot": (0,), "oracle": (0,)}
REPS = 200
BROKEN = "Faces-v0__broken__seed0"
STRAY = "stray-copy"


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> Path:
    """A small real results directory, plus a failed run, a stray table and a learning curve."""
    root = tmp_path_factory.mktemp("results")
    cells = [Cell(env, algo, seed=seed, protocol=TINY) for env in ENVS for algo, seeds in SEEDS.items() for seed in seeds]
    outcomes = run_grid(cells, root)
    assert all(o.status == "ok" for o in outcomes), [o.error for o in outcomes]
    broken = root / BROKEN
    broken.mkdir()
    (broken / "run.json").write_text(json.dumps({"run_id": BROKEN, "status": "failed", "error": "RuntimeError: boom\ntrace"}))
    # An episodes table copied without its run.json: it must be listed, not read.
    (root / STRAY).mkdir()
    shutil.copy(next(root.glob("Faces-v0__random__seed0*")) / "episodes.parquet", root / STRAY / "episodes.parquet")
    curve = pd.DataFrame({"frames": [1000, 2000, 3000], "wall_time": [1.0, 2.0, 3.0], "mean_return": [-400.0, np.nan, -250.0]})
    curve.to_csv(next(root.glob("Faces-v0__random__seed0*")) / "train.csv", index=False)
    return root


@pytest.fixture(scope="module")
def report(results, tmp_path_factory) -> Path:
    return write_report(results, tmp_path_factory.mktemp("report"), seed=0, reps=REPS)


def _copy(results: Path, tmp_path: Path, keep=lambda name: True) -> Path:
    """A copy of the results directory with only the run directories ``keep`` accepts (no failed or stray run)."""
    out = tmp_path / "copy"
    out.mkdir()
    for run in results.iterdir():
        if run.is_dir() and run.name not in (BROKEN, STRAY) and keep(run.name):
            shutil.copytree(run, out / run.name)
    return out


def _plain(text: str) -> str:
    """``text`` without the TINY protocol in block titles (every block of the main fixture has it)."""
    return text.replace(f", protocol {TINY.label}", "")


def _sections(markdown: str) -> dict[str, list[dict[str, str]]]:
    """The first table under each heading, as rows of ``{column: cell}``."""
    tables: dict[str, list[dict[str, str]]] = {}
    heading, lines = None, []

    def flush() -> None:
        if heading is not None and lines and heading not in tables:
            header = [c.strip() for c in lines[0].strip("|").split(" | ")]
            rows = [[c.strip() for c in line.strip().strip("|").split(" | ")] for line in lines[2:]]
            tables[heading] = [dict(zip(header, row)) for row in rows]

    for line in markdown.splitlines() + [""]:
        if line.startswith("#"):
            flush()
            # Blocks of a non-default protocol carry it in their title; the main fixture's is TINY.
            heading, lines = _plain(line.lstrip("#").strip()), []
        elif line.startswith("|"):
            lines.append(line)
        elif lines:
            flush()
            lines = []
    return tables


def _by_policy(rows: list[dict[str, str]]) -> dict[str, dict[str, str]]:
    return {row["policy"]: row for row in rows}


def _section(markdown: str, heading: str) -> str:
    return markdown.split(f"## {heading}\n")[1].split("\n## ")[0]


def _ci(cell: str) -> tuple[float, float, float]:
    point, low, high = (float(v) for v in cell.replace("[", "").replace("]", "").replace(",", "").split())
    return point, low, high


# -------------------------------------------------------------- synthetic results
def _protocol(num_traces: int = 4, fracs: tuple[float, ...] = (0.5,), trials: int = 1) -> dict:
    return {"num_traces": num_traces, "budget_fracs": list(fracs), "trials": trials}


def _write_run(root: Path, env_id: str, algo: str, returns, *, seed: int = 0, env_options: dict | None = None,
               protocol: dict | None = None, protocol_label: str | None = None, columns: dict | None = None,
               run: dict | None = None, name: str | None = None) -> Path:
    """A run directory written by hand: run.json and an episodes table with the given returns."""
    protocol = protocol or _protocol()
    env_config = json.dumps(env_options, sort_keys=True, separators=(",", ":")) if env_options else ""
    run_id = name or f"{env_id}__{algo}__seed{seed}__{zlib.crc32((env_config + json.dumps(protocol)).encode()):08x}"
    n = protocol["num_traces"] * len(protocol["budget_fracs"]) * protocol["trials"]
    returns = np.resize(np.asarray(returns, dtype=float), n)
    per_trial = protocol["num_traces"] * len(protocol["budget_fracs"])
    index = np.arange(n)
    frame = pd.DataFrame({
        "run_id": run_id, "env_id": env_id, "env_config": env_config, "algo": algo, "seed": seed,
        "episode": index, "trial": index // per_trial,
        "trace_id": (index % per_trial) // len(protocol["budget_fracs"]),
        "budget_frac": np.asarray(protocol["budget_fracs"], dtype=float)[index % len(protocol["budget_fracs"])],
        "return": returns, "loss_term": returns * 0.6, "cost_term": returns * 0.4,
        "cloud_queries": 2.0, "accuracy": 0.8,
    })
    if protocol_label is not None:
        frame["protocol"] = protocol_label
    for key, values in (columns or {}).items():
        frame[key] = values
    run_dir = root / run_id
    run_dir.mkdir(parents=True)
    frame.to_parquet(run_dir / "episodes.parquet", index=False)
    record = {"run_id": run_id, "status": "ok",
              "config": {"env_id": env_id, "env_options": env_options or {}, "algo": algo, "seed": seed,
                         "protocol": protocol, "algo_options": {}},
              "env": {"env_id": env_id, "horizon": 80}, **(run or {})}
    (run_dir / "run.json").write_text(json.dumps(record))
    return run_dir


def _references(root: Path, env_id: str = "Toy-v0", **kw) -> list[Path]:
    return [_write_run(root, env_id, "all-robot", [-100.0], **kw), _write_run(root, env_id, "oracle", [0.0], **kw)]


# ----------------------------------------------------------------------- loading
def test_load_results_keeps_sound_runs_and_says_what_it_left_out(tmp_path):
    refs = _references(tmp_path)
    good = _write_run(tmp_path, "Toy-v0", "x", [-50.0])
    # An orphan table, a truncated one, one with too few rows, one with another run's id,
    # an unreadable run.json, a run still marked running, a failed run and a duplicate run id.
    (tmp_path / "orphan").mkdir()
    shutil.copy(good / "episodes.parquet", tmp_path / "orphan" / "episodes.parquet")
    torn = _write_run(tmp_path, "Toy-v0", "torn", [-50.0])
    data = (torn / "episodes.parquet").read_bytes()
    (torn / "episodes.parquet").write_bytes(data[: len(data) // 2])
    short = _write_run(tmp_path, "Toy-v0", "short", [-50.0])
    pd.read_parquet(short / "episodes.parquet").head(2).to_parquet(short / "episodes.parquet", index=False)
    other = _write_run(tmp_path, "Toy-v0", "other", [-50.0])
    frame = pd.read_parquet(other / "episodes.parquet").assign(run_id="someone-else")
    frame.to_parquet(other / "episodes.parquet", index=False)
    garbled = _write_run(tmp_path, "Toy-v0", "garbled", [-50.0])
    (garbled / "run.json").write_text("{not json")
    running = _write_run(tmp_path, "Toy-v0", "running", [-50.0], run={"status": "running"})
    (tmp_path / "failed").mkdir()
    (tmp_path / "failed" / "run.json").write_text(json.dumps({"run_id": "failed", "status": "failed", "error": "boom\nmore"}))
    twin = tmp_path / "nested" / "twin"
    shutil.copytree(good, twin)

    results = load_results(tmp_path)
    assert sorted(results.runs) == sorted(p.name for p in [*refs, good])
    assert set(results.episodes["algo"]) == {"all-robot", "oracle", "x"}
    assert results.run_dirs[good.name] == good and results.runs[good.name]["status"] == "ok"
    assert [r["run_id"] for r in results.failed] == ["failed"]
    reasons = {path: reason for path, reason in results.ignored}
    assert "no run.json beside it" in reasons[tmp_path / "orphan" / "episodes.parquet"]
    assert "cannot be read" in reasons[torn / "episodes.parquet"]
    assert "has 2 rows; its run.json's protocol makes 4" in reasons[short / "episodes.parquet"]
    assert "run_id (someone-else) is not its run.json's" in reasons[other / "episodes.parquet"]
    assert "cannot be read as JSON" in reasons[garbled / "run.json"]
    assert "status 'running'" in reasons[running / "run.json"]
    assert f"already read from {good}" in reasons[twin]
    assert len(results.ignored) == 7 and all("\n" not in r for r in reasons.values())
    lines = results.left_out()
    assert lines[0] == "failed run failed: boom" and len(lines) == 8
    # The old interface is a thin wrapper.
    episodes, failed = load_episodes(tmp_path)
    pd.testing.assert_frame_equal(episodes, results.episodes)
    assert failed == results.failed


@pytest.mark.slow
def test_two_configurations_of_a_policy_are_never_pooled(tmp_path):
    """A directory holding a policy under two configurations (an earlier budget beside the
    current one) scores them as two policies, named by what differs; seeds of one
    configuration stay one policy."""
    _references(tmp_path)
    old = {"epochs": 2, "frames": 1_500_000, "lr": 0.001}
    new = {"epochs": 8, "frames": 1_000_000, "lr": 0.001}
    for seed in (0, 1):
        _write_run(tmp_path, "Toy-v0", "learner", [-40.0], seed=seed, run={"algo_config": old}, name=f"old{seed}")
        _write_run(tmp_path, "Toy-v0", "learner", [-20.0], seed=seed, run={"algo_config": new}, name=f"new{seed}")
    _write_run(tmp_path, "Toy-v0", "other", [-30.0], seed=0, run={"algo_config": old})
    results = load_results(tmp_path)
    assert results.variants == {**{f"old{s}": "learner [epochs=2, frames=1500000]" for s in (0, 1)},
                                **{f"new{s}": "learner [epochs=8, frames=1000000]" for s in (0, 1)}}
    table = summary_table(results.episodes, results.runs).set_index("algo")
    assert table.loc["learner [epochs=2, frames=1500000]", "runs"] == 2
    assert table.loc["learner [epochs=2, frames=1500000]", "mean_return"] == pytest.approx(-40.0)
    assert table.loc["learner [epochs=8, frames=1000000]", "mean_return"] == pytest.approx(-20.0)
    assert "learner" not in table.index and table.loc["other", "runs"] == 1
    rows = _by_policy(_sections((write_report(tmp_path, tmp_path / "report", reps=50) / "leaderboard.md").read_text())["Toy-v0"])
    assert {"learner [epochs=2, frames=1500000]", "learner [epochs=8, frames=1000000]", "other"} <= set(rows)
    # One configuration with a seed run twice (under two run ids) is not counted as two seeds.
    _write_run(tmp_path, "Toy-v0", "other", [-30.0], seed=0, run={"algo_config": old}, name="other-again")
    labels = set(load_results(tmp_path).variants.values())
    assert {label for label in labels if label.startswith("other")} == {"other [other-again]", f"other [{_run_name(tmp_path)}]"}


def _run_name(root: Path) -> str:
    return next(p.name for p in root.iterdir() if p.name.startswith("Toy-v0__other__"))


def test_load_results_with_nothing_finished(tmp_path):
    with pytest.raises(ResultsError, match="not found"):
        load_results(tmp_path / "nowhere")
    (tmp_path / "orphan").mkdir()
    pd.DataFrame({"run_id": ["a"]}).to_parquet(tmp_path / "orphan" / "episodes.parquet")
    with pytest.raises(ResultsError, match=r"no finished runs .* \(0 failed, 1 ignored; first ignored: .*orphan"):
        load_results(tmp_path)


# ------------------------------------------------------------------------- contents
def test_report_holds_every_env_policy_and_figure(report):
    markdown = (report / "leaderboard.md").read_text()
    tables = _sections(markdown)
    for env in ENVS:
        assert set(_by_policy(tables[env])) == set(SEEDS)
        for kind in ("returns", "terms", "score-by-budget", "pareto", "profile"):
            name = f"{env}-{kind}.png"
            assert (report / name).read_bytes().startswith(b"\x89PNG") and f"]({name})" in markdown
    # Only the Faces-v0 random run has a train.csv: one learning-curve figure, no error elsewhere.
    assert (report / "Faces-v0-learning.png").exists() and not (report / "Faces-Staged-v0-learning.png").exists()
    overall = _by_policy(next(rows for title, rows in tables.items() if title.startswith("All envs")))
    assert set(overall) == set(SEEDS) and overall["random"]["blocks"] == "2" and overall["random"]["runs"] == "4"
    # Policies are ordered by score: the oracle first. The tables record no masked actions or training.
    assert tables["Faces-v0"][0]["policy"] == "oracle"
    assert "masked actions/ep" not in tables["Faces-v0"][0] and "stopped by time limit" not in tables["Faces-v0"][0]
    # The page says which blocks it holds.
    assert "This page holds 2 blocks" in markdown
    assert "- Faces-v0: 4 policies, 6 runs, 16 episodes per run" in _plain(markdown)
    assert sum(p.stat().st_size for p in report.iterdir()) < 2_000_000


def test_leaderboard_numbers_are_the_shared_aggregation(results, report):
    loaded = load_results(results)
    shared = summary_table(loaded.episodes, loaded.runs, reps=REPS)
    scored = shared.set_index(["env_id", "algo"])
    tables = _sections((report / "leaderboard.md").read_text())
    episodes = load_episodes(results)[0]
    from offbench.scores import add_normalized_score

    episodes = add_normalized_score(episodes)
    for env in ENVS:
        rows = _by_policy(tables[env])
        for algo, frame in episodes[episodes["env_id"] == env].groupby("algo"):
            row, mine = rows[algo], scored.loc[(env, algo)]
            assert row["episodes"] == str(len(frame)) == str(len(SEEDS[algo]) * TINY.trials * TINY.episodes_per_trial)
            assert row["runs"] == str(len(SEEDS[algo])) and row["seeds"] == ",".join(map(str, SEEDS[algo]))
            assert float(row["mean return"]) == pytest.approx(frame["return"].mean(), abs=0.006)
            assert float(row["median return"]) == pytest.approx(frame["return"].median(), abs=0.006)
            assert float(row["cloud queries/ep"]) == pytest.approx(frame["cloud_queries"].mean(), abs=0.006)
            assert float(row["mean loss term"]) == pytest.approx(frame["loss_term"].mean(), abs=0.006)
            assert float(row["mean cost term"]) == pytest.approx(frame["cost_term"].mean(), abs=0.006)
            assert float(row["accuracy"]) == pytest.approx(frame["accuracy"].mean(), abs=0.0006)
            # A run's score: its normalised mean return against the references' on the same episodes.
            means = frame.groupby("run_id")[["return", "robot_return", "oracle_return"]].mean()
            per_run = ((means["return"] - means["robot_return"]) / (means["oracle_return"] - means["robot_return"])).to_numpy()
            point, low, high = _ci(row["IQM score [95% CI]"])
            assert point == pytest.approx(interquartile_mean(per_run), abs=0.0006)
            assert point == pytest.approx(mine["iqm"], abs=0.0006) and low <= point <= high
            assert float(row["mean score [95% CI]"].split()[0]) == pytest.approx(per_run.mean(), abs=0.0006)
        assert rows["all-robot"]["IQM score [95% CI]"] == "0.000 [0.000, 0.000]"
        assert rows["oracle"]["IQM score [95% CI]"] == "1.000 [1.000, 1.000]"


def test_ranking_by_score_is_ranking_by_mean_return(results, report):
    tables = _sections((report / "leaderboard.md").read_text())
    loaded = load_results(results)
    shared = summary_table(loaded.episodes, loaded.runs, reps=REPS)
    for env in ENVS:
        block = shared[shared["env_id"] == env]
        by_return = list(block.sort_values("mean_return", ascending=False, kind="stable")["algo"])
        by_score = list(block.sort_values("score", ascending=False, kind="stable")["algo"])
        assert by_score == by_return
        # The page prints the same scores, in the same order of mean scores.
        rows = _by_policy(tables[env])
        printed = sorted(rows, key=lambda a: -float(rows[a]["mean score [95% CI]"].split()[0]))
        assert printed == by_return


def test_probability_of_improvement_matrix(results, report):
    tables = _sections((report / "leaderboard.md").read_text())
    matrix = {row["P(row > column)"]: row for row in tables["Faces-v0: probability of improvement"]}
    assert set(matrix) == set(SEEDS)
    # On paired episode returns: the share of (episode, run of the row, run of the column) the row wins.
    episodes = load_episodes(results)[0]
    episodes = episodes[episodes["env_id"] == "Faces-v0"]
    key = ["trace_id", "budget_frac", "trial"]
    robot = episodes[episodes["algo"] == "all-robot"].set_index(key)["return"]
    for algo in ("oracle", "all-cloud", "random"):
        mine = episodes[episodes["algo"] == algo].join(robot.rename("robot"), on=key)
        wins = ((mine["return"] > mine["robot"]) + 0.5 * (mine["return"] == mine["robot"])).mean()
        assert float(matrix[algo]["all-robot"].split()[0]) == pytest.approx(wins, abs=0.005)
    assert matrix["random"]["random"] == "—"
    for x in matrix:
        for y in matrix:
            if x != y:
                assert float(matrix[x][y].split()[0]) + float(matrix[y][x].split()[0]) == pytest.approx(1.0)


def test_the_page_says_what_the_score_is_and_labels_per_episode_values(report):
    markdown = (report / "leaderboard.md").read_text()
    intro = markdown.split("\n## ")[0]
    assert "(mean R − mean R_all-robot) / (mean R_oracle − mean R_all-robot)" in intro
    assert "ranking by score is ranking by mean return" in intro
    assert "weigh an episode where the oracle gains little as much as one where it gains a lot" in intro
    # The profile is the one figure of per-episode values, and says so; score by budget is of means.
    assert "per-episode normalised return (R − R_all-robot) / (R_oracle − R_all-robot)" in markdown
    assert "not the score" in markdown
    assert "the normalised mean return (mean R − mean R_all-robot) / (mean R_oracle − mean R_all-robot) over the " \
           "fraction's episodes" in markdown
    assert "P(X > Y) on paired episode returns" in _section(markdown, "Provenance")


def test_failed_and_ignored_runs_are_listed(report):
    markdown = (report / "leaderboard.md").read_text()
    left_out = _section(markdown, "Left out")
    assert "1 failed run and 1 ignored item are left out" in left_out
    assert f"failed run `{BROKEN}`: RuntimeError: boom" in left_out
    assert f"ignored `{STRAY}/episodes.parquet`: an episodes table with no run.json beside it" in left_out
    assert "trace" not in left_out.replace("traces", "")  # one line per failed run
    assert NOTHING_LEFT_OUT not in markdown and "No run failed" not in markdown
    # Said at the top too, before any table.
    assert markdown.index("**Warning:** 1 failed run and 1 ignored item") < markdown.index("| policy")
    assert "left out: 1 failed run, 1 ignored item" in _section(markdown, "Provenance")


def test_provenance_says_how_it_was_made(results, report):
    provenance = _section((report / "leaderboard.md").read_text(), "Provenance")
    run = json.loads(next(results.glob("Faces-v0__oracle*/run.json")).read_text())
    assert f"command: `offbench report {results} --out {report}`" in provenance
    assert f"offbench {__version__}" in provenance and "git commit" in provenance
    assert f"torch {run['versions']['torch']}" in provenance and f"torchrl {run['versions']['torchrl']}" in provenance
    assert "Faces-v0: evaluation protocol: 4 test traces x budget fractions {0.2, 1.0} x 2 trials = 16 episodes per run" in _plain(provenance)
    assert "2 seed(s): 0, 1" in provenance and "12 finished runs in the tables (2 blocks, 4 policies" in provenance
    assert f"{len(load_episodes(results)[0])} episodes" in provenance
    assert "stratified bootstrap (scipy.stats.bootstrap" in provenance and f"{REPS} resamples, seed 0" in provenance
    # all-robot and the oracle ran once: the report warns.
    assert "**Warning:** Faces-v0: oracle, all-robot ran with a single seed" in _plain(provenance)
    # Made by the code installed now: no note that they were not.
    assert "other code than this checkout's" not in provenance


def test_a_report_of_runs_made_by_other_code_says_which(results, tmp_path, capsys):
    """A table made by code that has changed since is not what this checkout gives: the report and
    the command name the runs, so a stale table is not published unnoticed."""
    copy = _copy(results, tmp_path)
    run_file = next(copy.glob("Faces-v0__random__seed0*")) / "run.json"
    run = json.loads(run_file.read_text())
    run["fingerprint"]["algo_source"]["code"] = "0" * 64
    run_file.write_text(json.dumps(run))
    assert main(["report", str(copy), "--out", str(tmp_path / "out")]) == 0
    note = next(line for line in capsys.readouterr().out.splitlines() if "other code" in line)
    assert note.startswith("note: 1 of ") and f"{run_file.parent.name}: policy" in note
    provenance = _section((tmp_path / "out" / "leaderboard.md").read_text(), "Provenance")
    assert f"{run_file.parent.name}: policy" in _plain(provenance)


class _Page(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data):
        self.text.append(data)


def test_html_is_self_contained(report):
    source = (report / "index.html").read_text()
    page = _Page()
    page.feed(source)
    page.close()
    tags = [t for t, _ in page.tags]
    assert {"html", "head", "style", "body", "table", "img"} <= set(tags)
    for tag, attrs in page.tags:
        for name in ("src", "href"):
            value = attrs.get(name) or ""
            assert not value.startswith(("http://", "https://", "//")), (tag, value)
        assert not (tag == "script" and "src" in attrs)
        assert not (tag == "link" and "stylesheet" in (attrs.get("rel") or ""))
    assert "@import" not in source and "url(" not in source
    images = [attrs["src"] for tag, attrs in page.tags if tag == "img"]
    assert len(images) == len(list(report.glob("*.png")))
    for src in images:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1]).startswith(b"\x89PNG")
    # The page's tables come from the same data as the Markdown.
    text = " ".join(page.text)
    row = _by_policy(_sections((report / "leaderboard.md").read_text())["Faces-v0"])["random"]
    assert row["mean return"] in text and row["IQM score [95% CI]"] in text and BROKEN in text and STRAY in text


def _stable_lines(path: Path, out_dir: Path) -> list[str]:
    # The line naming the checkout's current commit changes when someone commits meanwhile.
    text = path.read_text().replace(str(out_dir), "OUT")
    return [line for line in text.splitlines() if not line.startswith("- report made by offbench")]


@pytest.mark.slow
def test_same_seed_same_report(results, report, tmp_path):
    again = write_report(results, tmp_path / "again", seed=0, reps=REPS)
    assert _stable_lines(again / "leaderboard.md", again) == _stable_lines(report / "leaderboard.md", report)
    for png in report.glob("*.png"):
        assert (again / png.name).read_bytes() == png.read_bytes(), png.name
    assert not list(again.glob("*.tmp")) and not list(again.glob(".*"))


# ------------------------------------------------------------------------- blocks
@pytest.mark.slow
def test_protocols_and_env_options_are_separate_blocks(tmp_path):
    # One env under two protocols and, in the first, two env option sets: three blocks, each with
    # its own references, never pooled.
    first, second = _protocol(4, (0.5,), 1), _protocol(2, (1.0,), 2)
    for protocol, label in ((first, "4x[0.5]x1"), (second, "2x[1]x2")):
        _references(tmp_path, protocol=protocol, protocol_label=label)
        _write_run(tmp_path, "Toy-v0", "x", [-50.0] if label == "4x[0.5]x1" else [-10.0], protocol=protocol, protocol_label=label)
    _references(tmp_path, protocol=first, protocol_label="4x[0.5]x1", env_options={"k": 1})
    _write_run(tmp_path, "Toy-v0", "x", [-90.0], protocol=first, protocol_label="4x[0.5]x1", env_options={"k": 1})
    out = write_report(tmp_path, tmp_path / "report", reps=50)
    markdown = (out / "leaderboard.md").read_text()
    tables = _sections(markdown)
    titles = ["Toy-v0, protocol 2x[1]x2", "Toy-v0, protocol 4x[0.5]x1", 'Toy-v0 {"k":1}, protocol 4x[0.5]x1']
    assert "This page holds 3 blocks" in markdown
    for title, score in zip(titles, ("0.900", "0.500", "0.100")):
        assert f"- {title}: 3 policies" in markdown
        assert _by_policy(tables[title])["x"]["IQM score [95% CI]"].startswith(score)
    # Figure names stay apart: the protocol gets a hash only where one env's options have several.
    names = sorted(p.name for p in out.glob("*-returns.png"))
    assert len(names) == 3 and len({n.split("-returns")[0] for n in names}) == 3
    assert sum("-p" in n for n in names) == 2


def test_masked_actions_are_flagged(tmp_path):
    _references(tmp_path, columns={"masked_actions": 0})
    _write_run(tmp_path, "Toy-v0", "sloppy", [-20.0], columns={"masked_actions": [0, 3, 0, 1]})
    _write_run(tmp_path, "Toy-v0", "careful", [-30.0], columns={"masked_actions": 0})
    markdown = (write_report(tmp_path, tmp_path / "report", reps=50) / "leaderboard.md").read_text()
    rows = _by_policy(_sections(markdown)["Toy-v0"])
    assert rows["sloppy"]["masked actions/ep"] == "1.00 ⚠" and rows["careful"]["masked actions/ep"] == "0"
    assert "**Warning:** masked actions (⚠): sloppy (2 episodes, 1.00 per episode)" in markdown
    assert "careful (" not in markdown


def test_training_budget_and_learning_curves(tmp_path):
    _references(tmp_path)
    quick = {"name": "quick", "frames": 3000, "time_limit": 600}
    full = {"frames": 3000, "seconds": 5.0, "frames_per_s": 600.0, "time_limit_hit": False}
    stopped = {"frames": 2000, "seconds": 600.0, "frames_per_s": 3.3, "time_limit_hit": True}
    runs = [
        _write_run(tmp_path, "Toy-v0", "learner", [-40.0], seed=0, run={"train": full, "train_budget": quick}),
        _write_run(tmp_path, "Toy-v0", "learner", [-30.0], seed=1, run={"train": stopped, "train_budget": quick}),
        _write_run(tmp_path, "Toy-v0", "veteran", [-60.0], seed=0, run={"train": {"frames": 1000, "seconds": 9.0}}),
    ]
    curves = [[1000, 2000, 3000], [1000, 2000], [500, 1000]]
    values = [[np.nan, -80.0, -60.0], [-90.0, np.nan], [-99.0, -70.0]]
    for run_dir, frames, mean_return in zip(runs, curves, values):
        pd.DataFrame({"frames": frames, "mean_return": mean_return}).to_csv(run_dir / "train.csv", index=False)
    out = write_report(tmp_path, tmp_path / "report", reps=50)
    rows = _by_policy(_sections((out / "leaderboard.md").read_text())["Toy-v0"])
    assert rows["learner"]["training frames (mean per run)"] == "2,500 (quick)"
    assert rows["learner"]["stopped by time limit"] == "1 of 2 runs"
    assert rows["veteran"]["training frames (mean per run)"] == "1,000 (unknown)"
    assert rows["veteran"]["stopped by time limit"] == "unknown"
    assert rows["oracle"]["training frames (mean per run)"] == "—"
    assert (out / "Toy-v0-learning.png").read_bytes().startswith(b"\x89PNG")
    # One curve per algorithm on one frames axis, NaN-free, with the batches without an ended
    # episode carrying the last value.
    block = analyse(load_results(tmp_path), seed=0, reps=50).blocks[0]
    assert set(block.curves) == {"learner", "veteran"} and block.curve_seeds == {"learner": 2, "veteran": 1}
    learner = block.curves["learner"].set_index("frames")
    assert not block.curves["learner"].isna().any().any()
    assert learner.loc[1000.0, ["mean", "seeds"]].tolist() == [-90.0, 1]  # seed 0 has no value yet
    assert learner.loc[2000.0, ["mean", "low", "high", "seeds"]].tolist() == [-85.0, -90.0, -80.0, 2]
    assert learner.loc[3000.0, ["mean", "seeds"]].tolist() == [-60.0, 1]  # seed 1 stopped at 2000


def test_seed_curves_by_hand(tmp_path):
    path = tmp_path / "train.csv"
    path.write_text("frames,mean_return\n300,nan\n100,nan\n200,-5\n400,nan\n")
    curve = read_curve(path, seed=3)
    assert curve.frames.tolist() == [200.0, 300.0, 400.0] and curve.mean_return.tolist() == [-5.0, -5.0, -5.0]
    path.write_text("frames,mean_return\n100,nan\n")
    assert "no batch in which an episode ended" in read_curve(path, seed=0)
    path.write_text("steps,return\n1,2\n")
    assert "lacks column(s) frames, mean_return" in read_curve(path, seed=0)
    table = aggregate_curves([SeedCurve(0, np.array([1.0, 3.0]), np.array([1.0, 3.0])),
                              SeedCurve(1, np.array([2.0]), np.array([10.0]))])
    assert table["frames"].tolist() == [1.0, 2.0, 3.0]
    assert table["mean"].tolist() == [1.0, 5.5, 3.0] and table["seeds"].tolist() == [1, 2, 1]


def test_a_header_only_train_csv_does_not_break_the_report(tmp_path):
    """A learner stopped before its first logged batch leaves train.csv with its header alone; the
    report reads it (no curve for that run) instead of failing on text columns."""
    _references(tmp_path)
    short = _write_run(tmp_path, "Toy-v0", "learner", [-40.0], run={"train": {"frames": 10, "seconds": 0.1}})
    (short / "train.csv").write_text("frames,mean_return\n")
    assert "no batch in which an episode ended" in read_curve(short / "train.csv", seed=0)
    out = write_report(tmp_path, tmp_path / "report", reps=50)
    rows = _by_policy(_sections((out / "leaderboard.md").read_text())["Toy-v0"])
    assert "learner" in rows and (out / "index.html").exists()


# ------------------------------------------------------------------ link scenarios
def _link_run(root: Path, algo: str, returns, capacity: float, *, queries, delay, answers, lost, bytes_sent=426_000.0,
              step_seconds: float | None = 0.1) -> Path:
    env = {"env_id": "Lidar-v0", "horizon": 80, "network": {"name": "wifi", "capacity_mbps": capacity}}
    if step_seconds is not None:
        env["step_seconds"] = step_seconds
    columns = {"cloud_queries": queries, "mean_cloud_delay": delay, "cloud_answers": answers, "lost_requests": lost,
               "bytes_sent": bytes_sent}
    return _write_run(root, "Lidar-v0", algo, returns, env_options={"capacity": capacity}, columns=columns, run={"env": env})


def test_link_section_delays_rates_and_capacity(tmp_path):
    for capacity in (5.0, 20.0):
        quiet = dict(queries=0.0, delay=0.0, answers=0.0, lost=0.0, bytes_sent=0.0)
        _link_run(tmp_path, "all-robot", [-100.0], capacity, **quiet)
        _link_run(tmp_path, "oracle", [0.0], capacity, queries=2.0, delay=[0.0, 1.0, 2.0, 1.0], answers=2.0, lost=0.0)
        _link_run(tmp_path, "greedy", [-80.0 if capacity == 5.0 else -40.0], capacity, queries=[10.0, 9.0, 2.0, 6.0],
                  delay=[4.0, 6.0, 8.0, 6.0], answers=[8.0, 8.0, 0.0, 4.0], lost=[1.0, 0.0, 2.0, 1.0])
    out = write_report(tmp_path, tmp_path / "report", reps=50)
    markdown = (out / "leaderboard.md").read_text()
    block = 'Lidar-v0 {"capacity":5.0}'
    link = _by_policy(_sections(markdown)[f"{block}: the link"])
    greedy = link["greedy"]
    assert greedy["cloud requests/ep"] == "6.75" and greedy["answers/ep"] == "5.00" and greedy["lost requests/ep"] == "1.00"
    # Delay over episodes with an answer (the third has none): (4 + 6 + 6) / 3 steps, 0.1 s each.
    assert greedy["mean delay (steps)"] == "5.33" and greedy["mean delay (s)"] == "0.533"
    # 5 answers per 8-second episode; 426 kB x 8 / 8 s = 0.426 Mbit/s of bytes sent.
    assert greedy["received (answers/s)"] == "0.62"
    assert greedy["upload rate (Mbit/s, bytes sent)"] == "0.426"
    assert "rate shown is the upload rate of every request sent, answered or not" in markdown
    slug = next(p.name for p in out.glob("Lidar-v0-*-cloud-delay.png"))
    assert f"]({slug})" in markdown and len(list(out.glob("*-cloud-delay.png"))) == 2
    # Two link settings of one env: score against capacity, from the run.json's capacity.
    assert (out / "Lidar-v0-capacity.png").read_bytes().startswith(b"\x89PNG")
    assert "## Lidar-v0: score against link capacity" in markdown and "2 link settings of Lidar-v0" in markdown


def test_goodput_when_answered_bytes_are_recorded_and_units_without_step_seconds():
    episodes = pd.DataFrame({"algo": "a", "cloud_queries": 4.0, "cloud_answers": [2.0, 4.0], "lost_requests": 0.0,
                             "mean_cloud_delay": [1.0, 3.0], "bytes_sent": 4e6, "bytes_answered": [1e6, 3e6]})
    runs = [{"env": {"horizon": 100, "step_seconds": 0.1}}]
    summary = link_summary(episodes, runs)
    assert summary.rate == "goodput" and summary.delay_unit == "s"
    row = summary.table.iloc[0]
    assert row["mbit_per_s"] == pytest.approx(2e6 * 8 / 1e6 / 10.0) and row["answers_per_s"] == pytest.approx(0.3)
    blind = link_summary(episodes.drop(columns=["bytes_answered"]), [{"env": {"horizon": 100}}])
    assert blind.rate == "upload" and blind.delay_unit == "steps" and np.isnan(blind.table.iloc[0]["mbit_per_s"])
    assert any("step_seconds" in note for note in blind.notes)
    assert capacity_of({"env": {"network": {"name": "mm", "trace": {"mean_capacity_mbps": 12}}}}) == ("trace.mean_capacity_mbps", 12.0)
    assert capacity_of({"env": {"network": {"name": "instant"}}}) is None


def test_no_link_section_when_the_link_does_nothing(tmp_path):
    # The columns exist, but every answer arrives at once and none is lost (the paper's link).
    for algo, returns in (("all-robot", [-100.0]), ("oracle", [0.0]), ("x", [-50.0])):
        _write_run(tmp_path, "Toy-v0", algo, returns,
                   columns={"mean_cloud_delay": 0.0, "cloud_answers": 2.0, "lost_requests": 0.0, "bytes_sent": 10.0})
    out = write_report(tmp_path, tmp_path / "report", reps=50)
    markdown = (out / "leaderboard.md").read_text()
    assert "the link" not in markdown and not list(out.glob("*cloud-delay*")) and not list(out.glob("*capacity*"))


# -------------------------------------------------------------------------------- CLI
def test_cli_writes_the_report_into_the_results_directory_by_default(results, tmp_path, capsys):
    copy = _copy(results, tmp_path, keep=lambda name: name.startswith("Faces-v0"))
    assert main(["report", str(copy), "--seed", "3"]) == 0
    assert "leaderboard.md" in capsys.readouterr().out
    markdown = (copy / "report" / "leaderboard.md").read_text()
    assert f"`offbench report {copy} --seed 3`" in markdown and "seed 3" in markdown
    assert "## Faces-Staged-v0" not in markdown and "## All envs" not in markdown
    assert NOTHING_LEFT_OUT in markdown and "**Warning:** 0" not in markdown


def _fails(args: list[str], capsys, *needles: str) -> None:
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("offbench: error:"), err
    for needle in needles:
        assert needle in _plain(err[0]), err[0]


def test_missing_and_empty_directories(tmp_path, capsys):
    _fails(["report", str(tmp_path / "nowhere")], capsys, "results directory not found")
    (tmp_path / "empty").mkdir()
    _fails(["report", str(tmp_path / "empty")], capsys, "holds no runs", "offbench run --out")
    with pytest.raises(ReportError, match="holds no runs"):
        write_report(tmp_path / "empty")


def test_out_pointing_at_a_file(results, tmp_path, capsys):
    target = tmp_path / "leaderboard.md"
    target.write_text("keep me")
    _fails(["report", str(results), "--out", str(target)], capsys, f"the report directory {target} is an existing file")
    with pytest.raises(ReportError, match="existing file"):
        write_report(results, target)
    assert target.read_text() == "keep me"


def test_only_failed_runs(results, tmp_path, capsys):
    only = tmp_path / "only"
    shutil.copytree(results / BROKEN, only / BROKEN)
    _fails(["report", str(only)], capsys, "no finished runs", "1 failed")


def test_corrupt_episodes_table_is_left_out_and_listed(results, tmp_path):
    copy = _copy(results, tmp_path)
    table = next(copy.glob("Faces-v0__random__seed1*")) / "episodes.parquet"
    table.write_bytes(b"not a parquet file")
    markdown = (write_report(copy, reps=50) / "leaderboard.md").read_text()
    left_out = _section(markdown, "Left out")
    assert f"ignored `{table.relative_to(copy)}`: cannot be read" in left_out
    assert _by_policy(_sections(markdown)["Faces-v0"])["random"]["runs"] == "1"
    assert NOTHING_LEFT_OUT not in markdown


def test_missing_column_is_named(results, tmp_path, capsys):
    copy = _copy(results, tmp_path)
    table = next(copy.glob("Faces-Staged-v0__all-cloud__seed0*")) / "episodes.parquet"
    pd.read_parquet(table).drop(columns=["cloud_queries"]).to_parquet(table, index=False)
    _fails(["report", str(copy)], capsys, "column cloud_queries is missing", str(table))
    for run in copy.glob("*/episodes.parquet"):
        pd.read_parquet(run).drop(columns=["accuracy", "cloud_queries"], errors="ignore").to_parquet(run, index=False)
    _fails(["report", str(copy)], capsys, "lack column(s) cloud_queries, accuracy")


def test_env_without_references_says_how_to_add_them(results, tmp_path, capsys):
    copy = _copy(results, tmp_path, keep=lambda name: not name.startswith("Faces-Staged-v0__oracle"))
    _fails(["report", str(copy)], capsys, "Faces-Staged-v0 has no oracle runs", "normalised score needs",
           f"offbench run --env Faces-Staged-v0 --algo all-robot,oracle --num-traces 4 --budget-fracs 0.2,1.0 "
           f"--trials 2 --out {copy}")


@pytest.mark.slow
@pytest.mark.subprocess
def test_exit_status_from_the_console(tmp_path):
    done = subprocess.run([sys.executable, "-m", "offbench.cli", "report", str(tmp_path)], capture_output=True, text=True)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        f"offbench: error: {tmp_path} holds no runs (no run.json under it); make some with `offbench run --out {tmp_path}`"
    ]


def test_numbers_are_finite_for_a_policy_without_scored_episodes(results, tmp_path):
    # The oracle equal to all-robot on every episode leaves no gain to normalise by: no run has a
    # score, and the report still renders.
    copy = _copy(results, tmp_path, keep=lambda name: name.startswith("Faces-v0"))
    oracle = next(copy.glob("Faces-v0__oracle*")) / "episodes.parquet"
    robot = pd.read_parquet(next(copy.glob("Faces-v0__all-robot*")) / "episodes.parquet")
    frame = pd.read_parquet(oracle)
    frame["return"] = robot["return"].to_numpy()
    frame.to_parquet(oracle, index=False)
    out = write_report(copy, reps=50)
    markdown = (out / "leaderboard.md").read_text()
    assert "Runs without a score" in markdown and "random 32" in markdown
    rows = _by_policy(_sections(markdown)["Faces-v0"])
    assert rows["random"]["IQM score [95% CI]"] == "n/a"
    assert np.isfinite(float(rows["random"]["mean return"]))
