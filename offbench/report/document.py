"""What a report says: the leaderboard document as a list of render blocks.

Its parts, in page order: what the score is; a warning when anything was left out; which blocks
(env, env options, protocol) the page holds; the table over all blocks; per block its leaderboard
(with masked actions flagged and the training budget of learned policies), its link section, its
probability-of-improvement matrix and figures; score against link capacity; everything left out
and why; and how the page was made.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np
import pandas as pd

from offbench.currency import other_code_note
from offbench.errors import first_line
from offbench.provenance import versions
from offbench.published import uncommitted_note, version_drift
from offbench.report.analysis import CONFIDENCE, Analysis, BlockResult, CapacitySweep
from offbench.report.render import Block, Table

__all__ = ["document", "NOTHING_LEFT_OUT"]

#: What the page says when every run under the results directory is in its tables.
NOTHING_LEFT_OUT = "Nothing was left out: every run under the results directory is in the tables."


# ------------------------------------------------------------------------- numbers
def _num(value: float, digits: int = 2) -> str:
    # Adding 0.0 turns a rounded -0.0 into 0.0, so a zero term does not print as "-0.00".
    return f"{round(float(value), digits) + 0.0:.{digits}f}" if value is not None and np.isfinite(value) else "n/a"


def _ci(point: float, low: float, high: float, digits: int = 3) -> str:
    if point is None or not np.isfinite(point):
        return "n/a"
    return f"{_num(point, digits)} [{_num(low, digits)}, {_num(high, digits)}]"


def _plural(n: int, word: str, many: str | None = None) -> str:
    return f"{n} {word if n == 1 else (many or word + 's')}"


# -------------------------------------------------------------------------- tables
def _masked_cell(value: float) -> str:
    if not np.isfinite(value):
        return "not recorded"
    return f"{_num(value)} ⚠" if value > 0 else "0"


def _frames_cell(row: Any) -> str:
    if not row.learned:
        return "—"
    frames = f"{row.train_frames:,.0f}" if np.isfinite(row.train_frames) else "unknown"
    return f"{frames} ({row.train_budget})" if row.train_budget else frames


def _time_limit_cell(row: Any) -> str:
    if not row.learned:
        return "—"
    known, hit, runs = int(row.time_limit_known), int(row.time_limit_hit), int(row.runs)
    if known == 0:
        return "unknown"
    text = "no" if hit == 0 else ("yes" if hit == runs else f"{hit} of {runs} runs")
    return text + (f" ({runs - known} unknown)" if known < runs else "")


def leaderboard_table(block: BlockResult) -> Table:
    """The block's policies, best IQM first, as a table."""
    table = block.table
    # Shown only when some policy took a masked action (zeros everywhere would be noise).
    masked = bool(table["masked"].any())
    learned = bool(table["learned"].any())
    columns = ["policy", "runs", "seeds", "episodes", "IQM score [95% CI]", "mean score [95% CI]",
               "median return", "mean return", "mean loss term", "mean cost term", "cloud queries/ep", "accuracy"]
    columns += ["masked actions/ep"] if masked else []
    columns += ["training frames (mean per run)", "stopped by time limit"] if learned else []
    rows = []
    for r in table.itertuples(index=False):
        row = [r.algo, str(r.runs), r.seed_list, str(r.episodes), _ci(r.iqm, r.iqm_low, r.iqm_high),
               _ci(r.score, r.score_low, r.score_high), _num(r.median_return), _num(r.mean_return),
               _num(r.loss_term), _num(r.cost_term), _num(r.cloud_queries), _num(r.accuracy, 3)]
        row += [_masked_cell(r.masked_actions)] if masked else []
        row += [_frames_cell(r), _time_limit_cell(r)] if learned else []
        rows.append(row)
    return Table(columns, rows, ["l", *["r"] * (len(columns) - 1)])


def _poi_table(block: BlockResult) -> Table | None:
    if block.poi.empty:
        return None
    algos = [a for a in block.order if a in set(block.poi["x"])]
    cells = {(r.x, r.y): _ci(r.point, r.low, r.high, 2) for r in block.poi.itertuples(index=False)}
    rows = [[x, *[("—" if x == y else cells.get((x, y), "n/a")) for y in algos]] for x in algos]
    return Table(["P(row > column)", *algos], rows, ["l", *["r"] * len(algos)])


