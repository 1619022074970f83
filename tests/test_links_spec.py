"""Selecting a link by name: spec format, normalisation, one-line errors, describe()."""

from __future__ import annotations

import json
import tomllib

import pytest
import torch

from offbench.envs.links import LINK_NAMES, CongestedLink, LinkSpecError, make_link, network_option, normalise_link_spec
from offbench.envs.links.interface import InstantLink
from offbench.envs.links.mahimahi import write_mahimahi
from offbench.envs.links.presets import PRESETS
from offbench.options import OptionError, validate_options


@pytest.fixture()
def trace_file(tmp_path):
    return str(write_mahimahi(tmp_path / "up.mahi", [1, 2, 5, 9, 12, 20]))


@pytest.mark.parametrize("name", [n for n in LINK_NAMES if n != "trace"])
def test_every_name_builds_and_normalises_once(name):
    link = make_link(name, step_seconds=0.1)
    assert link.name == name
    spec = normalise_link_spec(name)
    assert normalise_link_spec(spec) == spec
    assert json.loads(json.dumps(spec)) == spec
    if name == "instant":
        assert isinstance(link, InstantLink)
        return
    assert isinstance(link, CongestedLink) and link.spec == spec
    described = link.describe()
    json.dumps(described)
    assert described["formulas"] and described["sources"]
    assert described["capacity"]["formulas"] and described["capacity"]["sources"]
    for part in ("loss", "sharing"):
        if described[part] is not None:
            assert described[part]["formulas"] and described[part]["sources"]


def test_table_specs_as_a_user_writes_them(trace_file):
    options = tomllib.loads(
        'network = {name="markov", levels=[2,5,10], stay=0.95, '
        'loss={name="gilbert-elliott", p=0.01, r=0.4, loss_bad=0.7}}'
    )
    link = make_link(options["network"], step_seconds=0.05)
    assert link.capacity.levels == (2.0, 5.0, 10.0) and link.capacity.stay == 0.95 and link.capacity.sigma == 0.15
    assert link.loss.p == 0.01 and link.loss.loss_bad == 0.7 and link.loss.loss_good == 0.0
    assert link.step_seconds == 0.05 and link.overhead == 1.23
    uplink = {"name": "trace", "path": trace_file}
    shared = make_link({"name": "shared", "robots": 3, "uplink": uplink, "loss": "gilbert-elliott"})
    assert shared.sharing.robots == 3 and shared.capacity.name == "trace" and shared.loss.r == 0.4
    assert make_link({"name": "trace", "path": trace_file}).capacity.period_ms == 20
    assert make_link({"name": "constant", "loss": "none"}).loss is None


def test_presets_take_overrides():
    wifi = make_link({"name": "wifi", "compute_seconds": 0.05})
    assert wifi.compute_seconds == 0.05 and wifi.capacity.levels == tuple(PRESETS["wifi"]["levels"])
    spec = normalise_link_spec({"name": "cellular", "robots": 8})
    assert spec["model"] == "shared" and spec["robots"] == 8 and spec["loss"]["p"] == PRESETS["cellular"]["loss"]["p"]
    assert normalise_link_spec(spec) == spec
    with pytest.raises(LinkSpecError, match="preset 'wifi' is a 'markov' link"):
        normalise_link_spec({"name": "wifi", "model": "constant"})


BAD_SPECS = [
    ("markv", "unknown network 'markv'; did you mean markov"),
    (5, "must be a name or a table"),
    ({"levels": [1, 2]}, "needs a 'name'"),
    ({"name": 3}, "name must be a string"),
    ({"name": "instant", "mbps": 3}, "'instant' has no parameters"),
    ({"name": "markov", "stey": 0.9}, "no option 'stey'; did you mean stay"),
    ({"name": "markov", "stay": 2}, "option 'stay' must be a finite number in [0, 1]"),
    ({"name": "markov", "levels": "fast"}, "option 'levels' must be a list"),
    ({"name": "markov", "levels": []}, "option 'levels' must not be empty"),
    ({"name": "markov", "levels": [5, -1]}, "option 'levels' must be a list of values, each a finite number in (0, 1000000]"),
    ({"name": "markov", "jump": "teleport"}, "option 'jump' must be one of uniform, neighbour"),
    ({"name": "constant", "mbps": 0}, "option 'mbps' must be a finite number in (0, 1000000]"),
    ({"name": "constant", "overhead": 0.5}, "option 'overhead' must be a finite number in [1, 1000]"),
    ({"name": "constant", "timeout_steps": 0}, "option 'timeout_steps' must be an integer in [1, 1000000]"),
    ({"name": "constant", "timeout_steps": 2.5}, "option 'timeout_steps' must be an integer"),
    ({"name": "constant", "compute_seconds": -1.0}, "option 'compute_seconds'"),
    ({"name": "constant", "loss": "erasure"}, "unknown loss model 'erasure'"),
    (
        {"name": "constant", "loss": {"name": "gilbert-elliott", "r": 0}},
        "loss 'gilbert-elliott': option 'r' must be a finite number in (0, 1]",
    ),
    ({"name": "constant", "loss": {"name": "gilbert-elliott", "q": 0.1}}, "loss 'gilbert-elliott' has no option 'q'"),
    ({"name": "trace"}, "needs 'path'"),
    ({"name": "trace", "path": "/nonexistent/up.mahi"}, "does not exist"),
    ({"name": "shared", "uplink": "shared"}, "unknown shared uplink capacity model 'shared'"),
    ({"name": "shared", "uplink": {"name": "markov", "stay": -1}}, "shared uplink 'markov': option 'stay'"),
    ({"name": "shared", "robots": 0}, "option 'robots' must be an integer in [1, 32]"),
    ({"name": "shared", "active": 0.9, "burst_steps": 2}, "burst_steps 2 is too short for active 0.9"),
    ({"name": "shared", "mbps": 10}, "network 'shared' has no option 'mbps'"),
    # Limits that keep what is derived from a number representable (docs/network.md): without them
    # these were accepted and wrong (an arrival step that overflows int64 makes every answer
    # instant, a timeout of 2**63 - 1 steps wraps around) or failed every cell (sigma**2
    # overflowing a float, a million robots exhausting memory).
    ({"name": "constant", "compute_seconds": 1e300}, "option 'compute_seconds' must be a finite number in [0, 3600]"),
    ({"name": "constant", "downlink_seconds": 1e18}, "option 'downlink_seconds' must be a finite number in [0, 3600]"),
    ({"name": "constant", "timeout_steps": 2**63 - 1}, "option 'timeout_steps' must be an integer in [1, 1000000]"),
    ({"name": "constant", "timeout_steps": 2**70}, "option 'timeout_steps' must be an integer in [1, 1000000]"),
    ({"name": "constant", "mbps": 1e308}, "option 'mbps' must be a finite number in (0, 1000000]"),
    ({"name": "markov", "levels": [1e308]}, "option 'levels' must be a list of values, each a finite number in (0, 1000000]"),
    ({"name": "markov", "sigma": 1e200}, "option 'sigma' must be a finite number in [0, 10]"),
    ({"name": "constant", "overhead": 1e308}, "option 'overhead' must be a finite number in [1, 1000]"),
    ({"name": "shared", "robots": 10**6}, "option 'robots' must be an integer in [1, 32]"),
    ({"name": "shared", "burst_steps": 1e300}, "option 'burst_steps' must be a finite number in [1, 1000000000]"),
    ({"name": "shared", "demand_mbps": 1e308}, "option 'demand_mbps' must be a finite number in (0, 1000000]"),
    ({"name": "shared", "uplink": {"name": "trace", "path": "x", "scale": 1e300}}, "option 'scale' must be a finite number in (0, 1000000]"),
]


