"""How offbench answers bad input: clean refusals, tracebacks, hangs and silent runs, by defect class.

    python benchmarks/bench_robustness.py                      # this checkout, with this Python
    python benchmarks/bench_robustness.py --before /tmp/old     # and another checkout's code, side by side
    python benchmarks/bench_robustness.py --python OTHER/bin/python --timeout 60
    python benchmarks/bench_robustness.py --only new            # only the cases of the newer surfaces

The cases are the tables of tests/test_cli_errors.py (the command line: ``CASES``, and
``SOUND_CASES``, valid input that must run) and tests/test_api_errors.py (the Python API:
``API_CASES``), with the files ``make_fixtures`` writes. Every case runs in a process of its own,
forked from one that imported offbench and torch once, and is killed at ``--timeout``. For each
case it prints what happened, then a table of every defect class: how many of its cases are
handled, i.e. bad input refused cleanly (exit status 2, or an exception of the API, in one line
that holds the expected words, no traceback, before any work: no cell ran and no clip was
analysed) and valid input run (exit status 0).

``--before DIR`` runs every case against the code of another checkout too (say
``git archive COMMIT | tar -x -C DIR``), with the same Python and its installed libraries:
offbench's four packages are imported from DIR instead of the installed ones.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import textwrap
from collections import Counter
from pathlib import Path

HERE = Path(__file__).resolve().parent
TESTS = HERE.parent / "tests"

#: What handles a case well: a bad input refused cleanly, a valid input run.
GOOD = {"bad": "clean refusal", "sound": "ran"}

DRIVER = textwrap.dedent(
    """
    import importlib.abc, importlib.util, json, os, signal, sys, time, traceback
    from pathlib import Path

    source, cases_file, tmp, timeout = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
    if source:
        class _Checkout(importlib.abc.MetaPathFinder):
            # offbench's four packages from another checkout (its folders, as pyproject maps them).
            folders = {"offbench": "offbench", "offbench.envs": "envs", "offbench.algorithms": "algorithms",
                       "offbench.baselines": "baselines"}

            def find_spec(self, name, path=None, target=None):
                if name not in self.folders:
                    return None
                where = Path(source) / self.folders[name]
                return importlib.util.spec_from_file_location(name, where / "__init__.py",
                                                              submodule_search_locations=[str(where)])

        sys.meta_path.insert(0, _Checkout())
    import numpy as np, pandas as pd, torch
    torch.set_num_threads(1)
    import offbench, offbench.api as api
    from offbench.cli import main
    os.chdir(tmp)
    cases = json.loads(Path(cases_file).read_text())

    def run(case):
        if case["kind"] == "cli":
            return {"rc": main(case["args"])}
        space = {"offbench": offbench, "api": api, "pd": pd, "np": np, "tmp": tmp, "FREE_PORT": case["port"]}
        try:
            exec(case["code"], space)
        except BaseException as exc:
            return {"raised": type(exc).__name__, "user": isinstance(exc, (ValueError, TypeError, LookupError, OSError)),
                    "message": str(exc)}
        return {"returned": True}

    for case in cases:
        out = Path(tmp) / "bench" / case["id"]
        out.mkdir(parents=True, exist_ok=True)
        pid = os.fork()
        if pid == 0:
            os.setpgrp()
            for fd, name in ((1, "stdout"), (2, "stderr")):
                handle = os.open(out / name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
                os.dup2(handle, fd)
            sys.stdout = open(1, "w", closefd=False)
            sys.stderr = open(2, "w", closefd=False)
            try:
                result = run(case)
            except BaseException:
                result = {"escaped": traceback.format_exc()}
            sys.stdout.flush()
            sys.stderr.flush()
            (out / "result.json").write_text(json.dumps(result))
            os._exit(0)
        deadline, finished = time.monotonic() + timeout, False
        while not finished and time.monotonic() < deadline:
            finished = os.waitpid(pid, os.WNOHANG)[0] != 0
            time.sleep(0 if finished else 0.2)
        try:  # the case, if it is still running, and whatever it started (workers, Ray)
            os.killpg(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        if not finished:
            os.waitpid(pid, 0)
        print(case["id"], flush=True)
    """
)


def load_tables() -> dict:
    """The case tables of tests/test_cli_errors.py and tests/test_api_errors.py."""
    sys.path.insert(0, str(TESTS))
    modules = {}
    for name in ("test_cli_errors", "test_api_errors"):
        spec = importlib.util.spec_from_file_location(name, TESTS / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        modules[name] = module
    return modules


def build_cases(modules: dict, root: Path, only_new: bool) -> list[dict]:
    """Every case as a plain dict for the driver, with its class and whether the input is bad."""
    cli, api_cases = modules["test_cli_errors"], modules["test_api_errors"]
    fills = cli.make_fixtures(root)
    classes = getattr(cli, "CLASSES", {})
    cases = []
    for name, args, fragment in cli.CASES:
        if only_new and name not in classes:
            continue
        cases.append({"id": name, "kind": "cli", "input": "bad", "fragment": fragment,
                      "class": classes.get(name, "earlier cases"), "args": cli.case_arguments(args, root, fills, name)})
    for name, args, kind in getattr(cli, "SOUND_CASES", []):
        cases.append({"id": name, "kind": "cli", "input": "sound", "fragment": "", "class": kind,
                      "args": cli.case_arguments(args, root, fills, name)})
    for name, code, fragment, kind in api_cases.API_CASES:
        cases.append({"id": f"api:{name}", "kind": "api", "input": "bad", "fragment": fragment, "class": kind,
                      "code": code, "port": cli.free_port()})
    for name, code, kind in api_cases.SOUND_API_CASES:
        cases.append({"id": f"api:{name}", "kind": "api", "input": "sound", "fragment": "", "class": kind,
                      "code": code, "port": cli.free_port()})
    return cases


def classify(case: dict, folder: Path, markers: tuple[str, ...] = ()) -> tuple[str, str]:
    """One word for what happened to a case, and the line that says it (``markers``: what a
    command prints on stdout once work has started)."""
    result_file = folder / "result.json"
    stderr = (folder / "stderr").read_text(errors="replace") if (folder / "stderr").exists() else ""
    stdout = (folder / "stdout").read_text(errors="replace") if (folder / "stdout").exists() else ""
    if not result_file.exists():
        return "still running at --timeout", ""
    result = json.loads(result_file.read_text())
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    last = lines[-1][:110] if lines else ""
    if "escaped" in result or "Traceback" in stderr:
        return "traceback", last
    if case["kind"] == "api":
        if "returned" in result:
            return ("ran" if case["input"] == "sound" else "accepted"), ""
        message = result["message"].strip()
        line = f"{result['raised']}: {message.splitlines()[0] if message else ''}"[:110]
        if case["input"] == "sound":
            return "failed", line
        if not result["user"]:
            return "internal error", line
        if "\n" in message or case["fragment"] not in message:
            return "unclear message", line
        return "clean refusal", line
    errors = [line for line in lines if line.startswith("offbench: error:")]
    rc = result["rc"]
    if rc == 0:
        return ("ran" if case["input"] == "sound" else "accepted"), last
    if rc == 2 and errors:
        if case["input"] == "sound":
            return "refused valid input", last
        if any(marker in stdout for marker in markers):
            return "refused after work started", last
        if len(lines) > 1:
            return "more than one line", last
        return ("clean refusal" if case["fragment"] in errors[0] else "unclear message"), last
    if rc == 1 and "internal error" in stderr:
        return "internal error", last
    return f"other (exit {rc})", last


def run_all(python: str, source: str, modules: dict, root: Path, only_new: bool,
            timeout: float) -> tuple[list[dict], dict[str, tuple[str, str]]]:
    """Run every case with one Python and one checkout (``source``, or the installed code), in
    fresh fixtures under ``root``: the cases, and each one's verdict and last line."""
    root.mkdir(parents=True)
    cases = build_cases(modules, root, only_new)
    work = Path(tempfile.mkdtemp(dir=root, prefix="run-"))
    (work / "cases.json").write_text(json.dumps(cases))
    env = {**os.environ, **getattr(sys.modules["test_cli_errors"], "CASE_ENV", {}),
           "OFFBENCH_CACHE_DIR": str(root / "cache"), "XDG_CACHE_HOME": str(root / "xdg")}
    total = timeout * (len(cases) + 2)
    subprocess.run([python, "-c", DRIVER, source, str(work / "cases.json"), str(root), str(timeout)], env=env,
                   timeout=total, check=False, stdout=subprocess.DEVNULL)
    markers = tuple(getattr(modules["test_cli_errors"], "WORK_MARKERS", ()))
    return cases, {case["id"]: classify(case, root / "bench" / case["id"], markers) for case in cases}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--python", default=sys.executable, help="the Python whose libraries (and offbench) to use")
    parser.add_argument("--before", metavar="DIR", help="also run the cases on the code of the checkout in DIR")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds before a case counts as a hang")
    parser.add_argument("--only", choices=["all", "new"], default="all",
                        help="new: only the cases of the newer surfaces and the API (default: all)")
    args = parser.parse_args()
    modules = load_tables()
    order = list(getattr(modules["test_cli_errors"], "CLASS_ORDER", ())) + ["valid API calls", "earlier cases"]
    with tempfile.TemporaryDirectory() as tmp:
        sources = {"before": str(Path(args.before).resolve())} if args.before else {}
        sources["after" if args.before else "now"] = ""
        runs = {}
        for name, source in sources.items():
            cases, runs[name] = run_all(args.python, source, modules, Path(tmp) / name, args.only == "new",
                                        args.timeout)
    names = list(runs)
    print(f"{'case':<34} {'class':<42} " + " ".join(f"{n:<28}" for n in names))
    for case in cases:
        verdicts = [runs[n][case["id"]][0] for n in names]
        print(f"{case['id']:<34} {case['class']:<42} " + " ".join(f"{v:<28}" for v in verdicts), flush=True)
        for n in names:  # what each run said, when it said something
            last = runs[n][case["id"]][1]
            if last:
                print(f"{'':<34} {n + ':':<8} {last}")
    print()
    print(f"{'defect class':<44} {'cases':>5}  " + "  ".join(f"{'handled ' + n:>16}" for n in names))
    classes = sorted({c["class"] for c in cases}, key=lambda k: order.index(k) if k in order else len(order))
    totals = Counter()
    for kind in classes:
        members = [c for c in cases if c["class"] == kind]
        handled = [sum(runs[n][c["id"]][0] == GOOD[c["input"]] for c in members) for n in names]
        totals["cases"] += len(members)
        for n, h in zip(names, handled):
            totals[n] += h
        print(f"{kind:<44} {len(members):>5}  " + "  ".join(f"{h:>16}" for h in handled))
    print(f"{'all':<44} {totals['cases']:>5}  " + "  ".join(f"{totals[n]:>16}" for n in names))
    print()
    for n in names:
        counts = Counter(v for v, _ in runs[n].values())
        print(f"{n}: " + ", ".join(f"{count} {verdict}" for verdict, count in counts.most_common()))


if __name__ == "__main__":
    main()