def _overall_table(table: pd.DataFrame) -> Table:
    rows = [
        [r.algo, str(r.strata), str(r.runs), _ci(r.iqm, r.iqm_low, r.iqm_high), _ci(r.mean, r.mean_low, r.mean_high),
         _ci(r.median, r.median_low, r.median_high)]
        for r in table.itertuples(index=False)
    ]
    return Table(["policy", "blocks", "runs", "IQM score [95% CI]", "mean score [95% CI]", "median score [95% CI]"],
                 rows, ["l", "r", "r", "r", "r", "r"])


def _link_blocks(block: BlockResult) -> list[Block]:
    links = block.links
    if links is None:
        return []
    rate_name = {"goodput": "goodput (Mbit/s, answered requests)",
                 "upload": "upload rate (Mbit/s, bytes sent)"}.get(links.rate or "", "Mbit/s")
    columns = ["policy", "cloud requests/ep", "answers/ep", "lost requests/ep", "mean delay (steps)",
               "mean delay (s)", "received (answers/s)", rate_name]
    order = {a: i for i, a in enumerate(block.order)}
    rows = [
        [r.algo, _num(r.requests), _num(r.answers), _num(r.lost), _num(r.delay_steps), _num(r.delay_s, 3),
         _num(r.answers_per_s), _num(r.mbit_per_s, 3)]
        for r in sorted(links.table.itertuples(index=False), key=lambda r: order.get(r.algo, len(order)))
    ]
    step = f"{links.step_seconds:g} s per step" if links.step_seconds else "seconds per step not recorded"
    text = (f"The link of this block delays or loses cloud requests ({step}). Means per episode; the delay is over "
            "episodes with at least one answer; rates are per second of episode time (T steps x seconds per step).")
    if links.rate == "upload":
        text += (" The tables record the bytes sent but not the bytes of the requests that were answered, so the "
                 "rate shown is the upload rate of every request sent, answered or not; it is an upper bound of "
                 "the goodput.")
    elif links.rate == "goodput":
        text += " Goodput: bytes of the requests whose answer arrived x 8 / episode seconds."
    blocks: list[Block] = [("h3", f"{block.label}: the link"), ("p", text),
                           ("table", Table(columns, rows, ["l", *["r"] * (len(columns) - 1)]))]
    blocks += [("p", f"Not shown: {note}.") for note in links.notes]
    return blocks


# --------------------------------------------------------------------- sections
def _intro() -> list[Block]:
    return [
        ("h1", "offbench leaderboard"),
        ("p", "The score of a run (env, policy, seed) is its normalised mean return over its episodes, paired "
              "with the references on the same episodes: (mean R − mean R_all-robot) / (mean R_oracle − mean "
              "R_all-robot), the fraction of the oracle's gain over the robot alone that the policy captures; "
              "0 = no better than the robot alone, 1 = the hindsight oracle. Within a block every policy plays "
              "the same episodes, so ranking by score is ranking by mean return. (A mean of per-episode ratios "
              "would weigh an episode where the oracle gains little as much as one where it gains a lot, and "
              "can rank a policy below the robot alone while its mean return is higher.) IQM is the "
              "interquartile mean of the scores over runs, the mean score their mean, with 95% stratified "
              "bootstrap intervals in brackets. Terms and returns are in reward units per episode (the loss and "
              "cost terms are the negative parts of the return). Policies are ordered by IQM score. The score "
              "intervals are over runs (seeds): a policy that scores the same on every seed, as the "
              "deterministic baselines do, gets a zero-width interval; the intervals of the figures resample "
              "episodes within each run and show the uncertainty from the finite set of test episodes."),
    ]


def _left_out_warning(analysis: Analysis) -> list[Block]:
    results = analysis.results
    if not results.failed and not results.ignored:
        return []
    parts = [p for p in (_plural(len(results.failed), "failed run") if results.failed else "",
                         _plural(len(results.ignored), "ignored item") if results.ignored else "") if p]
    return [("warning", f"{' and '.join(parts)} are left out of every table and figure; see “Left out” below.")]


def _blocks_overview(analysis: Analysis) -> list[Block]:
    items = []
    for block in analysis.blocks:
        per_run = sorted(set(block.episodes.groupby("run_id").size()))
        episodes = "/".join(str(n) for n in per_run)
        items.append(f"{block.label}: {_plural(len(block.order), 'policy', 'policies')}, "
                     f"{_plural(block.episodes['run_id'].nunique(), 'run')}, {episodes} episodes per run")
    intro = (f"This page holds {_plural(len(analysis.blocks), 'block')}. A block is one env with its env options "
             "and its evaluation protocol; episodes are paired and policies compared only within a block, and "
             "nothing is pooled across blocks except in the table over all blocks, which resamples within each.")
    return [("p", intro), ("list", items)]


