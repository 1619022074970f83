"""Tests of the synthetic face data, the robot's SVM and the face trace banks."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch

from offbench.envs.faces import (
    CloudSVM,
    FaceDataConfig,
    FaceEmbeddings,
    RobotModel,
    build_face_banks,
    build_face_data,
    generate_face_embeddings,
    generate_face_traces,
    load_face_embeddings,
    sample_face_streams,
)
from offbench.envs.traces import SPLITS, TraceBank


@pytest.fixture(scope="module")
def faces() -> tuple[FaceEmbeddings, RobotModel]:
    cfg = FaceDataConfig()
    data = generate_face_embeddings(cfg)
    return data, RobotModel.from_config(data, cfg)


@pytest.fixture(scope="module")
def train_bank(faces) -> TraceBank:
    data, robot = faces
    return generate_face_traces(data, robot, split="train", num_traces=2000, seed=0)


@pytest.fixture(scope="module")
def train_streams(faces):
    data, _ = faces
    return sample_face_streams(data, split="train", num_traces=2000, seed=0)


def _pair_distances(data: FaceEmbeddings) -> tuple[np.ndarray, np.ndarray]:
    e = data.embedding.astype(np.float64)
    dist = 2.0 - 2.0 * e @ e.T
    i, j = np.triu_indices(data.num_images, 1)
    same = data.identity[i] == data.identity[j]
    return dist[i, j][same], dist[i, j][~same]


# ----------------------------------------------------------------------------------- embeddings
def test_embeddings_layout(faces) -> None:
    data, _ = faces
    cfg = FaceDataConfig()
    assert data.embedding.shape == (cfg.num_identities * cfg.images_per_identity, cfg.dim)
    assert data.embedding.dtype == np.float32
    assert data.identity.dtype == np.int64
    np.testing.assert_allclose(np.linalg.norm(data.embedding, axis=1), 1.0, atol=1e-5)
    assert set(data.split) == {"train", "test"}
    for k in range(cfg.num_identities):
        own = data.identity == k
        assert (data.split[own] == "train").sum() == cfg.train_images_per_identity
        assert data.seen[own].all() == (k < cfg.num_seen)
        assert data.seen[own].any() == (k < cfg.num_seen)


def test_distance_calibration(faces) -> None:
    within, between = _pair_distances(faces[0])
    # Measured on the original FaceNet data: within mean 0.43 (median 0.37), between mean 1.69
    # (median 1.77).
    assert abs(within.mean() - 0.43) < 0.05
    assert abs(between.mean() - 1.69) < 0.05
    assert abs(np.median(within) - 0.37) < 0.05
    assert abs(np.median(between) - 1.77) < 0.07
    # Skews as in the reference: within right-skewed, between left-skewed.
    assert np.median(within) < within.mean()
    assert np.median(between) > between.mean()


def test_robot_calibration(faces) -> None:
    data, robot = faces
    pred, conf = robot.predict(data.embedding)
    assert pred.dtype == np.int64 and conf.dtype == np.float32
    assert sorted(robot.classes.tolist()) == list(range(FaceDataConfig().num_seen))
    correct = pred == data.identity
    train_seen = data.seen & (data.split == "train")
    test_seen = data.seen & (data.split == "test")
    assert correct[train_seen].mean() >= 0.99
    assert correct[test_seen].mean() >= 0.97
    assert correct[~data.seen].sum() == 0
    # Measured on the original data: confidence on seen 0.79 +- 0.10, on unseen 0.37 +- 0.09.
    assert abs(conf[data.seen].mean() - 0.79) < 0.05
    assert abs(conf[~data.seen].mean() - 0.37) < 0.05
    assert conf[data.seen].mean() > conf[~data.seen].mean() + 0.3


def test_robot_accepts_tensors_and_single_rows(faces) -> None:
    data, robot = faces
    pred, conf = robot.predict(data.embedding[:5])
    pred_t, conf_t = robot.predict(torch.from_numpy(data.embedding[:5]))
    np.testing.assert_array_equal(pred, pred_t)
    np.testing.assert_array_equal(conf, conf_t)
    one_pred, one_conf = robot.predict(data.embedding[0])
    assert one_pred.shape == (1,) and one_pred[0] == pred[0] and one_conf[0] == conf[0]


def test_robot_trains_on_requested_train_images(faces) -> None:
    data, robot = faces
    cfg = FaceDataConfig()
    assert len(robot.train_rows) == cfg.num_seen * cfg.robot_train_images
    assert (data.split[robot.train_rows] == "train").all()
    assert data.seen[robot.train_rows].all()


def test_embeddings_and_robot_deterministic() -> None:
    cfg = FaceDataConfig()
    a, b = generate_face_embeddings(cfg), generate_face_embeddings(cfg)
    np.testing.assert_array_equal(a.embedding, b.embedding)
    ra, rb = RobotModel.from_config(a, cfg), RobotModel.from_config(b, cfg)
    np.testing.assert_array_equal(ra.predict(a.embedding)[1], rb.predict(b.embedding)[1])
    other = generate_face_embeddings(FaceDataConfig(seed=1))
    assert not np.array_equal(a.embedding, other.embedding)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"num_identities": 1}, "num_identities"),
        ({"num_seen": 1}, "num_seen"),
        ({"num_seen": 13}, "num_seen"),
        ({"train_images_per_identity": 48}, "train_images_per_identity"),
        ({"robot_train_images": 0}, "robot_train_images"),
        ({"seed": -1}, "seed"),
        ({"noise_weight": -0.1}, "noise_weight"),
        ({"svm_c": 0.0}, "svm_c"),
        ({"lookalike_seen": (0.5, 0.2)}, "lookalike_seen"),
        ({"dim": 2.5}, "dim"),
    ],
)
def test_config_validation(kwargs, name) -> None:
    with pytest.raises(ValueError, match=name):
        FaceDataConfig(**kwargs)


def test_config_is_hashable() -> None:
    from_list = FaceDataConfig(lookalike_seen=[0.0, 0.5])
    assert hash(from_list) == hash(FaceDataConfig(lookalike_seen=(0.0, 0.5)))
    assert from_list == FaceDataConfig(lookalike_seen=(0.0, 0.5))


# ---------------------------------------------------------------------------------------- traces
def test_trace_bank_layout(faces, train_bank) -> None:
    data, _ = faces
    bank = train_bank
    assert bank.label.shape == (2000, 80)
    assert bank.features.shape == (2000, 80, 1) and bank.feature_names == ("frame_diff",)
    assert bank.embedding.shape == (2000, 80, data.dim) and bank.embedding.dtype == torch.float32
    assert bank.num_classes == data.num_identities
    assert bank.distance_scale == 4.0
    assert torch.equal(bank.trace_ids, torch.arange(2000))
    assert bank.label.dtype == torch.int64 and bank.robot_conf.dtype == torch.float32
    # Oracle cloud: the label, with certainty.
    assert torch.equal(bank.cloud_pred, bank.label)
    assert torch.all(bank.cloud_conf == 1.0)
    prov = bank.provenance
    assert prov["generator"] == "offbench.faces" and prov["version"] == 1
    assert prov["seed"] == 0 and prov["split"] == "train" and prov["refresh_every"] == 3


def test_frame_diff_is_scaled_step_distance(train_bank) -> None:
    e = train_bank.embedding[:300].double()
    expected = ((e[:, 1:] - e[:, :-1]) ** 2).sum(-1) / 4.0
    frame_diff = train_bank.features[:300, :, 0]
    assert torch.all(frame_diff[:, 0] == 0)
    torch.testing.assert_close(frame_diff[:, 1:].double(), expected, atol=1e-5, rtol=0)
    assert float(frame_diff.min()) >= 0.0 and float(frame_diff.max()) <= 1.0


def test_streams_match_bank(faces, train_bank, train_streams) -> None:
    data, robot = faces
    np.testing.assert_array_equal(train_streams.identity, train_bank.label.numpy())
    shown = data.embedding[train_streams.image[:300]]
    np.testing.assert_array_equal(shown, train_bank.embedding[:300].numpy())
    pred, conf = robot.predict(data.embedding)
    np.testing.assert_array_equal(pred[train_streams.image], train_bank.robot_pred.numpy())
    np.testing.assert_array_equal(train_streams.seen, data.seen[train_streams.image])


def test_segment_statistics(train_streams) -> None:
    starts = train_streams.segment_start
    assert starts[:, 0].all()
    # Complete segments (start to next start) of Poisson(7) + 1 lengths: mean 8.
    lengths = np.concatenate([np.diff(np.flatnonzero(row)) for row in starts])
    assert abs(lengths.mean() - 8.0) < 0.3
    assert lengths.min() >= 1
    assert abs(train_streams.seen.mean() - 0.6) < 0.03
    # Identity is constant within a segment.
    same_segment = ~starts[:, 1:]
    assert (train_streams.identity[:, 1:] == train_streams.identity[:, :-1])[same_segment].all()
    # Both groups appear, and unseen identities uniformly (ids 10 and 11 by default).
    unseen_ids = train_streams.identity[~train_streams.seen]
    assert set(np.unique(unseen_ids).tolist()) == {10, 11}


def test_image_refresh_every_three_steps(train_bank, train_streams) -> None:
    starts, refresh = train_streams.segment_start, train_streams.refresh
    # Refresh steps are exactly the segment starts plus every third step after them.
    offset = np.zeros(starts.shape, dtype=np.int64)
    for t in range(1, starts.shape[1]):
        offset[:, t] = np.where(starts[:, t], 0, offset[:, t - 1] + 1)
    np.testing.assert_array_equal(refresh, offset % 3 == 0)
    # The image (and so the embedding) changes only at refresh steps.
    e = train_bank.embedding
    changed = (e[:, 1:] != e[:, :-1]).any(-1).numpy()
    assert not changed[~refresh[:, 1:]].any()
    assert (train_streams.image[:, 1:] == train_streams.image[:, :-1])[~refresh[:, 1:]].all()
    # With replacement a refresh may redraw the same image, but mostly it is a new one.
    assert changed[refresh[:, 1:]].mean() > 0.9


def test_splits_use_disjoint_images(faces) -> None:
    data, _ = faces
    for split, image_split in (("train", "train"), ("val", "train"), ("test", "test")):
        streams = sample_face_streams(data, split=split, num_traces=300, seed=3)
        assert (data.split[streams.image] == image_split).all()
    test_images = set(sample_face_streams(data, split="test", num_traces=300).image.ravel().tolist())
    train_images = set(sample_face_streams(data, split="train", num_traces=300).image.ravel().tolist())
    assert not test_images & train_images


def test_traces_deterministic_and_split_specific(faces) -> None:
    data, robot = faces
    a = generate_face_traces(data, robot, split="val", num_traces=50, seed=7)
    b = generate_face_traces(data, robot, split="val", num_traces=50, seed=7)
    for name in ("label", "robot_pred", "robot_conf", "features", "embedding"):
        assert torch.equal(getattr(a, name), getattr(b, name))
    train = generate_face_traces(data, robot, split="train", num_traces=50, seed=7)
    other_seed = generate_face_traces(data, robot, split="val", num_traces=50, seed=8)
    assert not torch.equal(a.label, train.label)
    assert not torch.equal(a.label, other_seed.label)


_CHECKSUM_SNIPPET = """
import hashlib
from offbench.envs.faces import build_face_banks
banks = build_face_banks(splits={"train": 40, "test": 20}, seed=5)
h = hashlib.sha256()
for name, bank in banks.items():
    for t in (bank.label, bank.robot_pred, bank.robot_conf, bank.features, bank.embedding):
        h.update(name.encode()); h.update(t.contiguous().numpy().tobytes())
