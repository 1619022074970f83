"""How offbench's CLI answers bad input: counts of clean refusals, tracebacks and silent runs.

    python benchmarks/bench_robustness.py                     # the installed offbench
    python benchmarks/bench_robustness.py --python OTHER/bin/python --timeout 30

Runs every case of the bad-input table in tests/test_cli_errors.py through ``offbench.cli`` in
its own subprocess (``--python`` picks another install, e.g. an older offbench, to compare) and
prints, per case and in total, whether it was refused cleanly (exit 2, one line, no traceback),
crashed with a traceback, or was accepted (it ran, or was still running at ``--timeout``).
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _cases():
    spec = importlib.util.spec_from_file_location("cli_cases", HERE.parent / "tests" / "test_cli_errors.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.CASES, module.GRIDS


def classify(rc: int | None, stderr: str) -> str:
    """One word for what happened to a case."""
    lines = stderr.strip().splitlines()
    if rc is None:
        return "accepted (still running)"
    if "Traceback" in stderr:
        return "traceback"
    if rc == 2 and len(lines) == 1 and lines[0].startswith("offbench: error:"):
        return "clean refusal"
    if rc == 0:
        return "accepted"
    return f"other (exit {rc}, {len(lines)} lines)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--python", default=sys.executable, help="the Python whose offbench to test")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds before a case counts as accepted")
    args = parser.parse_args()
    cases, grids = _cases()
    counts: Counter[str] = Counter()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for name, text in grids.items():
            (root / name).write_text(text)
        (root / "a_file").write_text("not a directory")
        (root / "results").mkdir()
        for name, argv, _ in cases:
            argv = [a.replace("{tmp}", str(root)) for a in argv]
            if argv[0] == "run" and "--out" not in argv and not argv[1].endswith(".toml"):
                argv += ["--out", str(root / "out" / name)]
            try:
                done = subprocess.run([args.python, "-m", "offbench.cli", *argv], capture_output=True, text=True,
                                      timeout=args.timeout, cwd=root)
                verdict = classify(done.returncode, done.stderr)
                first = (done.stderr.strip().splitlines() or [""])[-1][:100]
            except subprocess.TimeoutExpired:
                verdict, first = classify(None, ""), ""
            counts[verdict] += 1
            print(f"{name:<22} {verdict:<26} {first}", flush=True)
    print()
    for verdict, count in counts.most_common():
        print(f"{count:>4}  {verdict}")
    print(f"{sum(counts.values()):>4}  cases")


if __name__ == "__main__":
    main()
