"""The ``offbench`` command line: run grids, list the registries, export traces, report.

Exit status: 0 on success, 1 when some cells failed (the others are kept) or a re-evaluation
differs, 2 on bad input: one line on stderr, before any work starts, never a traceback (``--debug``
shows it). ``offbench run`` ends by writing its results directory's report; a report that cannot be
written is one line naming the command that writes it, and does not change the exit status.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
import time
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from offbench.errors import user_message
from offbench.schema import WEIGHTS_FILE

# Each command imports the modules it needs when it runs, so that ``offbench --help`` and a bad
# flag answer at once instead of after importing torch, TorchRL and pandas.

__all__ = ["main"]


class BadInput(ValueError):
    """Raised for user errors; main() prints the message and exits 2."""


def _parse_value(text: str, what: str) -> Any:
    """A TOML value (``0.5``, ``true``, ``[1, 2]``, ``{name = "markov"}``), else the text itself."""
    if not text.strip():
        raise BadInput(f"{what} has no value")
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _parse_options(items: Sequence[str] | None, what: str) -> dict[str, Any]:
    options: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise BadInput(f"{what} {item!r} must look like key=value")
        key, value = item.split("=", 1)
        key = key.strip()
        if not key:
            raise BadInput(f"{what} {item!r} has no key")
        if key in options:
            raise BadInput(f"{what} sets {key!r} twice")
        options[key] = _parse_value(value.strip(), f"{what} {key}=")
    return options


def _parse_list(text: str | None, kind: type, what: str) -> list | None:
    if text is None:
        return None
    parts = [v.strip() for v in text.split(",")]
    if not any(parts):
        raise BadInput(f"{what} is empty")
    if not all(parts):
        raise BadInput(f"{what} has an empty item: {text!r}")
    try:
        values = [kind(v) for v in parts]
    except ValueError:
        raise BadInput(f"{what} must be a comma-separated list of {kind.__name__}s, got {text!r}") from None
    seen = set()
    for v in values:
        if v in seen:
            raise BadInput(f"{what} lists {v} twice")
        seen.add(v)
    return values


# ----------------------------------------------------------------------------- run
def _grid_arguments(args: argparse.Namespace) -> dict[str, Any]:
    """The keyword arguments of :func:`offbench.api.make_grid` that the flags give."""
    kwargs: dict[str, Any] = {}
    if args.env is not None:
        kwargs["envs"] = _parse_list(args.env, str, "--env")
    if args.algo is not None:
        kwargs["algos"] = _parse_list(args.algo, str, "--algo")
    if args.seeds is not None:
        seeds = _parse_list(args.seeds, int, "--seeds")
        if any(s < 0 for s in seeds):
            raise BadInput("--seeds must be non-negative")
        # Seeds are unsigned 64-bit integers (torch's generators take no more), as in offbench.run.
        if any(s >= 2**64 for s in seeds):
            raise BadInput(f"--seeds must be integers in [0, 2**64), got {max(seeds)}")
        kwargs["seeds"] = seeds
    if args.out is not None:
        if not args.out.strip():
            raise BadInput("--out is empty")
        kwargs["out"] = args.out
    if args.workers is not None:
        from offbench.grid import GridError, parse_workers

        try:
            parse_workers(args.workers, "--workers")
        except GridError as exc:
            raise BadInput(str(exc)) from None
        kwargs["workers"] = args.workers
    for name in ("num_traces", "trials", "frames"):
        value = getattr(args, name)
        if value is not None:
            if value < 1:
                raise BadInput(f"--{name.replace('_', '-')} must be >= 1")
            kwargs[name] = value
    if args.budget_fracs is not None:
        kwargs["budget_fracs"] = _parse_list(args.budget_fracs, float, "--budget-fracs")
    if args.time_limit is not None:
        if not (args.time_limit > 0 and args.time_limit != float("inf")):
            raise BadInput(f"--time-limit must be a finite number of seconds > 0, got {args.time_limit}")
        kwargs["time_limit"] = args.time_limit
    if args.quick:
        kwargs["quick"] = True
    env_options = _parse_options(args.env_opt, "--env-opt")
    if env_options:
        kwargs["env_options"] = env_options
    algo_options: dict[str, dict[str, Any]] = {}
    for key, value in _parse_options(args.algo_opt, "--algo-opt").items():
        if "." not in key or not all(key.split(".", 1)):
            raise BadInput(f"--algo-opt {key!r} must look like ALGO.key=value")
        algo, name = key.split(".", 1)
        algo_options.setdefault(algo, {})[name] = value
    if algo_options:
        kwargs["algo_options"] = algo_options
    return kwargs


def _grid_file(path: str | None, algos: list[str] | None) -> Any:
    """The grid file, as a :class:`~offbench.grid.Grid` when ``--algo`` narrows its policies: the
    file's ``algo_options`` of the policies left out then do not apply (``--algo-opt`` for a policy
    not run is still refused)."""
    if path is None or algos is None or "all" in algos:
        return path
    from offbench.grid import load_grid

    grid = load_grid(path)
    grid.algo_options = {algo: options for algo, options in grid.algo_options.items() if algo in algos}
    return grid


def _print_summary(console, result, requested: set[str]) -> None:
    """The summary of a run: one table per block (env, env options, protocol), never pooled."""
    from rich.table import Table

    from offbench.results import read_run
    from offbench.scores import block_label, summary_table

    if not result.fleet_episodes.empty:
        _print_fleet_summary(console, result.fleet_episodes, requested)
    if result.episodes.empty:
        if result.fleet_episodes.empty:
            console.print("no summary: no cell finished")
        return
    runs = {}
    for outcome in result.outcomes:
        run = read_run(outcome.run_dir)
        if run is not None and run.get("status") == "ok":
            runs[outcome.cell.run_id] = run
    try:
        table = summary_table(result.episodes, runs)
    except ValueError as exc:
        console.print(f"no summary: {exc}")
        return
    for (env_id, env_config, protocol), rows in table.groupby(["env_id", "env_config", "protocol"], sort=False):
        title = block_label(env_id, env_config, protocol)
        view = Table(title=f"{title}  (score: normalised mean return, 0 = all-robot, 1 = hindsight oracle)")
        learned = bool(rows["learned"].any())
        names = ["policy", "seeds", "episodes", "mean return", "score", "IQM [95% CI]", "cloud queries/ep", "accuracy"]
        if learned:
            names.append("training")
        for name in names:
            view.add_column(name, justify="left" if name in ("policy", "training") else "right", no_wrap=True)
        for row in rows.itertuples(index=False):
            label = row.algo if row.algo in requested else f"{row.algo} (reference)"
            if row.masked:
                label += f" [masked actions: {row.masked_actions:.1f}/ep]"
            iqm = f"{row.iqm:.3f}" + (f" [{row.iqm_low:.3f}, {row.iqm_high:.3f}]" if row.runs > 1 else "")
            cells = [label, str(row.seeds), str(row.episodes), f"{row.mean_return:.1f}",
                     f"{row.score:.3f}", iqm, f"{row.cloud_queries:.1f}", f"{row.accuracy:.3f}"]
            if learned:
                cells.append(_training_text(row) if row.learned else "")
            view.add_row(*cells)
        console.print(view)
        flagged = [r.algo for r in rows.itertuples(index=False) if r.masked]
        if flagged:
            console.print(
                f"  {', '.join(flagged)} took masked actions (executed as docs/dynamics.md defines; "
                "a reuse of an empty cache outputs no prediction)"
            )


def _print_fleet_summary(console, fleet_episodes, requested: set[str]) -> None:
    """The fleet blocks of a run's summary (score 0 = all-robot, 1 = the bound on the optimum)."""
    from rich.table import Table

    from offbench.fleet_scores import FleetScoreError, fleet_leaderboard
    from offbench.report.fleet import fleet_table

    try:
        blocks = fleet_leaderboard(fleet_episodes)
    except FleetScoreError as exc:
        console.print(f"no fleet summary: {exc}", **_LINE)
        return
    for block in blocks:
        table = fleet_table(block)
        view = Table(title=f"{block.label}  (score: 0 = all-robot, 1 = the bound on the fleet's hindsight optimum)")
        for name, align in zip(table.columns, table.align):
            view.add_column(name, justify="left" if align == "l" else "right", no_wrap=True)
        for row in table.rows:
            name = row[0]
            reference = name not in requested and (name in ("all-robot", "bound") or name.startswith("bound:"))
            view.add_row(*([f"{name} (reference)"] if reference else [name]), *row[1:])
        console.print(view)


