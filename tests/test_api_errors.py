"""Bad input through the Python API: one line naming the argument, raised before any work starts.

The twin of tests/test_cli_errors.py for ``offbench.run``, ``offbench.api.plan``,
``offbench.api.make_grid``, ``offbench.make_env`` and ``offbench.summary``: each case is a line of
Python (run with ``offbench``, ``api``, ``pd``, ``np`` and ``tmp``, the test's directory)
that must raise a ``ValueError``, ``TypeError``, ``LookupError`` or ``OSError`` whose one-line
message holds the fragment. ``benchmarks/bench_robustness.py`` counts these cases too, by the class of defect
they once showed.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import offbench
from offbench import api
from test_cli_errors import EARLIER, HANG, INTERNAL, SILENTLY_WRONG, SMALLER, UNCLEAR, free_port

GRID = "envs=['Faces-v0'], algos=['all-robot'], out=tmp + '/out'"

# (case id, code, fragment of the one-line message, class of defect it once showed)
API_CASES = [
    # Accepted and silently wrong: seeds "12" ran as seeds 1 and 2; seed=-1 played the episodes of
    # 2**64 - 1 and seed=1.5 those of seed 1; a truthy string was a yes.
    ("seeds-string", f"api.make_grid({GRID}, seeds='12')", "seeds must be a list of integer seeds, got the string '12'",
     SILENTLY_WRONG),
    ("seeds-float", f"api.make_grid({GRID}, seeds=[1.5])", "seeds must be an integer in [0, 2**64), got 1.5",
     SILENTLY_WRONG),
    ("seeds-negative", f"api.make_grid({GRID}, seeds=[-1])", "seeds must be", EARLIER),
    ("make-env-seed-negative", "offbench.make_env('Faces-v0', seed=-1)", "seed must be an integer in [0, 2**64), got -1",
     SILENTLY_WRONG),
    ("make-env-seed-float", "offbench.make_env('Faces-v0', seed=1.5)", "seed must be an integer in [0, 2**64), got 1.5",
     SILENTLY_WRONG),
    ("make-env-seed-string", "offbench.make_env('Faces-v0', seed='1')", "seed must be an integer in [0, 2**64), got '1'",
     SILENTLY_WRONG),
    ("quick-string", f"api.make_grid({GRID}, quick='no')", "quick must be True or False, got 'no'", SILENTLY_WRONG),
    ("yes-string", f"api.plan({GRID}, yes='no')", "yes must be True or False, got 'no'", SILENTLY_WRONG),
    ("resume-string", f"api.run({GRID}, resume='no')", "resume must be True or False, got 'no'", SILENTLY_WRONG),
    ("out-number", "api.plan(envs=['Faces-v0'], algos=['all-robot'], out=5)", "out must be a path", SILENTLY_WRONG),
    # Internal errors: an empty table, a number where a list goes.
    ("summary-empty", "offbench.summary(pd.DataFrame())", "episodes must be a non-empty episodes table", INTERNAL),
    ("summary-none", "offbench.summary(None)", "episodes must be a non-empty episodes table", INTERNAL),
    ("seeds-number", f"api.make_grid({GRID}, seeds=3)", "seeds must be a list of integer seeds, got 3; write seeds=[3]",
     INTERNAL),
    ("fracs-number", f"api.plan({GRID}, budget_fracs=0.5)", "budget_fracs must be a list of budget fractions, got 0.5",
     INTERNAL),
    ("algo-options-flat", "api.plan(envs=['Faces-v0'], algos=['threshold'], algo_options={'step': 0.1}, out=tmp)",
     "algo_options must be a dict {algo: {option: value}}: the value of 'step' is 0.1", INTERNAL),
    ("env-options-list", f"api.plan({GRID}, env_options=['alpha=1'])", "env_options must be a dict", INTERNAL),
    ("unknown-argument", f"api.plan({GRID}, seed=[0])", "run() has no argument 'seed'; did you mean seeds?", INTERNAL),
    ("grid-number", "api.plan(5)", "run() takes a grid file, a Grid or a list of Cells, got 5", INTERNAL),
    # Unclear one-liners: a string where a list goes was split into its characters.
    ("envs-string", "api.plan(envs='Faces-v0', algos=['all-robot'], out=tmp)",
     "envs must be a list of env ids, got the string 'Faces-v0'; write envs=['Faces-v0']", UNCLEAR),
    ("algos-string", "api.plan(envs=['Faces-v0'], algos='all-robot', out=tmp)",
     "algos must be a list of algorithm ids, got the string 'all-robot'", UNCLEAR),
    ("fracs-string", f"api.plan({GRID}, budget_fracs='0.5')", "budget_fracs must be a list of budget fractions, got the "
     "string '0.5'", UNCLEAR),
    ("envs-not-strings", "api.plan(envs=[3], algos=['all-robot'], out=tmp)", "envs must be a list of env ids (strings), "
     "got 3 in it", UNCLEAR),
    ("make-env-seed-huge", "offbench.make_env('Faces-v0', seed=2**64)", "seed must be an integer in [0, 2**64)", UNCLEAR),
    ("executor-number", f"api.plan({GRID}, executor=1)", "executor must be one of local, ray, got 1", UNCLEAR),
    ("ray-nothing-listens", f"api.plan({GRID}, executor='ray', address='127.0.0.1:' + str(FREE_PORT))",
     "no Ray cluster answers at 127.0.0.1:", HANG),
]

#: A run whose cells a killed run had started: the killed run's staging directories (made by a
#: process that then ended without cleaning up) are gone once the rerun finished those cells.
STAGING_LEFTOVERS = """
import os
from pathlib import Path
from offbench.staging import staging_dir
out = Path(tmp) / "staged"
args = dict(envs=["Faces-v0"], algos=["all-robot"], out=out, num_traces=1, trials=1, budget_fracs=[0.5])
ids = [o.cell.run_id for o in offbench.run(**args).outcomes]
child = os.fork()
if child == 0:
    for run_id in ids:
        staging_dir(out, run_id)
    os._exit(0)
