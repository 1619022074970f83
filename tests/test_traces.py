"""Trace banks: Parquet round trip, schema validation with errors that name the column."""

from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from offbench.envs.traces import TraceBank, TraceFileError
from offbench.envs.synthetic import synthetic_bank


def test_parquet_round_trip(tmp_path):
    bank = synthetic_bank(num_traces=5, horizon=7, num_classes=4, seed=3)
    path = bank.to_parquet(tmp_path / "traces.parquet", extra_metadata={"env_id": "X-v0"})
    back = TraceBank.from_parquet(path)
    for name in ("label", "robot_pred", "robot_conf", "cloud_pred", "cloud_conf", "features", "embedding", "trace_ids"):
        assert torch.equal(getattr(bank, name), getattr(back, name)), name
    assert back.feature_names == bank.feature_names
    assert back.num_classes == 4
    assert back.provenance["generator"] == "offbench.synthetic"
    meta = pq.read_schema(path).metadata[b"offbench"]
    assert b'"env_id": "X-v0"' in meta


def test_frame_layout_one_row_per_trace_step():
    bank = synthetic_bank(num_traces=3, horizon=4)
    frame = bank.to_frame()
    assert len(frame) == 12
    assert list(frame.columns[:7]) == ["trace_id", "t", "label", "robot_pred", "robot_conf", "cloud_pred", "cloud_conf"]
    assert frame.groupby("trace_id")["t"].apply(list).tolist() == [[0, 1, 2, 3]] * 3
    assert "feat_frame_diff" in frame and "emb_000" in frame


def _write(tmp_path, frame):
    path = tmp_path / "bad.parquet"
    pq.write_table(pa.Table.from_pandas(frame, preserve_index=False), path)
    return path


def test_missing_column_is_named(tmp_path):
    frame = synthetic_bank(num_traces=2, horizon=3).to_frame().drop(columns=["robot_conf"])
    with pytest.raises(TraceFileError, match="missing column 'robot_conf'"):
        TraceBank.from_parquet(_write(tmp_path, frame))


def test_mistyped_column_is_named(tmp_path):
    frame = synthetic_bank(num_traces=2, horizon=3).to_frame()
    frame["label"] = frame["label"].astype(str)
    with pytest.raises(TraceFileError, match="column 'label' must be integer"):
        TraceBank.from_parquet(_write(tmp_path, frame))


def test_ragged_traces_and_bad_values(tmp_path):
    frame = synthetic_bank(num_traces=2, horizon=3).to_frame()
    with pytest.raises(TraceFileError, match="different lengths"):
        TraceBank.from_parquet(_write(tmp_path, frame.iloc[:-1]))
    bad = frame.copy()
    bad.loc[0, "robot_conf"] = 1.5
    with pytest.raises(TraceFileError, match=r"robot_conf values must lie in \[0, 1\]"):
        TraceBank.from_parquet(_write(tmp_path, bad))


def test_unreadable_and_missing_file(tmp_path):
    with pytest.raises(TraceFileError, match="not found"):
        TraceBank.from_parquet(tmp_path / "nope.parquet")
    junk = tmp_path / "junk.parquet"
    junk.write_text("not parquet")
    with pytest.raises(TraceFileError, match="not a readable Parquet file"):
        TraceBank.from_parquet(junk)


def test_pairwise_distance_matches_embedding():
    bank = synthetic_bank(num_traces=2, horizon=5, seed=1)
    d = bank.pairwise_distance()
    e = bank.embedding
    direct = ((e[1, 3] - e[1, 0]) ** 2).sum() / 4.0
    assert d[1, 3, 0].item() == pytest.approx(direct.item(), abs=1e-5)
    assert torch.allclose(d, d.transpose(1, 2), atol=1e-6)
