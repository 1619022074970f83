"""``offbench report``: the leaderboard's numbers, the self-contained page, the figures, and bad input."""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
import sys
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
from offbench.results import ResultsError, load_episodes
from offbench.scores import add_normalized_score
from offbench.stats import interquartile_mean

TINY = EvalProtocol(num_traces=4, budget_fracs=(0.2, 1.0), trials=2)
ENVS = ("Faces-v0", "Faces-Staged-v0")
SEEDS = {"random": (0, 1), "all-cloud": (0, 1), "all-robot": (0,), "oracle": (0,)}
REPS = 200
BROKEN = "Faces-v0__broken__seed0"


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> Path:
    """A small real results directory, plus one failed run and one learning curve."""
    root = tmp_path_factory.mktemp("results")
    cells = [Cell(env, algo, seed=seed, protocol=TINY) for env in ENVS for algo, seeds in SEEDS.items() for seed in seeds]
    outcomes = run_grid(cells, root)
    assert all(o.status == "ok" for o in outcomes), [o.error for o in outcomes]
    broken = root / BROKEN
    broken.mkdir()
    (broken / "run.json").write_text(json.dumps({"run_id": BROKEN, "status": "failed", "error": "RuntimeError: boom\ntrace"}))
    curve = pd.DataFrame({"frames": [1000, 2000, 3000], "wall_time": [1.0, 2.0, 3.0], "mean_return": [-400.0, -300.0, -250.0]})
    curve.to_csv(next(root.glob("Faces-v0__random__seed0*")) / "train.csv", index=False)
    return root


@pytest.fixture(scope="module")
def report(results, tmp_path_factory) -> Path:
    return write_report(results, tmp_path_factory.mktemp("report"), seed=0, reps=REPS)


def _copy(results: Path, tmp_path: Path, keep=lambda name: True) -> Path:
    """A copy of the results directory with only the run directories ``keep`` accepts (and no failed run)."""
    out = tmp_path / "copy"
    out.mkdir()
    for run in results.iterdir():
        if run.is_dir() and run.name != BROKEN and keep(run.name):
            shutil.copytree(run, out / run.name)
    return out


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
            heading, lines = line.lstrip("#").strip(), []
        elif line.startswith("|"):
            lines.append(line)
        elif lines:
            flush()
            lines = []
    return tables


def _by_policy(rows: list[dict[str, str]]) -> dict[str, dict[str, str]]:
    return {row["policy"]: row for row in rows}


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
    assert set(overall) == set(SEEDS) and overall["random"]["envs"] == "2" and overall["random"]["runs"] == "4"
    # Policies are ordered by score: the oracle first.
    assert tables["Faces-v0"][0]["policy"] == "oracle"
    assert sum(p.stat().st_size for p in report.iterdir()) < 2_000_000


def test_leaderboard_numbers_match_the_episodes_tables(results, report):
    episodes, _ = load_episodes(results)
    scored = add_normalized_score(episodes)
    tables = _sections((report / "leaderboard.md").read_text())
    for env in ENVS:
        rows = _by_policy(tables[env])
        mine = scored[scored["env_id"] == env]
        for algo, frame in mine.groupby("algo"):
            row = rows[algo]
            assert row["episodes"] == str(len(frame)) == str(len(SEEDS[algo]) * TINY.trials * TINY.episodes_per_trial)
            assert row["runs"] == str(len(SEEDS[algo])) and row["seeds"] == ",".join(map(str, SEEDS[algo]))
            assert float(row["mean return"]) == pytest.approx(frame["return"].mean(), abs=0.006)
            assert float(row["median return"]) == pytest.approx(frame["return"].median(), abs=0.006)
            assert float(row["cloud queries/ep"]) == pytest.approx(frame["cloud_queries"].mean(), abs=0.006)
            assert float(row["mean loss term"]) == pytest.approx(frame["loss_term"].mean(), abs=0.006)
            assert float(row["mean cost term"]) == pytest.approx(frame["cost_term"].mean(), abs=0.006)
            assert float(row["accuracy"]) == pytest.approx(frame["accuracy"].mean(), abs=0.0006)
            per_run = frame.groupby("run_id")["score"].mean().to_numpy()
            point, low, high = (float(v) for v in row["IQM score [95% CI]"].replace("[", "").replace("]", "").replace(",", "").split())
            assert point == pytest.approx(interquartile_mean(per_run), abs=0.0006)
            assert low <= point <= high
            assert float(row["mean score [95% CI]"].split()[0]) == pytest.approx(per_run.mean(), abs=0.0006)
        assert rows["all-robot"]["IQM score [95% CI]"] == "0.000 [0.000, 0.000]"
        assert rows["oracle"]["IQM score [95% CI]"] == "1.000 [1.000, 1.000]"


def test_probability_of_improvement_matrix(report):
    tables = _sections((report / "leaderboard.md").read_text())
    matrix = {row["P(row > column)"]: row for row in tables["Faces-v0: probability of improvement"]}
    assert set(matrix) == set(SEEDS)
    assert matrix["oracle"]["all-robot"] == "1.00 [1.00, 1.00]"
    assert matrix["all-robot"]["oracle"] == "0.00 [0.00, 0.00]"
    assert matrix["random"]["random"] == "—"
    for x in matrix:
        for y in matrix:
            if x != y:
                assert float(matrix[x][y].split()[0]) + float(matrix[y][x].split()[0]) == pytest.approx(1.0)


