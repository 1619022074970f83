"""Reports: a leaderboard (Markdown and a self-contained HTML page) and figures of a results directory.

:func:`write_report` only reads tables: every finished run's ``episodes.parquet`` (through
:func:`~offbench.results.load_episodes`), its ``run.json`` for provenance, and ``train.csv`` for
learning curves when a run has one. It scores episodes with the paired normalised score
(:func:`~offbench.scores.add_normalized_score`) and summarises runs with the statistics of
:mod:`offbench.stats`. Failed runs are left out and listed.

Output, in ``out_dir``:

- ``leaderboard.md``: per env a table of policies (IQM and mean score with 95% intervals, returns,
  the loss and cost terms, cloud queries, accuracy), a probability-of-improvement matrix, the
  figures; an overall table stratified over envs; and a provenance block (command, commit,
  versions, protocol, seeds, warnings).
- ``index.html``: the same document, with figures embedded as data URIs and inline CSS only, so the
  file can be mailed or published alone.
- PNG figures: per env the returns boxplot (the paper's figure 5), the loss and cost terms with 95%
  intervals (figure 6), score against budget fraction, accuracy against cost, the performance
  profile, and learning curves when runs have them.

The numbers are deterministic for a given ``seed``: every bootstrap draws from a stream derived
from the seed and the names of what it estimates.
"""

from __future__ import annotations

import base64
import hashlib
import html
import io
import os
import re
import shlex
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from . import stats
from .results import RUN_FILE, ResultsError, atomic_write_text, load_episodes, read_run, versions
from .scores import REFERENCE_ALGOS, add_normalized_score

__all__ = ["write_report", "ReportError", "REQUIRED_COLUMNS", "REPORT_FILES"]

#: Episode columns the report reads.
REQUIRED_COLUMNS = (
    "run_id", "env_id", "algo", "seed", "trace_id", "budget_frac", "trial",
    "return", "loss_term", "cost_term", "cloud_queries", "accuracy",
)
#: The two documents every report holds (figures come beside them).
REPORT_FILES = ("leaderboard.md", "index.html")
TRAIN_FILE = "train.csv"
#: Resolution of the PNG figures: readable on screen, small enough to commit.
DPI = 100
CONFIDENCE = 0.95


class ReportError(ResultsError):
    """A results directory a report cannot be made from (the message says why and what to do)."""


# ============================================================================ loading
def _load(results_dir: Path) -> tuple[pd.DataFrame, list[dict[str, Any]], dict[str, tuple[Path, dict]]]:
    """Episodes of finished runs, the failed runs, and ``run_id -> (run dir, run.json)`` of the rest."""
    if not results_dir.exists():
        raise ReportError(f"results directory not found: {results_dir}")
    if not results_dir.is_dir():
        raise ReportError(f"{results_dir} is not a directory")
    if next(results_dir.rglob(RUN_FILE), None) is None:
        raise ReportError(
            f"{results_dir} holds no runs (no {RUN_FILE} under it); make some with "
            f"`offbench run --out {results_dir}`"
        )
    episodes, failed = load_episodes(results_dir)
    finished = {}
    for run_file in sorted(results_dir.rglob(RUN_FILE)):
        run = read_run(run_file.parent)
        if run is not None and run.get("status") == "ok":
            finished[str(run.get("run_id", run_file.parent.name))] = (run_file.parent, run)
    return episodes, failed, finished


def _check_columns(episodes: pd.DataFrame, finished: dict[str, tuple[Path, dict]]) -> None:
    """Every column the report needs is present in every run's table."""
    missing = [c for c in REQUIRED_COLUMNS if c not in episodes]
    if missing:
        raise ReportError(
            f"the episodes tables lack column(s) {', '.join(missing)}; the report needs "
            f"{', '.join(REQUIRED_COLUMNS)}"
        )
    # Tables concatenate by column name, so a column one table lacks shows up as empty rows.
    for column in REQUIRED_COLUMNS:
        holes = episodes[column].isna()
        if not holes.any():
            continue
        if column == "run_id":
            raise ReportError("column run_id is missing from some episodes tables")
        runs = sorted(set(episodes.loc[holes, "run_id"].astype(str)))
        where = [str(finished[r][0] / "episodes.parquet") if r in finished else r for r in runs]
        raise ReportError(f"column {column} is missing or empty in {', '.join(where)}")


def _env_label(env_id: str, env_config: str) -> str:
    return f"{env_id} {env_config}" if env_config else env_id


def _check_references(episodes: pd.DataFrame, results_dir: Path) -> None:
    """Every env has the two runs the normalised score is relative to."""
    for (env_id, env_config), frame in episodes.groupby(["env_id", "env_config"], sort=True):
        missing = [ref for ref in REFERENCE_ALGOS if not (frame["algo"] == ref).any()]
        if missing:
            options = " (with the same protocol and --env-opt options)" if env_config else " (with the same protocol)"
            raise ReportError(
                f"{_env_label(env_id, env_config)} has no {' or '.join(missing)} runs: the normalised "
                f"score needs {' and '.join(REFERENCE_ALGOS)} runs on the same episodes; add them with "
                f"`offbench run --env {env_id} --algo {','.join(REFERENCE_ALGOS)} --out {results_dir}`{options}"
            )


