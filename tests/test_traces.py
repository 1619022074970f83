"""Trace banks: Parquet round trip, schema and class checks with errors that name the problem,
the one split-aware loader, atomic writes and the content digest."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
import warnings

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from offbench.envs.synthetic import synthetic_bank
from offbench.envs.traces import (
    METADATA_KEY,
    SPLITS,
    TraceBank,
    TraceFileError,
    check_trace_path,
    load_split_traces,
)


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


def _write(tmp_path, frame, meta=None, name="bad.parquet"):
    """A traces file from a frame, with ``meta`` as its offbench metadata (none if omitted)."""
    path = tmp_path / name
    table = pa.Table.from_pandas(frame, preserve_index=False)
    if meta is not None:
        table = table.replace_schema_metadata({METADATA_KEY: json.dumps(meta).encode()})
    pq.write_table(table, path)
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
        TraceBank.from_parquet(_write(tmp_path, bad, meta={"num_classes": 4}))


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


def test_embedding_columns_are_read_in_numeric_order(tmp_path):
    bank = synthetic_bank(num_traces=2, horizon=3, embedding_dim=12, seed=2)
    frame = bank.to_frame()
    # A user's file with unpadded names: emb_10 must not come before emb_2.
    frame = frame.rename(columns={f"emb_{i:03d}": f"emb_{i}" for i in range(12)})
    back = TraceBank.from_parquet(_write(tmp_path, frame, meta={"num_classes": bank.num_classes}))
    assert torch.equal(back.embedding, bank.embedding)


# ------------------------------------------------------------------------------ class ids
def _labelled(values: list[int]):
    """A 1-trace frame whose label and predictions are ``values`` (one step each)."""
    frame = synthetic_bank(num_traces=1, horizon=len(values), num_classes=1, with_embedding=False).to_frame()
    for column in ("label", "robot_pred", "cloud_pred"):
        frame[column] = values
    return frame


def test_num_classes_inferred_only_from_contiguous_ids(tmp_path):
    back = TraceBank.from_parquet(_write(tmp_path, _labelled([2, 0, 1, 1])))
    assert back.num_classes == 3
    # Label 99 among 0..2 would silently make 100 classes: refused, with the fix in the message.
    with pytest.raises(TraceFileError, match=r"column 'label' has \[99\].*set 'num_classes'"):
        TraceBank.from_parquet(_write(tmp_path, _labelled([0, 1, 2, 99])))
    # A gap is refused too (classes 0, 1, 3: which class is 2?).
    with pytest.raises(TraceFileError, match=r"exactly 0..2"):
        TraceBank.from_parquet(_write(tmp_path, _labelled([0, 1, 3, 3])))
    frame = _labelled([0, 1, 1, 0])
    frame.loc[2, "robot_pred"] = -1
    with pytest.raises(TraceFileError, match=r"column 'robot_pred' has \[-1\]"):
        TraceBank.from_parquet(_write(tmp_path, frame))


def test_num_classes_from_metadata_bounds_every_column(tmp_path):
    # With the metadata, classes the file never shows are fine ...
    back = TraceBank.from_parquet(_write(tmp_path, _labelled([0, 1, 3, 99]), meta={"num_classes": 100}))
    assert back.num_classes == 100
    # ... and a value outside 0..K-1 is refused, naming its column.
    frame = _labelled([0, 1, 2, 3])
    frame.loc[1, "cloud_pred"] = 4
    with pytest.raises(TraceFileError, match=r"column 'cloud_pred' has values outside 0..3.*\[4\]"):
        TraceBank.from_parquet(_write(tmp_path, frame, meta={"num_classes": 4}))
    for bad in ("4", 0, 2.5, True):
        with pytest.raises(TraceFileError, match="metadata 'num_classes' must be an integer >= 1"):
            TraceBank.from_parquet(_write(tmp_path, _labelled([0, 1, 2, 3]), meta={"num_classes": bad}))


# -------------------------------------------------------------------------- split loader
def test_splits_are_the_three_scenario_splits():
    assert SPLITS == ("train", "val", "test")


def test_split_placeholder_selects_one_file_per_split(tmp_path):
    banks = {split: synthetic_bank(num_traces=3, horizon=4, seed=i) for i, split in enumerate(SPLITS)}
    for split, bank in banks.items():
        bank.to_parquet(tmp_path / f"{split}" / f"traces_{split}.parquet")
    pattern = str(tmp_path / "{split}" / "traces_{split}.parquet")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # one file per split: no warning
        for split, bank in banks.items():
            assert load_split_traces(pattern, split).digest() == bank.digest()


def test_one_file_serves_every_split_with_a_warning(tmp_path):
    bank = synthetic_bank(num_traces=3, horizon=4, seed=1)
    path = bank.to_parquet(tmp_path / "traces.parquet")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_split_traces(path, "test").digest() == bank.digest()
    for split in ("train", "val"):
        with pytest.warns(UserWarning, match=f"the {split} split replays the same traces as the test split"):
            assert load_split_traces(path, split).digest() == bank.digest()
    with pytest.raises(ValueError, match="split must be one of train, val, test"):
        load_split_traces(path, "holdout")


@pytest.mark.parametrize(
    "name",
    ["traces_{splt}.parquet", "traces_{split.__class__}.parquet", "traces_{0}.parquet", "traces_{}.parquet"],
)
def test_other_placeholders_are_refused(tmp_path, name):
    # str.format would evaluate {split.__class__} or fail obscurely on {0}; they are errors here.
    synthetic_bank(num_traces=2, horizon=3).to_parquet(tmp_path / "traces_test.parquet")
    placeholder = name[len("traces_") : -len(".parquet")]
    with pytest.raises(TraceFileError, match=f"has the placeholder {re.escape(placeholder)}"):
        load_split_traces(tmp_path / name, "test")
    with pytest.raises(TraceFileError, match="the only placeholder is {split}"):
        check_trace_path(name)
    assert check_trace_path("runs/{split}/traces_{split}.parquet") == "runs/{split}/traces_{split}.parquet"


def test_substitution_is_plain_text(tmp_path):
    # Braces that do not form a placeholder stay as they are; {split} is replaced everywhere.
    folder = tmp_path / "a{b"
    bank = synthetic_bank(num_traces=2, horizon=3, seed=4)
    bank.to_parquet(folder / "val-val.parquet")
    assert load_split_traces(str(folder / "{split}-{split}.parquet"), "val").digest() == bank.digest()


# --------------------------------------------------------------------------- atomic write
def test_to_parquet_refuses_a_directory(tmp_path):
    bank = synthetic_bank(num_traces=2, horizon=3)
    with pytest.raises(TraceFileError, match="is a directory; give a file name"):
        bank.to_parquet(tmp_path)


def test_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    path = synthetic_bank(num_traces=2, horizon=3, seed=0).to_parquet(tmp_path / "traces.parquet")
    before = path.read_bytes()

    def torn_write(table, where, **kwargs):
        with open(where, "wb") as handle:
            handle.write(b"PAR1 half a file")
        raise OSError("disk full")

    monkeypatch.setattr(pq, "write_table", torn_write)
    with pytest.raises(OSError, match="disk full"):
        synthetic_bank(num_traces=2, horizon=3, seed=1).to_parquet(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["traces.parquet"]


# ----------------------------------------------------------------------------------- digest
def test_digest_is_stable_and_ignores_provenance(tmp_path):
    bank = synthetic_bank(num_traces=4, horizon=5, seed=3)
    digest = bank.digest()
    assert len(digest) == 64 and int(digest, 16) >= 0
    assert synthetic_bank(num_traces=4, horizon=5, seed=3).digest() == digest
    assert dataclasses.replace(bank, provenance={"generator": "elsewhere"}).digest() == digest
    # A bank read back from its file (whose provenance gains the source) keeps its digest.
    back = TraceBank.from_parquet(bank.to_parquet(tmp_path / "traces.parquet"))
    assert back.provenance != bank.provenance and back.digest() == digest


def _changed(bank: TraceBank, name: str) -> TraceBank:
    if name in ("feature_names", "num_classes", "distance_scale"):
        other = {"feature_names": ("other",), "num_classes": bank.num_classes + 1, "distance_scale": 2.0}
        return dataclasses.replace(bank, **{name: other[name]})
    if name == "no_embedding":
        return dataclasses.replace(bank, embedding=None)
    tensor = getattr(bank, name).clone()
    flat = tensor.view(-1)
    if tensor.dtype.is_floating_point:
        flat[-1] = 0.125 if flat[-1] != 0.125 else 0.375
    else:
        flat[-1] = (flat[-1] + 1) % bank.num_classes if name != "trace_ids" else flat[-1] + 100
    return dataclasses.replace(bank, **{name: tensor})


def test_digest_of_a_bank_without_features_or_embedding(tmp_path):
    frame = synthetic_bank(num_traces=2, horizon=3, with_embedding=False).to_frame()
    frame = frame.drop(columns=[c for c in frame.columns if c.startswith("feat_")])
    bare = TraceBank.from_parquet(_write(tmp_path, frame, meta={"num_classes": 4}))
    assert bare.features.shape == (2, 3, 0) and bare.embedding is None
    assert len(bare.digest()) == 64


@pytest.mark.parametrize(
    "name",
    [
        "label", "robot_pred", "robot_conf", "cloud_pred", "cloud_conf", "features", "embedding",
        "trace_ids", "feature_names", "num_classes", "distance_scale", "no_embedding",
    ],
)
def test_digest_covers_every_field(name):
    bank = synthetic_bank(num_traces=4, horizon=5, seed=3)
    assert _changed(bank, name).digest() != bank.digest()


_DIGEST_SNIPPET = """
from offbench.envs.synthetic import synthetic_bank
print(synthetic_bank(num_traces=6, horizon=9, seed=11).digest())
"""


@pytest.mark.slow
@pytest.mark.subprocess
def test_digest_is_the_same_in_any_process():
    expected = synthetic_bank(num_traces=6, horizon=9, seed=11).digest()
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _DIGEST_SNIPPET],
            env=dict(os.environ, PYTHONHASHSEED=hash_seed),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for hash_seed in ("0", "777")
    ]
    for proc in procs:
        out, err = proc.communicate(timeout=180)
        assert proc.returncode == 0, err
        assert out.strip() == expected


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_traces": 0}, "num_traces"),
        ({"horizon": 2.0}, "horizon"),
        ({"num_classes": 0}, "num_classes"),
        ({"seed": -1}, "seed"),
        ({"robot_accuracy": 1.5}, "robot_accuracy"),
        ({"segment_mean": 0.0}, "segment_mean"),
        ({"embedding_dim": 0}, "embedding_dim"),
    ],
)
def test_synthetic_bank_refuses_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        synthetic_bank(**kwargs)
