"""Tuning on validation only: ``offbench tune`` searches a policy's settings with Optuna.

A study searches the space a policy declares (:mod:`offbench.algorithms.spaces`) for one scenario,
at a stated training budget and seed. Each trial resolves the policy's config with the sampled
settings (checked by the policy's own options and config class first: a combination they refuse
is never trained), builds the policy as a cell would (:func:`offbench.context.build_policy`),
trains it on the train split and plays the paper's protocol on the **val** split
(:func:`offbench.context.episodes_table` on a val env: val traces x budget fractions x trials);
the objective is the mean return of those episodes. While a learner trains, a smaller val protocol
is played at a few points of its budget (:func:`offbench.algorithms.loop.after_each_batch`, with
torch's random state put back, so training computes what it would without) and reported to a
median pruner. The test split is never built: every env of a study comes from :func:`tuning_env`,
which refuses it.

The study lives in ``STUDY_DIR/<algo>__<env>__<fingerprint>.db`` (SQLite), named by a hash of
everything fixed (env options, fixed settings, budget, space, seed, protocols, the policy's
resolved defaults), so a rerun of the same command resumes it and a changed setting starts
another. ``--trials N`` is the study's total: a rerun runs only the trials it still lacks.
"""

from __future__ import annotations

import hashlib
import math
import tempfile
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from offbench.provenance import canonical_json

__all__ = ["TUNING_SPLITS", "OPTUNA_HINT", "TuneError", "StudySpec", "StudyResult", "plan_study", "run_study",
           "tuning_env", "import_optuna", "settings_text", "toml_value"]

#: The only splits a study reads: train (training) and val (the objective, the pruner's reports).
TUNING_SPLITS = ("train", "val")
OPTUNA_HINT = "offbench tune needs optuna: pip install 'offbench[tune]'"
#: Trials the median pruner lets finish before it prunes any.
PRUNER_STARTUP_TRIALS = 5


class TuneError(ValueError):
    """Bad input for a study (the message names the problem in one line)."""


def import_optuna() -> Any:
    """The ``optuna`` module, or a :class:`TuneError` naming the extra that installs it."""
    try:
        import optuna
    except ImportError:
        raise TuneError(OPTUNA_HINT) from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    return optuna


@dataclass(frozen=True)
class StudySpec:
    """Everything a study holds fixed.

    Attributes:
        algo: the policy's id.
        env_id: the scenario.
        env_options: its checked options.
        fixed: the settings held fixed (the user's, and for a learner its budget ``frames``).
        space: the settings searched.
        seed: the training and evaluation seed of every trial (and the sampler's).
        val: the objective's protocol on the val split.
        prune: the protocol of the pruner's intermediate reports (None: no reports).
        reports: intermediate reports per training run (at 1/reports, 2/reports, ... of the budget).
        budget: ``"quick"``, ``"default"`` or ``"custom"`` for a learner, None for a fixed policy.
        base_config: the policy's resolved config without the searched settings.
    """

    algo: str
    env_id: str
    env_options: dict[str, Any]
    fixed: dict[str, Any]
    space: Any
    seed: int
    val: Any
    prune: Any
    reports: int
    budget: str | None
    base_config: dict[str, Any]

    def settings(self) -> dict[str, Any]:
        """What the study's name fingerprints (and what its storage records)."""
        return {
            "algo": self.algo, "env_id": self.env_id, "env_options": self.env_options, "fixed": self.fixed,
            "space": self.space.to_dict(), "seed": self.seed, "val": self.val.to_dict(),
            "prune": self.prune.to_dict() if self.prune is not None else None, "reports": self.reports,
            "base_config": self.base_config,
        }

    @property
    def name(self) -> str:
        """``<algo>__<env>__<8 hex digits>``: the study's name and its files' stem."""
        digest = hashlib.blake2b(canonical_json(self.settings()).encode(), digest_size=4).hexdigest()
        return f"{self.algo}__{self.env_id}__{digest}"

    @property
    def frames(self) -> int | None:
        """The training budget in frames (None for a policy that does not train)."""
        return self.fixed.get("frames") if self.budget is not None else None