def _training_text(row) -> str:
    """``250,000 frames (quick budget)``, and whether the time limit stopped training."""
    frames = f"{row.train_frames:,.0f} frames" if row.train_frames == row.train_frames else "frames unknown"
    text = f"{frames} ({row.train_budget} budget)"
    if row.time_limit_known and row.time_limit_hit:
        text += f", time limit stopped {int(row.time_limit_hit)} of {int(row.time_limit_known)} run(s)"
    return text


#: A message printed as one line: never wrapped, no markup or highlighting of its text.
_LINE = {"markup": False, "highlight": False, "soft_wrap": True}


def _write_run_report(console: Any, out: Path, skip: str | None) -> None:
    """The last line of a run: its results directory's report, written into ``out/report``, or
    the one command that writes it. The report only reads the results (and writes each of its
    own files atomically), so it cannot change them; a report that fails says why in one line and
    leaves the exit status to the cells (docs/results.md)."""
    import shlex

    command = shlex.join(["offbench", "report", str(out)])
    if skip:
        console.print(f"report not written ({skip}); write it with: {command}", **_LINE)
        return
    try:
        from offbench.report import write_report

        with console.status(f"writing the report of {out} ...") if console.is_terminal else contextlib.nullcontext():
            path = write_report(out, command=command)
    except KeyboardInterrupt:
        console.print(f"report interrupted; write it with: {command}", **_LINE)
        return
    except Exception as exc:
        console.print(f"report not written: {user_message(exc)}; write it with: {command}", **_LINE)
        return
    console.print(f"report of every finished run in {out}: {path}/index.html (and leaderboard.md, PNG figures)",
                  **_LINE)


