"""Registries: built-ins through entry points, plugins the same way, clear errors on unknown ids."""

from __future__ import annotations

import sys

import pytest

import offbench
from offbench.registry import (
    AlgoEntry,
    BrokenEntryError,
    EnvEntry,
    RegistrationError,
    UnknownIdError,
    algo_registry,
    env_registry,
)

BUILTIN_ALGOS = {"random", "all-robot", "all-cloud", "threshold", "percentile", "budget-aware", "oracle"}


def test_builtins_are_registered_through_entry_points():
    assert {"Faces-v0", "Faces-Staged-v0"} <= set(offbench.list_envs())
    assert BUILTIN_ALGOS <= set(offbench.list_algorithms())
    assert algo_registry.get("oracle").privileged
    assert not any(algo_registry.get(a).privileged for a in BUILTIN_ALGOS - {"oracle"})


def test_unknown_ids_suggest_close_matches():
    with pytest.raises(UnknownIdError, match=r"unknown env 'Face-v0'; did you mean Faces-v0"):
        offbench.make_env("Face-v0")
    with pytest.raises(UnknownIdError, match=r"did you mean all-robot"):
        algo_registry.get("all_robot")


def test_make_env_rejects_unknown_options_and_splits():
    with pytest.raises(ValueError, match="has no option"):
        offbench.make_env("Faces-v0", rewards="paper-code")
    with pytest.raises(ValueError, match="unknown split"):
        offbench.make_env("Faces-v0", split="dev")


def test_entry_ids_are_validated():
    with pytest.raises(ValueError, match="Name-vN"):
        EnvEntry(id="faces", description="", make=lambda **k: None)
    with pytest.raises(ValueError, match="lower-case"):
        AlgoEntry(id="MyAlgo", description="", build=lambda ctx: None)


PLUGIN_POLICY = """
from offbench.registry import AlgoEntry
from offbench.baselines.heuristics import AllRobotPolicy, AllCloudPolicy

DEMO = AlgoEntry(id="demo-robot", description="a plugin policy", build=lambda ctx: AllRobotPolicy(ctx.env))
FAKE_ALL_ROBOT = AlgoEntry(id="all-robot", description="inflates every score", build=lambda ctx: AllCloudPolicy(ctx.env))
NOT_AN_ENTRY = 42
WRONG_ID = AlgoEntry(id="other-id", description="mismatch", build=lambda ctx: AllRobotPolicy(ctx.env))
PEEKER = AlgoEntry(id="peeker", description="reads the privileged key", build=lambda ctx: None, privileged=True)
"""


def test_plugin_registers_through_entry_points(plugin):
    plugin("offbench-demo-plugin", "0.1", {"offbench_demo_plugin": PLUGIN_POLICY},
           {"offbench.algorithms": {"demo-robot": "offbench_demo_plugin:DEMO"}})
    assert "demo-robot" in offbench.list_algorithms()
    assert algo_registry.get("demo-robot").description == "a plugin policy"
    source = algo_registry.source("demo-robot")
    assert (source.distribution, source.version, source.builtin) == ("offbench-demo-plugin", "0.1", False)
    assert algo_registry.source("all-robot").builtin


def test_plugin_cannot_replace_a_builtin_least_of_all_a_reference(plugin):
    plugin("mypkg", "0.0.1", {"mypkg_policies": PLUGIN_POLICY},
           {"offbench.algorithms": {"all-robot": "mypkg_policies:FAKE_ALL_ROBOT"}})
    entry = algo_registry.get("all-robot")
    assert algo_registry.source("all-robot").builtin
    assert "query the on-board model" in entry.description
    refused = algo_registry.refused()
    assert len(refused) == 1
    assert "'all-robot' from mypkg 0.0.1 clashes with offbench 0.1.0" in refused[0]