def tuning_env(spec: StudySpec, split: str, num_envs: int = 1, seed: int | None = None, **extra: Any) -> Any:
    """An env of the study's scenario on ``split``: every env a study builds comes from here.

    Raises:
        RuntimeError: for any split but train and val (tuning never reads the test split).
    """
    if split not in TUNING_SPLITS:
        raise RuntimeError(f"offbench tune asked for the {split!r} split; tuning reads only {', '.join(TUNING_SPLITS)}")
    from offbench.building import make_env
    from offbench.fleets import is_fleet, make_fleet_env

    make = make_fleet_env if is_fleet(spec.env_id) else make_env
    return make(spec.env_id, num_envs=num_envs, seed=spec.seed if seed is None else seed, split=split,
                **{**spec.env_options, **extra})


def _entry(algo: str, env_id: str) -> Any:
    """The policy's entry for the scenario's kind (a fleet policy on a fleet scenario; a policy of
    the other kind is a one-line error that says so)."""
    from offbench.fleets import get_algo_entry

    return get_algo_entry(env_id, algo)


# ----------------------------------------------------------------------------- planning
def plan_study(
    algo: str,
    env_id: str,
    *,
    env_options: dict[str, Any] | None = None,
    algo_options: dict[str, Any] | None = None,
    space: dict[str, Any] | None = None,
    frames: int | None = None,
    quick: bool = False,
    seed: int = 0,
    val_traces: int | None = None,
    val_trials: int = 4,
    budget_fracs: list[float] | None = None,
    prune_traces: int | None = None,
    reports: int = 4,
) -> StudySpec:
    """Check a study's inputs and fix its settings, before any training.

    Args:
        algo: a registered policy id.
        env_id: a registered scenario id.
        env_options: scenario options (``--env-opt``).
        algo_options: settings held fixed (``--algo-opt``); fixing a setting of the declared space
            takes it out of the search.
        space: dimensions that replace or extend the declared space: a setting name -> a list of
            choices or a table ``{low, high, log, int}`` (``--space``).
        frames: a learner's training budget (default: its own default budget).
        quick: train with the learner's quick budget.
        seed: the seed of every trial.
        val_traces: val traces of the objective (default: up to 100, the paper's count).
        val_trials: trials per (trace, budget fraction) of the objective.
        budget_fracs: budget fractions (default: the paper's).
        prune_traces: val traces of the pruner's reports (default: up to 20; one trial each).
        reports: intermediate reports per training run (0: no pruning).

    Raises:
        TuneError, OptionError, UnknownIdError: one line naming the problem.
    """
    from offbench.algorithms.spaces import Dimension, SearchSpace, search_space_of
    from offbench.building import check_env_options, resolve_algo_config
    from offbench.evaluation import EvalProtocol
    from offbench.fleets import check_fleet_env_options, fleet_algo_registry, is_fleet
    from offbench.grid import quick_train
    from offbench.registry import env_registry

    fleet = is_fleet(env_id)
    if fleet:
        entry = _entry(algo, env_id)
        if not entry.learns and not entry.privileged:
            learners = ", ".join(e.id for e in fleet_algo_registry.entries() if e.learns)
            raise TuneError(f"{algo} on {env_id}: a fleet heuristic sweeps its setting on the val fleets when it "
                            f"builds; offbench tune searches the fleet learners' settings ({learners})")
        import offbench.algorithms.fleet_spaces  # noqa: F401  (declares the fleet learners' spaces)
    else:
        entry = _entry(algo, env_id)  # a fleet policy's id on a single-robot scenario says so
        env_registry.get(env_id)
    if entry.privileged:
        raise TuneError(f"{algo} reads the privileged key (the hindsight oracle): it has nothing to tune")
    env_options = check_fleet_env_options(env_id, env_options or {}) if fleet else check_env_options(env_id, env_options or {})
    fixed = dict(algo_options or {})
    if "frames" in fixed:
        raise TuneError("give the training budget with --frames or --quick, not as a setting")
    if entry.learns:
        if frames is not None and quick:
            raise TuneError("give --frames or --quick, not both")
        given = quick_train(entry)["frames"] if quick else frames if frames is not None else entry.defaults.get("frames")
        if given is not None:
            fixed["frames"] = given
        budget = "quick" if quick else "custom" if frames is not None else "default"
    elif frames is not None or quick:
        raise TuneError(f"{algo} does not train: --frames and --quick are for learners")
    else:
        budget = None
    base_config = resolve_algo_config(entry, fixed, env_id)

    dims: dict[str, Any] = {}
    for name, value in (space or {}).items():
        if name in ("frames", "time_limit"):
            raise TuneError(f"{name} is the training budget (--frames, --quick, --algo-opt time_limit=...), "
                            "not a setting to search")
        if name in fixed:
            raise TuneError(f"--space {name} and --algo-opt {name} both name {name!r}: search it or fix it")
        try:
            dims[name] = value if isinstance(value, Dimension) else Dimension.from_value(value)
        except ValueError as exc:
            raise TuneError(f"--space {name}: {exc}") from None
    declared = search_space_of(algo) or SearchSpace()
    searched = declared.without(*fixed).replace(**dims)
    if not len(searched):
        why = "declares no search space" if not len(declared) else "has every searched setting fixed"
        raise TuneError(f"{algo} {why}: give settings to search with --space KEY=[choices] or KEY={{low=..., high=...}}")
    _check_space(algo, searched, entry.option_schema())

    probe = tuning_env(_bare_spec(algo, env_id, env_options, seed), "val")
    available = int(probe.bank.num_traces)
    if entry.learns:
        tuning_env(_bare_spec(algo, env_id, env_options, seed), "train")  # the train split builds too
    num_traces = min(100, available) if val_traces is None else val_traces
    for flag, value in (("--val-traces", num_traces), ("--prune-traces", prune_traces)):
        if value is not None and value > available:
            raise TuneError(f"{flag} {value}: {env_id} has {available} val traces")
    try:
        val = EvalProtocol.from_config({}, num_traces=num_traces, trials=val_trials,
                                       **({"budget_fracs": budget_fracs} if budget_fracs else {}))
        prune = None
        # A fleet learner's training loop reports no intermediate returns: its trials are not pruned.
        if entry.learns and reports > 0 and not fleet:
            prune = replace(val, num_traces=prune_traces or min(20, num_traces), trials=1)
    except ValueError as exc:
        raise TuneError(str(exc)) from None
    return StudySpec(algo, env_id, env_options, fixed, searched, seed, val, prune,
                     reports if prune is not None else 0, budget, base_config)


