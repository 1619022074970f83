"""The ``offbench`` command line: run grids, list the registries, export traces.

Exit status: 0 on success, 1 when some cells failed (the others are kept), 2 on bad input (with a
one-line reason, before any work starts).
"""

from __future__ import annotations

import argparse
import sys
import time
import tomllib
from pathlib import Path
from typing import Any, Sequence

__all__ = ["main"]


class _BadInput(Exception):
    """Raised for user errors; main() prints the message and exits 2."""


def _parse_value(text: str) -> Any:
    """A TOML scalar or list (``0.5``, ``true``, ``[1, 2]``), else the text itself."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _parse_options(items: Sequence[str] | None, what: str) -> dict[str, Any]:
    options: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise _BadInput(f"{what} {item!r} must look like key=value")
        key, value = item.split("=", 1)
        options[key.strip()] = _parse_value(value.strip())
    return options


def _parse_list(text: str | None, kind: type, what: str) -> list | None:
    if text is None:
        return None
    try:
        values = [kind(v.strip()) for v in text.split(",") if v.strip()]
    except ValueError:
        raise _BadInput(f"{what} must be a comma-separated list of {kind.__name__}s, got {text!r}") from None
    if not values:
        raise _BadInput(f"{what} is empty")
    return values


# ----------------------------------------------------------------------------- run
def _build_grid(args: argparse.Namespace):
    from .evaluation import EvalProtocol
    from .grid import QUICK_TRAIN, Grid, load_grid

    grid = load_grid(args.grid) if args.grid else Grid(seeds=[0, 1, 2], train=dict(QUICK_TRAIN))
    if args.env:
        grid.envs = _parse_list(args.env, str, "--env")
    if args.algo:
        grid.algos = _parse_list(args.algo, str, "--algo")
    if args.seeds:
        grid.seeds = _parse_list(args.seeds, int, "--seeds")
    if args.out:
        grid.out = args.out
    if args.workers is not None:
        if args.workers < 1:
            raise _BadInput("--workers must be >= 1")
        grid.workers = args.workers
    protocol = {}
    if args.budget_fracs:
        protocol["budget_fracs"] = tuple(_parse_list(args.budget_fracs, float, "--budget-fracs"))
    if args.trials is not None:
        protocol["trials"] = args.trials
    if args.num_traces is not None:
        protocol["num_traces"] = args.num_traces
    if protocol:
        grid.protocol = EvalProtocol.from_config(grid.protocol.to_dict(), **protocol)
    if args.frames is not None:
        if args.frames < 1:
            raise _BadInput("--frames must be >= 1")
        grid.train["frames"] = args.frames
    if args.time_limit is not None:
        if args.time_limit <= 0:
            raise _BadInput("--time-limit must be > 0 seconds")
        grid.train["time_limit"] = args.time_limit
    grid.env_options.update(_parse_options(args.env_opt, "--env-opt"))
    for key, value in _parse_options(args.algo_opt, "--algo-opt").items():
        if "." not in key:
            raise _BadInput(f"--algo-opt {key!r} must look like ALGO.key=value")
        algo, name = key.split(".", 1)
        grid.algo_options.setdefault(algo, {})[name] = value
    return grid


def _print_summary(console, out_dir: Path, requested: set[str]) -> None:
    from rich.table import Table

    from .results import load_episodes
    from .scores import summary_table

    episodes, _ = load_episodes(out_dir)
    table = summary_table(episodes)
    for (env_id, env_config), rows in table.groupby(["env_id", "env_config"], sort=False):
        title = env_id + (f" {env_config}" if env_config else "")
        view = Table(title=f"{title}  (score: 0 = all-robot, 1 = hindsight oracle, paired per episode)")
        for name in ("policy", "seeds", "episodes", "mean return", "median return", "score", "cloud queries/ep", "accuracy"):
            view.add_column(name, justify="left" if name == "policy" else "right")
        for row in rows.itertuples(index=False):
            label = row.algo if row.algo in requested else f"{row.algo} (reference)"
            view.add_row(
                label,
                str(row.seeds),
                str(row.episodes),
                f"{row.mean_return:.1f}",
                f"{row.median_return:.1f}",
                f"{row.score:.3f}",
                f"{row.cloud_queries:.1f}",
                f"{row.accuracy:.3f}",
            )
        console.print(view)


def _cmd_run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from .pipeline import run_grid, validate_cells
    from .registry import algo_registry

    # Logs and CI have no terminal width; a fixed one keeps the table readable there.
    console = Console(width=None if sys.stdout.isatty() else 120)
    grid = _build_grid(args)
    cells = validate_cells(grid.cells())
    out_dir = Path(grid.out)
    console.print(
        f"offbench: {len(cells)} cells ({len(grid.envs)} env(s) x {len(grid.algo_ids())} policies x "
        f"{len(grid.seeds)} seed(s), plus references) -> {out_dir}"
    )
    learners = [a for a in grid.algo_ids() if algo_registry.get(a).learns]
    if learners and grid.train:
        budget = ", ".join(f"{k}={v}" for k, v in sorted(grid.train.items()))
        console.print(f"learning algorithms ({', '.join(learners)}) train with {budget}")
        if not args.grid and args.frames is None and args.time_limit is None:
            console.print(
                "  (a quick budget; for the full one run: offbench run benchmarks/grids/full.toml)"
            )
    progress_bars = grid.workers == 1 and not args.quiet
    started = time.perf_counter()
    failures = []
    with Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        console=console, transient=False, disable=args.quiet,
    ) as progress:
        task = progress.add_task("cells", total=len(cells))

        def on_done(outcome) -> None:
            progress.advance(task)
            tag = {"ok": "done", "skipped": "skipped (finished before)", "failed": "FAILED"}[outcome.status]
            if outcome.status == "failed":
                failures.append(outcome)
            if not args.quiet or outcome.status == "failed":
                progress.console.print(
                    f"  {outcome.cell.run_id}: {tag}"
                    + (f" in {outcome.seconds:.1f} s" if outcome.status == "ok" else "")
                    + (f": {outcome.error}" if outcome.error else "")
                )

        run_grid(
            cells, out_dir, workers=grid.workers, resume=not args.no_resume, on_done=on_done,
            progress=progress_bars,
        )
    console.print(f"finished in {time.perf_counter() - started:.1f} s; results in {out_dir}/")
    try:
        _print_summary(console, out_dir, set(grid.algo_ids()))
    except ValueError as exc:
        console.print(f"no summary: {exc}")
    if failures:
        console.print(f"{len(failures)} cell(s) failed; see run.json in their run directories")
        return 1
    return 0


# ------------------------------------------------------------------------ evaluate
def _cmd_evaluate(args: argparse.Namespace) -> int:
    import pandas as pd

    from .pipeline import reevaluate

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
    from .registry import algo_registry, env_registry

    print("envs:")
    for entry in env_registry.entries():
        print(f"  {entry.id:<20} {entry.description}")
    print("algorithms:")
    for entry in algo_registry.entries():
        tags = [t for t, on in (("learns", entry.learns), ("stochastic", entry.stochastic), ("privileged", entry.privileged)) if on]
        suffix = f"  [{', '.join(tags)}]" if tags else ""
        print(f"  {entry.id:<20} {entry.description}{suffix}")
    return 0


# -------------------------------------------------------------------------- traces
def _cmd_traces_export(args: argparse.Namespace) -> int:
    from . import make_env

    options = _parse_options(args.env_opt, "--env-opt")
    env = make_env(args.env_id, num_envs=1, seed=0, split=args.split, **options)
    extra = {**env.describe(), "split": args.split, "env_options": options}
    path = env.bank.to_parquet(args.out, extra_metadata=extra)
    print(f"wrote {env.bank.num_traces} traces x {env.bank.horizon} steps of {args.env_id} ({args.split}) to {path}")
    return 0


# -------------------------------------------------------------------------- report
def _cmd_report(args: argparse.Namespace) -> int:
    import shlex

    from .report import write_report

    # The command as the user could retype it, for the report's provenance block.
    command = ["offbench", "report", args.results_dir]
    command += ["--out", args.out] if args.out else []
    command += ["--seed", str(args.seed)] if args.seed else []
    out = write_report(args.results_dir, args.out, seed=args.seed, command=shlex.join(command))
    print(f"wrote the report of {args.results_dir} to {out}/ (leaderboard.md, index.html, PNG figures)")
    return 0


# ---------------------------------------------------------------------------- main
def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="offbench", description="Benchmark robot offloading policies on TorchRL."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser(
        "run",
        help="run a grid of env x policy x seed cells",
        description="Run a grid from a TOML file and/or flags. With no arguments, runs the default "
        "benchmark: every registered policy on Faces-v0 and Faces-Staged-v0, seeds 0,1,2, into ./results.",
    )
    run.add_argument("grid", nargs="?", help="grid file (TOML); flags override its values")
    run.add_argument("--env", help="comma-separated env ids (default: Faces-v0,Faces-Staged-v0)")
    run.add_argument("--algo", help="comma-separated algorithm ids, or 'all' (default: all)")
    run.add_argument("--seeds", help="comma-separated seeds (default: 0,1,2)")
    run.add_argument("--out", help="results directory (default: results)")
    run.add_argument("--workers", type=int, help="local worker processes (default: 1)")
    run.add_argument("--budget-fracs", help="evaluation budget fractions, each in (0, 1]")
    run.add_argument("--trials", type=int, help="trials per (trace, budget) (default: 4)")
    run.add_argument("--num-traces", type=int, help="test traces (default: 100)")
    run.add_argument("--frames", type=int, help="training frames of every learning algorithm")
    run.add_argument("--time-limit", type=float, help="training seconds of every learning algorithm (at most)")
    run.add_argument("--env-opt", action="append", metavar="KEY=VALUE", help="env option, e.g. reward=paper-text")
    run.add_argument("--algo-opt", action="append", metavar="ALGO.KEY=VALUE", help="algorithm option, e.g. threshold.step=0.1")
    run.add_argument("--no-resume", action="store_true", help="rerun cells that already finished")
    run.add_argument("--quiet", action="store_true", help="no progress bar or per-cell lines")
    run.set_defaults(func=_cmd_run)

    evaluate = sub.add_parser(
        "evaluate",
        help="re-evaluate a finished run from its saved config and weights",
        description="Rebuild a run's policy (loading policy.pt for learned ones), play the evaluation "
        "protocol again and compare with the stored episodes table (exit 1 if they differ).",
    )
    evaluate.add_argument("run_dir")
    evaluate.set_defaults(func=_cmd_evaluate)

    lst = sub.add_parser("list", help="list registered envs and algorithms")
    lst.set_defaults(func=_cmd_list)

    traces = sub.add_parser("traces", help="trace bank tools")
    traces_sub = traces.add_subparsers(dest="traces_command", required=True)
    export = traces_sub.add_parser("export", help="write the traces an env replays to a Parquet file")
    export.add_argument("env_id")
    export.add_argument("--split", choices=["train", "val", "test"], default="test")
    export.add_argument("--out", required=True, help="output .parquet file")
    export.add_argument("--env-opt", action="append", metavar="KEY=VALUE", help="env option")
    export.set_defaults(func=_cmd_traces_export)
    from .envs.video.builder import register_cli as register_video_cli
    register_video_cli(traces_sub)

    report = sub.add_parser(
        "report",
        help="write the leaderboard (Markdown, HTML) and figures of a results directory",
        description="Read every finished run under RESULTS_DIR and write leaderboard.md, index.html "
        "(self-contained) and PNG figures. Failed runs are left out and listed.",
    )
    report.add_argument("results_dir", metavar="RESULTS_DIR", help="a results directory (offbench run --out)")
    report.add_argument("--out", help="report directory (default: RESULTS_DIR/report)")
    report.add_argument("--seed", type=int, default=0, help="seed of the bootstrap intervals (default: 0)")
    report.set_defaults(func=_cmd_report)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``offbench`` console script."""
    args = _parser().parse_args(argv)
    from .envs.traces import TraceFileError
    from .registry import UnknownIdError

    try:
        return int(args.func(args))
    except (_BadInput, UnknownIdError, TraceFileError, ValueError, FileNotFoundError) as exc:
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"offbench: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("offbench: interrupted; finished cells are kept, rerun to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
