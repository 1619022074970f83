"""A new user's first hour: live progress, the report at the end of a run, one results path, docs
that say what the committed artefacts hold.

The documented commands are parsed out of the docs (README.md, reports/README.md, docs/*.md and
the grid files' comments) and run, after the README's ``offbench run``, on a tiny protocol in a
temporary directory; the figures reports/README.md gives about the committed leaderboards are
checked against them.
"""

from __future__ import annotations

import hashlib
import io
import re
import shlex
import shutil
import textwrap
import time
import tomllib
from pathlib import Path

import pytest
from rich.console import Console

from offbench import api
from offbench.cells import Cell, CellOutcome, CheckedCell
from offbench.cli import main
from offbench.progress import CellTimes, RunProgress, time_left
from offbench.registry import algo_registry
from offbench.report import REPORT_FILES

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--num-traces", "2", "--trials", "1", "--budget-fracs", "0.5"]
CELL_LINE = re.compile(r"^\[(\d+)/(\d+)\] (\S+): (.*)$")


def _run(capsys, *args: str) -> tuple[int, list[str]]:
    code = main(["run", *args])
    return code, capsys.readouterr().out.splitlines()


def _cell_lines(lines: list[str]) -> list[re.Match]:
    return [m for m in map(CELL_LINE.match, lines) if m]


# ------------------------------------------------------------------------- estimates
def _checked(algo: str, seed: int = 0, env_id: str = "Faces-v0", **config) -> CheckedCell:
    options = {"frames": config["frames"]} if "frames" in config and config["frames"] != 1_000_000 else {}
    return CheckedCell(Cell(env_id, algo, seed=seed, algo_options=options), {"algo_config": config})


def test_each_learner_is_estimated_from_its_own_frames_per_second():
    ppo = [_checked("ppo", s, frames=1_000_000, time_limit=None) for s in (0, 1)]
    half = _checked("ppo", 2, frames=500_000, time_limit=None)
    capped = _checked("ppo", 3, frames=10_000_000, time_limit=100.0)
    dqn = [_checked("dqn", s, frames=1_000_000, time_limit=None) for s in (0, 1)]
    fixed = [_checked("random", s) for s in (0, 1)]
    times = CellTimes([*ppo, half, capped, *dqn, *fixed])
    # Before anything finished: the harness's first estimate (offbench.checking.estimate_seconds),
    # from the speed each learner declares (AlgoEntry.frames_per_second).
    ppo_prior = 5 + 1_000_000 / algo_registry.get("ppo").frames_per_second
    dqn_prior = 5 + 1_000_000 / algo_registry.get("dqn").frames_per_second
    assert times.seconds(ppo[1].cell.run_id) == pytest.approx(ppo_prior) and not times.measured
    assert times.seconds(dqn[1].cell.run_id) == pytest.approx(dqn_prior) != pytest.approx(ppo_prior)

    times.finished(ppo[0].cell.run_id, 60.0, {"train": {"frames": 1_000_000, "seconds": 50.0}})  # 20,000 frames/s
    assert times.measured
    assert times.seconds(ppo[1].cell.run_id) == pytest.approx(60.0)
    assert times.seconds(half.cell.run_id) == pytest.approx(10 + 500_000 / 20_000)
    assert times.seconds(capped.cell.run_id) == pytest.approx(10 + 100)  # its time limit stops training
    # dqn has not finished a cell: its first estimate, scaled as the finished learner compared with its own.
    assert times.seconds(dqn[1].cell.run_id) == pytest.approx(dqn_prior * 60 / ppo_prior)

    times.finished(dqn[0].cell.run_id, 210.0, {"train": {"frames": 1_000_000, "seconds": 200.0}})  # 5,000 frames/s
    assert times.seconds(dqn[1].cell.run_id) == pytest.approx(210.0)
    assert times.seconds(ppo[1].cell.run_id) == pytest.approx(60.0)  # not one rate for all

    times.finished(fixed[0].cell.run_id, 2.0, None)
    assert times.seconds(fixed[1].cell.run_id) == pytest.approx(2.0)


