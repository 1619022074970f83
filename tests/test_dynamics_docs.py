"""docs/dynamics.md and docs/results.md suffice to recompute every return on a link.

Each rule those pages state that a recomputation needs is checked against the env: the staged
protocol's second cloud query on the instant and on delayed links, the evaluation's link keys,
trace ids and bank rows, the metadata layout of every registered env, the episodes columns; and
an independent replay, written from the pages alone (plain Python over a traces file), recomputes
every column of recorded stream episodes on delayed, lossy links in both protocols.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import torch
from tensordict import TensorDict

import offbench
from offbench.baselines.link_policies import StreamPolicy
from offbench.cli import main
from offbench.envs.links import make_link
from offbench.envs.offload import OffloadEnv
from offbench.envs.synthetic import synthetic_bank
from offbench.envs.traces import TraceBank
from offbench.evaluation import EvalProtocol, evaluate_policy, link_keys
from offbench.registry import env_registry
from offbench.schema import EPISODE_COLUMNS, ID_COLUMNS, PROTOCOL_COLUMN
from toy_links import ConstantDelayLink

DOCS = Path(__file__).resolve().parents[1] / "docs"
#: The tiny LIDAR scenario of tests/test_lidar_env.py: three test traces of 20 steps.
TINY_LIDAR = {"drives": {"fit": 3, "train": 1, "val": 1, "test": 1}, "drive_steps": 60, "horizon": 20, "eval_stride": 20}
#: The smallest options of every registered env.
SMALL = {
    "Faces-v0": {"num_traces": 3, "horizon": 20},
    "Faces-Staged-v0": {"num_traces": 3, "horizon": 20},
    "Lidar-v0": TINY_LIDAR,
    "Lidar-Shared-v0": TINY_LIDAR,
    "Video-v0": {},
}


@pytest.fixture(scope="module", autouse=True)
def cache(tmp_path_factory):
    """A cache directory of this module's own (never the user's)."""
    directory = tmp_path_factory.mktemp("dynamics-docs-cache")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("OFFBENCH_CACHE_DIR", str(directory))
        yield directory


def _step(env: OffloadEnv, action: int) -> TensorDict:
    td = TensorDict({"action": torch.tensor([action])}, batch_size=env.batch_size)
    return env.step(td)["next"]


def _budget_left(env: OffloadEnv, out: TensorDict) -> int:
    return round(float(out["observation"][0, env.obs_index("budget_left")]) * env.horizon)


def _doc_table(path: Path, heading: str) -> list[list[str]]:
    """The rows of the first table after ``heading`` in a docs page, as cells without backticks."""
    text = path.read_text(encoding="utf-8")
    start = text.index(heading)
    rows, in_table = [], False
    for line in text[start:].splitlines()[1:]:
        if line.startswith("|"):
            in_table = True
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not set(cells[0]) <= set("-: "):
                rows.append([c.replace("`", "") for c in cells])
        elif in_table:
            break
    return rows[1:]  # without the header


# ------------------------------------------------------------------- the staged second cloud query
def _staged(link=None, budget_frac=1.0) -> OffloadEnv:
    bank = synthetic_bank(num_traces=1, horizon=4, num_classes=3, seed=7)
    env = OffloadEnv(bank, num_envs=1, protocol="staged", budget_fracs=(budget_frac,), link=link)
    env.reset()
    return env


def test_second_cloud_query_on_the_instant_link_is_a_free_cloud_reuse_while_budget_is_left():
    env = _staged(budget_frac=1.0)  # budget 4
    r, bank = env.reward_model, env.bank
    first = _step(env, 3)
    assert first["info", "cloud_query"].item() and _budget_left(env, first) == 3
    second = _step(env, 3)
    assert second["info", "masked"].item()  # the mask forbids it; the env still executes it
    assert second["info", "action"].item() == 1 and not second["info", "cloud_query"].item()
    assert second["info", "scored"].item() and second["info", "t"].item() == 0
    # It outputs the cloud cache (the answer of this step's request), costs cost(1), spends nothing.
    correct = bool(bank.cloud_pred[0, 0] == bank.label[0, 0])
    assert second["info", "correct"].item() == correct
    assert second["reward"].item() == pytest.approx(-r.alpha * (not correct) - r.beta * r.costs[1])
    assert _budget_left(env, second) == 3
    assert second["observation"][0, env.obs_index("time_left")] == pytest.approx(3 / 4)  # the step ended


@pytest.mark.parametrize("robot_first", [False, True])
def test_second_cloud_query_on_the_instant_link_without_budget_is_a_robot_query(robot_first):
    env = _staged(budget_frac=0.25)  # budget 1: the step's request spends it
    r, bank = env.reward_model, env.bank
    if robot_first:
        _step(env, 2)
    assert _budget_left(env, _step(env, 3)) == 0
    out = _step(env, 3)
    if robot_first:  # rule 1 makes it a 2, rule 2 a robot reuse that ends the step
        correct = bool(bank.robot_pred[0, 0] == bank.label[0, 0])
        assert out["info", "action"].item() == 0 and out["info", "scored"].item()
        assert out["reward"].item() == pytest.approx(-r.alpha * (not correct) - r.beta * r.costs[0])
    else:  # a robot query: cost(2), the step goes on
        assert out["info", "action"].item() == 2 and not out["info", "scored"].item()
        assert out["reward"].item() == pytest.approx(-r.beta * r.costs[2])
    assert not out["info", "cloud_query"].item() and _budget_left(env, out) == 0


DELAYED = {
    "plan answering at once": lambda: ConstantDelayLink(0),  # the instant link's plan, not the instant link
    "one-step delay": lambda: ConstantDelayLink(1),
    "constant 20 Mbit/s": lambda: make_link({"name": "constant", "mbps": 20.0}),
}


@pytest.mark.parametrize("robot_first", [False, True])
@pytest.mark.parametrize("name", sorted(DELAYED))
def test_second_cloud_query_on_a_delayed_link_is_a_robot_query_with_budget_left(name, robot_first):
    env = _staged(link=DELAYED[name](), budget_frac=1.0)  # budget 4: only the link refuses
    r, bank = env.reward_model, env.bank
    assert not env.instant_link and not env.describe()["link"]["instant"]
    if robot_first:
        _step(env, 2)
    first = _step(env, 3)
    assert first["info", "cloud_query"].item() and _budget_left(env, first) == 3
    out = _step(env, 3)
    assert out["info", "masked"].item() and not out["info", "cloud_query"].item()
    if robot_first:
        correct = bool(bank.robot_pred[0, 0] == bank.label[0, 0])
        assert out["info", "action"].item() == 0 and out["info", "scored"].item()
        assert out["info", "correct"].item() == correct
        assert out["reward"].item() == pytest.approx(-r.alpha * (not correct) - r.beta * r.costs[0])
    else:
        assert out["info", "action"].item() == 2 and not out["info", "scored"].item()
        assert out["reward"].item() == pytest.approx(-r.beta * r.costs[2])
        assert out["info", "t"].item() == 0
    assert _budget_left(env, out) == 3


def test_a_paper_step_on_the_instant_link_sends_whenever_budget_is_left():
    bank = synthetic_bank(num_traces=1, horizon=4, num_classes=3, seed=7)
    env = OffloadEnv(bank, num_envs=1, protocol="paper", budget_fracs=(0.5,))
    env.reset()
    executed = [_step(env, 3)["info", "action"].item() for _ in range(4)]
    assert executed == [3, 3, 2, 2]  # two requests in a row, then no budget


# ---------------------------------------------------------------- link keys, trace ids and rows
def _documented_key(trace_id: int, trial: int) -> int:
    """The formula of docs/dynamics.md, written out with hashlib."""
    digest = hashlib.blake2b(repr(("link", int(trace_id), int(trial))).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & (2**63 - 1)


def test_evaluation_plays_the_documented_rows_budgets_and_link_keys(monkeypatch):
    bank = synthetic_bank(num_traces=5, horizon=10, num_classes=3, seed=2)
    bank = dataclasses.replace(bank, trace_ids=torch.tensor([40, 12, 7, 33, 90]))
    protocol = EvalProtocol(num_traces=3, budget_fracs=(0.25, 1.0), trials=2)
    env = OffloadEnv(bank, num_envs=protocol.episodes_per_trial, link=ConstantDelayLink(1), budget_fracs=(0.25, 1.0))
    seen = []
    original = env.set_schedule

    def record(rows, budgets, episode_ids=None, link_keys=None):
        seen.append((rows.clone(), budgets.clone(), link_keys.clone()))
        original(rows, budgets, episode_ids, link_keys)

    monkeypatch.setattr(env, "set_schedule", record)
    table = evaluate_policy(env, StreamPolicy(env), protocol)
    assert len(seen) == protocol.trials
    for trial, (rows, budgets, keys) in enumerate(seen):
        assert rows.tolist() == [0, 0, 1, 1, 2, 2] and budgets.tolist() == [2, 10] * 3
        ids = bank.trace_ids[rows]
        assert keys.tolist() == [_documented_key(t, trial) for t in ids.tolist()]
        assert torch.equal(link_keys(ids, trial), keys)
        assert all(_documented_key(t, trial) == offbench.evaluation.derive_seed("link", t, trial) for t in ids.tolist())
    # The columns that say which episode a row is, as docs/results.md defines them.
    assert table["episode"].tolist() == list(range(12))
    assert table["trial"].tolist() == [0] * 6 + [1] * 6
    assert table["trace_id"].tolist() == [40, 40, 12, 12, 7, 7] * 2
    assert table["budget"].tolist() == [round(f * 10) for f in table["budget_frac"]]
    # Trace ids map back to the rows set_schedule takes.
    assert bank.rows_of(table["trace_id"].to_numpy()[:6]).tolist() == [0, 0, 1, 1, 2, 2]


def test_rows_of_and_the_row_order_of_a_traces_file(tmp_path):
    bank = synthetic_bank(num_traces=4, horizon=5, num_classes=3, seed=1).select(torch.tensor([3, 0, 2, 1]))
    assert bank.trace_ids.tolist() == [3, 0, 2, 1]
    assert bank.rows_of([2, 3, 3]).tolist() == [2, 0, 0] and bank.rows_of(1).tolist() == [3]
    read = TraceBank.from_parquet(bank.to_parquet(tmp_path / "t.parquet"))
    assert read.trace_ids.tolist() == [0, 1, 2, 3]  # a file's traces come back in trace id order
    for trace_id in range(4):
        assert torch.equal(read.label[read.rows_of(trace_id)], bank.label[bank.rows_of(trace_id)])
    with pytest.raises(ValueError, match="trace id 9 is not in this bank") as info:
        bank.rows_of([1, 9])
    assert "\n" not in str(info.value)


# -------------------------------------------------------------------------- the metadata layout
def _documented_keys(heading: str) -> set[str]:
    return {row[0] for row in _doc_table(DOCS / "dynamics.md", heading)}


@pytest.mark.parametrize("network", [None, "instant", "wifi"])
@pytest.mark.parametrize("env_id", sorted(SMALL))
def test_every_registered_env_describes_itself_in_one_layout(env_id, network):
    assert set(SMALL) == set(env_registry.ids())
    options = {**SMALL[env_id], **({} if network is None else {"network": network})}
    env = offbench.make_env(env_id, **options)
    described = json.loads(json.dumps(env.describe()))  # JSON, as files hold it
    bank_keys = set(env.bank.metadata())
    assert bank_keys | set(described) | {"split", "env_options"} == _documented_keys("## What a traces file holds")
    per_step = env.bank.payload_bytes is not None
    assert described["payload_per_step"] is per_step
    if per_step:
        assert described["payload_bytes"] is None
    else:
        assert isinstance(described["payload_bytes"], float) and described["payload_bytes"] >= 0
    link = described["link"]
    assert _documented_keys("The `link` entry always has these keys") <= set(link)
    assert link["instant"] is env.instant_link and isinstance(link["step_seconds"], float)
    assert isinstance(link["spec"], dict) and link["spec"]["name"] == link["name"]
    if network is not None:
        assert link["name"] == network
    # The spec rebuilds the link: the same plans for the same keys and payloads.
    rebuilt = make_link(link["spec"], link["step_seconds"])
    keys = link_keys(env.bank.trace_ids[:2], 1)
    payload = (
        env.bank.payload_bytes[:2] if per_step
        else torch.full((2, env.horizon), described["payload_bytes"], dtype=torch.float64)
    )
    a, b = env.link.plan(keys, payload), rebuilt.plan(keys, payload)
    assert torch.equal(a.arrival, b.arrival) and torch.equal(a.free_at, b.free_at)


def test_a_link_that_was_not_built_from_a_spec_says_so():
    env = OffloadEnv(synthetic_bank(num_traces=2, horizon=4), link=ConstantDelayLink(1))
    link = env.describe()["link"]
    assert link["spec"] is None and link["instant"] is False and link["name"] == "toy-constant-delay"


# ---------------------------------------------------------------------------- the episodes columns
def test_every_episodes_column_is_defined_in_the_results_docs(tmp_path):
    rows = _doc_table(DOCS / "results.md", "### The episodes table")
    documented = [row[0] for row in rows]
    assert documented == [*ID_COLUMNS, PROTOCOL_COLUMN, *EPISODE_COLUMNS]  # every one, in table order
    assert all(len(row) == 3 and row[2] for row in rows)
    types = {row[0]: row[1] for row in rows}
    from offbench.pipeline import Cell, run_cell

    cell = Cell("Faces-v0", "all-cloud", env_options={"num_traces": 2}, protocol=EvalProtocol(2, (0.5,), 1))
    assert run_cell(cell, tmp_path).status == "ok"
    table = pd.read_parquet(tmp_path / cell.run_id / "episodes.parquet")
    assert list(table.columns) == documented
    for column in documented:
        dtype = table[column].dtype
        if types[column] == "string":
            assert pd.api.types.is_string_dtype(dtype), column
        else:
            assert dtype == np.dtype(types[column]), (column, dtype)


# --------------------------------------------------- an independent replay from the docs alone
def _loss(name: str, pred: int, conf: float, label: int, k: int) -> float:
    if name == "zero-one":
        return float(pred != label)
    p = 1.0 / k if pred == -1 else conf if pred == label else (1.0 - conf) / max(k - 1, 1)
    return -math.log(max(p, 1e-6))


def _replay_stream(trace: pd.DataFrame, meta: dict, budget: int, arrival: list[int], free_at: list[int],
                   payload: list[float]) -> dict[str, float]:
    """One episode of the stream policy, from docs/dynamics.md: send whenever the mask allows,
    else output the fresher cache (the cloud's on a tie), else ask the robot; in the staged
    protocol a step's queries are followed by that output."""
    T, staged, instant = meta["horizon"], meta["protocol"] == "staged", meta["link"]["instant"]
    rew, k = meta["reward"], meta["num_classes"]
    y, rp, rc = trace["label"].tolist(), trace["robot_pred"].tolist(), trace["robot_conf"].tolist()
    cp, cc = trace["cloud_pred"].tolist(), trace["cloud_conf"].tolist()
    robot, cloud = (-1, 0.0, -1), (-1, 0.0, -1)  # (pred, conf, tau)
    if meta["initial_cloud_label"]:
        cloud = (y[0], 1.0, 0)
    left, link_free, pending = budget, 0, None  # pending: (sent at, arrives at)
    out = dict.fromkeys(["return", "loss_term", "cost_term", "decisions", "correct", "bytes_sent", "cloud_answers",
                         "lost_requests", "delay", *("n_reuse_robot", "n_reuse_cloud", "robot_queries", "cloud_queries")], 0.0)
    counts = {0: "n_reuse_robot", 1: "n_reuse_cloud", 2: "robot_queries", 3: "cloud_queries"}
    t = 0
    while t < T:
        rq = cq = False
        while True:
            can_send = left > 0 and (instant or t >= link_free)
            mask = [robot[2] >= 0, cloud[2] >= 0, not (staged and rq), can_send and not (staged and cq)]
            if mask[3] and not (staged and (rq or cq)):
                action = 3
            elif mask[0] or mask[1]:
                action = 0 if mask[0] and (robot[2] > cloud[2] or not mask[1]) else 1
            else:
                action = 2
            assert mask[action]  # stream never takes a masked action, so no conversion applies
            cost = rew["beta"] * rew["costs"][action]
            out[counts[action]] += 1
            out["decisions"] += 1
            out["cost_term"] -= cost
            out["return"] -= cost
            if action == 2:
                robot, rq = (rp[t], rc[t], t), True
            if action == 3:
                left, cq, link_free = left - 1, True, free_at[t]
                out["bytes_sent"] += payload[t]
                if arrival[t] == t:
                    cloud = (cp[t], cc[t], t)
                    out["cloud_answers"] += 1
                elif arrival[t] == -1:
                    out["lost_requests"] += 1
                else:
                    pending = (t, arrival[t])
            if staged and action >= 2:
                continue  # a staged query does not end the step
            pred, conf, _ = robot if action in (0, 2) else cloud
            loss = _loss(rew["loss"], pred, conf, y[t], k)
            out["correct"] += pred == y[t]
            out["loss_term"] -= rew["alpha"] * loss
            out["return"] -= rew["alpha"] * loss
            break
        t += 1
        if pending is not None and pending[1] <= t:  # arrives at the start of step t
            if t < T:
                cloud = (cp[pending[0]], cc[pending[0]], pending[0])
                out["cloud_answers"] += 1
                out["delay"] += pending[1] - pending[0]
            pending = None
    out["accuracy"] = out.pop("correct") / T
    delay = out.pop("delay")
    out["mean_cloud_delay"] = delay / out["cloud_answers"] if out["cloud_answers"] else float("nan")
    return out


RECOMPUTED = [
    ("Lidar-Shared-v0", [], TINY_LIDAR),  # per-step payloads over the shared cellular uplink, with losses
    ("Faces-Staged-v0", ["network=cellular"], {"num_traces": 3, "horizon": 20, "network": "cellular"}),
    ("Faces-v0", ["network={name=\"markov\", levels=[2, 4], loss=\"gilbert-elliott\"}"],
     {"num_traces": 3, "horizon": 20, "network": {"name": "markov", "levels": [2, 4], "loss": "gilbert-elliott"}}),
]


@pytest.mark.parametrize("env_id,cli_options,options", RECOMPUTED, ids=[r[0] for r in RECOMPUTED])
def test_recorded_stream_episodes_recompute_from_the_traces_file_and_the_docs(tmp_path, env_id, cli_options, options):
    protocol = EvalProtocol(num_traces=3, budget_fracs=(0.2, 1.0), trials=2)
    env = offbench.make_env(env_id, num_envs=protocol.episodes_per_trial, **options)
    recorded = evaluate_policy(env, StreamPolicy(env), protocol)

    # From here on only the traces file and the rules of docs/dynamics.md.
    path = tmp_path / "traces.parquet"
    flags = [f"--env-opt={o}" for o in cli_options]
    if env_id.startswith("Lidar"):
        flags += ['--env-opt=drives={fit=3, train=1, val=1, test=1}', "--env-opt=drive_steps=60",
                  "--env-opt=horizon=20", "--env-opt=eval_stride=20"]
    else:
        flags += ["--env-opt=num_traces=3", "--env-opt=horizon=20"]
    assert main(["traces", "export", env_id, "--split", "test", "--out", str(path), *flags]) == 0
    meta = json.loads(pq.read_schema(path).metadata[b"offbench"])
    frame = pd.read_parquet(path).sort_values(["trace_id", "t"])
    assert not meta["link"]["instant"] and meta["link"]["spec"] is not None
    link = make_link(meta["link"]["spec"], meta["link"]["step_seconds"])
    stats = {"answers": 0, "delayed": 0, "trace_id_keys_differ": 0}
    for row in recorded.to_dict("records"):
        trace = frame[frame["trace_id"] == row["trace_id"]]
        assert len(trace) == meta["horizon"]
        payload = (trace["payload_bytes"].to_numpy(np.float64) if meta["payload_per_step"]
                   else np.full(meta["horizon"], meta["payload_bytes"], dtype=np.float64))
        assert row["budget"] == round(row["budget_frac"] * meta["horizon"])

        def replay(key: int, trace=trace, payload=payload, row=row) -> dict[str, float]:
            plan = link.plan(torch.tensor([key]), torch.tensor(payload)[None])
            return _replay_stream(trace, meta, row["budget"], plan.arrival[0].tolist(), plan.free_at[0].tolist(),
                                  payload.tolist())

        got = replay(_documented_key(row["trace_id"], row["trial"]))
        for column, value in got.items():
            want = row[column]
            if math.isnan(value):
                assert math.isnan(want), (row["episode"], column)
            else:
                assert want == pytest.approx(value, rel=1e-5, abs=1e-3), (row["episode"], column, want, value)
        assert row["cloud_answers"] + row["lost_requests"] <= row["cloud_queries"]
        stats["answers"] += row["cloud_answers"]
        stats["delayed"] += int(row["cloud_answers"] > 0 and row["mean_cloud_delay"] > 0)
        # The trace id itself as the key (set_schedule's default) plays another link.
        stats["trace_id_keys_differ"] += replay(int(row["trace_id"]))["return"] != pytest.approx(got["return"])
    # The episodes exercise what the link adds (answers that wait), and the key formula matters.
    assert stats["answers"] > 0 and stats["delayed"] > 0 and stats["trace_id_keys_differ"] > 0