def _scored_episodes(episodes: pd.DataFrame, results_dir: Path) -> pd.DataFrame:
    """Episodes with the normalised ``score`` and an ``env`` label (env id plus its options)."""
    frame = episodes.copy()
    frame["env_config"] = frame["env_config"].fillna("").astype(str) if "env_config" in frame else ""
    _check_references(frame, results_dir)
    try:
        frame = add_normalized_score(frame)
    except ValueError as exc:
        raise ReportError(
            f"{exc}: the references were evaluated on other episodes (another protocol?); rerun "
            f"`offbench run --algo {','.join(REFERENCE_ALGOS)}` with the protocol of the other runs"
        ) from exc
    frame["env"] = [_env_label(e, c) for e, c in zip(frame["env_id"], frame["env_config"])]
    return frame


def _env_order(labels: set[str]) -> list[str]:
    """The default benchmark's envs first, in their order, then the rest sorted."""
    from .grid import DEFAULT_ENVS

    first = [e for e in DEFAULT_ENVS if e in labels]
    return first + sorted(labels - set(first))


# ======================================================================== analysis
@dataclass
class _Figure:
    """One PNG figure: its file name, caption and bytes."""

    name: str
    caption: str
    png: bytes


@dataclass
class _EnvResult:
    """Everything the report shows about one env."""

    label: str
    slug: str
    episodes: pd.DataFrame
    runs: pd.DataFrame
    table: pd.DataFrame
    order: list[str]
    poi: pd.DataFrame
    single_seed: list[str]
    figures: list[_Figure] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _slug(label: str) -> str:
    env_id, _, config = label.partition(" ")
    base = re.sub(r"[^A-Za-z0-9._-]+", "-", env_id)
    return base + ("-" + hashlib.blake2b(config.encode(), digest_size=3).hexdigest() if config else "")


def _int_seed(seed: int, *names: object) -> int:
    """An int seed for one named part of the report, derived from the report's seed."""
    return int(stats.derive_rng(seed, *names).integers(2**31 - 1))


def _policy_table(episodes: pd.DataFrame, runs: pd.DataFrame, *, seed: int, reps: int) -> pd.DataFrame:
    """One row per policy of one env, best IQM score first."""
    grouped = episodes.groupby("algo", sort=True)
    table = grouped.agg(
        runs=("run_id", "nunique"),
        seeds=("seed", lambda s: ",".join(str(v) for v in sorted(set(int(x) for x in s)))),
        n_seeds=("seed", "nunique"),
        episodes=("return", "size"),
        scored=("score", lambda s: int(np.isfinite(s).sum())),
        median_return=("return", "median"),
        mean_return=("return", "mean"),
        loss_term=("loss_term", "mean"),
        cost_term=("cost_term", "mean"),
        cloud_queries=("cloud_queries", "mean"),
        accuracy=("accuracy", "mean"),
    )
    if not runs.empty:
        scores = stats.aggregate_table(
            runs, by="algo", stratum="env", value="score", reps=reps, confidence=CONFIDENCE, seed=seed
        ).set_index("algo").drop(columns=["runs", "strata"])
        table = table.join(scores)
    for column in ("iqm", "iqm_low", "iqm_high", "mean", "mean_low", "mean_high"):
        if column not in table:
            table[column] = np.nan
    table = table.reset_index()
    # Policies with no scored episode (NaN) go last; ties break by mean score, then by name.
    table = table.sort_values(["iqm", "mean", "algo"], ascending=[False, False, True], na_position="last", kind="stable")
    return table.reset_index(drop=True)


def _analyse_env(label: str, episodes: pd.DataFrame, *, seed: int, reps: int) -> _EnvResult:
    runs = stats.run_scores(episodes, value="score", keep=("env", "algo", "seed"))
    env_seed = _int_seed(seed, "env", label)
    table = _policy_table(episodes, runs, seed=env_seed, reps=reps)
    order = list(table["algo"])
    poi = stats.improvement_matrix(
        runs, by="algo", stratum="env", value="score", order=[a for a in order if a in set(runs["algo"])],
        reps=reps, confidence=CONFIDENCE, seed=_int_seed(seed, "poi", label),
    )
    single = [a for a, n in zip(table["algo"], table["n_seeds"]) if n == 1]
    return _EnvResult(label, _slug(label), episodes, runs, table, order, poi, single)


def _overall(envs: list[_EnvResult], *, seed: int, reps: int) -> pd.DataFrame | None:
    """Scores stratified over envs, for the policies every env has (None for a single env)."""
    if len(envs) < 2:
        return None
    runs = pd.concat([e.runs for e in envs], ignore_index=True)
    shared = set.intersection(*(set(e.runs["algo"]) for e in envs))
    runs = runs[runs["algo"].isin(shared)]
    if runs.empty:
        return None
    table = stats.aggregate_table(
        runs, by="algo", stratum="env", value="score", reps=reps, confidence=CONFIDENCE,
        seed=_int_seed(seed, "overall"),
    )
    return table.sort_values(["iqm", "mean", "algo"], ascending=[False, False, True], kind="stable").reset_index(drop=True)