def _cmd_run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from offbench import api
    from offbench.executors import quiet_torchrl
    from offbench.fleets import fleet_algo_registry, fleet_env_registry, get_algo_entry, is_fleet
    from offbench.progress import RunProgress, budget_lines
    from offbench.provenance import library_versions
    from offbench.published import version_drift
    from offbench.registry import algo_registry, env_registry

    quiet_torchrl()
    # Logs and CI have no terminal width; a fixed one keeps the table readable there.
    console = Console(width=None if sys.stdout.isatty() else 160)
    kwargs = _grid_arguments(args)
    checking = console.status("checking the grid (ids, options, the traces of every split)") \
        if console.is_terminal and not args.quiet else contextlib.nullcontext()
    with checking:
        plan = api.plan(_grid_file(args.grid, kwargs.get("algos")), yes=args.yes, executor=args.executor,
                        address=args.address, **kwargs)
    requested = set(plan.requested)
    n_refs = sum(1 for c in plan.cells if c.cell.algo not in requested)
    grid = plan.grid
    console.print(
        f"offbench: {len(plan.cells)} cells ({len(grid.envs)} env(s) x {len(grid.algo_ids())} policies x "
        f"{len(grid.seeds)} seed(s), plus {n_refs} reference cell(s)) -> {plan.out}"
    )
    for line in env_registry.refused() + algo_registry.refused() + fleet_env_registry.refused() + fleet_algo_registry.refused():
        console.print(f"  note: {line}")
    if "all" in grid.algos:
        for name, reason in sorted(algo_registry.broken().items()):
            console.print(f"  note: 'all' leaves out the broken algorithm {name!r}: {reason}")
        if any(is_fleet(e) for e in grid.envs):
            for name, reason in sorted(fleet_algo_registry.broken().items()):
                console.print(f"  note: 'all' leaves out the broken fleet policy {name!r}: {reason}")
    learners = [a for a in grid.algo_ids() if any(get_algo_entry(e, a).learns for e in grid.envs if a in grid.algo_ids(e))]
    if learners:
        for line in budget_lines(grid, learners):
            console.print(line, **_LINE)

    if plan.executor == "ray":
        where = f"the Ray cluster at {plan.address}" if plan.address else f"a local Ray with {plan.workers} CPU(s)"
        console.print(f"executor: ray, on {where}; every node must see {plan.out}")
    elif plan.workers > 1 and len(plan.cells) > 1:
        console.print(f"{min(plan.workers, len(plan.cells))} worker processes, longest cells first")
    display = RunProgress(console, plan.cells, workers=plan.workers, quiet=args.quiet,
                          share_seeds=not args.no_share_seeds)
    # Training's own bars (tqdm, on stderr) only where no live display shares the terminal.
    progress_bars = (not display.live and not args.quiet and plan.workers == 1 and plan.executor == "local"
                     and sys.stderr.isatty())
    started = time.perf_counter()
    with display:
        result = api.execute(plan, resume=not args.no_resume, progress=progress_bars, on_done=display.done,
                             on_start=display.start, share_seeds=not args.no_share_seeds)
    console.print(f"finished in {time.perf_counter() - started:.1f} s; results in {plan.out}/")
    _print_summary(console, result, requested)
    drift = version_drift(library_versions(), "this run")
    if drift:
        console.print(drift, **_LINE)
    kept = [o for o in result.outcomes if o.kept_previous]
    for outcome in kept:
        console.print(f"  note: {outcome.cell.run_id} failed this time; its previous result is kept and shown")
    code = 0
    if result.failed:
        console.print(f"{len(result.failed)} cell(s) failed; the others are kept (rerun to retry the failed ones)")
        code = 1
    skip = "--no-report" if args.no_report else None
    if skip is None and os.environ.get("OFFBENCH_NO_REPORT", "") not in ("", "0"):
        skip = "OFFBENCH_NO_REPORT is set"
    _write_run_report(console, plan.out, skip)
    return code