def test_a_copied_seed_is_expected_to_take_no_time_and_teaches_nothing():
    from offbench.progress import COPY_SECONDS

    source, copy = (_checked("calibrated", s) for s in (0, 1))
    other = _checked("calibrated", 0, "Faces-Staged-v0")
    times = CellTimes([source, copy, other])
    assert times.prior(copy.cell.run_id) == times.seconds(copy.cell.run_id) == COPY_SECONDS
    assert times.seconds(source.cell.run_id) == times.prior(source.cell.run_id) > COPY_SECONDS
    times.finished(copy.cell.run_id, COPY_SECONDS, None)
    assert not times.measured  # a copy's time says nothing of the policy's
    times.finished(source.cell.run_id, 30.0, None)
    assert times.seconds(other.cell.run_id) == pytest.approx(30.0) and times.seconds(copy.cell.run_id) == COPY_SECONDS


def test_a_declared_speed_must_be_a_positive_number():
    from offbench.contract import AlgoEntry, RegistrationError

    for bad in (0, -1.0, float("nan"), float("inf"), "fast", True):
        with pytest.raises(RegistrationError, match="frames_per_second must be a positive number"):
            AlgoEntry(id="x", description="x", build=lambda ctx: None, train=lambda *a: {}, frames_per_second=bad)


def test_one_slow_heuristic_does_not_scale_every_other_one():
    slow = [_checked("calibrated", 0, env_id) for env_id in ("Faces-v0", "Faces-Staged-v0")]
    fixed = [_checked(algo) for algo in ("all-cloud", "stream", "periodic")]
    ppo = [_checked("ppo", s, frames=1_000_000, time_limit=None) for s in (0, 1)]
    times = CellTimes([*slow, *fixed, *ppo])
    prior = times.prior(fixed[1].cell.run_id)
    # A heuristic whose fit takes minutes: its own next cell expects as long, the others do not.
    times.finished(slow[0].cell.run_id, 300.0, None)
    times.finished(fixed[0].cell.run_id, 2.0, None)
    times.finished(fixed[2].cell.run_id, 3.0, None)
    assert times.seconds(slow[1].cell.run_id) == pytest.approx(300.0)
    assert times.seconds(fixed[1].cell.run_id) < 3 * prior
    # Once a learner finished, its measured speed against its estimate scales the unmeasured ones.
    times.finished(ppo[0].cell.run_id, 2 * times.prior(ppo[0].cell.run_id), None)
    assert times.seconds(fixed[1].cell.run_id) == pytest.approx(2 * prior)


def test_time_left_lays_the_cells_on_the_workers():
    assert time_left([10.0], [20.0, 5.0, 5.0], workers=2) == pytest.approx(20.0)
    assert time_left([10.0], [20.0, 5.0, 5.0], workers=1) == pytest.approx(40.0)
    assert time_left([], [], workers=4) == 0.0
    # A cluster that runs more cells than the workers asked for: every running cell counts.
    assert time_left([3.0, 3.0, 3.0], [], workers=1) == pytest.approx(3.0)


# --------------------------------------------------------------------------- display
def test_the_live_display_shows_the_count_the_time_left_and_the_cells_in_progress(tmp_path):
    items = [_checked("ppo", s, frames=100_000, time_limit=900.0) for s in (0, 1)] + [_checked("all-cloud")]
    now = [0.0]
    console = Console(file=io.StringIO(), force_terminal=True, width=150, color_system=None)
    progress = RunProgress(console, items, workers=2, live=True, clock=lambda: now[0])
    assert progress.live
    progress.start(items[0].cell)
    progress.start(items[2].cell)
    now[0] = 12.0

    def shown() -> str:
        console.file = io.StringIO()
        console.print(progress)
        return console.file.getvalue()

    text = shown()
    assert "0/3" in text and "0:00:12 elapsed" in text and "(first guess)" in text
    rows = {line.split()[0]: line for line in text.splitlines()[1:] if line.strip()}
    assert set(rows) == {items[0].cell.run_id, items[2].cell.run_id}
    assert "0:00:12" in rows[items[0].cell.run_id] and "about 3 s left" in rows[items[0].cell.run_id]  # 15 s expected
    assert "longer than expected" in rows[items[2].cell.run_id]  # 5 s expected

    console.file = io.StringIO()
    progress.done(CellOutcome(items[2].cell, "ok", tmp_path / "none", seconds=3.0))
    assert console.file.getvalue().strip() == f"[1/3] {items[2].cell.run_id}: done in 3.0 s"
    text = shown()
    assert "1/3" in text and items[2].cell.run_id not in text and "first guess" not in text

    # Started for real, the display refreshes on its own from a thread of its own.
    console = Console(file=io.StringIO(), force_terminal=True, width=150, color_system=None)
    with RunProgress(console, items, workers=2) as live:
        live.start(items[1].cell)
        time.sleep(1.2)
    assert items[1].cell.run_id in console.file.getvalue() and "0/3" in console.file.getvalue()