# ========================================================================= figures
def _plotting():
    """seaborn and the matplotlib pieces, imported here: they are the optional ``report`` extra."""
    try:
        import matplotlib
        import seaborn as sns
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise ReportError(f"reports need the report extra ({exc.name} is missing): pip install 'offbench[report]'") from exc
    return matplotlib, sns, Figure, FigureCanvasAgg


class _Plots:
    """Draws the report's figures on the Agg canvas, without pyplot's global state."""

    def __init__(self, algos: list[str], *, seed: int, reps: int) -> None:
        self.matplotlib, self.sns, self._Figure, self._Canvas = _plotting()
        self.seed, self.reps = seed, reps
        self.palette = self._palette(algos)

    def _palette(self, algos: list[str]) -> dict[str, Any]:
        # One colour per policy across every figure and env; the oracle is grey, as in the paper.
        others = [a for a in sorted(algos) if a != "oracle"]
        # tab10 without its grey, then the light halves of tab20's pairs: 18 distinct colours before
        # falling back to evenly spaced hues, which look alike for neighbours.
        tab20 = self.sns.color_palette("tab20", 20)
        colours = [tab20[2 * i] for i in range(10) if i != 7] + [tab20[2 * i + 1] for i in range(10) if i != 7]
        if len(others) > len(colours):
            colours = list(self.sns.color_palette("husl", len(others)))
        palette = {a: colours[i] for i, a in enumerate(others)}
        palette["oracle"] = (0.5, 0.5, 0.5)
        return palette

    def _style(self):
        rc = {"font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9, "legend.fontsize": 8,
              "xtick.labelsize": 8, "ytick.labelsize": 8, "savefig.dpi": DPI}
        return self.sns.axes_style("whitegrid", rc=rc), self.matplotlib.rc_context(rc)

    def _render(self, draw, width: float, height: float) -> bytes:
        style, rc = self._style()
        with style, rc:
            fig = self._Figure(figsize=(width, height), dpi=DPI, layout="constrained")
            self._Canvas(fig)
            draw(fig.add_subplot())
            buffer = io.BytesIO()
            # No software tag: the bytes then depend only on the data and the seed.
            fig.savefig(buffer, format="png", dpi=DPI, metadata={"Software": None})
        return _palette_png(buffer.getvalue())

    def _mean_ci(self, frame: pd.DataFrame, column: str, *names: object) -> stats.Interval:
        """Mean per episode with a bootstrap interval: episodes resampled within each run."""
        values = frame[["run_id", column]].dropna()
        strata = [g[column].to_numpy(dtype=float) for _, g in values.groupby("run_id", sort=True)]
        if not strata:
            return stats.Interval(np.nan, np.nan, np.nan)
        return stats.interval_estimate(
            strata, stats.AGGREGATES["mean"], reps=self.reps, confidence=CONFIDENCE,
            seed=stats.derive_rng(self.seed, *names, column),
        )

    @staticmethod
    def _height(n: int) -> float:
        return 1.3 + 0.32 * n

    # -- the paper's figure 5
    def returns_boxplot(self, env: _EnvResult) -> _Figure:
        counts = env.episodes.groupby("algo").size()

        def draw(ax) -> None:
            self.sns.boxplot(
                data=env.episodes, x="return", y="algo", order=env.order, hue="algo", hue_order=env.order,
                palette=self.palette, legend=False, ax=ax, fliersize=1.2, linewidth=0.8, width=0.6,
            )
            ax.set_title(f"{env.label}: episode returns per policy ({int(counts.max())} episodes each at most)")
            ax.set_xlabel("episode return (reward units; higher is better)")
            ax.set_ylabel("policy (best score first)")

        return _Figure(f"{env.slug}-returns.png", f"{env.label}: distribution of episode returns per policy "
                       "(box: quartiles, whiskers: 1.5 IQR; the paper's figure 5).",
                       self._render(draw, 7.0, self._height(len(env.order))))

    # -- the paper's figure 6
    def terms_bars(self, env: _EnvResult) -> _Figure:
        terms = {"loss_term": "loss (α · prediction loss)", "cost_term": "cost (β · query cost)"}
        estimates = {
            term: [self._mean_ci(env.episodes[env.episodes["algo"] == a], term, "terms", env.label, a)
                   for a in env.order]
            for term in terms
        }

        def draw(ax) -> None:
            y = np.arange(len(env.order))
            for k, (term, label) in enumerate(terms.items()):
                # The terms are negative parts of the return; bars show their size as a penalty.
                points = np.array([-e.point for e in estimates[term]])
                errors = np.array([[e.high - e.point for e in estimates[term]], [e.point - e.low for e in estimates[term]]])
                ax.barh(y + (k - 0.5) * 0.38, points, height=0.38, xerr=errors, capsize=2,
                        color=("#4c72b0", "#dd8452")[k], label=label, error_kw={"elinewidth": 0.8})
            ax.set_yticks(y, env.order)
            ax.invert_yaxis()
            ax.set_title(f"{env.label}: loss and cost terms per episode (mean, 95% CI)")
            ax.set_xlabel("penalty per episode (reward units; lower is better)")
            ax.set_ylabel("policy (best score first)")
            ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, frameon=False)

        return _Figure(f"{env.slug}-terms.png", f"{env.label}: the two parts of the return, prediction loss and "
                       "query cost, as mean penalties per episode with 95% bootstrap intervals (episodes "
                       "resampled within each run; the paper's figure 6).",
                       self._render(draw, 7.0, self._height(len(env.order))))

    def score_by_budget(self, env: _EnvResult) -> _Figure:
        fracs = sorted(env.episodes["budget_frac"].unique())
        curves = {}
        for algo in env.order:
            mine = env.episodes[env.episodes["algo"] == algo]
            curves[algo] = [self._mean_ci(mine[mine["budget_frac"] == f], "score", "budget", env.label, algo, f)
                            for f in fracs]

        def draw(ax) -> None:
            for algo, points in curves.items():
                mid = np.array([p.point for p in points])
                ax.plot(fracs, mid, marker="o", markersize=3, linewidth=1.2, color=self.palette[algo], label=algo)
                ax.fill_between(fracs, [p.low for p in points], [p.high for p in points],
                                color=self.palette[algo], alpha=0.15, linewidth=0)
            ax.axhline(0.0, color="black", linewidth=0.6)
            ax.set_title(f"{env.label}: normalised score against cloud budget (mean, 95% CI)")
            ax.set_xlabel("cloud budget N_budget / T (fraction of steps)")
            ax.set_ylabel("normalised score (0 = all-robot, 1 = oracle)")
            ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), title="policy")

        return _Figure(f"{env.slug}-score-by-budget.png", f"{env.label}: mean normalised score per budget "
                       "fraction, with 95% bootstrap bands.", self._render(draw, 7.5, 3.8))

    def pareto(self, env: _EnvResult) -> _Figure:
        table = env.table.assign(cost=-env.table["cost_term"])
        # The oracle sees the future, so the front that matters is the one the others span.
        achievable = table[table["algo"] != "oracle"].reset_index(drop=True)

        def draw(ax) -> None:
            # A legend, not labels by the points: policies often sit close together or on top of
            # one another (a threshold tuned down to all-robot).
            for row in table.itertuples(index=False):
                ax.scatter(row.cost, row.accuracy, s=34, color=self.palette[row.algo], zorder=3, label=row.algo,
                           edgecolors="white", linewidths=0.5)
            if not achievable.empty:
                front = _pareto_front(achievable["cost"].to_numpy(), achievable["accuracy"].to_numpy())
                ax.plot(achievable["cost"].to_numpy()[front], achievable["accuracy"].to_numpy()[front],
                        linestyle="--", color="black", linewidth=0.8, drawstyle="steps-post", marker="o",
                        markersize=10, markerfacecolor="none", label="Pareto front\n(oracle excluded)", zorder=2)
            ax.set_title(f"{env.label}: accuracy against cost (one point per policy)")
            ax.set_xlabel("mean query cost per episode (−cost term, reward units)")
            ax.set_ylabel("mean accuracy (fraction of steps correct)")
            ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), title="policy (best score first)")
            ax.margins(x=0.08, y=0.08)

        return _Figure(f"{env.slug}-pareto.png", f"{env.label}: mean accuracy against mean query cost; the dashed "
                       "line joins the policies (other than the oracle) that no other beats on both.",
                       self._render(draw, 7.5, 4.0))

    def profile(self, env: _EnvResult) -> _Figure:
        taus = _profile_taus(env.episodes["score"])
        profiles = stats.performance_profiles(
            env.episodes, taus, by="algo", stratum="env", run="run_id", value="score", reps=self.reps,
            confidence=CONFIDENCE, seed=_int_seed(self.seed, "profile", env.label),
        )

        def draw(ax) -> None:
            for algo in env.order:
                mine = profiles[profiles["algo"] == algo]
                if mine.empty:
                    continue
                ax.plot(mine["tau"], mine["point"], color=self.palette[algo], linewidth=1.2, label=algo)
                ax.fill_between(mine["tau"], mine["low"], mine["high"], color=self.palette[algo], alpha=0.15, linewidth=0)
            ax.set_title(f"{env.label}: performance profile of episode scores (95% bands over runs)")
            ax.set_xlabel("normalised score threshold τ")
            ax.set_ylabel("fraction of episodes with score > τ")
            ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), title="policy")

        return _Figure(f"{env.slug}-profile.png", f"{env.label}: fraction of episodes scoring above each "
                       "threshold (rliable's performance profile), with 95% bootstrap bands.",
                       self._render(draw, 7.5, 3.8))

    def learning_curves(self, env: _EnvResult, curves: dict[str, list[tuple[int, pd.DataFrame]]]) -> _Figure:
        def draw(ax) -> None:
            for algo in [a for a in env.order if a in curves]:
                for i, (seed, curve) in enumerate(curves[algo]):
                    ax.plot(curve["frames"], curve["mean_return"], color=self.palette[algo], linewidth=1.0,
                            alpha=0.85, label=f"{algo} ({len(curves[algo])} seed(s))" if i == 0 else None)
            ax.set_title(f"{env.label}: learning curves (one line per seed)")
            ax.set_xlabel("environment frames trained")
            ax.set_ylabel("mean training episode return (reward units)")
            ax.legend(loc="lower right")

        return _Figure(f"{env.slug}-learning.png", f"{env.label}: mean return of training episodes against "
                       "frames, from each learned run's train.csv.", self._render(draw, 7.0, 3.8))