# ------------------------------------------------------------------------ evaluate
def _cmd_evaluate(args: argparse.Namespace) -> int:
    import pandas as pd

    from offbench.pipeline import reevaluate

    new, stored = reevaluate(args.run_dir)
    columns = [c for c in stored.columns if c in new.columns]
    same = len(new) == len(stored)
    if same:
        try:
            pd.testing.assert_frame_equal(
                new[columns].reset_index(drop=True), stored[columns].reset_index(drop=True), check_exact=True
            )
        except AssertionError:
            same = False
    print(
        f"{args.run_dir}: {len(new)} episodes, mean return {new['return'].mean():.2f} "
        f"(stored {stored['return'].mean():.2f}): "
        + ("identical to the stored episodes table" if same else "DIFFERS from the stored episodes table")
    )
    return 0 if same else 1


# ---------------------------------------------------------------------------- list
def _cmd_list(args: argparse.Namespace) -> int:
    from offbench.listing import list_command

    return list_command(args.ids)


# -------------------------------------------------------------------------- traces
def _cmd_traces_export(args: argparse.Namespace) -> int:
    from offbench import make_env

    out = Path(args.out)
    if not args.out.strip():
        raise BadInput("--out is empty")
    if out.is_dir():
        raise BadInput(f"--out {out} is a directory; give a .parquet file name")
    options = _parse_options(args.env_opt, "--env-opt")
    env = make_env(args.env_id, num_envs=1, seed=0, split=args.split, **options)
    extra = {**env.describe(), "split": args.split, "env_options": options}
    path = env.bank.to_parquet(out, extra_metadata=extra)
    print(f"wrote {env.bank.num_traces} traces x {env.bank.horizon} steps of {args.env_id} ({args.split}) to {path}")
    return 0


def _cmd_traces_link_examples(args: argparse.Namespace) -> int:
    from offbench.envs.links.mahimahi import (
        EXAMPLE_TRACES,
        MAX_EXAMPLE_SECONDS,
        MAX_KEY,
        read_mahimahi,
        write_example_traces,
    )

    if not args.out.strip():
        raise BadInput("--out is empty")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {out} exists and is not a directory")
    if not 0 < args.seconds <= MAX_EXAMPLE_SECONDS:
        raise BadInput(f"--seconds must be a number in (0, {MAX_EXAMPLE_SECONDS:g}] (a trace loops, so an hour "
                       f"is plenty), got {args.seconds:g}")
    if not 0 <= args.key <= MAX_KEY:
        raise BadInput(f"--key must be an integer in [0, 2**63 - 1] (link keys are int64), got {args.key}")
    for path in write_example_traces(out, seconds=args.seconds, key=args.key):
        times = read_mahimahi(path)
        mean = times.numel() * 1500 * 8 / 1e6 / (int(times[-1]) / 1000)
        print(f"{path}: {times.numel()} delivery opportunities, period {int(times[-1])} ms, mean {mean:.1f} Mbit/s "
              f"(generated by the Markov model {EXAMPLE_TRACES[path.name]}, not measured)")
    print('use one with --env-opt \'network={name="trace", path="PATH"}\'')
    return 0


