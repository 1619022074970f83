"""``Video-v0`` on its shipped bank: schema, recorded figures, splits, every policy, the oracle."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys

import pandas as pd
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

import offbench
from offbench.baselines.oracle_dp import solve_oracle
from offbench.envs.offload import OffloadEnv
from offbench.envs.traces import TraceBank
from offbench.envs.video.bank import bank_statistics, split_rows, step_payload_bytes
from offbench.envs.video.labels import read_labels
from offbench.envs.video.scenario import default_bank_path, load_bank
from offbench.evaluation import EvalProtocol
from offbench.pipeline import Cell, run_cell
from offbench.registry import algo_registry
from offbench.results import load_episodes

DATA = default_bank_path().parent
TINY = EvalProtocol(num_traces=6, budget_fracs=(0.2, 1.0), trials=1)


@pytest.fixture(scope="module")
def bank() -> TraceBank:
    return load_bank()


def test_shipped_files_are_small_numbers_only_and_valid(bank):
    total = sum(p.stat().st_size for p in DATA.iterdir() if p.is_file())
    assert total <= 2 * 1024 * 1024, f"bundled video data is {total} bytes"
    # The schema is validated on read; the file is one of offbench's traces files.
    again = TraceBank.from_parquet(default_bank_path())
    assert again.num_traces == bank.num_traces and again.horizon == 80
    assert bank.num_classes == 3 and bank.embedding is not None
    prov = bank.provenance
    assert "no pixels" in prov["contents"]
    assert {c["name"] for c in prov["clips"]} == set(prov["clip_order"])
    assert all(c["licence"] for c in prov["clips"])
    for role in ("robot", "trigger", "cloud"):
        assert prov["models"][role]["version"] not in ("", "unknown"), role
    assert len(prov["models"]["voters"]) == 2


def test_bank_reproduces_its_recorded_figures(bank):
    recorded = bank.provenance["statistics"]
    recomputed = json.loads(json.dumps(bank_statistics(bank)))  # the same float rounding as the file
    assert _close(recomputed, recorded)


def _close(a, b, tol=1e-6) -> bool:
    if isinstance(a, dict):
        assert set(a) == set(b)
        return all(_close(a[k], b[k], tol) for k in a)
    if isinstance(a, list):
        assert len(a) == len(b)
        return all(_close(x, y, tol) for x, y in zip(a, b))
    if isinstance(a, float):
        assert a == pytest.approx(b, abs=tol)
        return True
    assert a == b
    return True


def test_test_split_meets_the_scenario_targets(bank):
    stats = bank.provenance["statistics"]["test"]
    assert stats["traces"] >= 100
    assert max(stats["class_share"]) <= 0.70, stats["class_share"]
    assert 0.3 <= stats["robot_accuracy"] <= 0.8, stats["robot_accuracy"]
    assert stats["cloud_accuracy"] >= 0.9, stats["cloud_accuracy"]


def test_test_frames_are_disjoint_from_train_and_val_with_a_guard(bank):
    prov = bank.provenance
    guard = prov["layout"]["guard"]
    frames: dict[str, dict[int, set[int]]] = {}
    for split, ids in prov["splits"].items():
        for trace_id in ids:
            for clip, first, length in prov["traces"][trace_id]:
                frames.setdefault(split, {}).setdefault(clip, set()).update(range(first, first + length))
    for clip, test in frames["test"].items():
        others = frames["train"].get(clip, set()) | frames["val"].get(clip, set())
        assert not test & others
        gap = min(abs(a - b) for a in test for b in others) if others else 10**9
        assert gap > 2 * guard


def test_every_disputed_frame_was_checked_by_hand(bank):
    prov = bank.provenance
    assert "majority" not in prov["label_sources"], prov["label_sources"]
    hand = read_labels(DATA / "hand_labels.csv")
    assert prov["labels_file"]["rows"] == len(hand) and prov["label_sources"].get("hand", 0) == len(hand)
    assert prov["disputed_frames"] <= len(hand)


def test_payload_is_the_jpeg_size_of_each_step(bank):
    payload = step_payload_bytes(bank)
    assert payload.shape == bank.label.shape and int(payload.min()) > 1000
    assert torch.equal(bank.payload_bytes, payload.to(torch.float64))
    env = offbench.make_env("Video-v0")
    rows = split_rows(bank, "test")
    assert torch.equal(env.bank.payload_bytes, bank.payload_bytes[rows])


@pytest.mark.parametrize("split", ["train", "val", "test"])
def test_env_specs_and_splits(split, bank):
    env = offbench.make_env("Video-v0", split=split, num_envs=4, seed=2)
    check_env_specs(env)
    assert set(env.bank.trace_ids.tolist()) == set(bank.provenance["splits"][split])
    assert env.observation_names[:5] == ("frame_diff", "sharpness", "brightness", "trigger_conf", "trigger_box")
    assert "cloud_dist" in env.observation_names


@pytest.mark.slow
@pytest.mark.subprocess
def test_video_v0_needs_none_of_the_video_extra():
    code = (
        "import sys\n"
        "for name in ('cv2', 'dlib', 'yuface', 'skvideo', 'face_recognition_models'):\n"
        "    sys.modules[name] = None\n"
        "import offbench\n"
        "env = offbench.make_env('Video-v0', num_envs=2)\n"
        "print(env.bank.num_traces, env.reset()['observation'].shape[-1])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[0] == "100"


def _tiny(algo: str) -> dict:
    options = {"frames": 640, "num_envs": 8, "rollout": 80, "time_limit": None}
    if algo == "dqn":
        options.update(rollout=16, init_random_frames=128, batch_size=32, buffer_size=2000)
    if algo.startswith("ppo"):
        options.update(epochs=1, minibatches=2)
    return options


@pytest.fixture(scope="module")
def every_policy(tmp_path_factory) -> pd.DataFrame:
    out = tmp_path_factory.mktemp("video-runs")
    for entry in algo_registry.entries():
        options = _tiny(entry.id) if entry.learns else {}
        outcome = run_cell(Cell("Video-v0", entry.id, seed=0, algo_options=options, protocol=TINY), out)
        assert outcome.status == "ok", f"{entry.id}: {outcome.error}"
    episodes, failed = load_episodes(out)
    assert not failed
    return episodes


def test_every_registered_policy_runs_on_video(every_policy):
    assert set(every_policy.algo) == set(algo_registry.ids())
    assert (every_policy.groupby("algo").size() == TINY.trials * TINY.episodes_per_trial).all()
    assert (every_policy["cloud_queries"] <= every_policy["budget"]).all()


def test_no_policy_beats_the_oracle_on_any_video_episode(every_policy):
    key = ["trace_id", "budget_frac", "trial"]
    oracle = every_policy[every_policy.algo == "oracle"].set_index(key)["return"]
    others = every_policy[every_policy.algo != "oracle"].join(oracle.rename("oracle"), on=key)
    assert others["oracle"].notna().all()
    assert (others["return"] - others["oracle"]).max() <= 1e-3


def _best_valid_return(env: OffloadEnv, row: int, budget: int, sequences: torch.Tensor) -> float:
    """The best return over the sequences that take only actions the env's mask allows."""
    n, length = sequences.shape
    env.set_schedule(torch.full((n,), row), torch.full((n,), budget))
    td = env.reset()
    total = torch.zeros(n, dtype=torch.float64)
    valid = torch.ones(n, dtype=torch.bool)
    for k in range(length):
        valid &= td["action_mask"].gather(1, sequences[:, k : k + 1]).squeeze(1)
        td = env.step(TensorDict({"action": sequences[:, k]}, batch_size=[n]))["next"]
        total += td["reward"].squeeze(-1).double()
    return total[valid].max().item()


