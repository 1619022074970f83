"""Figures for reports: seaborn/matplotlib on the Agg canvas, one PNG per figure.

Per block: the episode returns per policy (the paper's figure 5), the loss and cost terms with 95%
intervals (figure 6), the score (normalised mean return) against budget fraction, accuracy against
cost (a Pareto view), the performance profile of per-episode normalised returns, learning curves (every learner on one frames axis) and, for link scenarios,
the cloud-answer delays per policy; per env with several link settings, score against link
capacity. Figures never touch pyplot's global state, and their bytes depend only on the data and
the seed (no software tag, a deterministic palette re-encoding).
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import pandas as pd

from offbench import paired, stat_tables, stats
from offbench.report.analysis import CONFIDENCE, BlockResult, CapacitySweep, Figure, int_seed
from offbench.report.loading import ReportError

__all__ = ["DPI", "plotting", "Plots", "block_figures", "pareto_front"]

#: Resolution of the PNG figures: readable on screen, small enough to commit.
DPI = 100


def plotting():
    """seaborn and the matplotlib pieces, imported here: they are the optional ``report`` extra."""
    try:
        import matplotlib
        import seaborn as sns
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure as MatplotlibFigure
    except ImportError as exc:
        raise ReportError(f"reports need the report extra ({exc.name} is missing): pip install 'offbench[report]'") from exc
    return matplotlib, sns, MatplotlibFigure, FigureCanvasAgg


class Plots:
    """Draws the report's figures on the Agg canvas, without pyplot's global state."""

    def __init__(self, algos: list[str], *, seed: int, reps: int) -> None:
        self.matplotlib, self.sns, self._Figure, self._Canvas = plotting()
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
    def returns_boxplot(self, block: BlockResult) -> Figure:
        """Episode returns per policy as boxplots (the paper's figure 5)."""
        counts = block.episodes.groupby("algo").size()

        def draw(ax) -> None:
            self.sns.boxplot(
                data=block.episodes, x="return", y="algo", order=block.order, hue="algo", hue_order=block.order,
                palette=self.palette, legend=False, ax=ax, fliersize=1.2, linewidth=0.8, width=0.6,
            )
            ax.set_title(f"{block.label}: episode returns per policy ({int(counts.max())} episodes each at most)")
            ax.set_xlabel("episode return (reward units; higher is better)")
            ax.set_ylabel("policy (best score first)")

        return Figure(f"{block.slug}-returns.png", f"{block.label}: distribution of episode returns per policy "
                       "(box: quartiles, whiskers: 1.5 IQR; the paper's figure 5).",
                       self._render(draw, 7.0, self._height(len(block.order))))

    # -- the paper's figure 6
    def terms_bars(self, block: BlockResult) -> Figure:
        """The loss and cost terms per policy with 95% intervals (the paper's figure 6)."""
        terms = {"loss_term": "loss (α · prediction loss)", "cost_term": "cost (β · query cost)"}
        estimates = {
            term: [self._mean_ci(block.episodes[block.episodes["algo"] == a], term, "terms", block.label, a)
                   for a in block.order]
            for term in terms
        }

        def draw(ax) -> None:
            y = np.arange(len(block.order))
            for k, (term, label) in enumerate(terms.items()):
                # The terms are negative parts of the return; bars show their size as a penalty.
                points = np.array([-e.point for e in estimates[term]])
                errors = np.array([[e.high - e.point for e in estimates[term]], [e.point - e.low for e in estimates[term]]])
                ax.barh(y + (k - 0.5) * 0.38, points, height=0.38, xerr=errors, capsize=2,
                        color=("#4c72b0", "#dd8452")[k], label=label, error_kw={"elinewidth": 0.8})
            ax.set_yticks(y, block.order)
            ax.invert_yaxis()
            ax.set_title(f"{block.label}: loss and cost terms per episode (mean, 95% CI)")
            ax.set_xlabel("penalty per episode (reward units; lower is better)")
            ax.set_ylabel("policy (best score first)")
            ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, frameon=False)

        return Figure(f"{block.slug}-terms.png", f"{block.label}: the two parts of the return, prediction loss and "
                       "query cost, as mean penalties per episode with 95% bootstrap intervals (episodes "
                       "resampled within each run; the paper's figure 6).",
                       self._render(draw, 7.0, self._height(len(block.order))))

    def _normalized_ci(self, frame: pd.DataFrame, *names: object) -> stats.Interval:
        """Normalised mean return with a bootstrap interval: episodes resampled within each run."""
        strata = [(g["return"], g["robot_return"], g["oracle_return"]) for _, g in frame.groupby("run_id", sort=True)]
        if not strata:
            return stats.Interval(np.nan, np.nan, np.nan)
        return paired.normalized_mean_interval(strata, reps=self.reps, confidence=CONFIDENCE,
                                               seed=stats.derive_rng(self.seed, *names))

    def score_by_budget(self, block: BlockResult) -> Figure:
        """The score (normalised mean return) within each budget fraction, one line per policy."""
        fracs = sorted(block.episodes["budget_frac"].unique())
        curves = {}
        for algo in block.order:
            mine = block.episodes[block.episodes["algo"] == algo]
            curves[algo] = [self._normalized_ci(mine[mine["budget_frac"] == f], "budget", block.label, algo, f)
                            for f in fracs]

        def draw(ax) -> None:
            for algo, points in curves.items():
                mid = np.array([p.point for p in points])
                ax.plot(fracs, mid, marker="o", markersize=3, linewidth=1.2, color=self.palette[algo], label=algo)
                ax.fill_between(fracs, [p.low for p in points], [p.high for p in points],
                                color=self.palette[algo], alpha=0.15, linewidth=0)
            ax.axhline(0.0, color="black", linewidth=0.6)
            ax.set_title(f"{block.label}: score against cloud budget (95% CI)")
            ax.set_xlabel("cloud budget N_budget / T (fraction of steps)")
            ax.set_ylabel("normalised mean return (0 = all-robot, 1 = oracle)")
            ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), title="policy")

        return Figure(f"{block.slug}-score-by-budget.png", f"{block.label}: the score within each budget fraction: "
                       "the normalised mean return (mean R − mean R_all-robot) / (mean R_oracle − mean R_all-robot) "
                       "over the fraction's episodes, with 95% bootstrap bands (episodes resampled within each run).",
                       self._render(draw, 7.5, 3.8))

    def pareto(self, block: BlockResult) -> Figure:
        """Mean accuracy against mean query cost, with the Pareto front of the non-oracle policies."""
        table = block.table.assign(cost=-block.table["cost_term"])
        # The oracle sees the future, so the front that matters is the one the others span.
        achievable = table[table["algo"] != "oracle"].reset_index(drop=True)

        def draw(ax) -> None:
            # A legend, not labels by the points: policies often sit close together or on top of
            # one another (a threshold tuned down to all-robot).
            for row in table.itertuples(index=False):
                ax.scatter(row.cost, row.accuracy, s=34, color=self.palette[row.algo], zorder=3, label=row.algo,
                           edgecolors="white", linewidths=0.5)
            if not achievable.empty:
                front = pareto_front(achievable["cost"].to_numpy(), achievable["accuracy"].to_numpy())
                ax.plot(achievable["cost"].to_numpy()[front], achievable["accuracy"].to_numpy()[front],
                        linestyle="--", color="black", linewidth=0.8, drawstyle="steps-post", marker="o",
                        markersize=10, markerfacecolor="none", label="Pareto front\n(oracle excluded)", zorder=2)
            ax.set_title(f"{block.label}: accuracy against cost (one point per policy)")
            ax.set_xlabel("mean query cost per episode (−cost term, reward units)")
            ax.set_ylabel("mean accuracy (fraction of steps correct)")
            ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), title="policy (best score first)")
            ax.margins(x=0.08, y=0.08)

        return Figure(f"{block.slug}-pareto.png", f"{block.label}: mean accuracy against mean query cost; the dashed "
                       "line joins the policies (other than the oracle) that no other beats on both.",
                       self._render(draw, 7.5, 4.0))

    def profile(self, block: BlockResult) -> Figure:
        """The performance profile of per-episode normalised returns per policy, with bands over runs."""
        taus = _profile_taus(block.episodes["episode_score"])
        profiles = stat_tables.performance_profiles(
            block.episodes, taus, by="algo", stratum="block", run="run_id", value="episode_score", reps=self.reps,
            confidence=CONFIDENCE, seed=int_seed(self.seed, "profile", block.label),
        )

        def draw(ax) -> None:
            for algo in block.order:
                mine = profiles[profiles["algo"] == algo]
                if mine.empty:
                    continue
                ax.plot(mine["tau"], mine["point"], color=self.palette[algo], linewidth=1.2, label=algo)
                ax.fill_between(mine["tau"], mine["low"], mine["high"], color=self.palette[algo], alpha=0.15, linewidth=0)
            ax.set_title(f"{block.label}: profile of per-episode normalised returns")
            ax.set_xlabel("per-episode normalised return threshold τ (not the score)")
            ax.set_ylabel("fraction of episodes above τ")
            ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), title="policy")

        return Figure(f"{block.slug}-profile.png", f"{block.label}: fraction of episodes whose per-episode "
                       "normalised return (R − R_all-robot) / (R_oracle − R_all-robot) is above each threshold "
                       "(rliable's performance profile), with 95% bootstrap bands over runs. This is a "
                       "distribution of episodes, not the score (a normalised mean return); episodes where the "
                       "oracle gains nothing over all-robot have no value and are left out.",
                       self._render(draw, 7.5, 3.8))

    def learning_curves(self, block: BlockResult) -> Figure:
        """Every learner of the block on one frames axis: mean over seeds with a band."""
        algos = [a for a in block.order if a in block.curves]

        def draw(ax) -> None:
            for algo in algos:
                curve = block.curves[algo]
                seeds = block.curve_seeds[algo]
                ax.plot(curve["frames"], curve["mean"], color=self.palette[algo], linewidth=1.2,
                        label=f"{algo} ({seeds} seed{'s' if seeds > 1 else ''})")
                ax.fill_between(curve["frames"], curve["low"], curve["high"], color=self.palette[algo],
                                alpha=0.15, linewidth=0)
            ax.set_title(f"{block.label}: learning curves (mean over seeds, band: lowest to highest seed)")
            ax.set_xlabel("environment frames trained")
            ax.set_ylabel("mean training episode return (reward units)")
            ax.legend(loc="lower right", title="algorithm")

        return Figure(f"{block.slug}-learning.png", f"{block.label}: mean return of training episodes against "
                      "frames, one line per algorithm (mean over its seeds; the band runs from the lowest to the "
                      "highest seed; a batch in which no episode ended carries the last value; past a seed's last "
                      "frame the mean is over the seeds still training), from each learned run's train.csv.",
                      self._render(draw, 7.0, 3.8))

    # -- link scenarios
    def cloud_delays(self, block: BlockResult) -> Figure:
        """Per-episode mean cloud-answer delays per policy (link scenarios)."""
        links = block.links
        order = [a for a in block.order if a in set(links.delays["algo"])]
        unit = "seconds" if links.delay_unit == "s" else "time steps"

        def draw(ax) -> None:
            self.sns.boxplot(
                data=links.delays, x="delay", y="algo", order=order, hue="algo", hue_order=order,
                palette=self.palette, legend=False, ax=ax, fliersize=1.2, linewidth=0.8, width=0.6,
            )
            ax.set_title(f"{block.label}: cloud-answer delay per policy")
            ax.set_xlabel(f"mean delay from request to answer in an episode ({unit})")
            ax.set_ylabel("policy (best score first)")

        return Figure(f"{block.slug}-cloud-delay.png", f"{block.label}: distribution over episodes of the mean "
                      f"delay ({unit}) between a cloud request and its answer, per policy; episodes without an "
                      "answer are left out.", self._render(draw, 7.0, self._height(max(1, len(order)))))

    def capacity_sweep(self, sweep: CapacitySweep) -> Figure:
        """IQM score per policy against link capacity, one point per link setting."""
        settings = sweep.settings
        numeric = bool(settings["capacity"].notna().all()) and settings["capacity"].nunique() > 1
        configs = sorted(set(settings["env_config"]), key=lambda c: (
            float(settings.loc[settings["env_config"] == c, "capacity"].iloc[0]) if numeric else 0.0, c))
        position = {c: (float(settings.loc[settings["env_config"] == c, "capacity"].iloc[0]) if numeric else i)
                    for i, c in enumerate(configs)}
        key = settings["capacity_key"].iloc[0] if numeric else ""
        algos = sorted(set(settings["algo"]), key=lambda a: (a != "oracle", a))
        title = f"{sweep.env_id}" + (f", protocol {sweep.protocol}" if sweep.protocol else "")

        def draw(ax) -> None:
            for algo in algos:
                mine = settings[settings["algo"] == algo].copy()
                mine["x"] = [position[c] for c in mine["env_config"]]
                mine = mine.sort_values("x")
                ax.errorbar(mine["x"], mine["iqm"], yerr=[mine["iqm"] - mine["iqm_low"], mine["iqm_high"] - mine["iqm"]],
                            color=self.palette[algo], marker="o", markersize=3, linewidth=1.2, capsize=2, label=algo)
            if not numeric:
                ax.set_xticks(range(len(configs)), [f"setting {i + 1}" for i in range(len(configs))])
            ax.axhline(0.0, color="black", linewidth=0.6)
            ax.set_title(f"{title}: score against link capacity (IQM over runs, 95% CI)")
            ax.set_xlabel(f"link capacity (env.network.{key})" if numeric else "link setting (env options, listed below)")
            ax.set_ylabel("normalised mean return (0 = all-robot, 1 = oracle)")
            ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), title="policy")

        legend = "" if numeric else " Settings: " + "; ".join(f"{i + 1} = {c}" for i, c in enumerate(configs)) + "."
        return Figure(f"{sweep.slug}.png", f"{title}: IQM over runs of the score (normalised mean return) per policy for each link setting "
                      "(each setting scored against its own all-robot and oracle runs)." + legend,
                      self._render(draw, 7.5, 3.8))