def _palette_png(data: bytes, colours: int = 256) -> bytes:
    """A PNG re-encoded with a palette of its most frequent colours, about three times smaller.

    Figures are flat fills, lines and text, so their most frequent colours hold every fill and line
    colour exactly; the rare rest (anti-aliased edges) maps to the nearest kept colour. Adaptive
    quantisers instead merge small areas of similar hues (two policies' legend swatches).
    """
    from PIL import Image

    image = Image.open(io.BytesIO(data)).convert("RGB")
    pixels = np.asarray(image, dtype=np.int64).reshape(-1, 3)
    packed = (pixels[:, 0] << 16) | (pixels[:, 1] << 8) | pixels[:, 2]
    unique, inverse, counts = np.unique(packed, return_inverse=True, return_counts=True)
    kept = unique[np.argsort(-counts, kind="stable")[:colours]]

    def rgb(values: np.ndarray) -> np.ndarray:
        return np.stack([(values >> 16) & 255, (values >> 8) & 255, values & 255], axis=1).astype(np.float32)

    source, palette = rgb(unique), rgb(kept)
    # Squared distances |s|^2 - 2 s.p + |p|^2, as one (unique colours x palette) product.
    distance = (source**2).sum(1)[:, None] - 2.0 * source @ palette.T + (palette**2).sum(1)[None, :]
    index = distance.argmin(axis=1).astype(np.uint8)[inverse.reshape(-1)]
    out = Image.frombytes("P", image.size, index.tobytes())
    out.putpalette(palette.astype(np.uint8).reshape(-1).tolist())
    buffer = io.BytesIO()
    out.save(buffer, format="png", optimize=True)
    return buffer.getvalue()