def _block_section(block: BlockResult) -> list[Block]:
    blocks: list[Block] = [("h2", block.label), ("table", leaderboard_table(block))]
    if block.single_seed:
        blocks.append(("warning", f"{', '.join(block.single_seed)}: a single seed on {block.label}."))
    if block.masked:
        rows = block.table.set_index("algo")
        detail = ", ".join(f"{a} ({int(rows.loc[a, 'masked_episodes'])} episodes, {_num(rows.loc[a, 'masked_actions'])} "
                           "per episode)" for a in block.masked)
        blocks.append(("warning", f"masked actions (⚠): {detail} took actions the action mask marked invalid; the env "
                                  "executed them as its dynamics define, but a policy should never take them, so "
                                  "these scores are not comparable with the others'."))
    unscored = [f"{r.algo} {r.episodes - r.scored}" for r in block.table.itertuples(index=False) if r.scored < r.episodes]
    if unscored:
        blocks.append(("p", "Runs without a score (the oracle's mean return on their episodes is no higher than "
                            "all-robot's, so there is no gain to normalise by) are left out of the scores; "
                            "episodes in them: " + ", ".join(unscored) + "."))
    blocks += [("p", note) for note in block.notes]
    blocks += _link_blocks(block)
    poi = _poi_table(block)
    if poi is not None:
        blocks += [("h3", f"{block.label}: probability of improvement"),
                   ("p", "P(row > column): the chance that the row's policy gets a higher return than the "
                         "column's on the same episode (same trace, budget fraction and trial; every run of the "
                         "one against every run of the other), ties counting one half, with 95% bootstrap "
                         "intervals (episodes and each policy's runs resampled)."),
                   ("table", poi)]
    blocks.append(("h3", f"{block.label}: figures"))
    blocks.extend(("figure", fig) for fig in block.figures)
    return blocks


def _sweep_section(sweep: CapacitySweep) -> list[Block]:
    title = sweep.env_id + (f", protocol {sweep.protocol}" if sweep.protocol else "")
    configs = sorted(set(sweep.settings["env_config"]))
    return [("h2", f"{title}: score against link capacity"),
            ("p", f"{_plural(len(configs), 'link setting')} of {sweep.env_id}, each a block of its own above: "
                  + "; ".join(f"`{c}`" for c in configs) + "."),
            *[("figure", fig) for fig in sweep.figures]]


def _left_out(analysis: Analysis) -> list[Block]:
    results = analysis.results
    if not results.failed and not results.ignored:
        return [("h2", "Left out"), ("p", NOTHING_LEFT_OUT)]
    items = []
    for run in results.failed:
        error = first_line(run.get("error"), "no error recorded")
        items.append(f"failed run `{run.get('run_id', '?')}`: {error}")
    for path, reason in results.ignored:
        try:
            shown = path.relative_to(results.root)
        except ValueError:
            shown = path
        items.append(f"ignored `{shown}`: {reason}")
    text = " and ".join(p for p in (_plural(len(results.failed), "failed run") if results.failed else "",
                                    _plural(len(results.ignored), "ignored item") if results.ignored else "") if p)
    return [("h2", "Left out"), ("p", f"{text} are left out of every table and figure:"), ("list", items)]


def _distinct(values: list[Any]) -> str:
    """``v`` when all runs agree, else ``v1 (n1 runs), v2 (n2 runs)``."""
    counts = Counter("unknown" if v is None else str(v) for v in values)
    if len(counts) == 1:
        return next(iter(counts))
    return ", ".join(f"{v} ({_plural(n, 'run')})" for v, n in sorted(counts.items()))