def test_a_piped_run_prints_each_cell_with_the_count_and_resumed_cells_count_at_once(tmp_path, capsys):
    out = tmp_path / "r"
    args = ["--env", "Faces-v0", "--algo", "all-cloud,random", "--seeds", "0,1", *TINY, "--workers", "1",
            "--out", str(out), "--no-report"]
    code, lines = _run(capsys, *args)
    assert code == 0
    cells = _cell_lines(lines)
    assert [(int(m[1]), int(m[2])) for m in cells] == [(k, 6) for k in range(1, 7)]
    # all-cloud's results do not depend on the seed: its seed 1 copies seed 0's table.
    done = r"(done in \d+\.\d s|copied from Faces-v0__all-cloud__seed0\S* \(its results do not depend on the seed\))"
    assert all(re.fullmatch(done + r"  \(\d:\d\d:\d\d elapsed, about \d+ (s|min) left\)", m[4])
               for m in cells[:-1]), lines
    assert re.fullmatch(done + r"  \(\d:\d\d:\d\d elapsed\)", cells[-1][4])
    assert sum(m[4].startswith("copied from") for m in cells) == 1
    first = next(i for i, line in enumerate(lines) if line.startswith("6 cells to run, about "))
    assert first < lines.index(cells[0][0])
    assert lines[-1] == f"report not written (--no-report); write it with: offbench report {out}"

    # Rerun: every cell is unchanged, so it is counted at once and no cell is started.
    code, again = _run(capsys, *args)
    assert code == 0
    cells = _cell_lines(again)
    assert [(int(m[1]), m[4]) for m in cells] == [(k, "skipped (finished before)") for k in range(1, 7)]
    assert not any("cells to run" in line for line in again)


@pytest.mark.slow
@pytest.mark.parametrize("executor", ["local", "ray"])
def test_executors_say_when_each_cell_starts(tmp_path, executor):
    if executor == "ray":
        pytest.importorskip("ray")
    plan = api.plan(envs=["Faces-v0"], algos=["all-cloud", "random"], seeds=[0, 1], out=tmp_path / "r", workers=2,
                    num_traces=2, trials=1, budget_fracs=[0.5], executor=executor)
    events: list[tuple[str, str]] = []
    api.execute(plan, on_start=lambda cell: events.append(("start", cell.run_id)),
                on_done=lambda outcome: events.append(("done", outcome.cell.run_id)))
    ids = [c.cell.run_id for c in plan.cells]
    assert sorted(r for kind, r in events if kind == "start") == sorted(ids)
    for run_id in ids:
        assert events.index(("start", run_id)) < events.index(("done", run_id))
    if executor == "local":  # two workers, one cell each at a time
        running = peak = 0
        for kind, _ in events:
            running += 1 if kind == "start" else -1
            peak = max(peak, running)
        assert peak == 2


# ---------------------------------------------------------------------------- report
def _digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and "report" not in p.relative_to(root).parts}


def test_a_run_ends_with_its_report_and_a_failing_report_keeps_the_exit_status(tmp_path, capsys, monkeypatch, plugin):
    monkeypatch.delenv("OFFBENCH_NO_REPORT", raising=False)
    out = tmp_path / "r"
    args = ["--env", "Faces-v0", "--algo", "all-cloud", "--seeds", "0", *TINY, "--workers", "1", "--out", str(out)]
    code, lines = _run(capsys, *args, "--no-report")
    assert code == 0 and lines[-1] == f"report not written (--no-report); write it with: offbench report {out}"
    before = _digests(out)

    code, lines = _run(capsys, *args)
    assert code == 0
    assert lines[-1] == f"report of every finished run in {out}: {out / 'report'}/index.html (and leaderboard.md, PNG figures)"
    assert all((out / "report" / name).is_file() for name in REPORT_FILES)
    assert _digests(out) == before  # the report read the results and changed none of them
    holds = (out / "report" / "README.md").read_text()
    assert "- 3 finished runs, 6 episodes, 3 policies, 1 seed (0), 1 block; left out: 0 failed runs" in holds
    assert f"- made by: `offbench report {out}`" in holds

    # A report that cannot be written: one line naming the command; the exit status is the cells'.
    shutil.rmtree(out / "report")
    (out / "report").write_text("a file where the report goes")
    code, lines = _run(capsys, *args)
    assert code == 0
    assert lines[-1].startswith("report not written: ") and "is an existing file" in lines[-1]
    assert lines[-1].endswith(f"; write it with: offbench report {out}")
    assert _digests(out) == before
    (out / "report").unlink()

    plugin("failing-policy", "0.1", {"failing_policy": textwrap.dedent("""
        from offbench import AlgoEntry

        def build(ctx):
            raise RuntimeError("this policy refuses to build")

        FAILER = AlgoEntry(id="failer", description="raises", build=build, splits=())
        """)}, {"offbench.algorithms": {"failer": "failing_policy:FAILER"}})
    code, lines = _run(capsys, *[a if a != "all-cloud" else "all-cloud,failer" for a in args])
    assert code == 1  # a failed cell, whatever the report did
    assert lines[-2] == "1 cell(s) failed; the others are kept (rerun to retry the failed ones)"
    assert lines[-1].startswith(f"report of every finished run in {out}: ")
    assert "failed run `Faces-v0__failer__seed0" in (out / "report" / "leaderboard.md").read_text()
    assert "; left out: 1 failed run, 0 ignored items" in (out / "report" / "README.md").read_text()