def _pareto_front(cost: np.ndarray, accuracy: np.ndarray) -> np.ndarray:
    """Indices of the points no other has both lower-or-equal cost and higher accuracy, by cost."""
    order = np.lexsort((-accuracy, cost))
    front, best = [], -np.inf
    for i in order:
        if accuracy[i] > best:
            front.append(i)
            best = accuracy[i]
    return np.array(front, dtype=int)


def _profile_taus(scores: pd.Series) -> np.ndarray:
    """Thresholds from a low quantile of the scores (clipped to [-2, 0]) up to 1, the oracle."""
    finite = scores[np.isfinite(scores)]
    low = float(np.clip(np.floor(np.quantile(finite, 0.05) * 4) / 4, -2.0, 0.0)) if len(finite) else 0.0
    return np.linspace(low, 1.0, 61)


def _learning_curves(env: _EnvResult, finished: dict[str, tuple[Path, dict]]) -> tuple[dict, list[str]]:
    """``algo -> [(seed, curve)]`` from the env's runs that wrote a train.csv, and notes on bad ones."""
    curves: dict[str, list[tuple[int, pd.DataFrame]]] = {}
    notes = []
    for row in env.runs.drop_duplicates("run_id").itertuples(index=False):
        if row.run_id not in finished:
            continue
        path = finished[row.run_id][0] / TRAIN_FILE
        if not path.exists():
            continue
        try:
            curve = pd.read_csv(path)
        except (OSError, ValueError, pd.errors.ParserError) as exc:
            notes.append(f"{path} cannot be read ({exc}); its learning curve is left out")
            continue
        missing = [c for c in ("frames", "mean_return") if c not in curve]
        if missing:
            notes.append(f"{path} lacks column(s) {', '.join(missing)}; its learning curve is left out")
            continue
        curve = curve[["frames", "mean_return"]].apply(pd.to_numeric, errors="coerce").dropna()
        if not curve.empty:
            curves.setdefault(row.algo, []).append((int(row.seed), curve.sort_values("frames")))
    return curves, notes


def _env_figures(env: _EnvResult, plots: _Plots, finished: dict[str, tuple[Path, dict]]) -> None:
    env.figures = [plots.returns_boxplot(env), plots.terms_bars(env), plots.score_by_budget(env),
                   plots.pareto(env)]
    if env.episodes["score"].notna().any():
        env.figures.append(plots.profile(env))
    curves, notes = _learning_curves(env, finished)
    env.notes.extend(notes)
    if curves:
        env.figures.append(plots.learning_curves(env, curves))


# ======================================================================== documents
@dataclass
class _Table:
    """A table as strings, rendered to Markdown and HTML from the same cells."""

    columns: list[str]
    rows: list[list[str]]
    align: list[str]


# A document is a list of blocks: (kind, payload). Kinds: h1, h2, h3, p, warning, list, table, figure.
Block = tuple[str, Any]


