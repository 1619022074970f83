"""Bad input through the CLI: one line on stderr, exit status 2, no traceback, nothing written.

One subprocess runs the whole table through ``offbench.cli.main`` (importing torch once instead of
once per case), recording each case's exit status and stderr.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

LONG = "x" * 300

# (case id, arguments, expected fragment of the one-line message). "{tmp}" is the test's tmp dir.
CASES = [
    ("empty-algo", ["run", "--algo", ""], "--algo is empty"),
    ("empty-seeds", ["run", "--seeds", ""], "--seeds is empty"),
    ("empty-env", ["run", "--env", ""], "--env is empty"),
    ("empty-fracs", ["run", "--budget-fracs", ""], "--budget-fracs is empty"),
    ("empty-out", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--out", ""], "--out is empty"),
    ("empty-item", ["run", "--env", "Faces-v0,", "--algo", "all-robot"], "empty item"),
    ("empty-grid", ["run", "{tmp}/empty.toml"], "missing key(s) envs, algos"),
    ("bool-text", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "initial_cloud_label=no"], "must be true or false, got 'no'"),
    ("alpha-nan", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "alpha=nan"], "'alpha' must be a finite number"),
    ("beta-inf", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "beta=inf"], "'beta' must be a finite number"),
    ("threshold-nan", ["run", "--env", "Faces-v0", "--algo", "threshold", "--algo-opt", "threshold.threshold=nan"], "'threshold' must be a finite number"),
    ("time-limit-nan", ["run", "--env", "Faces-v0", "--algo", "ppo", "--time-limit", "nan"], "--time-limit must be a finite number"),
    ("grid-bool-trials", ["run", "{tmp}/bool_trials.toml"], "protocol.trials' must be an integer"),
    ("grid-bool-fracs", ["run", "{tmp}/bool_fracs.toml"], "protocol.budget_fracs' must be a list"),
    ("step-zero", ["run", "--env", "Faces-v0", "--algo", "threshold", "--algo-opt", "threshold.step=0"], "'step' must be a finite number in (0, 1]"),
    ("lr-text", ["run", "--env", "Faces-v0", "--algo", "ppo", "--algo-opt", "ppo.lr=fast"], "'lr' must be"),
    ("num-traces-float", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "num_traces=10.7"], "'num_traces' must be an integer"),
    ("grid-frames-text", ["run", "{tmp}/frames_text.toml"], "train.frames' must be an integer"),
    ("dup-fracs", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--budget-fracs", "0.5,0.5"], "--budget-fracs lists 0.5 twice"),
    ("dup-env", ["run", "--env", "Faces-v0,Faces-v0", "--algo", "all-robot"], "--env lists Faces-v0 twice"),
    ("dup-seeds", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--seeds", "1,1"], "--seeds lists 1 twice"),
    ("dup-grid-seeds", ["run", "{tmp}/dup_seeds.toml"], "'seeds' lists 3 twice"),
    ("huge-grid", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--seeds", ",".join(map(str, range(1200)))], "1,201 cells"),
    ("huge-sweep", ["run", "--env", "Faces-v0", "--algo", "threshold", "--algo-opt", "threshold.step=0.0001"], "10,001 candidates"),
    ("out-file", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--out", "{tmp}/a_file"], "exists and is not a directory"),
    ("out-devnull", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--out", "/dev/null"], "exists and is not a directory"),
    ("out-long", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--out", "{tmp}/" + LONG], "File name too long"),
    ("opt-seed", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "seed="], "--env-opt seed= has no value"),
    ("opt-seed-value", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "seed=3"], "'seed' cannot be set as an option"),
    ("opt-num-envs", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "num_envs=4"], "'num_envs' cannot be set as an option"),
    ("opt-split", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "split=train"], "'split' cannot be set as an option"),
    ("opt-privileged", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "privileged=true"], "'privileged' cannot be set as an option"),
    ("alpha-text", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "alpha=abc"], "'alpha' must be a finite number"),
    ("reward-table", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "reward={a=1}"], "'reward' must be one of"),
    ("traces-placeholder", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "traces=t_{name}.parquet"], "has the placeholder {name}"),
    ("traces-attr", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--env-opt", "traces={split.__class__}.parquet"], "has the placeholder {split.__class__}"),
    ("report-out-file", ["report", "{tmp}/results", "--out", "{tmp}/a_file"], "is an existing file"),
    ("report-missing", ["report", "{tmp}/no_results"], "not found"),
    ("export-out-dir", ["traces", "export", "Faces-v0", "--out", "{tmp}"], "is a directory"),
    ("evaluate-missing", ["evaluate", "{tmp}/no_run"], "is not a run directory"),
    ("unknown-env", ["run", "--env", "Face-v0", "--algo", "all-robot"], "did you mean Faces-v0"),
    ("unknown-algo", ["run", "--env", "Faces-v0", "--algo", "orcale"], "did you mean oracle"),
    ("frac-range", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--budget-fracs", "0.5,1.5"], "budget fraction 1.5 is outside (0, 1]"),
    ("workers-zero", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--workers", "0"], "--workers must be an integer >= 1 or auto, got 0"),
    ("frames-zero", ["run", "--env", "Faces-v0", "--algo", "ppo", "--frames", "0"], "--frames must be >= 1"),
    ("too-many-traces", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--num-traces", "500"], "asks for 500"),
    ("unknown-flag", ["run", "--frobnicate"], "unrecognized arguments"),
    ("grid-unknown-key", ["run", "{tmp}/unknown_key.toml"], "unknown key(s) envz"),
    ("grid-missing", ["run", "{tmp}/missing.toml"], "grid file not found"),
    ("algo-opt-shape", ["run", "--env", "Faces-v0", "--algo", "threshold", "--algo-opt", "step=0.1"], "must look like ALGO.key=value"),
    ("algo-opt-stray", ["run", "--env", "Faces-v0", "--algo", "all-robot", "--algo-opt", "ppo.lr=0.1"], "algo_options given for ppo"),
]

GRIDS = {
    "empty.toml": "",
    "bool_trials.toml": 'envs = ["Faces-v0"]\nalgos = ["all-robot"]\n[protocol]\ntrials = true\n',
    "bool_fracs.toml": 'envs = ["Faces-v0"]\nalgos = ["all-robot"]\n[protocol]\nbudget_fracs = [true]\n',
    "frames_text.toml": 'envs = ["Faces-v0"]\nalgos = ["ppo"]\n[train]\nframes = "lots"\n',
    "dup_seeds.toml": 'envs = ["Faces-v0"]\nalgos = ["all-robot"]\nseeds = [3, 3]\n',
    "unknown_key.toml": 'envz = ["Faces-v0"]\nalgos = ["all-robot"]\n',
}

DRIVER = textwrap.dedent(
    """
    import contextlib, io, json, os, sys, traceback
    from offbench.cli import main

    cases = json.loads(sys.argv[1])
    os.chdir(sys.argv[2])
    results = {}
    for name, args in cases:
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                rc = main(args)
        except BaseException:
            rc, err = "escaped", io.StringIO(traceback.format_exc())
        results[name] = [rc, err.getvalue()]
    print(json.dumps(results))
    """
)


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli_errors")
    for name, text in GRIDS.items():
        (tmp / name).write_text(text)
    (tmp / "a_file").write_text("not a directory")
    (tmp / "results").mkdir()
    cases = [(name, [a.replace("{tmp}", str(tmp)) for a in args]) for name, args, _ in CASES]
    # Every run writes into a fresh directory unless the case names one.
    for name, args in cases:
        if args[0] == "run" and "--out" not in args and not args[1].endswith(".toml"):
            args += ["--out", str(tmp / "out" / name)]
    done = subprocess.run(
        [sys.executable, "-c", DRIVER, json.dumps(cases), str(tmp)], capture_output=True, text=True, timeout=1800
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return tmp, json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("name,args,fragment", CASES, ids=[c[0] for c in CASES])
def test_bad_input_gives_one_line_and_exit_2(outcomes, name, args, fragment):
    tmp, results = outcomes
    rc, stderr = results[name]
    lines = stderr.strip().splitlines()
    assert "Traceback" not in stderr, stderr
    assert rc == 2, (rc, stderr)
    assert len(lines) == 1 and lines[0].startswith("offbench: error:"), stderr
    assert fragment in lines[0], lines[0]
    # Nothing was written: no results directory for a refused run.
    assert not (tmp / "out" / name).exists()