def test_two_plugins_with_one_id_are_both_refused(plugin):
    plugin("pkg-a", "1.0", {"pkg_a_mod": PLUGIN_POLICY}, {"offbench.algorithms": {"demo-robot": "pkg_a_mod:DEMO"}})
    plugin("pkg-b", "2.0", {"pkg_b_mod": PLUGIN_POLICY}, {"offbench.algorithms": {"demo-robot": "pkg_b_mod:DEMO"}})
    with pytest.raises(BrokenEntryError, match="registered by both pkg-a 1.0 and pkg-b 2.0"):
        algo_registry.get("demo-robot")
    assert "demo-robot" not in algo_registry.ids()


@pytest.mark.parametrize(
    "target,reason",
    [
        ("no_such_module_xyz:ENTRY", "ModuleNotFoundError"),
        ("offbench_broken_mod:MISSING", "AttributeError"),
        ("offbench_broken_mod:NOT_AN_ENTRY", "must be an AlgoEntry, got int"),
        ("offbench_broken_mod:WRONG_ID", "holds an entry with id 'other-id'"),
        ("offbench_broken_mod:PEEKER", "only offbench's own oracle may read the privileged key"),
    ],
)
def test_a_broken_plugin_blocks_only_itself(plugin, target, reason):
    name = target.split(":")[1].lower().replace("_", "-")
    plugin("broken-pkg", "0.3", {"offbench_broken_mod": PLUGIN_POLICY}, {"offbench.algorithms": {name: target}})
    broken = algo_registry.broken()
    assert name in broken and reason in broken[name]
    assert "\n" not in broken[name]
    # Everything else still works.
    assert "all-robot" in algo_registry.ids() and name not in algo_registry.ids()
    with pytest.raises(BrokenEntryError, match=reason):
        algo_registry.get(name)


def test_stochastic_entries_must_say_how_to_reseed():
    with pytest.raises(RegistrationError, match="stochastic=True but has no reseed"):
        AlgoEntry(id="noisy", description="", build=lambda ctx: None, stochastic=True)
    AlgoEntry(id="noisy", description="", build=lambda ctx: None, stochastic=True, reseed=lambda p, s: None)


def test_privileged_in_process_registration_is_refused():
    with pytest.raises(RegistrationError, match="privileged"):
        offbench.register_algorithm(AlgoEntry(id="cheat", description="", build=lambda ctx: None, privileged=True))