def _protocol_lines(analysis: Analysis) -> list[str]:
    from offbench.evaluation import EvalProtocol

    paper = EvalProtocol().to_dict()
    lines = []
    for block in analysis.blocks:
        recorded = Counter(repr((r.get("config") or {}).get("protocol")) for r in block.run_records.values())
        protocols = {repr((r.get("config") or {}).get("protocol")): (r.get("config") or {}).get("protocol")
                     for r in block.run_records.values()}
        for key, n in sorted(recorded.items()):
            proto = protocols[key]
            if not isinstance(proto, dict):
                lines.append(f"{block.label}: evaluation protocol not recorded ({_plural(n, 'run')})")
                continue
            fracs = ", ".join(str(float(f)) for f in proto.get("budget_fracs", []))
            per_run = proto.get("num_traces", 0) * len(proto.get("budget_fracs", [])) * proto.get("trials", 0)
            tag = " (the paper's)" if proto == paper else ""
            lines.append(
                f"{block.label}: evaluation protocol{tag}: {proto.get('num_traces')} test traces x budget fractions "
                f"{{{fracs}}} x {proto.get('trials')} trials = {per_run} episodes per run, the same episodes for every "
                f"policy ({_plural(n, 'run')}); deterministic exploration"
            )
    return lines


def _provenance(analysis: Analysis, command: str) -> list[Block]:
    import matplotlib
    import seaborn

    results = analysis.results
    now = versions()
    items = [
        f"command: `{command}`",
        f"report made by offbench {now['offbench']} at git commit `{now['git_commit'] or 'unknown'}` "
        f"(python {now['python']}, numpy {now['numpy']}, pandas {now['pandas']}, seaborn {seaborn.__version__}, "
        f"matplotlib {matplotlib.__version__})",
    ]
    recorded = [run.get("versions", {}) for run in results.runs.values()]
    keys = ["offbench", "git_commit", "torch", "torchrl", "tensordict", "numpy", "pandas", "python", "cpu"]
    items.append("runs made with (from their run.json): " + "; ".join(
        f"{k} {_distinct([v.get(k) for v in recorded])}" for k in keys
    ))
    drift = version_drift(recorded, "these runs") if recorded else None
    if drift:
        items.append(drift.removeprefix("note: "))
    for note in (other_code_note(results.runs, "these tables"),
                 uncommitted_note(recorded, "these tables") if recorded else None):
        if note:
            items.append(note.removeprefix("note: "))
    episodes = results.episodes
    seeds = sorted(set(episodes["seed"].tolist()))
    items.append(
        f"{len(results.runs)} finished runs in the tables ({_plural(len(analysis.blocks), 'block')}, "
        f"{episodes['algo'].nunique()} policies, {len(seeds)} seed(s): {', '.join(map(str, seeds))}), "
        f"{len(episodes)} episodes; left out: {_plural(len(results.failed), 'failed run')}, "
        f"{_plural(len(results.ignored), 'ignored item')}"
    )
    items.extend(_protocol_lines(analysis))
    items.append(
        "statistics: per-run score = normalised mean return over the run's paired episodes, (mean R − mean "
        "R_all-robot) / (mean R_oracle − mean R_all-robot); IQM (interquartile mean, fractionally trimmed), mean "
        f"and median over runs; {CONFIDENCE:.0%} percentile intervals from a stratified bootstrap "
        "(scipy.stats.bootstrap; runs resampled with replacement within each block), "
        f"{analysis.reps} resamples, seed {analysis.seed}; P(X > Y) on paired episode returns (episodes and runs "
        "resampled); figure intervals resample episodes within each run; the performance profiles are of "
        "per-episode normalised returns"
    )
    blocks: list[Block] = [("h2", "Provenance"), ("list", items)]
    for block in analysis.blocks:
        if block.single_seed:
            blocks.append(("warning", f"{block.label}: {', '.join(block.single_seed)} ran with a single seed, so "
                                      "their score intervals are zero-width and say nothing about variation "
                                      "across seeds; run more seeds before comparing them"))
    return blocks


def document(analysis: Analysis, *, command: str) -> list[Block]:
    """The whole leaderboard page.

    Args:
        analysis: the report's numbers and figures.
        command: the command line that made the report (for the provenance block).

    Returns:
        The document's blocks, for :func:`~offbench.report.render.to_markdown` and
        :func:`~offbench.report.render.to_html`.
    """
    blocks = _intro() + _left_out_warning(analysis) + _blocks_overview(analysis)
    if analysis.overall is not None:
        blocks += [("h2", "All envs (stratified over " + "; ".join(b.label for b in analysis.blocks) + ")"),
                   ("table", _overall_table(analysis.overall))]
    for block in analysis.blocks:
        blocks += _block_section(block)
    for sweep in analysis.sweeps:
        blocks += _sweep_section(sweep)
    return blocks + _left_out(analysis) + _provenance(analysis, command)
