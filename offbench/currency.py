"""Whether finished runs were made by the code installed now.

Every run.json records the digest of the code behind its policy and its scenario (see
:func:`offbench.provenance.code_digest`). ``offbench run`` reruns a cell whose digest changed; a
report only reads tables, so it checks the same digests here and says which runs were made by other
code than this checkout's. Such a run's table is not what this code gives: regenerate it with
``offbench run`` (resume reruns exactly those cells) before publishing the report.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from offbench.fleets import fleet_algo_registry, fleet_env_registry
from offbench.registry import BrokenEntryError, UnknownIdError, algo_registry, env_registry
from offbench.schema import RUN_FILE

__all__ = ["other_code", "other_code_note", "results_other_code"]


def _current(kind: str, entry_id: str, fleet: bool, cache: dict[tuple[str, str, bool], str | None]) -> str | None:
    key = (kind, entry_id, fleet)
    if key not in cache:
        if kind == "env":
            registry = fleet_env_registry if fleet else env_registry
        else:
            registry = fleet_algo_registry if fleet else algo_registry
        try:
            cache[key] = registry.source(entry_id).code_digest()
        except (UnknownIdError, BrokenEntryError):
            cache[key] = None  # not registered here, or broken: nothing to compare against
    return cache[key]


def other_code(runs: Mapping[str, Mapping[str, Any]]) -> dict[str, str]:
    """``{run_id: what differs}`` for each run whose recorded code digest differs from the code
    registered now: ``"policy"``, ``"scenario"`` or ``"policy and scenario"``.

    A run without a fingerprint, or whose policy or scenario is not registered here, is left out
    (there is nothing to compare it with); so is an entry without a source file.
    """
    cache: dict[tuple[str, str, bool], str | None] = {}
    fleets = set(fleet_env_registry.ids())
    found = {}
    for run_id, run in runs.items():
        fingerprint = run.get("fingerprint")
        config = run.get("config")
        if not isinstance(fingerprint, Mapping) or not isinstance(config, Mapping):
            continue
        env_id, algo = config.get("env_id"), config.get("algo")
        if not isinstance(env_id, str) or not isinstance(algo, str):
            continue
        fleet = env_id in fleets
        differ = []
        for kind, entry_id, part, name in (("algo", algo, "algo_source", "policy"), ("env", env_id, "env_source", "scenario")):
            recorded = (fingerprint.get(part) or {}).get("code") if isinstance(fingerprint.get(part), Mapping) else None
            now = _current(kind, entry_id, fleet, cache)
            if recorded is not None and now is not None and recorded != now:
                differ.append(name)
        if differ:
            found[run_id] = " and ".join(differ)
    return found


def other_code_note(runs: Mapping[str, Mapping[str, Any]], what: str = "these results") -> str | None:
    """One line naming the runs made by other code than this checkout's (see :func:`other_code`),
    or None when every run's code is the installed code."""
    found = other_code(runs)
    if not found:
        return None
    shown = sorted(found)[:3]
    more = f" and {len(found) - len(shown)} more" if len(found) > len(shown) else ""
    return (f"note: {len(found)} of {len(runs)} runs of {what} were made by other code than this checkout's "
            f"({', '.join(f'{r}: {found[r]}' for r in shown)}{more}): this code need not give their tables; "
            "rerun them with `offbench run` (it reruns exactly those cells) before publishing")


def results_other_code(results_dir: str | Path) -> str | None:
    """:func:`other_code_note` of the runs of a results directory, read from their run.json
    (unreadable ones are left to :func:`offbench.results.load_results` to report)."""
    runs = {}
    for path in sorted(Path(results_dir).glob(f"*/{RUN_FILE}")):
        try:
            run = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(run, dict):
            runs[path.parent.name] = run
    return other_code_note(runs, "these results") if runs else None