def test_the_main_install_has_what_reports_need():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = {re.split(r"[<>=!~ \[]", r, maxsplit=1)[0] for r in project["dependencies"]}
    assert {"seaborn", "matplotlib"} <= names
    assert "report" in project["optional-dependencies"]  # `pip install 'offbench[report]'` still works


# ------------------------------------------------------------- documented commands
#: Every command line the docs give with `offbench report`: those run after the README's two
#: commands (in order), and those that need something else, with the reason.
RUN_AFTER_THE_README = [
    "offbench run benchmarks/grids/default.toml && offbench report results/default --out reports/default",
    "offbench run benchmarks/grids/full.toml && offbench report results/full --out reports/full",
    "offbench report results/default --out my-report",
    "offbench run benchmarks/grids/fleet.toml && offbench report results/fleet --out reports/fleet",
    "offbench report results/fleet --out reports/fleet",
]
NOT_RUN = {
    "offbench report /shared/offbench/default --out /shared/offbench/default/report":
        "docs/cluster.md: a results directory on a Ray cluster's shared disk",
}
README_RUN = "pip install -e . -c reports/constraints.txt && offbench run"
#: Flags that make any documented run tiny (a grid file's values are overridden by flags).
TINY_RUN = [*TINY, "--frames", "2000", "--seeds", "0", "--workers", "1"]
#: The full grid's learners would train again, and the fleet grid's; one policy shows the same paths.
SMALLER = {"benchmarks/grids/full.toml": ["--algo", "all-cloud"], "benchmarks/grids/fleet.toml": ["--algo", "staggered"]}


def _code_lines(path: Path) -> list[str]:
    """The command lines of a doc: its fenced code blocks, or a grid file's indented comments."""
    text = path.read_text(encoding="utf-8")
    if path.suffix == ".toml":
        return [line.lstrip("#").strip() for line in text.splitlines() if line.startswith("#   offbench")]
    lines, fenced = [], False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
        elif fenced:
            lines.append(line.split("  #")[0].strip())
    return lines


def _documented() -> list[str]:
    docs = [ROOT / "README.md", ROOT / "reports" / "README.md", *sorted((ROOT / "docs").glob("*.md")),
            *sorted((ROOT / "benchmarks" / "grids").glob("*.toml"))]
    return [line for path in docs for line in _code_lines(path)]


def test_every_documented_report_command_is_covered():
    documented = _documented()
    assert README_RUN in documented
    reports = {line for line in documented if "offbench report" in line}
    assert reports == set(RUN_AFTER_THE_README) | set(NOT_RUN), (
        "a documented `offbench report` command is new or gone: run it in "
        "test_documented_commands_work_after_the_readme_commands, or say in NOT_RUN why not")


def _offbench(argv: list[str]) -> int:
    assert argv[0] == "offbench", argv
    args = argv[1:]
    if args[0] == "run":
        grid = args[1] if len(args) > 1 and args[1].endswith(".toml") else None
        args = [*args, *TINY_RUN, *SMALLER.get(grid, [])]
    return main(args)