def block_figures(block: BlockResult, plots: Plots) -> list[Figure]:
    """Every figure of one block, in page order."""
    figures = [plots.returns_boxplot(block), plots.terms_bars(block), plots.score_by_budget(block), plots.pareto(block)]
    if block.episodes["episode_score"].notna().any():
        figures.append(plots.profile(block))
    if block.curves:
        figures.append(plots.learning_curves(block))
    if block.links is not None and len(block.links.delays):
        figures.append(plots.cloud_delays(block))
    return figures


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


def pareto_front(cost: np.ndarray, accuracy: np.ndarray) -> np.ndarray:
    """Indices of the points no other has both lower-or-equal cost and higher accuracy, by cost."""
    order = np.lexsort((-accuracy, cost))
    front, best = [], -np.inf
    for i in order:
        if accuracy[i] > best:
            front.append(i)
            best = accuracy[i]
    return np.array(front, dtype=int)


def _profile_taus(scores: pd.Series) -> np.ndarray:
    """Thresholds from a low quantile of the per-episode values (clipped to [-2, 0]) up to 1, the oracle."""
    finite = scores[np.isfinite(scores)]
    low = float(np.clip(np.floor(np.quantile(finite, 0.05) * 4) / 4, -2.0, 0.0)) if len(finite) else 0.0
    return np.linspace(low, 1.0, 61)