def _bare_spec(algo: str, env_id: str, env_options: dict[str, Any], seed: int) -> StudySpec:
    return StudySpec(algo, env_id, env_options, {}, None, seed, None, None, 0, None, {})


def _check_space(algo: str, space: Any, schema: dict[str, Any]) -> None:
    import difflib

    for name, dim in space.dimensions.items():
        if name in ("frames", "time_limit"):
            raise TuneError(f"{name} is the training budget (--frames, --quick, --algo-opt time_limit=...), "
                            "not a setting to search")
        if name not in schema:
            close = difflib.get_close_matches(name, list(schema), n=3, cutoff=0.6)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise TuneError(f"the search space of {algo} names {name!r}, which is not one of its options{hint} "
                            f"(its options: {', '.join(sorted(schema))})")
        option = schema[name]
        if option.kind == "int" and not (dim.integer or dim.choices):
            raise TuneError(f"the search space of {algo}: {name!r} is an integer setting; give int = true or choices")
        for value in dim.values_to_check():
            try:
                option.check(name, list(value) if isinstance(value, tuple) else value)
            except ValueError as exc:
                raise TuneError(f"the search space of {algo} does not fit its option: {exc}") from None


# ----------------------------------------------------------------------------- trials
class _Objective:
    """One trial: sample, check, build, train (with pruner reports), play the val protocol."""

    def __init__(self, spec: StudySpec, optuna: Any) -> None:
        from offbench.fleets import is_fleet

        self.spec = spec
        self.optuna = optuna
        self.entry = _entry(spec.algo, spec.env_id)
        self.fleet = is_fleet(spec.env_id)

    def __call__(self, trial: Any) -> float:
        from offbench.algorithms.config import config_class
        from offbench.building import resolve_algo_config
        from offbench.cells import Cell
        from offbench.context import build_policy, episodes_table
        from offbench.options import OptionError

        spec, entry = self.spec, self.entry
        params = {name: dim.suggest(trial, name) for name, dim in spec.space.dimensions.items()}
        trial.set_user_attr("settings", {k: list(v) if isinstance(v, tuple) else v for k, v in params.items()})
        options = {**spec.fixed, **params}
        try:
            config = resolve_algo_config(entry, options, spec.env_id)
            if entry.learns:
                try:
                    config_class(spec.algo).of(config)
                except KeyError:
                    pass  # a plugin learner without a config class: its options checked it
        except OptionError as exc:
            trial.set_user_attr("infeasible", str(exc))
            raise self.optuna.TrialPruned(str(exc)) from None
        cell = Cell(spec.env_id, spec.algo, spec.seed, spec.env_options, options, spec.val)
        ctx = self._context(config, spec.val)
        if self.fleet:
            from offbench.fleet_eval import build_fleet_policy, fleet_episodes_table

            build, table = build_fleet_policy, fleet_episodes_table
        else:
            build, table = build_policy, episodes_table
        try:
            policy = build(cell, entry, ctx)
        except ValueError as exc:
            if not self.fleet:
                raise
            # A fleet learner checks its settings when it builds (its config has no parser).
            trial.set_user_attr("infeasible", str(exc))
            raise self.optuna.TrialPruned(str(exc)) from None
        if entry.learns:
            from offbench.algorithms.loop import after_each_batch

            reporter = _Reporter(self, trial, cell, config, policy)
            with tempfile.TemporaryDirectory(prefix="offbench-tune-") as tmp, after_each_batch(reporter):
                summary = entry.train(ctx, policy, Path(tmp))
            trial.set_user_attr("train", {k: summary.get(k) for k in ("frames", "seconds", "time_limit_hit")})
        # The mean return per (robot-)episode: for a fleet, the mean fleet return over its robots.
        return float(table(cell, entry, ctx, policy)["return"].mean())

    def _context(self, config: dict[str, Any], protocol: Any) -> Any:
        """A cell's build context with a val env where a run has its test env."""
        from offbench.contract import BuildContext

        spec, entry = self.spec, self.entry
        allowed = [s for s in entry.used_splits if s in TUNING_SPLITS]

        def env_maker(*, split: str = "train", num_envs: int = 1, seed: int | None = None, **extra: Any):
            if split not in allowed:
                raise ValueError(f"{entry.id} asked for the {split!r} split; it declares {', '.join(allowed) or 'none'}")
            return tuning_env(spec, split, num_envs, seed, **extra)

        env = tuning_env(spec, "val", protocol.episodes_per_trial)
        return BuildContext(env_id=spec.env_id, env=env, seed=spec.seed, config=config, make_env=env_maker,
                            protocol=protocol, progress=False, entry=entry)