def _ci(point: float, low: float, high: float, digits: int = 3) -> str:
    if not np.isfinite(point):
        return "n/a"
    return f"{_num(point, digits)} [{_num(low, digits)}, {_num(high, digits)}]"


def _num(value: float, digits: int = 2) -> str:
    # Adding 0.0 turns a rounded -0.0 into 0.0, so a zero term does not print as "-0.00".
    return f"{round(float(value), digits) + 0.0:.{digits}f}" if np.isfinite(value) else "n/a"


def _leaderboard_table(env: _EnvResult) -> _Table:
    columns = ["policy", "runs", "seeds", "episodes", "IQM score [95% CI]", "mean score [95% CI]",
               "median return", "mean return", "mean loss term", "mean cost term", "cloud queries/ep", "accuracy"]
    rows = [
        [r.algo, str(r.runs), r.seeds, str(r.episodes), _ci(r.iqm, r.iqm_low, r.iqm_high),
         _ci(r.mean, r.mean_low, r.mean_high), _num(r.median_return), _num(r.mean_return), _num(r.loss_term),
         _num(r.cost_term), _num(r.cloud_queries), _num(r.accuracy, 3)]
        for r in env.table.itertuples(index=False)
    ]
    return _Table(columns, rows, ["l", "r", "r", "r", "r", "r", "r", "r", "r", "r", "r", "r"])


def _poi_table(env: _EnvResult) -> _Table | None:
    if env.poi.empty:
        return None
    algos = [a for a in env.order if a in set(env.poi["x"])]
    cells = {(r.x, r.y): _ci(r.point, r.low, r.high, 2) for r in env.poi.itertuples(index=False)}
    rows = [[x, *[("—" if x == y else cells.get((x, y), "n/a")) for y in algos]] for x in algos]
    return _Table(["P(row > column)", *algos], rows, ["l", *["r"] * len(algos)])


def _overall_table(table: pd.DataFrame) -> _Table:
    rows = [
        [r.algo, str(r.strata), str(r.runs), _ci(r.iqm, r.iqm_low, r.iqm_high), _ci(r.mean, r.mean_low, r.mean_high),
         _ci(r.median, r.median_low, r.median_high)]
        for r in table.itertuples(index=False)
    ]
    return _Table(["policy", "envs", "runs", "IQM score [95% CI]", "mean score [95% CI]", "median score [95% CI]"],
                  rows, ["l", "r", "r", "r", "r", "r"])


def _distinct(values: list[Any]) -> str:
    """``v`` when all runs agree, else ``v1 (n1 runs), v2 (n2 runs)``."""
    counts = Counter("unknown" if v is None else str(v) for v in values)
    if len(counts) == 1:
        return next(iter(counts))
    return ", ".join(f"{v} ({n} run{'s' if n > 1 else ''})" for v, n in sorted(counts.items()))


def _protocol_lines(finished: dict[str, tuple[Path, dict]]) -> list[str]:
    from .evaluation import EvalProtocol

    paper = EvalProtocol().to_dict()
    counts = Counter(
        repr(run.get("config", {}).get("protocol")) for _, run in finished.values()
    )
    protocols = {repr(run.get("config", {}).get("protocol")): run.get("config", {}).get("protocol")
                 for _, run in finished.values()}
    lines = []
    for key, n in sorted(counts.items()):
        proto = protocols[key]
        if not isinstance(proto, dict):
            lines.append(f"evaluation protocol: not recorded ({n} runs)")
            continue
        fracs = ", ".join(str(float(f)) for f in proto.get("budget_fracs", []))
        per_run = proto.get("num_traces", 0) * len(proto.get("budget_fracs", [])) * proto.get("trials", 0)
        tag = " (the paper's)" if proto == paper else ""
        lines.append(
            f"evaluation protocol{tag}: {proto.get('num_traces')} test traces x budget fractions {{{fracs}}} x "
            f"{proto.get('trials')} trials = {per_run} episodes per run, the same episodes for every policy "
            f"({n} runs); deterministic exploration"
        )
    return lines