def test_every_number_at_its_limit_gives_a_sound_plan():
    """At every upper limit the plan is still exact: steps in int64 that keep the plan's rules, the
    arrivals and timeouts where the formulas put them (no overflow to an instant answer, no wrap)."""
    keys = torch.arange(4, dtype=torch.int64)
    payload = torch.full((4, 6), 426_000.0)
    slow = make_link({"name": "constant", "mbps": 1e6, "compute_seconds": 3600, "downlink_seconds": 3600})
    plan = slow.plan(keys, payload)
    # Ready 7,200 s (72,000 steps) plus the upload's 4 microseconds after the send: the next step.
    assert (plan.arrival - torch.arange(6) == 72_001).all()
    lossy = make_link({"name": "constant", "timeout_steps": 1_000_000,
                       "loss": {"name": "gilbert-elliott", "p": 1.0, "r": 0.01, "loss_good": 1.0, "loss_bad": 1.0}})
    plan = lossy.plan(keys, payload)
    assert (plan.arrival == -1).all() and (plan.free_at == torch.arange(6) + 1_000_000).all()
    for spec in ({"name": "markov", "sigma": 10.0, "levels": [1e6]}, {"name": "shared", "robots": 32, "burst_steps": 1e9},
                 {"name": "constant", "mbps": 1e-300, "overhead": 1000.0}):
        plan = make_link(spec).plan(keys, payload)
        assert plan.arrival.dtype == torch.int64 and bool((plan.free_at > torch.arange(6)).all())


@pytest.mark.parametrize("spec, message", BAD_SPECS)
def test_bad_specs_give_one_line_errors(spec, message):
    with pytest.raises(LinkSpecError) as info:
        make_link(spec)
    text = str(info.value)
    assert message in text
    assert "\n" not in text
    assert isinstance(info.value, ValueError)


def test_bad_trace_file_is_refused_with_its_line(tmp_path):
    path = tmp_path / "bad.mahi"
    path.write_text("1\n2\nx\n")
    with pytest.raises(LinkSpecError, match="line 3"):
        normalise_link_spec({"name": "trace", "path": str(path)})


def test_network_option_validates_and_normalises_a_scenario_option():
    schema = {"network": network_option(default="wifi")}
    out = validate_options(schema, {"network": {"name": "markov", "levels": [2, 5]}}, "Lidar-v0")
    assert out["network"]["levels"] == [2.0, 5.0] and out["network"]["stay"] == 0.95
    with pytest.raises(OptionError) as info:
        validate_options(schema, {"network": {"name": "markov", "stay": 3}}, "Lidar-v0")
    text = str(info.value)
    assert text.startswith("Lidar-v0: option 'network': network 'markov': option 'stay'") and "\n" not in text
    assert schema["network"].default == "wifi"


def test_step_seconds_is_checked():
    with pytest.raises(LinkSpecError, match="step_seconds"):
        make_link("markov", step_seconds=0)
    link = make_link("markov")
    assert make_link(link) is link


def test_docs_name_every_link_and_parameter():
    from pathlib import Path

    from offbench.envs.links.spec import CAPACITY_OPTIONS, LOSS_OPTIONS, REQUEST_OPTIONS, SHARED_OPTIONS

    text = (Path(__file__).resolve().parents[1] / "docs" / "network.md").read_text(encoding="utf-8")
    names = set(LINK_NAMES) | set(LOSS_OPTIONS) | set(REQUEST_OPTIONS) | set(SHARED_OPTIONS)
    for schema in (*CAPACITY_OPTIONS.values(), *LOSS_OPTIONS.values()):
        names |= set(schema)
    missing = sorted(name for name in names if f"`{name}`" not in text)
    assert not missing, f"docs/network.md does not mention {missing}"
