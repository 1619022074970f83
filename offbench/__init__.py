"""offbench: a benchmarking suite for robot offloading policies, built on TorchRL.

The Python entry points most users need::

    import offbench
    env = offbench.make_env("Faces-v0", num_envs=8, seed=0, split="test")
    offbench.list_envs(), offbench.list_algorithms()
    result = offbench.run(envs=["Faces-v0"], algos=["all-cloud"], seeds=[0], out="runs/demo")
    offbench.summary(result.episodes)

docs/api.md documents the API.
"""

from __future__ import annotations

from offbench.building import make_env
from offbench.contract import SPLITS, AlgoEntry, BuildContext, EnvEntry
from offbench.registry import UnknownIdError, algo_registry, env_registry, register_algorithm, register_env
from offbench.version import __version__

__all__ = [
    "make_env",
    "list_envs",
    "list_algorithms",
    "EnvEntry",
    "AlgoEntry",
    "BuildContext",
    "UnknownIdError",
    "register_env",
    "register_algorithm",
    "SPLITS",
    "run",
    "load_results",
    "summary",
    "__version__",
]


# run, load_results and summary import their modules when called: ``import offbench`` (which every
# plugin's ``from offbench.contract import ...`` runs first) stays light, without torch or pandas.
def run(*args, **kwargs):
    """Run a grid exactly as ``offbench run`` does (see :func:`offbench.api.run` and docs/api.md)."""
    from offbench.api import run as _run

    return _run(*args, **kwargs)


def load_results(results_dir):
    """Every finished run under a directory, and what was left out (see docs/api.md)."""
    from offbench.results import load_results as _load

    return _load(results_dir)


def summary(episodes):
    """The one aggregation of episodes into policy scores (the CLI summary's table)."""
    from offbench.scores import summary_table

    return summary_table(episodes)


def list_envs() -> list[str]:
    """Ids of every registered env."""
    return env_registry.ids()


def list_algorithms() -> list[str]:
    """Ids of every registered algorithm (learned policies, heuristics and the oracle)."""
    return algo_registry.ids()