def test_failed_run_is_listed_as_ignored(report):
    markdown = (report / "leaderboard.md").read_text()
    ignored = markdown.split("## Ignored runs")[1].split("## ")[0]
    assert "1 failed run(s)" in ignored and f"`{BROKEN}`: RuntimeError: boom" in ignored
    assert "trace" not in ignored.replace("traces", "")  # one line per failed run
    assert "1 failed run(s) ignored" in markdown.split("## Provenance")[1]


def test_provenance_says_how_it_was_made(results, report):
    provenance = (report / "leaderboard.md").read_text().split("## Provenance")[1]
    run = json.loads(next(results.glob("Faces-v0__oracle*/run.json")).read_text())
    assert f"command: `offbench report {results} --out {report}`" in provenance
    assert f"offbench {__version__}" in provenance and "git commit" in provenance
    assert f"torch {run['versions']['torch']}" in provenance and f"torchrl {run['versions']['torchrl']}" in provenance
    assert "4 test traces x budget fractions {0.2, 1.0} x 2 trials = 16 episodes per run" in provenance
    assert "2 seed(s): 0, 1" in provenance and "12 finished runs (2 env(s), 4 policies" in provenance
    assert f"{len(load_episodes(results)[0])} episodes" in provenance
    assert "stratified bootstrap" in provenance and f"{REPS} resamples, seed 0" in provenance
    # all-robot and the oracle ran once: the report warns.
    assert "**Warning:** Faces-v0: oracle, all-robot ran with a single seed" in provenance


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
    assert row["mean return"] in text and row["IQM score [95% CI]"] in text and BROKEN in text


def _stable_lines(path: Path, out_dir: Path) -> list[str]:
    # The line naming the checkout's current commit changes when someone commits meanwhile.
    text = path.read_text().replace(str(out_dir), "OUT")
    return [line for line in text.splitlines() if not line.startswith("- report made by offbench")]


def test_same_seed_same_report(results, report, tmp_path):
    again = write_report(results, tmp_path / "again", seed=0, reps=REPS)
    assert _stable_lines(again / "leaderboard.md", again) == _stable_lines(report / "leaderboard.md", report)
    for png in report.glob("*.png"):
        assert (again / png.name).read_bytes() == png.read_bytes(), png.name


# -------------------------------------------------------------------------------- CLI
def test_cli_writes_the_report_into_the_results_directory_by_default(results, tmp_path, capsys):
    copy = _copy(results, tmp_path, keep=lambda name: name.startswith("Faces-v0"))
    assert main(["report", str(copy), "--seed", "3"]) == 0
    assert "leaderboard.md" in capsys.readouterr().out
    markdown = (copy / "report" / "leaderboard.md").read_text()
    assert f"`offbench report {copy} --seed 3`" in markdown and "seed 3" in markdown
    assert "## Faces-Staged-v0" not in markdown and "## All envs" not in markdown
    assert "No run failed" in markdown


def _fails(args: list[str], capsys, *needles: str) -> None:
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("offbench: error:"), err
    for needle in needles:
        assert needle in err[0], err[0]


def test_missing_and_empty_directories(tmp_path, capsys):
    _fails(["report", str(tmp_path / "nowhere")], capsys, "results directory not found")
    (tmp_path / "empty").mkdir()
    _fails(["report", str(tmp_path / "empty")], capsys, "holds no runs", "offbench run --out")
    with pytest.raises(ReportError, match="holds no runs"):
        write_report(tmp_path / "empty")


def test_only_failed_runs(results, tmp_path, capsys):
    only = tmp_path / "only"
    shutil.copytree(results / BROKEN, only / BROKEN)
    _fails(["report", str(only)], capsys, "no finished runs", "1 failed")


def test_corrupt_episodes_table(results, tmp_path, capsys):
    copy = _copy(results, tmp_path)
    table = next(copy.glob("Faces-v0__random__seed1*")) / "episodes.parquet"
    table.write_bytes(b"not a parquet file")
    _fails(["report", str(copy)], capsys, str(table), "cannot be read")
    with pytest.raises(ResultsError):
        write_report(copy)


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
           f"offbench run --env Faces-Staged-v0 --algo all-robot,oracle --out {copy}")


def test_exit_status_from_the_console(tmp_path):
    done = subprocess.run([sys.executable, "-m", "offbench.cli", "report", str(tmp_path)], capture_output=True, text=True)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        f"offbench: error: {tmp_path} holds no runs (no run.json under it); make some with `offbench run --out {tmp_path}`"
    ]


def test_numbers_are_finite_for_a_policy_without_scored_episodes(results, tmp_path):
    # The oracle equal to all-robot on every episode leaves no episode scored: the report still renders.
    copy = _copy(results, tmp_path, keep=lambda name: name.startswith("Faces-v0"))
    oracle = next(copy.glob("Faces-v0__oracle*")) / "episodes.parquet"
    robot = pd.read_parquet(next(copy.glob("Faces-v0__all-robot*")) / "episodes.parquet")
    frame = pd.read_parquet(oracle)
    frame["return"] = robot["return"].to_numpy()
    frame.to_parquet(oracle, index=False)
    out = write_report(copy, reps=50)
    markdown = (out / "leaderboard.md").read_text()
    assert "Episodes without a score" in markdown and "random 32" in markdown
    rows = _by_policy(_sections(markdown)["Faces-v0"])
    assert rows["random"]["IQM score [95% CI]"] == "n/a"
    assert np.isfinite(float(rows["random"]["mean return"]))
