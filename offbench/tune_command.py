"""The ``offbench tune`` command: its flags, what it prints, and the per-env override file it writes.

The study itself (planning, trials, the Optuna storage) is :mod:`offbench.tuning`'s.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from offbench.provenance import canonical_json
from offbench.tuning import StudyResult, import_optuna, plan_study, run_study, settings_text, toml_value

__all__ = ["register_cli", "override_text", "override_values", "docs_line"]


#: Settings a per-env override never holds: the budget is the study's, not the env's.
_BUDGET = ("frames", "time_limit")


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, (list, tuple)) else value


def _best_config(result: StudyResult) -> tuple[Any, dict[str, Any]]:
    from offbench.building import resolve_algo_config
    from offbench.fleets import algos_for

    entry = algos_for(result.spec.env_id).get(result.spec.algo)
    options = {**result.spec.fixed, **(result.best or {}).get("settings", {})}
    return entry, resolve_algo_config(entry, options, result.spec.env_id)


def override_values(result: StudyResult) -> dict[str, Any]:
    """The per-env table that makes the env's config the best trial's: every setting but the budget
    in which that config differs from the policy's defaults (an existing table's values included,
    since the new one replaces it)."""
    from offbench.building import resolve_algo_config

    entry, best = _best_config(result)
    plain = resolve_algo_config(entry, {}, None)
    return {k: v for k, v in best.items() if k not in _BUDGET and _plain(v) != _plain(plain.get(k))}


def _replaced_by_preset(result: StudyResult) -> list[str]:
    """Settings the table cannot give because the config's preset replaces an env's values."""
    import dataclasses

    from offbench.building import resolve_algo_config

    entry, best = _best_config(result)
    adopted = dataclasses.replace(entry, env_defaults={**entry.env_defaults, result.spec.env_id: override_values(result)})
    budget = {k: v for k, v in result.spec.fixed.items() if k in _BUDGET}
    config = resolve_algo_config(adopted, budget, result.spec.env_id)
    return sorted(k for k in best if _plain(best[k]) != _plain(config.get(k)))


def docs_line(result: StudyResult, command: str) -> str:
    """The row of docs/algorithms.md's table of per-env overrides that names this study."""
    spec, best, counts = result.spec, result.best or {}, result.counts
    budget = f"{spec.frames:,} frames ({spec.budget})" if spec.frames is not None else "no training"
    current = f", current settings {result.current['value']:.3f}" if result.current is not None else ""
    values = settings_text(override_values(result)) or "none (the defaults)"
    return (f"| {spec.algo} | {spec.env_id} | {values} | `{command}` | "
            f"{sum(counts.values())} ({counts['complete']} complete, {counts['pruned']} pruned, "
            f"{counts['infeasible']} infeasible) | "
            f"{best.get('value', float('nan')):.3f}{current} (val {spec.val.label}, {budget}, seed {spec.seed}) |")