def test_oracle_is_exact_on_video_traces(bank):
    """The first 5 steps of real test traces: the dynamic program equals the best of the 4^5 plans
    that take only allowed actions, played through the env."""
    rows = split_rows(bank, "test")[:4]
    short = TraceBank(
        label=bank.label[rows, :5], robot_pred=bank.robot_pred[rows, :5], robot_conf=bank.robot_conf[rows, :5],
        cloud_pred=bank.cloud_pred[rows, :5], cloud_conf=bank.cloud_conf[rows, :5],
        features=bank.features[rows, :5], feature_names=bank.feature_names, num_classes=bank.num_classes,
        embedding=bank.embedding[rows, :5],
    )
    sequences = torch.tensor(list(itertools.product(range(4), repeat=5)), dtype=torch.int64)
    env = OffloadEnv(short, num_envs=sequences.shape[0])
    for row in range(short.num_traces):
        for budget in (0, 1, 5):
            best = _best_valid_return(env, row, budget, sequences)
            solution = solve_oracle(
                short.label[row : row + 1], short.robot_pred[row : row + 1], short.robot_conf[row : row + 1],
                short.cloud_pred[row : row + 1], short.cloud_conf[row : row + 1], torch.tensor([budget]),
                reward=env.reward_model, num_classes=short.num_classes, protocol="paper",
            )
            assert solution.value.item() == pytest.approx(best, abs=1e-4)