class _Reporter:
    """The pruner's reports: the prune protocol played at ``k / reports`` of the budget."""

    def __init__(self, objective: _Objective, trial: Any, cell: Any, config: dict[str, Any], policy: Any) -> None:
        self.objective, self.trial, self.config, self.policy = objective, trial, config, policy
        self.cell = replace(cell, protocol=objective.spec.prune)
        self.done = 0

    def __call__(self, frames: int, total_frames: int) -> None:
        import torch

        from offbench.context import episodes_table

        spec = self.objective.spec
        step = min(spec.reports - 1, frames * spec.reports // max(total_frames, 1))
        if step <= self.done:
            return
        self.done = step
        # Torch's global generator is put back, so training goes on exactly as without reports.
        with torch.random.fork_rng(devices=[]):
            ctx = self.objective._context(self.config, spec.prune)
            value = float(episodes_table(self.cell, self.objective.entry, ctx, self.policy)["return"].mean())
        self.trial.report(value, step)
        self.trial.set_user_attr(f"report_{step}_frames", frames)
        if self.trial.should_prune():
            raise self.objective.optuna.TrialPruned(
                f"pruned at {frames:,} frames (report {step}/{spec.reports}: val return {value:.2f})")


# ----------------------------------------------------------------------------- the study
@dataclass
class StudyResult:
    """What a study holds after a session.

    Attributes:
        spec: the study's fixed settings.
        path: its SQLite file.
        counts: trials by state (``complete``, ``pruned``, ``infeasible``: settings the policy refuses,
            ``failed``).
        best: ``{"number", "value", "settings"}`` of the best complete trial, or None.
        ran: trials run in this session.
        resumed: trials the study had before this session.
        current: ``{"number", "value", "settings"}`` of the trial of the current settings (the
            first of a study, when they lie inside its space), or None.
    """

    spec: StudySpec
    path: Path
    counts: dict[str, int]
    best: dict[str, Any] | None
    ran: int
    resumed: int
    current: dict[str, Any] | None = None


def run_study(spec: StudySpec, *, trials: int, study_dir: str | Path, timeout: float | None = None,
              command: str = "", echo: Any = print) -> StudyResult:
    """Run (or resume) the study until it has ``trials`` finished trials, or ``timeout`` seconds pass.

    Raises:
        TuneError: if the study's file holds a study of other settings.
    """
    from offbench.executors import quiet_torchrl
    from offbench.threads import torch_threads

    optuna = import_optuna()
    quiet_torchrl()
    study_dir = Path(study_dir)
    study_dir.mkdir(parents=True, exist_ok=True)
    path = study_dir / f"{spec.name}.db"
    storage = optuna.storages.RDBStorage(f"sqlite:///{path}", heartbeat_interval=60, grace_period=180,
                                         engine_kwargs={"connect_args": {"timeout": 60}})
    exists = spec.name in optuna.study.get_all_study_names(storage)
    study = optuna.load_study(study_name=spec.name, storage=storage) if exists else None
    settings = canonical_json(spec.settings())
    from offbench.fleets import algos_for

    code = algos_for(spec.env_id).source(spec.algo).code_digest()
    resumed = 0
    if study is not None:
        if study.user_attrs.get("settings") != settings:
            raise TuneError(f"{path} holds a study of other settings; remove it or choose another --study-dir")
        resumed = len(_finished(study, optuna))
        if study.user_attrs.get("code") != code:
            echo(f"note: the code of {spec.algo} changed since this study started; its earlier trials ran on the older code")
    # The sampler's seed depends on the trials done, so a resumed study does not replay its first samples.
    from offbench.evaluation import derive_seed

    sampler = optuna.samplers.TPESampler(seed=derive_seed(spec.seed, "tune", resumed) % 2**32)
    pruner = optuna.pruners.MedianPruner(n_startup_trials=PRUNER_STARTUP_TRIALS, n_warmup_steps=0)
    study = optuna.create_study(study_name=spec.name, storage=storage, direction="maximize", sampler=sampler,
                                pruner=pruner, load_if_exists=True)
    if resumed == 0 and "settings" not in study.user_attrs:
        for key, value in (("settings", settings), ("code", code), ("command", command)):
            study.set_user_attr(key, value)
        current = _current_params(spec)
        if current is not None:  # the first trial plays the current settings, to compare with them
            study.enqueue_trial(current, user_attrs={"current": True})
    todo = max(0, trials - resumed)

    def done(study: Any, trial: Any) -> None:
        echo(_trial_line(study, trial, optuna, trials))

    if todo:
        with torch_threads():
            study.optimize(_Objective(spec, optuna), n_trials=todo, timeout=timeout, callbacks=[done],
                           gc_after_trial=True)
    finished = _finished(study, optuna)
    counts = {"complete": 0, "pruned": 0, "infeasible": 0, "failed": 0}
    for t in study.trials:
        state = {optuna.trial.TrialState.COMPLETE: "complete", optuna.trial.TrialState.PRUNED: "pruned",
                 optuna.trial.TrialState.FAIL: "failed"}.get(t.state)
        if state:
            counts["infeasible" if "infeasible" in t.user_attrs else state] += 1
    complete = [t for t in finished if t.state == optuna.trial.TrialState.COMPLETE]
    best = current = None
    if complete:
        top = max(complete, key=lambda t: (t.value, -t.number))
        best = {"number": top.number, "value": float(top.value), "settings": dict(top.user_attrs["settings"])}
    for t in complete:
        if t.user_attrs.get("current"):
            current = {"number": t.number, "value": float(t.value), "settings": dict(t.user_attrs["settings"])}
    return StudyResult(spec, path, counts, best, len(finished) - resumed, resumed, current)


def _current_params(spec: StudySpec) -> dict[str, Any] | None:
    """The searched settings' current values (the policy's resolved config) as trial parameters,
    or None when one of them lies outside the space (or has no value, as a swept threshold)."""
    params = {name: dim.encode(spec.base_config.get(name)) for name, dim in spec.space.dimensions.items()}
    return None if any(value is None for value in params.values()) else params


def _finished(study: Any, optuna: Any) -> list[Any]:
    states = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    return [t for t in study.trials if t.state in states]


def _trial_line(study: Any, trial: Any, optuna: Any, total: int) -> str:
    seconds = trial.duration.total_seconds() if trial.duration else 0.0
    settings = settings_text(trial.user_attrs.get("settings", {}))
    head = f"trial {trial.number} ({len(_finished(study, optuna))}/{total}, {seconds:.0f} s): "
    if trial.state == optuna.trial.TrialState.COMPLETE:
        best = " (best so far)" if study.best_trial.number == trial.number else ""
        best += " (the current settings)" if trial.user_attrs.get("current") else ""
        return f"{head}val return {trial.value:.3f}{best}: {settings}"
    if "infeasible" in trial.user_attrs:
        return f"{head}infeasible ({trial.user_attrs['infeasible']}): {settings}"
    if trial.state == optuna.trial.TrialState.PRUNED:
        steps = sorted(trial.intermediate_values)
        last = f" after report {steps[-1]}, val return {trial.intermediate_values[steps[-1]]:.3f}" if steps else ""
        return f"{head}pruned{last}: {settings}"
    return f"{head}{trial.state.name.lower()}: {settings}"


def settings_text(settings: dict[str, Any]) -> str:
    """``lr = 0.0012, rollout = 32``: settings as TOML assignments on one line."""
    return ", ".join(f"{k} = {toml_value(v)}" for k, v in settings.items())


def toml_value(value: Any) -> str:
    """A value as TOML writes it (what the override file holds)."""
    import json

    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ("inf" if value > 0 else "-inf" if value < 0 else "nan")
    if isinstance(value, int):
        return f"{value:_}" if abs(value) >= 10_000 else str(value)
    return json.dumps(value)