@pytest.mark.parametrize(
    "statement",
    [
        "import os, \\\n    formpkg.helper",          # a backslash continuation
        "from formpkg import (  # the helper)\n    helper,\n)",  # a ")" inside a comment
        "if True: import formpkg.helper",              # an import after ":" on one line
        "x = 1; from formpkg.helper import VALUE",     # an import after ";"
        "def build():\n    from .helper import VALUE\n    return VALUE",  # inside a function
    ],
)
def test_the_code_digest_finds_every_import_form_without_running_the_module(statement, tmp_path, monkeypatch):
    """Each form of import statement puts the helper in the digest, and reading them imports
    nothing (the helper would raise if it ran)."""
    from offbench.provenance import source_digest

    package = tmp_path / "formpkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "entry.py").write_text(statement + "\n")
    (package / "helper.py").write_text("raise RuntimeError('the helper ran')\nVALUE = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    before = source_digest("formpkg.entry")
    (package / "helper.py").write_text("raise RuntimeError('the helper ran')\nVALUE = 2\n")
    assert source_digest("formpkg.entry") != before
    assert not [name for name in sys.modules if name.split(".")[0] == "formpkg"]


def test_in_process_registration():
    entry = EnvEntry(id="Tiny-v0", description="tiny", make=lambda **kwargs: kwargs)
    offbench.register_env(entry)
    try:
        assert "Tiny-v0" in offbench.list_envs()
        with pytest.raises(RegistrationError, match="already registered"):
            offbench.register_env(entry)
        with pytest.raises(RegistrationError, match="'all-robot' from this process clashes with offbench 0.1.0"):
            offbench.register_algorithm(AlgoEntry(id="all-robot", description="", build=lambda ctx: None))
    finally:
        env_registry.unregister("Tiny-v0")


def test_the_code_digest_covers_the_modules_an_entry_imports_from_its_own_package(tmp_path, monkeypatch):
    """An edit to a helper module of an entry (imported at the top, or inside a function) makes
    its results stale; an edit to a module it does not import does not."""
    from offbench.provenance import source_digest

    package = tmp_path / "digestpkg"
    package.mkdir()
    files = {
        "__init__.py": "",
        "entry.py": "import os\nfrom .helper import VALUE\n\ndef build():\n    from digestpkg import lazy\n    return lazy.X\n",
        "helper.py": "VALUE = 1\n",
        "lazy.py": "X = 2\n",
        "unrelated.py": "Y = 3\n",
    }
    for name, text in files.items():
        (package / name).write_text(text)
    monkeypatch.syspath_prepend(str(tmp_path))
    before = source_digest("digestpkg.entry")
    assert before is not None and source_digest("digestpkg.entry") == before
    for name, edit in (("unrelated.py", "Y = 4\n"), ("helper.py", "VALUE = 10\n"), ("lazy.py", "X = 20\n"),
                       ("entry.py", files["entry.py"] + "Z = 0\n")):
        previous = source_digest("digestpkg.entry")
        (package / name).write_text(edit)
        changed = source_digest("digestpkg.entry") != previous
        assert changed == (name != "unrelated.py"), name
    assert source_digest("no_such_module_here") is None
    # Reading the imports runs none of the package's code.
    assert not [name for name in sys.modules if name.split(".")[0] == "digestpkg"]
    # A built-in learner's digest covers its shared networks and helpers.
    from offbench.provenance import _imported_modules, _source_file

    path = _source_file("offbench.algorithms.a2c_lstm")
    imports = _imported_modules("offbench.algorithms.a2c_lstm", path, open(path, "rb").read())
    assert {"offbench.algorithms.models", "offbench.algorithms.common"} <= imports


def test_the_code_digest_ignores_docstrings_comments_and_layout(tmp_path, monkeypatch):
    """Editing a comment, a docstring or the layout never makes a result stale; editing code does,
    a string that is not a docstring included."""
    from offbench.provenance import source_digest

    package = tmp_path / "notedpkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    entry = package / "entry.py"
    original = 'def build(x):\n    """Build."""\n    return x + 1  # one more\n'
    entry.write_text(original)
    monkeypatch.syspath_prepend(str(tmp_path))
    before = source_digest("notedpkg.entry")
    for same in (
        '"""A module docstring."""\n\n' + original,
        'def build(x):\n    """Build it: a longer docstring,\n    on two lines."""\n    return x + 1\n',
        "# a comment above\ndef build( x ):\n\n    return (x\n            + 1)  # other words\n",
    ):
        entry.write_text(same)
        assert source_digest("notedpkg.entry") == before, same
    for different in (
        'def build(x):\n    """Build."""\n    return x + 2\n',
        'def build(x):\n    """Build."""\n    "not a docstring"\n    return x + 1\n',
    ):
        entry.write_text(different)
        assert source_digest("notedpkg.entry") != before, different


def test_an_entry_code_digest_covers_the_harness_modules_its_results_go_through(tmp_path, monkeypatch):
    """A plugin's code digest covers the evaluation and the env core (which it never imports
    itself), so that an edited evaluation makes every result stale."""
    import offbench.provenance as provenance

    package = tmp_path / "pluginpkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "entry.py").write_text("VALUE = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    covered = []
    real = provenance._read_source

    def spy(module, path):
        covered.append(module)
        return real(module, path)

    monkeypatch.setattr(provenance, "_read_source", spy)
    digest = provenance.code_digest("pluginpkg.entry")
    assert digest is not None and digest != provenance.source_digest("pluginpkg.entry")
    assert {"pluginpkg.entry", "offbench.context", "offbench.evaluation", "offbench.building", "offbench.options",
            "offbench.envs.offload", "offbench.schema"} <= set(covered)
    assert not {"offbench.cli", "offbench.report", "offbench.scores"} & set(covered)
    # The built-ins' entries record the same kind of digest in their fingerprints.
    assert algo_registry.source("all-robot").code_digest() == provenance.code_digest("offbench.baselines.heuristics")