@pytest.mark.slow
def test_documented_commands_work_after_the_readme_commands(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("OFFBENCH_NO_REPORT", raising=False)
    shutil.copytree(ROOT / "benchmarks" / "grids", tmp_path / "benchmarks" / "grids")
    monkeypatch.chdir(tmp_path)

    # The README's command: the default benchmark into results/default, ending with its report.
    assert _offbench(shlex.split(README_RUN.split("&&")[1])) == 0
    lines = capsys.readouterr().out.splitlines()
    cells = _cell_lines(lines)
    assert cells and all(m[4].startswith(("done in", "copied from")) for m in cells)
    assert lines[-1].startswith("report of every finished run in results/default: results/default/report/index.html")
    assert all((tmp_path / "results" / "default" / "report" / name).is_file() for name in REPORT_FILES)

    # The rest write no report of their own run (the first one did); the documented reports they write.
    monkeypatch.setenv("OFFBENCH_NO_REPORT", "1")
    for command in RUN_AFTER_THE_README:
        for part in command.split("&&"):
            assert _offbench(shlex.split(part)) == 0, part
            out = capsys.readouterr().out
            if part.strip() == "offbench run benchmarks/grids/default.toml":
                # The grid file is the plain run's grid, in the same place: nothing to run again.
                skipped = _cell_lines(out.splitlines())
                assert len(skipped) == len(cells) and all(m[4] == "skipped (finished before)" for m in skipped)
    for report in ("reports/default", "reports/full", "my-report", "reports/fleet"):
        assert all((tmp_path / report / name).is_file() for name in REPORT_FILES), report
    assert "- made by: `offbench report results/default --out reports/default`" in (
        tmp_path / "reports" / "default" / "README.md").read_text()


# ------------------------------------------------------------- committed artefacts
def _leaderboard_figures(report: Path) -> dict:
    """What a committed leaderboard.md says it holds: counts, and each learner's frames per run."""
    text = (report / "leaderboard.md").read_text(encoding="utf-8")
    match = re.search(r"^- (\d+) finished runs in the tables \((\d+) blocks, (\d+) policies, .*?\), (\d+) episodes;",
                      text, re.M)
    assert match, f"{report}/leaderboard.md has no provenance line with the counts"
    frames: dict[str, set[int]] = {}
    for algo, value in re.findall(r"^\| ([\w-]+) \| \d+ \| [\d,]+ \| \d+ \|.*\| ([\d,]+) \(\w+\) \| [^|]+ \|$", text, re.M):
        frames.setdefault(algo, set()).add(int(value.replace(",", "")))
    runs, blocks, policies, episodes = map(int, match.groups())
    return {"runs": runs, "blocks": blocks, "policies": policies, "episodes": episodes, "frames": frames}


def _section(text: str, title: str) -> str:
    return text.split(f"## {title}\n", 1)[1].split("\n## ", 1)[0]


def test_reports_readme_gives_the_figures_of_the_committed_reports():
    section = _section((ROOT / "reports" / "README.md").read_text(encoding="utf-8"), "The copies committed now")
    flat = " ".join(section.split())
    for name in ("default", "full"):
        bullet = re.search(rf"- `reports/{name}/`: (.*?)(?= - `reports/| tests/test_first_hour\.py|$)", flat)[1]
        policies = int(re.search(r"(\d+) (?:registered )?policies", bullet)[1])
        runs, episodes = re.search(r"(\d+) runs, ([\d,]+) episodes", bullet).groups()
        # "all N registered policies", or N with the policies registered since named.
        since = re.search(r"every registered policy but ([a-z0-9, -]+?), added since", bullet)
        later = set(since[1].replace(" and ", ", ").split(", ")) if since else set()
        assert since or f"all {policies} registered policies" in bullet, name
        assert later <= set(algo_registry.ids())
        assert policies == len(algo_registry.ids()) - len(later), name
        held = _leaderboard_figures(ROOT / "reports" / name)
        assert (held["policies"], held["runs"], held["episodes"]) == (policies, int(runs), int(episodes.replace(",", ""))), name
        stated = {algo: int(value.replace(",", "")) for algo, value in re.findall(r"([a-z][a-z0-9-]*) (\d{1,3}(?:,\d{3})+)", bullet)
                  if algo in algo_registry.ids()}
        # The same budget on every env: whole batches of it, so a per-env batch size (a tuned
        # override) moves the frames trained by less than one batch.
        assert all(max(values) - min(values) < 0.01 * min(values) for values in held["frames"].values()), (
            name, held["frames"])
        assert stated == {algo: min(values) for algo, values in held["frames"].items()}, name
        # A report written with its own README.md must agree with its leaderboard.
        readme = ROOT / "reports" / name / "README.md"
        if readme.exists():
            assert f"- {held['runs']:,} finished runs, {held['episodes']:,} episodes, {held['policies']} policies" in readme.read_text()
