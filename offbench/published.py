"""The library versions that made the published leaderboards (``reports/``), and the one line that
says when other versions made a run or a report.

A learner's weights, and so its row of a leaderboard, depend on the torch release (the baselines'
rows do not), so numbers made with other versions are not the published ones even with the same
code and seeds. ``reports/constraints.txt`` pins the whole environment for installing;
:data:`PUBLISHED_VERSIONS` is the part of it that run.json records, shipped inside the package so
that an installed offbench can compare without the repository. tests/test_published.py checks that
the two agree and that both committed leaderboards were made with these versions.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

__all__ = [
    "PUBLISHED_VERSIONS", "CONSTRAINTS_FILE", "public_version", "version_drift", "results_drift",
    "uncommitted_note", "results_uncommitted",
]

#: The versions run.json records for every run of reports/default and reports/full (python: its
#: major.minor is compared, as patch releases do not change offbench's numbers).
PUBLISHED_VERSIONS: dict[str, str] = {
    "torch": "2.15.0",
    "torchrl": "0.14.1",
    "tensordict": "0.14.3",
    "numpy": "2.4.6",
    "pandas": "3.1.2",
    "python": "3.11.7",
}

#: Where the full pin set lives, relative to the repository root.
CONSTRAINTS_FILE = "reports/constraints.txt"


def public_version(name: str, version: Any) -> str:
    """The part of a version that is compared: no local label (``2.15.0+cu132`` -> ``2.15.0``; the
    CPU and CUDA builds of one torch release compute the same CPU numbers), and for python only
    major.minor."""
    text = str(version).split("+", 1)[0]
    if name == "python":
        text = ".".join(text.split(".")[:2])
    return text


def version_drift(recorded: Mapping[str, Any] | Iterable[Mapping[str, Any]], what: str = "these results") -> str | None:
    """One line naming every library whose version differs from the published leaderboards', or
    None when all agree.

    Args:
        recorded: one ``{library: version}`` mapping (run.json's ``versions``, or
            :func:`offbench.provenance.library_versions`), or several (one per run: every version
            any of them used is named).
        what: what was made with them, for the message ("this run", "these results").
    """
    mappings = [recorded] if isinstance(recorded, Mapping) else list(recorded)
    differ = []
    for name, published in PUBLISHED_VERSIONS.items():
        used = sorted({public_version(name, m[name]) for m in mappings if m.get(name) is not None})
        want = public_version(name, published)
        if used and used != [want]:
            differ.append(f"{name} {'/'.join(used)} (published: {want})")
    if not differ:
        return None
    return (f"note: {what} used other library versions than the published leaderboards in reports/: "
            f"{', '.join(differ)}; learners' rows may differ from them (install with "
            f"`pip install -e . -c {CONSTRAINTS_FILE}` to reproduce them)")


def uncommitted_note(recorded: Mapping[str, Any] | Iterable[Mapping[str, Any]], what: str = "these results") -> str | None:
    """One line saying how many runs were made from a git checkout with uncommitted changes (their
    ``git_commit`` ends in ``-dirty``), or None when none was.

    No commit holds the code that made such a run, so checking out the commit it records need not
    give its tables again: a published report should be made from clean checkouts only.

    Args:
        recorded: run.json ``versions`` mappings, one per run (or one mapping).
        what: what was made with them, for the message.
    """
    mappings = [recorded] if isinstance(recorded, Mapping) else list(recorded)
    dirty = [str(m.get("git_commit")) for m in mappings if str(m.get("git_commit") or "").endswith("-dirty")]
    if not dirty:
        return None
    commits = ", ".join(sorted(set(dirty)))
    return (f"note: {len(dirty)} of {len(mappings)} runs of {what} were made from a checkout with uncommitted "
            f"changes ({commits}): no commit holds the code that made them, so their tables may not be "
            "reproducible; rerun them from a clean checkout before publishing them")


def _recorded_versions(results_dir: str | Path) -> list[dict[str, Any]]:
    """The ``versions`` of every run.json of a results directory (unreadable runs are left to
    :func:`offbench.results.load_results` to report)."""
    import json

    from offbench.schema import RUN_FILE

    recorded = []
    for path in sorted(Path(results_dir).glob(f"*/{RUN_FILE}")):
        try:
            recorded.append(json.loads(path.read_text()).get("versions") or {})
        except (OSError, ValueError, AttributeError):
            continue
    return recorded


def results_drift(results_dir: str | Path) -> str | None:
    """:func:`version_drift` of the versions every run of a results directory recorded in its
    run.json (None when they agree or none is recorded)."""
    recorded = _recorded_versions(results_dir)
    return version_drift(recorded, "these results") if recorded else None


def results_uncommitted(results_dir: str | Path) -> str | None:
    """:func:`uncommitted_note` of the runs of a results directory (None when every run was made
    from a clean checkout, or none recorded one)."""
    recorded = _recorded_versions(results_dir)
    return uncommitted_note(recorded, "these results") if recorded else None