def _provenance(
    *, command: str, episodes: pd.DataFrame, finished: dict[str, tuple[Path, dict]], failed: list[dict],
    envs: list[_EnvResult], seed: int, reps: int,
) -> list[Block]:
    import matplotlib
    import seaborn

    now = versions()
    items = [
        f"command: `{command}`",
        f"report made by offbench {now['offbench']} at git commit `{now['git_commit'] or 'unknown'}` "
        f"(python {now['python']}, numpy {now['numpy']}, pandas {now['pandas']}, seaborn {seaborn.__version__}, "
        f"matplotlib {matplotlib.__version__})",
    ]
    recorded = [run.get("versions", {}) for _, run in finished.values()]
    keys = ["offbench", "git_commit", "torch", "torchrl", "tensordict", "numpy", "pandas", "python"]
    items.append("runs made with (from their run.json): " + "; ".join(
        f"{k} {_distinct([v.get(k) for v in recorded])}" for k in keys
    ))
    seeds = sorted(set(int(s) for s in episodes["seed"]))
    items.append(
        f"{len(finished)} finished runs ({len(envs)} env(s), {episodes['algo'].nunique()} policies, "
        f"{len(seeds)} seed(s): {', '.join(map(str, seeds))}), {len(episodes)} episodes; "
        f"{len(failed)} failed run(s) ignored"
    )
    items.extend(_protocol_lines(finished))
    items.append(
        "statistics: per-run score = mean normalised score over the run's episodes; IQM (interquartile "
        f"mean, fractionally trimmed), mean and median over runs; {CONFIDENCE:.0%} percentile intervals from a "
        f"stratified bootstrap (runs resampled with replacement within each env), {reps} resamples, seed {seed}; "
        "P(X > Y) as rliable defines it (Mann-Whitney statistic over unpaired per-run scores); figure "
        "intervals resample episodes within each run"
    )
    blocks: list[Block] = [("h2", "Provenance"), ("list", items)]
    for env in envs:
        if env.single_seed:
            blocks.append(("warning", f"{env.label}: {', '.join(env.single_seed)} ran with a single seed, so "
                                      "their score intervals are zero-width and say nothing about variation "
                                      "across seeds; run more seeds before comparing them"))
    return blocks


def _failed_blocks(failed: list[dict]) -> list[Block]:
    if not failed:
        return [("h2", "Ignored runs"), ("p", "No run failed: every run in the results directory is in the tables.")]
    items = [f"`{run.get('run_id', '?')}`: {str(run.get('error', 'no error recorded')).splitlines()[0]}" for run in failed]
    return [("h2", "Ignored runs"),
            ("p", f"{len(failed)} failed run(s) are left out of every table and figure:"), ("list", items)]


def _document(
    envs: list[_EnvResult], overall: pd.DataFrame | None, provenance: list[Block], failed: list[dict]
) -> list[Block]:
    blocks: list[Block] = [
        ("h1", "offbench leaderboard"),
        ("p", "Normalised score per episode: (R − R_all-robot) / (R_oracle − R_all-robot), paired on the same "
              "episode; 0 = no better than the robot alone, 1 = the hindsight oracle. Scores are averaged per run "
              "(env, policy, seed); IQM is the interquartile mean over runs, with 95% stratified bootstrap "
              "intervals in brackets. Terms and returns are in reward units per episode (the loss and cost terms "
              "are the negative parts of the return). Policies are ordered by IQM score. The score intervals "
              "are over runs (seeds): a policy that scores the same on every seed, as the deterministic "
              "baselines do, gets a zero-width interval; the intervals of the figures resample episodes "
              "within each run and show the uncertainty from the finite set of test episodes."),
    ]
    if overall is not None:
        blocks += [("h2", "All envs (stratified over " + ", ".join(e.label for e in envs) + ")"),
                   ("table", _overall_table(overall))]
    for env in envs:
        blocks += [("h2", env.label), ("table", _leaderboard_table(env))]
        if env.single_seed:
            blocks.append(("warning", f"{', '.join(env.single_seed)}: a single seed on {env.label}."))
        unscored = [f"{r.algo} {r.episodes - r.scored}" for r in env.table.itertuples(index=False) if r.scored < r.episodes]
        if unscored:
            blocks.append(("p", "Episodes without a score (the oracle did no better than all-robot there, so the "
                                "score is undefined) are left out of the scores: " + ", ".join(unscored) + "."))
        for note in env.notes:
            blocks.append(("p", note))
        poi = _poi_table(env)
        if poi is not None:
            blocks += [("h3", f"{env.label}: probability of improvement"),
                       ("p", "P(row > column): the chance that a run of the row's policy scores higher than a run "
                             "of the column's, ties counting one half, with 95% bootstrap intervals."),
                       ("table", poi)]
        blocks.append(("h3", f"{env.label}: figures"))
        blocks.extend(("figure", fig) for fig in env.figures)
    return blocks + _failed_blocks(failed) + provenance


# ---------------------------------------------------------------------- rendering
def _md_cell(text: str) -> str:
    return text.replace("|", "\\|")


def _to_markdown(blocks: list[Block]) -> str:
    out = []
    for kind, payload in blocks:
        if kind in ("h1", "h2", "h3"):
            out.append("#" * int(kind[1]) + " " + payload)
        elif kind == "p":
            out.append(payload)
        elif kind == "warning":
            out.append(f"**Warning:** {payload}")
        elif kind == "list":
            out.append("\n".join(f"- {item}" for item in payload))
        elif kind == "table":
            rule = ["---:" if a == "r" else ":---" for a in payload.align]
            lines = [payload.columns, rule, *payload.rows]
            out.append("\n".join("| " + " | ".join(_md_cell(c) for c in line) + " |" for line in lines))
        elif kind == "figure":
            out.append(f"![{payload.caption}]({payload.name})")
    return "\n\n".join(out) + "\n"


def _inline_html(text: str) -> str:
    """Escape text, turning `code` spans into <code> elements."""
    parts = html.escape(text, quote=False).split("`")
    return "".join(f"<code>{p}</code>" if i % 2 else p for i, p in enumerate(parts))


