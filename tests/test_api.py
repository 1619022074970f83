"""The Python API: the example of docs/api.md runs as written, and run() matches the CLI."""

from __future__ import annotations

import re
from pathlib import Path

import pandas as pd

import offbench
from offbench.cli import main

DOC = Path(__file__).resolve().parents[1] / "docs" / "api.md"


def test_the_documented_example_runs(tmp_path):
    code = re.search(r"```python\n(.*?)```", DOC.read_text(), re.S).group(1)
    namespace = {"OUT": str(tmp_path / "demo")}
    exec(compile(code, str(DOC), "exec"), namespace)
    result = namespace["result"]
    assert set(result.episodes["algo"]) == {"all-cloud", "threshold", "all-robot", "oracle"}
    table = namespace["table"]
    assert table.set_index("algo").loc["oracle", "score"] == 1.0


def test_run_adds_references_and_gives_the_cli_tables(tmp_path):
    result = offbench.run(envs=["Faces-Staged-v0"], algos=["random"], seeds=[1], out=tmp_path / "api",
                          num_traces=3, trials=1, budget_fracs=[0.5])
    assert result.ok and {o.cell.algo for o in result.outcomes} == {"random", "all-robot", "oracle"}
    assert main(["run", "--env", "Faces-Staged-v0", "--algo", "random", "--seeds", "1", "--out",
                 str(tmp_path / "cli"), "--num-traces", "3", "--trials", "1", "--budget-fracs", "0.5", "--quiet"]) == 0
    cli = offbench.load_results(tmp_path / "cli").episodes
    columns = [c for c in result.episodes.columns if c != "run_id"]
    key = ["algo", "episode"]
    pd.testing.assert_frame_equal(
        result.episodes[columns].sort_values(key).reset_index(drop=True),
        cli[columns].sort_values(key).reset_index(drop=True),
    )


def test_run_takes_cells(tmp_path):
    from offbench.evaluation import EvalProtocol
    from offbench.pipeline import Cell

    protocol = EvalProtocol(num_traces=2, budget_fracs=(1.0,), trials=1)
    result = offbench.run([Cell("Faces-v0", "all-cloud", seed=4, protocol=protocol)], out=tmp_path)
    assert sorted(o.cell.algo for o in result.outcomes) == ["all-cloud", "all-robot", "oracle"]
    assert {o.cell.seed for o in result.outcomes} == {4}
