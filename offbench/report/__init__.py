"""Reports: a leaderboard (Markdown and a self-contained HTML page) and figures of a results directory.

:func:`write_report` only reads tables, in four steps, one module each:

- loading (:mod:`.loading`): every sound finished run through
  :func:`offbench.results.load_results`, which also lists the failed runs and everything it
  ignored (an orphan or torn table, a table that disagrees with its run.json) with the reason;
- analysis (:mod:`.analysis`, :mod:`.curves`, :mod:`.links`): the shared aggregation of
  :mod:`offbench.scores` per block (env, env options, evaluation protocol), probability of
  improvement, the table over all blocks, learning curves, and for link scenarios the delays,
  received rate and goodput per policy and the score against link capacity;
- figures (:mod:`.figures`): seaborn/matplotlib PNGs;
- rendering (:mod:`.document`, :mod:`.render`): one document, as ``leaderboard.md`` and as
  ``index.html`` (figures embedded as data URIs, inline CSS only, so the file can be mailed or
  published alone).

The page lists which blocks it holds and everything it left out, and says how it was made
(command, commit, versions, protocols, seeds). The numbers are deterministic for a given ``seed``:
every bootstrap draws from a stream derived from the seed and the names of what it estimates.
Every file is written atomically.
"""

from __future__ import annotations

from offbench.report.loading import REQUIRED_COLUMNS, ReportError
from offbench.report.writer import REPORT_FILES, write_report

__all__ = ["write_report", "ReportError", "REQUIRED_COLUMNS", "REPORT_FILES"]
