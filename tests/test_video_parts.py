"""The pure parts of the video scenario (numpy and pandas only: these run without the video extra)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import offbench
from offbench.envs.traces import TraceBank
from offbench.envs.video.bank import (
    FEATURE_NAMES,
    SplitLayout,
    TraceCutting,
    assemble_bank,
    frame_splits,
    split_rows,
    step_payload_bytes,
)
from offbench.envs.video.calibration import ScoreCalibration
from offbench.envs.video.frames import (
    THUMBNAIL_SHAPE,
    area_resize,
    box_height_fraction,
    brightness,
    frame_difference,
    sharpness,
    thumbnail,
)
from offbench.envs.video.labels import LabelFileError, ground_truth, read_labels, vote


# ----------------------------------------------------------------------------- frames
def test_area_resize_averages_each_area():
    image = np.arange(16, dtype=np.float64).reshape(4, 4)
    assert np.allclose(area_resize(image, (2, 2)), [[2.5, 4.5], [10.5, 12.5]])
    with pytest.raises(ValueError, match="smaller"):
        area_resize(image, (8, 8))


def test_frame_difference_sees_cuts_not_noise():
    scene = np.tile(np.linspace(0, 255, 176), (144, 1)).astype(np.uint8)
    other = 255 - scene  # another view: the same ramp the other way round
    shifted = np.clip(scene.astype(int) + 2, 0, 255).astype(np.uint8)
    a, b, c = thumbnail(scene), thumbnail(shifted), thumbnail(other)
    assert a.shape == THUMBNAIL_SHAPE
    assert frame_difference(a, None) == 0.0
    small, cut = frame_difference(b, a), frame_difference(c, a)
    assert 0.0 < small < 0.05 and cut > 10 * small and cut <= 1.0


def test_sharpness_brightness_and_box_size():
    rng = np.random.default_rng(1)
    crisp = rng.integers(0, 256, size=(64, 64)).astype(np.uint8)
    blurred = np.full((64, 64), 128, dtype=np.uint8)
    assert sharpness(crisp) > 0.8 and sharpness(blurred) == 0.0
    assert brightness(blurred) == pytest.approx(128 / 255)
    assert box_height_fraction(np.array([[0, 0, 10, 36], [5, 5, 20, 72]]), 288) == pytest.approx(0.25)
    assert box_height_fraction(np.zeros((0, 4)), 288) == 0.0


# ----------------------------------------------------------------------------- labels
def test_vote_takes_the_majority_and_flags_disagreement():
    label, unanimous = vote(np.array([[1, 1, 1], [0, 1, 1], [2, 0, 0], [0, 1, 2]]))
    assert label.tolist() == [1, 1, 0, 0] and unanimous.tolist() == [True, False, False, False]


def test_hand_labels_win_over_the_vote(tmp_path):
    path = tmp_path / "labels.csv"
    path.write_text("clip,frame,label,note\nc,1,0,a reflection\nc,2,3,three faces\n")
    labels = read_labels(path)
    assert labels["label"].tolist() == [0, 2]  # a count of 3 is the class 2+
    frames = pd.DataFrame({"clip": ["c"] * 3, "frame": [0, 1, 2], "a": [1, 1, 2], "b": [1, 0, 2], "c": [1, 1, 1]})
    truth = ground_truth(frames, ["a", "b", "c"], labels)
    assert truth["label"].tolist() == [1, 0, 2]
    assert truth["label_source"].tolist() == ["unanimous", "hand", "hand"]
    unchecked = ground_truth(frames, ["a", "b", "c"])
    assert unchecked["label_source"].tolist() == ["unanimous", "majority", "majority"]


@pytest.mark.parametrize(
    "text, message",
    [
        ("clip,frame\nc,1\n", "missing column 'label'"),
        ("clip,frame,label\nc,1,x\n", "column 'label' must hold non-negative integers"),
        ("clip,frame,label\nc,-1,0\n", "column 'frame'"),
        ("clip,frame,label\nc,1,0\nc,1,1\n", "labelled twice"),
    ],
)
def test_bad_labels_files_fail_with_one_line(tmp_path, text, message):
    path = tmp_path / "labels.csv"
    path.write_text(text)
    with pytest.raises(LabelFileError, match=message):
        read_labels(path)
    with pytest.raises(LabelFileError, match="not found"):
        read_labels(tmp_path / "missing.csv")


# ------------------------------------------------------------------------ calibration
def test_calibration_orders_confidence_by_score():
    rng = np.random.default_rng(2)
    found = rng.random(2000) < 0.5
    score = np.where(found, rng.random(2000) * 10, 0.0)
    # Ground truth: a face is likelier the higher the score; nothing found is right 80% of the time.
    has_face = np.where(found, rng.random(2000) < score / 10, rng.random(2000) < 0.2)
    calib = ScoreCalibration.fit(found, score, has_face)
    p = calib.face_probability(np.array([False, True, True]), np.array([0.0, 1.0, 9.0]))
    assert p[0] == pytest.approx(0.2, abs=0.04) and p[1] < 0.35 and p[2] > 0.75
    conf = calib.confidence(np.array([0, 1]), np.array([False, True]), np.array([0.0, 9.0]))
    assert conf[0] == pytest.approx(1 - p[0]) and conf[1] == pytest.approx(p[2], abs=1e-6)
    again = ScoreCalibration.fit(found, score, has_face)
    assert again.coef == calib.coef


# ------------------------------------------------------------------------------- bank
def synthetic_frames(seed: int = 0) -> pd.DataFrame:
    """A frames table like the analysis writes: two clips, faces in runs, a noisy robot."""
    rng = np.random.default_rng(seed)
    rows = []
    for clip, frames in (("alpha", 150), ("beta", 120)):
        base = rng.integers(0, 256, size=THUMBNAIL_SHAPE)
        faces = (np.arange(frames) // 17) % 3 == 1
        for frame in range(frames):
            thumb = np.clip(base + rng.integers(-3, 4, size=THUMBNAIL_SHAPE) + 40 * faces[frame], 0, 255)
            robot_found = faces[frame] if rng.random() < 0.7 else not faces[frame]
            rows.append(
                {
                    "clip": clip,
                    "frame": frame,
                    "label": int(faces[frame]),
                    "payload_bytes": 1000 + frame,
                    "thumb": thumb.astype(np.uint8).tobytes(),
                    "sharpness": rng.random(),
                    "brightness": rng.random(),
                    "trigger_conf": float(faces[frame]) * rng.random(),
                    "trigger_box": 0.2 * faces[frame],
                    "haar_count": int(robot_found),
                    "haar_score": 5.0 * robot_found,
                    "dlib_cnn_count": int(faces[frame]),
                    "dlib_cnn_score": 1.0 * faces[frame],
                }
            )
    return pd.DataFrame(rows)


SMALL_CUTTING = TraceCutting(horizon=20, sizes={"train": 12, "val": 6, "test": 6}, segment=(4, 10), seed=3)


def test_frame_splits_leave_guard_gaps():
    layout = SplitLayout(block=10, guard=2, pattern=("train", "val", "train", "test"))
    splits = frame_splits(45, layout)
    assert list(splits[:10]) == ["", "", *["train"] * 6, "", ""]
    assert list(splits[30:40]) == ["", "", *["test"] * 6, "", ""]
    assert list(splits[40:45]) == ["", "", "train", "", ""]  # a short last block
    with pytest.raises(ValueError, match="guard"):
        SplitLayout(block=4, guard=2)


def test_bank_splits_are_disjoint_frame_ranges_with_guards():
    layout = SplitLayout(block=20, guard=2)
    bank = assemble_bank(synthetic_frames(), layout=layout, cutting=SMALL_CUTTING)
    prov = bank.provenance
    assert {k: len(v) for k, v in prov["splits"].items()} == {"train": 12, "val": 6, "test": 6}
    used: dict[str, dict[str, set[int]]] = {}
    for split, ids in prov["splits"].items():
        for trace_id in ids:
            segments = prov["traces"][trace_id]
            assert sum(length for _, _, length in segments) == bank.horizon
            for clip_index, first, length in segments:
                frames = set(range(first, first + length))
                used.setdefault(split, {}).setdefault(prov["clip_order"][clip_index], set()).update(frames)
    for clip in prov["clip_order"]:
        test = used["test"].get(clip, set())
        others = used["train"].get(clip, set()) | used["val"].get(clip, set())
        assert test and not test & others
        # Every test frame is more than 2 * guard frames from any train or val frame.
        assert min(abs(a - b) for a in test for b in others) > 2 * layout.guard
    assert bank.feature_names == FEATURE_NAMES
    assert float(bank.features.min()) >= 0.0 and float(bank.features.max()) <= 1.0
    # Frame differences are 0 at t = 0 and jump at the cuts between segments.
    assert torch.all(bank.features[:, 0, 0] == 0)
    assert torch.allclose(bank.embedding.norm(dim=-1), torch.ones(bank.num_traces, bank.horizon), atol=1e-4)


def test_bank_is_reproducible_and_labels_follow_the_frames():
    a = assemble_bank(synthetic_frames(), cutting=SMALL_CUTTING, layout=SplitLayout(block=20, guard=2))
    b = assemble_bank(synthetic_frames(), cutting=SMALL_CUTTING, layout=SplitLayout(block=20, guard=2))
    for name in ("label", "robot_pred", "robot_conf", "cloud_pred", "features", "embedding"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    frames = synthetic_frames().set_index(["clip", "frame"])
    prov = a.provenance
    clip_index, first, length = prov["traces"][0][0]
    clip = prov["clip_order"][clip_index]
    expected = frames.loc[[(clip, f) for f in range(first, first + length)], "label"].to_numpy()
    assert a.label[0, :length].tolist() == expected.tolist()
    payload = step_payload_bytes(a)
    assert payload[0, :length].tolist() == [1000 + f for f in range(first, first + length)]


def test_statistics_are_recorded_and_the_robot_is_worse_than_the_cloud():
    bank = assemble_bank(synthetic_frames(), cutting=SMALL_CUTTING, layout=SplitLayout(block=20, guard=2))
    stats = bank.provenance["statistics"]["test"]
    rows = split_rows(bank, "test")
    assert stats["cloud_accuracy"] == 1.0
    recomputed = float((bank.robot_pred[rows] == bank.label[rows]).float().mean())
    assert stats["robot_accuracy"] == pytest.approx(recomputed) and 0.5 < recomputed < 0.9
    assert sum(stats["class_share"]) == pytest.approx(1.0)
    assert stats["robot_confidence_when_right"] > stats["robot_confidence_when_wrong"]


def test_bad_cutting_and_unknown_clip_weights_are_refused():
    with pytest.raises(ValueError, match="segment"):
        TraceCutting(segment=(5, 2))
    with pytest.raises(ValueError, match="clip_weights name clips"):
        assemble_bank(synthetic_frames(), cutting=TraceCutting(horizon=20, clip_weights={"gamma": 1.0}))


def test_a_users_bank_replays_with_its_splits(tmp_path):
    bank = assemble_bank(synthetic_frames(), cutting=SMALL_CUTTING, layout=SplitLayout(block=20, guard=2))
    path = bank.to_parquet(tmp_path / "mine.parquet")
    test = offbench.make_env("Video-v0", traces=str(path), split="test", num_envs=3)
    val = offbench.make_env("Video-v0", traces=str(path), split="val")
    assert test.bank.num_traces == 6 and val.bank.num_traces == 6
    assert set(test.bank.trace_ids.tolist()) == set(bank.provenance["splits"]["test"])
    assert torch.equal(test.bank.payload_bytes, step_payload_bytes(test.bank).double())
    check_env_specs(test)
    # A plain traces file without a split record replays for test, with a warning for the others.
    first = TraceBank.from_parquet(path)
    plain = TraceBank(**{f: getattr(first, f)[:2] for f in ("label", "robot_pred", "robot_conf", "cloud_pred",
                                                           "cloud_conf", "features")},
                      feature_names=first.feature_names, num_classes=first.num_classes)
    plain_path = plain.to_parquet(tmp_path / "plain.parquet")
    assert offbench.make_env("Video-v0", traces=str(plain_path)).bank.num_traces == 2
    with pytest.warns(UserWarning, match="no '\\{split\\}' placeholder"):
        offbench.make_env("Video-v0", traces=str(plain_path), split="val")


def test_options_are_checked_before_anything_is_built(tmp_path):
    with pytest.raises(ValueError, match="has no option 'rewards'; did you mean reward"):
        offbench.make_env("Video-v0", rewards="paper-text")
    with pytest.raises(ValueError, match="'budget_fracs'"):
        offbench.make_env("Video-v0", budget_fracs=[0.0, 0.5])
    with pytest.raises(ValueError, match="not found"):
        offbench.make_env("Video-v0", traces=str(tmp_path / "missing.parquet"))