def override_text(result: StudyResult, command: str) -> str:
    """The per-env override file of a study: comments naming the study, then ``[env."<env id>"]``."""
    spec, best, counts = result.spec, result.best, result.counts
    budget = f"training budget {spec.frames:,} frames ({spec.budget})" if spec.frames is not None else "no training"
    lines = [
        f"# offbench tune: the best of {sum(counts.values())} trials ({counts['complete']} complete, "
        f"{counts['pruned']} pruned, {counts['infeasible']} infeasible, {counts['failed']} failed) of the study {spec.name} ({result.path.name}).",
        f"# Best validation mean return {best['value']:.4f} (trial {best['number']}) on the val split of "
        f"{spec.env_id}: protocol {spec.val.label}, {budget}, seed {spec.seed}.",
        f"# Command: {command}",
    ]
    if result.current is not None:
        same = result.current["number"] == best["number"]
        lines.append(f"# The current settings (trial {result.current['number']}) scored {result.current['value']:.4f}"
                     + (": the study keeps them." if same else "."))
    if spec.env_options:
        lines.append(f"# Env options {canonical_json(spec.env_options)}: the configs key overrides by env id only.")
    from offbench.fleets import is_fleet

    if is_fleet(spec.env_id):
        lines.append(f"# Adopt: {spec.algo} is a fleet learner without a config file: give these as "
                     f"[algo_options.{spec.algo}] of a grid file (or --algo-opt), or as its AlgoEntry's env_defaults "
                     f'for "{spec.env_id}", and the line below into docs/algorithms.md:')
    elif spec.budget is not None:
        lines.append(f'# Adopt: put the table below into algorithms/configs/{spec.algo}.toml (replacing any '
                     f'[env."{spec.env_id}"] there), and the line below into docs/algorithms.md:')
    else:
        lines.append(f"# Adopt: {spec.algo} has no config file: give these as [algo_options.{spec.algo}] of a grid "
                     "file (or --algo-opt), and the line below into docs/algorithms.md:")
    lines.append(f"# {docs_line(result, command)}")
    values = override_values(result)
    if not values:
        lines.append(f'# (Empty: the best settings are the defaults; no [env."{spec.env_id}"] table is needed.)')
    replaced = _replaced_by_preset(result) if spec.budget is not None and not is_fleet(spec.env_id) else []
    if replaced:
        lines.append(f"# Warning: the preset replaces {', '.join(replaced)} of an env's table; give them with "
                     "--algo-opt (or a grid file) instead.")
    lines.append(f'[env."{spec.env_id}"]')
    lines += [f"{k} = {toml_value(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- command line
def register_cli(subparsers: Any) -> Any:
    """Add ``offbench tune`` to the command's subparsers; returns the new subparser."""
    tune = subparsers.add_parser(
        "tune",
        help="search a policy's settings for one env on the val split (Optuna; never the test split)",
        description="Search the settings ALGO declares (or --space) for ENV with Optuna (TPE sampler, median "
        "pruner on intermediate val returns while a learner trains). Each trial trains on the train split and "
        "scores the mean return of the paper's protocol on the val split; the test split is never read. The "
        "study is stored in STUDY_DIR/<algo>__<env>__<fingerprint>.db, so rerunning the command resumes it; "
        "the best settings are printed and written beside it as a per-env override (.toml).",
    )
    tune.add_argument("algo", metavar="ALGO", help="a registered learner or tunable heuristic")
    tune.add_argument("--env", required=True, help="the env id")
    tune.add_argument("--env-opt", action="append", metavar="KEY=VALUE", help="env option")
    tune.add_argument("--algo-opt", action="append", metavar="KEY=VALUE",
                      help="hold a setting fixed (a setting of the space is then not searched)")
    tune.add_argument("--space", action="append", metavar="KEY=VALUE",
                      help="search a setting over a list of choices ([16, 32]) or a range ({low=1e-4, high=1e-2, log=true})")
    tune.add_argument("--trials", type=int, default=20, help="finished trials the study should have (default: 20)")
    budget = tune.add_mutually_exclusive_group()
    budget.add_argument("--frames", type=int, help="training frames of every trial (default: the learner's default)")
    budget.add_argument("--quick", action="store_true", help="train every trial with the learner's quick budget")
    tune.add_argument("--seed", type=int, default=0, help="training and evaluation seed of every trial (default: 0)")
    tune.add_argument("--study-dir", default="studies", help="where the study (.db) and its result (.toml) go (default: studies)")
    tune.add_argument("--val-traces", type=int, help="val traces of the objective (default: up to 100)")
    tune.add_argument("--val-trials", type=int, default=4, help="trials per (trace, budget) of the objective (default: 4)")
    tune.add_argument("--budget-fracs", help="budget fractions (default: the paper's 0.1,0.2,0.5,0.7,1)")
    tune.add_argument("--prune-traces", type=int, help="val traces of the pruner's reports (default: up to 20, one trial)")
    tune.add_argument("--reports", type=int, default=4, help="pruner reports per training run (0: no pruning; default: 4)")
    tune.add_argument("--timeout", type=float, help="stop starting trials after this many seconds")
    tune.set_defaults(func=_cmd_tune)
    return tune


def _command(args: Any) -> str:
    import shlex

    words = ["offbench", "tune", args.algo, "--env", args.env]
    for flag in ("env_opt", "algo_opt", "space"):
        for item in getattr(args, flag) or []:
            words += [f"--{flag.replace('_', '-')}", item]
    words += ["--quick"] if args.quick else ["--frames", str(args.frames)] if args.frames is not None else []
    for flag in ("trials", "seed", "val_traces", "val_trials", "budget_fracs", "prune_traces", "reports", "study_dir"):
        value = getattr(args, flag)
        if value is not None:
            words += [f"--{flag.replace('_', '-')}", str(value)]
    return shlex.join(words)


def _cmd_tune(args: Any) -> int:
    from offbench.cli import BadInput, _parse_list, _parse_options

    for flag in ("trials", "val_trials", "frames", "val_traces", "prune_traces"):
        value = getattr(args, flag)
        if value is not None and value < 1:
            raise BadInput(f"--{flag.replace('_', '-')} must be >= 1, got {value}")
    if args.reports < 0 or args.seed < 0:
        raise BadInput("--reports and --seed must be >= 0")
    if args.timeout is not None and not (0 < args.timeout < float("inf")):
        raise BadInput(f"--timeout must be a finite number of seconds > 0, got {args.timeout}")
    if not args.study_dir.strip():
        raise BadInput("--study-dir is empty")
    if Path(args.study_dir).exists() and not Path(args.study_dir).is_dir():
        raise BadInput(f"--study-dir {args.study_dir} exists and is not a directory")
    import_optuna()
    spec = plan_study(
        args.algo, args.env, env_options=_parse_options(args.env_opt, "--env-opt"),
        algo_options=_parse_options(args.algo_opt, "--algo-opt"), space=_parse_options(args.space, "--space"),
        frames=args.frames, quick=args.quick, seed=args.seed, val_traces=args.val_traces, val_trials=args.val_trials,
        budget_fracs=_parse_list(args.budget_fracs, float, "--budget-fracs"), prune_traces=args.prune_traces,
        reports=args.reports,
    )
    command = _command(args)
    budget = f"{spec.frames:,} training frames ({spec.budget})" if spec.frames is not None else "no training"
    space = ", ".join(f"{k} {d.describe()}" for k, d in spec.space.dimensions.items())
    print(f"offbench tune: {spec.algo} on {spec.env_id} (val {spec.val.label}), {budget}, seed {spec.seed}; "
          f"searching {space}; study {Path(args.study_dir) / spec.name}.db", flush=True)
    if spec.prune is None and spec.budget is not None and args.reports > 0:
        print("offbench tune: this learner's training reports no intermediate returns, so no trial is pruned", flush=True)
    started = time.perf_counter()
    try:
        result = run_study(spec, trials=args.trials, study_dir=args.study_dir, timeout=args.timeout, command=command,
                           echo=lambda line: print(line, flush=True))
    except KeyboardInterrupt:
        print("offbench tune: interrupted; finished trials are kept in the study, rerun the command to resume")
        return 130
    counts = result.counts
    print(f"{result.ran} trial(s) in {time.perf_counter() - started:.1f} s ({result.resumed} before this session); "
          f"the study has {counts['complete']} complete, {counts['pruned']} pruned, {counts['infeasible']} infeasible, "
          f"{counts['failed']} failed")
    if result.best is None:
        print("no trial completed: nothing to write")
        return 1
    from offbench.atomic import atomic_write_text

    text = override_text(result, command)
    path = atomic_write_text(result.path.with_suffix(".toml"), text)
    print(f"best: trial {result.best['number']}, val return {result.best['value']:.4f}: "
          f"{settings_text(result.best['settings'])}")
    if result.current is not None:
        print(f"the current settings: trial {result.current['number']}, val return {result.current['value']:.4f}")
    print(f"wrote {path}:\n{text}", end="")
    return 0