os.waitpid(child, 0)
assert len(list((out / ".staging").iterdir())) == len(ids)
assert offbench.run(**args, resume=False).ok
assert not (out / ".staging").exists(), sorted(p.name for p in (out / ".staging").iterdir())
"""

#: Valid calls, near the limits or after a failure, which must work: (id, code, class).
SOUND_API_CASES = [
    ("make-env-seed-largest", "offbench.make_env('Faces-v0', seed=2**64 - 1)", "valid API calls"),
    ("make-env-seed-numpy", "offbench.make_env('Faces-v0', seed=np.int64(3))", "valid API calls"),
    ("seeds-tuple-of-numpy", f"api.make_grid({GRID}, seeds=(np.int64(4), 5))", "valid API calls"),
    ("envs-tuple", "api.make_grid(envs=('Faces-v0',), algos=('all-robot',), out=tmp)", "valid API calls"),
    ("staging-leftovers", STAGING_LEFTOVERS, SMALLER),
]

#: Cases that need an optional part.
NEEDS = {"ray-nothing-listens": "ray"}
#: The errors a user's bad argument may raise (what the command line turns into exit status 2; an
#: OSError such as "no Ray cluster answers" is the machine's answer to the argument).
USER_ERRORS = (ValueError, TypeError, LookupError, OSError)


def namespace(tmp: str) -> dict:
    """The names a case's code may use."""
    return {"offbench": offbench, "api": api, "pd": pd, "np": np, "tmp": tmp, "FREE_PORT": free_port()}


@pytest.mark.parametrize("name,code,fragment,kind", API_CASES, ids=[c[0] for c in API_CASES])
def test_bad_arguments_give_one_line_naming_the_argument(tmp_path, monkeypatch, name, code, fragment, kind):
    if name in NEEDS:
        pytest.importorskip(NEEDS[name])
    monkeypatch.setenv("OFFBENCH_RAY_CONNECT_SECONDS", "2")
    with pytest.raises(USER_ERRORS) as info:
        exec(code, namespace(str(tmp_path)))
    message = str(info.value)
    assert "\n" not in message.strip(), message
    assert fragment in message, message
    # Refused before any work: nothing was written where the run would have gone.
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name,code,kind", SOUND_API_CASES, ids=[c[0] for c in SOUND_API_CASES])
def test_valid_calls_work(tmp_path, name, code, kind):
    exec(code, namespace(str(tmp_path)))


def test_seeds_are_kept_as_given():
    grid = api.make_grid(envs=["Faces-v0"], algos=["all-robot"], seeds=(np.int64(4), 2**64 - 1))
    assert grid.seeds == [4, 2**64 - 1] and all(type(s) is int for s in grid.seeds)