# -------------------------------------------------------------------------- report
def _cmd_report(args: argparse.Namespace) -> int:
    import shlex

    from offbench.report import write_report

    # The command as the user could retype it, for the report's provenance block.
    command = ["offbench", "report", args.results_dir]
    command += ["--out", args.out] if args.out else []
    command += ["--seed", str(args.seed)] if args.seed else []
    out = write_report(args.results_dir, args.out, seed=args.seed, command=shlex.join(command))
    print(f"wrote the report of {args.results_dir} to {out}/ (leaderboard.md, index.html, README.md, PNG figures)")
    from offbench.currency import results_other_code
    from offbench.published import results_drift, results_uncommitted

    for note in (results_drift(args.results_dir), results_other_code(args.results_dir),
                 results_uncommitted(args.results_dir)):
        if note:
            print(note)
    return 0


# ---------------------------------------------------------------------------- main
class _Parser(argparse.ArgumentParser):
    """argparse that exits 2 with one line (its default prints the whole usage first)."""

    def error(self, message: str):  # noqa: D401 - argparse's hook
        raise BadInput(message)


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="offbench", description="Benchmark robot offloading policies on TorchRL.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser(
        "run",
        help="run a grid of env x policy x seed cells",
        description="Run a grid from a TOML file and/or flags. With no grid file and neither --env nor "
        "--algo, runs the default benchmark: every registered policy on the five built-in scenarios, "
        "seeds 0,1,2, learners with the quick budget, into results/default (the same grid and place as "
        "benchmarks/grids/default.toml). Otherwise learners train with their full default budget unless "
        "--quick, --frames or --time-limit say otherwise, into results. A run ends by writing the report "
        "of its results directory into OUT/report (--no-report: only name the command that does).",
    )
    run.add_argument("grid", nargs="?", help="grid file (TOML); flags override its values")
    run.add_argument("--env", help="comma-separated env ids (default: the five built-in scenarios)")
    run.add_argument("--algo", help="comma-separated algorithm ids, or 'all' (default: all)")
    run.add_argument("--seeds", help="comma-separated seeds (default: 0,1,2)")
    run.add_argument("--out", help="results directory (default: results/default for the default benchmark, else results)")
    run.add_argument("--workers", help="local worker processes, or the CPUs of a local Ray; auto: every CPU this "
                     "process may use, divided by OFFBENCH_NUM_THREADS (default: auto for the default benchmark, else 1 or the grid file's)")
    run.add_argument("--executor", choices=["local", "ray"], default="local",
                     help="run cells locally (default) or as Ray tasks (needs the ray extra)")
    run.add_argument("--address", help="with --executor ray: an existing cluster, e.g. auto (default: start a local Ray)")
    run.add_argument("--budget-fracs", help="evaluation budget fractions, each in (0, 1]")
    run.add_argument("--trials", type=int, help="trials per (trace, budget) (default: 4)")
    run.add_argument("--num-traces", type=int, help="test traces (default: 100)")
    run.add_argument("--quick", action="store_true", help="train learners with their quick budgets (about a minute each on one core)")
    run.add_argument("--frames", type=int, help="training frames of every learning algorithm")
    run.add_argument("--time-limit", type=float, help="training seconds of every learning algorithm (a cap)")
    run.add_argument("--env-opt", action="append", metavar="KEY=VALUE", help="env option, e.g. reward=paper-text")
    run.add_argument("--algo-opt", action="append", metavar="ALGO.KEY=VALUE", help="algorithm option, e.g. threshold.step=0.1")
    run.add_argument("--no-resume", action="store_true", help="rerun cells that already finished")
    run.add_argument("--no-share-seeds", action="store_true",
                     help="run every seed of a policy whose results do not depend on the seed (by default its "
                     "lowest seed runs and the others copy that table)")
    run.add_argument("--yes", action="store_true", help="confirm a grid of more than 1,000 cells or a sweep of more than 1,000 candidates")
    run.add_argument("--quiet", action="store_true", help="no progress display or per-cell lines (failures still print)")
    run.add_argument("--no-report", action="store_true",
                     help="do not write OUT/report at the end (the last line names the command that does; "
                     "OFFBENCH_NO_REPORT=1 in the environment does the same)")
    run.set_defaults(func=_cmd_run)

    evaluate = sub.add_parser(
        "evaluate",
        help="re-evaluate a finished run from its saved config and weights",
        description=f"Rebuild a run's policy (loading {WEIGHTS_FILE} for learned ones), play the evaluation "
        "protocol again and compare with the stored episodes table (exit 1 if they differ).",
    )
    evaluate.add_argument("run_dir")
    evaluate.set_defaults(func=_cmd_evaluate)

    lst = sub.add_parser(
        "list", help="list registered envs and algorithms (and broken plugins), or the options of some",
        description="Without ids: every registered env and algorithm, and broken or refused plugins. "
        "With ids: each one's options, their kinds, ranges and defaults.",
    )
    lst.add_argument("ids", nargs="*", metavar="ID", help="show the options of these envs or algorithms")
    lst.set_defaults(func=_cmd_list)

    traces = sub.add_parser("traces", help="trace bank tools")
    traces_sub = traces.add_subparsers(dest="traces_command", required=True, parser_class=_Parser)
    export = traces_sub.add_parser("export", help="write the traces an env replays to a Parquet file")
    export.add_argument("env_id")
    export.add_argument("--split", choices=["train", "val", "test"], default="test")
    export.add_argument("--out", required=True, help="output .parquet file")
    export.add_argument("--env-opt", action="append", metavar="KEY=VALUE", help="env option")
    export.set_defaults(func=_cmd_traces_export)
    examples = traces_sub.add_parser(
        "link-examples",
        help="write example Mahimahi uplink traces generated from the Markov link model",
        description="Write example Mahimahi-format uplink traces (one line per 1,500-byte delivery "
        "opportunity, in ms) generated by offbench's Markov capacity model. They are synthetic: no real "
        "network traces ship with offbench.",
    )
    examples.add_argument("--out", required=True, help="directory to write the traces to")
    examples.add_argument("--seconds", type=float, default=60.0, help="length of each trace before it loops (default 60)")
    examples.add_argument("--key", type=int, default=0, help="key of the generated link episode (default 0)")
    examples.set_defaults(func=_cmd_traces_link_examples)
    from offbench.envs.video.builder import register_cli as register_video_cli
    register_video_cli(traces_sub)

    report = sub.add_parser(
        "report",
        help="write the leaderboard (Markdown, HTML) and figures of a results directory",
        description="Read every finished run under RESULTS_DIR and write leaderboard.md, index.html "
        "(self-contained), PNG figures and README.md (what the report holds, in figures). What is left out "
        "(failed runs, tables without run.json) is listed.",
    )
    report.add_argument("results_dir", metavar="RESULTS_DIR", help="a results directory (offbench run --out)")
    report.add_argument("--out", help="report directory (default: RESULTS_DIR/report)")
    report.add_argument("--seed", type=int, default=0, help="seed of the bootstrap intervals (default: 0)")
    report.set_defaults(func=_cmd_report)
    from offbench.tune_command import register_cli as register_tune_cli
    register_tune_cli(sub)
    return parser


def _user_error_types() -> tuple[type[BaseException], ...]:
    from offbench.executors import RayUnavailableError
    from offbench.registry import BrokenEntryError, UnknownIdError

    return (BadInput, ValueError, LookupError, UnknownIdError, BrokenEntryError, OSError, RayUnavailableError)


class _Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C: stop the workers, keep what finished."""


def _on_sigterm(signum: int, frame: Any) -> None:
    raise _Terminated()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``offbench`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        args = _parser().parse_args(argv)
        return int(args.func(args))
    except KeyboardInterrupt as exc:
        how = "terminated" if isinstance(exc, _Terminated) else "interrupted"
        print(f"offbench: {how}; finished cells are kept, rerun to resume", file=sys.stderr)
        return 143 if isinstance(exc, _Terminated) else 130
    except BrokenPipeError:
        # The reader went away (``offbench list | head``): stop quietly.
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except OSError:
            pass
        return 0
    except Exception as exc:
        if debug:
            raise
        user = isinstance(exc, _user_error_types())
        hint = "" if user else " (an internal error: rerun with --debug for the traceback)"
        print(f"offbench: error: {user_message(exc)}{hint}", file=sys.stderr)
        return 2 if user else 1
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