_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,Helvetica,Arial,sans-serif;margin:0;color:#1d2329;background:#fff}
main{max-width:1180px;margin:0 auto;padding:1.5rem 2rem 3rem;line-height:1.45}
h1{font-size:1.7rem;margin-bottom:.4rem}h2{font-size:1.3rem;margin-top:2.2rem;border-bottom:1px solid #d8dee4;padding-bottom:.2rem}
h3{font-size:1.05rem;margin-top:1.4rem}
table{border-collapse:collapse;font-size:.82rem;margin:.6rem 0;display:block;overflow-x:auto}
th,td{padding:.28rem .55rem;border-bottom:1px solid #e4e8ec;white-space:nowrap}
th{background:#f3f5f7;text-align:left}td.r{text-align:right;font-variant-numeric:tabular-nums}
tr:hover td{background:#fafbfc}
code{font-family:ui-monospace,SFMono-Regular,Menlo,Consolas,monospace;font-size:.85em;background:#f3f5f7;padding:.05rem .25rem;border-radius:3px}
.warning{background:#fff8e1;border-left:4px solid #f0b400;padding:.4rem .7rem}
figure{margin:1rem 0}figure img{max-width:100%;height:auto;border:1px solid #e4e8ec}
figcaption{font-size:.85rem;color:#57606a;max-width:760px}
"""


def _table_html(table: _Table) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in table.columns)
    body = "".join(
        "<tr>" + "".join(f'<td class="{a}">{html.escape(c)}</td>' for c, a in zip(row, table.align)) + "</tr>"
        for row in table.rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _to_html(blocks: list[Block]) -> str:
    out = []
    for kind, payload in blocks:
        if kind in ("h1", "h2", "h3"):
            out.append(f"<{kind}>{html.escape(payload)}</{kind}>")
        elif kind == "p":
            out.append(f"<p>{_inline_html(payload)}</p>")
        elif kind == "warning":
            out.append(f'<p class="warning"><strong>Warning:</strong> {_inline_html(payload)}</p>')
        elif kind == "list":
            out.append("<ul>" + "".join(f"<li>{_inline_html(item)}</li>" for item in payload) + "</ul>")
        elif kind == "table":
            out.append(_table_html(payload))
        elif kind == "figure":
            data = base64.b64encode(payload.png).decode("ascii")
            caption = html.escape(payload.caption)
            out.append(f'<figure><img src="data:image/png;base64,{data}" alt="{caption}">'
                       f"<figcaption>{caption}</figcaption></figure>")
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
        f"<title>offbench leaderboard</title>\n<style>{_CSS}</style>\n</head>\n<body>\n<main>\n"
        + "\n".join(out) + "\n</main>\n</body>\n</html>\n"
    )


def _write_bytes(path: Path, data: bytes) -> None:
    """Write bytes through a temporary file and a rename, like the results files."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


# ============================================================================ entry
def write_report(
    results_dir: str | Path,
    out_dir: str | Path | None = None,
    *,
    seed: int = 0,
    command: str | None = None,
    reps: int = stats.DEFAULT_REPS,
) -> Path:
    """Write the leaderboard, the HTML page and the figures of a results directory.

    Args:
        results_dir: a directory of run directories (``offbench run --out``).
        out_dir: where the report goes (default: ``results_dir/report``).
        seed: seed of every bootstrap (same seed, same numbers and figures).
        command: the command line to record in the provenance block (default: the equivalent
            ``offbench report`` command).
        reps: bootstrap resamples per interval.

    Returns:
        The report directory, holding ``leaderboard.md``, ``index.html`` and the PNG figures.

    Raises:
        ReportError: for a missing or empty results directory, missing columns, or an env without
            all-robot and oracle runs.
        ResultsError: for an unreadable run.json or a corrupt episodes table.
    """
    root = Path(results_dir)
    out = Path(out_dir) if out_dir is not None else root / "report"
    if command is None:
        parts = ["offbench", "report", str(results_dir)]
        parts += ["--out", str(out_dir)] if out_dir is not None else []
        parts += ["--seed", str(seed)] if seed != 0 else []
        command = shlex.join(parts)
    _plotting()  # a missing extra fails here, before any work
    episodes, failed, finished = _load(root)
    _check_columns(episodes, finished)
    scored = _scored_episodes(episodes, root)
    envs = [
        _analyse_env(label, scored[scored["env"] == label].reset_index(drop=True), seed=seed, reps=reps)
        for label in _env_order(set(scored["env"]))
    ]
    plots = _Plots(sorted(set(scored["algo"])), seed=seed, reps=reps)
    for env in envs:
        _env_figures(env, plots, finished)
    overall = _overall(envs, seed=seed, reps=reps)
    provenance = _provenance(command=command, episodes=scored, finished=finished, failed=failed,
                             envs=envs, seed=seed, reps=reps)
    blocks = _document(envs, overall, provenance, failed)
    out.mkdir(parents=True, exist_ok=True)
    for env in envs:
        for fig in env.figures:
            _write_bytes(out / fig.name, fig.png)
    atomic_write_text(out / "leaderboard.md", _to_markdown(blocks))
    atomic_write_text(out / "index.html", _to_html(blocks))
    return out