print(h.hexdigest())
"""


@pytest.mark.slow
@pytest.mark.subprocess
def test_traces_identical_across_processes_and_hash_seeds() -> None:
    # Two fresh interpreters with different hash seeds, run side by side (imports dominate).
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _CHECKSUM_SNIPPET],
            env=dict(os.environ, PYTHONHASHSEED=hash_seed),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for hash_seed in ("1", "4242")
    ]
    banks = build_face_banks(splits={"train": 40, "test": 20}, seed=5)
    h = hashlib.sha256()
    for name, bank in banks.items():
        for t in (bank.label, bank.robot_pred, bank.robot_conf, bank.features, bank.embedding):
            h.update(name.encode())
            h.update(t.contiguous().numpy().tobytes())
    for proc in procs:
        out, err = proc.communicate(timeout=180)
        assert proc.returncode == 0, err
        assert out.strip() == h.hexdigest()


def test_svm_all_cloud(faces) -> None:
    data, robot = faces
    cloud = CloudSVM(data, seed=0)
    assert isinstance(cloud, CloudSVM)
    assert sorted(cloud.classes.tolist()) == list(range(data.num_identities))
    bank = generate_face_traces(
        data, robot, split="test", num_traces=100, cloud="svm-all", cloud_model=cloud
    )
    assert (bank.cloud_pred == bank.label).float().mean() > 0.97
    assert float(bank.cloud_conf.max()) < 1.0
    # Unseen faces: the robot is always wrong, the cloud knows them.
    seen = torch.from_numpy(data.identity_seen)[bank.label]
    assert not (bank.robot_pred == bank.label)[~seen].any()
    assert bank.provenance["cloud"] == "svm-all"
    # Without a model the same cloud is fitted on the fly.
    again = generate_face_traces(data, robot, split="test", num_traces=100, cloud="svm-all")
    assert torch.equal(again.cloud_conf, bank.cloud_conf)


def test_bank_parquet_round_trip(faces, tmp_path) -> None:
    data, robot = faces
    bank = generate_face_traces(data, robot, split="test", num_traces=5)
    back = TraceBank.from_parquet(bank.to_parquet(tmp_path / "faces.parquet"))
    assert torch.equal(back.label, bank.label)
    assert torch.equal(back.embedding, bank.embedding)
    assert back.provenance["generator"] == "offbench.faces"


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"split": "validation"}, "split"),
        ({"num_traces": 0}, "num_traces"),
        ({"horizon": 0}, "horizon"),
        ({"p_seen": 1.5}, "p_seen"),
        ({"refresh_every": 0}, "refresh_every"),
        ({"seed": -3}, "seed"),
        ({"cloud": "human"}, "cloud"),
    ],
)
def test_trace_argument_errors(faces, kwargs, match) -> None:
    data, robot = faces
    args = {"split": "train", "num_traces": 3} | kwargs
    with pytest.raises(ValueError, match=match):
        generate_face_traces(data, robot, **args)


def test_cloud_model_needs_svm_all(faces) -> None:
    data, robot = faces
    with pytest.raises(ValueError, match="svm-all"):
        generate_face_traces(data, robot, split="train", num_traces=2, cloud_model=robot)


# -------------------------------------------------------------------------------- build / cache
def test_build_face_banks_default_and_cached() -> None:
    banks = build_face_banks()
    assert tuple(banks) == SPLITS
    assert [b.num_traces for b in banks.values()] == [2000, 100, 100]
    again = build_face_banks()
    assert again is not banks and all(again[k] is banks[k] for k in banks)
    data, robot = build_face_data()
    assert build_face_data() == (data, robot)
    with pytest.raises(ValueError, match="splits"):
        build_face_banks(splits={"holdout": 3})


# ------------------------------------------------------------------------------------ user files
def _small_embeddings() -> FaceEmbeddings:
    cfg = FaceDataConfig(num_identities=4, num_seen=3, dim=16, images_per_identity=10,
                         train_images_per_identity=5, robot_train_images=5, seed=3)
    return generate_face_embeddings(cfg)


def test_user_parquet_round_trip_and_traces(tmp_path) -> None:
    data = _small_embeddings()
    path = data.to_parquet(tmp_path / "faces.parquet")
    loaded = load_face_embeddings(path)
    np.testing.assert_array_equal(loaded.identity, data.identity)
    np.testing.assert_array_equal(loaded.split, data.split)
    np.testing.assert_array_equal(loaded.seen, data.seen)
    np.testing.assert_allclose(loaded.embedding, data.embedding, atol=1e-6)
    assert loaded.source["kind"] == "file"

    cfg = FaceDataConfig(robot_train_images=4)
    banks = build_face_banks(cfg, splits={"train": 20, "test": 10}, horizon=30, embeddings_path=path)
    test_bank = banks["test"]
    assert test_bank.num_classes == 4 and test_bank.embedding.shape == (10, 30, 16)
    assert test_bank.provenance["data"]["kind"] == "file"
    _, robot = build_face_data(cfg, embeddings_path=path)
    assert len(robot.train_rows) == 3 * 4
    test_rows = set(np.flatnonzero(loaded.split == "test").tolist())
    streams = sample_face_streams(loaded, split="test", num_traces=10, horizon=30)
    assert set(streams.image.ravel().tolist()) <= test_rows


def test_embeddings_file_is_written_atomically(tmp_path, monkeypatch) -> None:
    data = _small_embeddings()
    path = data.to_parquet(tmp_path / "faces.parquet")
    before = path.read_bytes()
    with pytest.raises(ValueError, match="is a directory"):
        data.to_parquet(tmp_path)

    def torn_write(table, where, **kwargs):
        with open(where, "wb") as handle:
            handle.write(b"PAR1 half a file")
        raise OSError("disk full")

    monkeypatch.setattr("pyarrow.parquet.write_table", torn_write)
    with pytest.raises(OSError, match="disk full"):
        data.to_parquet(path)
    # The old file is intact and no temporary file is left behind.
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["faces.parquet"]


def test_user_csv_with_emb_columns_and_names(tmp_path) -> None:
    data = _small_embeddings()
    names = np.array(["ada", "bob", "cy", "dee"])
    frame = pd.DataFrame({"identity": names[data.identity], "split": data.split, "seen": data.seen})
    scaled = data.embedding * 3.0  # not unit norm: the loader re-normalises
    for i in range(data.dim):
        frame[f"emb_{i}"] = scaled[:, i]
    frame.to_csv(tmp_path / "faces.csv", index=False)
    loaded = load_face_embeddings(tmp_path / "faces.csv")
    assert loaded.identity_names == ("ada", "bob", "cy", "dee")
    np.testing.assert_array_equal(loaded.identity, data.identity)
    np.testing.assert_allclose(loaded.embedding, data.embedding, atol=1e-5)

    # A list column written to CSV becomes text; that is read too.
    listed = data.to_frame()
    listed["embedding"] = [str(v.tolist()) for v in data.embedding]
    listed.to_csv(tmp_path / "listed.csv", index=False)
    from_text = load_face_embeddings(tmp_path / "listed.csv")
    np.testing.assert_allclose(from_text.embedding, data.embedding, atol=1e-5)


def _write(frame: pd.DataFrame, path) -> str:
    frame.to_parquet(path)
    return str(path)


@pytest.mark.parametrize("column", ["identity", "split", "seen", "embedding"])
def test_user_file_missing_column(tmp_path, column) -> None:
    frame = _small_embeddings().to_frame().drop(columns=[column])
    with pytest.raises(ValueError, match=f"missing column '{column}'"):
        load_face_embeddings(_write(frame, tmp_path / "bad.parquet"))


def test_user_file_bad_values(tmp_path) -> None:
    base = _small_embeddings().to_frame()

    bad_split = base.copy()
    bad_split.loc[0, "split"] = "validation"
    with pytest.raises(ValueError, match="split.*validation"):
        load_face_embeddings(_write(bad_split, tmp_path / "split.parquet"))

    mixed_seen = base.copy()
    mixed_seen.loc[0, "seen"] = not bool(mixed_seen.loc[0, "seen"])
    with pytest.raises(ValueError, match="seen must be constant per identity"):
        load_face_embeddings(_write(mixed_seen, tmp_path / "seen.parquet"))

    no_seen_train = base.copy()
    no_seen_train["seen"] = False
    with pytest.raises(ValueError, match="at least one seen identity"):
        load_face_embeddings(_write(no_seen_train, tmp_path / "noseen.parquet"))

    zero = base.copy()
    zero.at[2, "embedding"] = np.zeros(16, dtype=np.float32)
    with pytest.raises(ValueError, match="zero"):
        load_face_embeddings(_write(zero, tmp_path / "zero.parquet"))

    (tmp_path / "faces.json").write_text("[]")
    with pytest.raises(ValueError, match="unknown file type"):
        load_face_embeddings(tmp_path / "faces.json")
    with pytest.raises(ValueError, match="not found"):
        load_face_embeddings(tmp_path / "absent.parquet")
