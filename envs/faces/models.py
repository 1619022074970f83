"""The face classifiers: the robot's on-board SVM and the "svm-all" cloud model.

Both are linear SVCs with libsvm's probability estimates (Platt scaling fitted by an internal
5-fold cross-validation, then pairwise coupling), trained the way the published code trained its
robot model. The robot knows only the seen identities, so it is always wrong on an unseen face; the
"svm-all" cloud knows every identity. The default cloud is ground truth instead (``"ground-truth"``:
the published code's human labeller), which needs no model (:data:`CLOUD_MODELS`).

scikit-learn 1.9 deprecates ``SVC(probability=True)`` (removal planned for 1.11). Its recommended
replacement, ``CalibratedClassifierCV``, calibrates one-vs-rest and gives unseen faces a confidence
of about 0.8 instead of the 0.37 measured on the original data, so offbench keeps libsvm's
pairwise-coupled probabilities, silences that one warning and needs ``scikit-learn < 1.11``. How
the robot's confidence depends on its number of training images is in
:mod:`offbench.envs.faces.embeddings` (the calibration).
"""

from __future__ import annotations

import warnings
from typing import Any, Protocol

import numpy as np
import torch
from sklearn.svm import SVC

from offbench.envs.faces.config import CLOUD_MODELS, FaceDataConfig
from offbench.envs.faces.embeddings import FaceEmbeddings
from offbench.envs.faces.seeding import (
    STREAM_CLOUD_SVC,
    STREAM_ROBOT_ROWS,
    STREAM_ROBOT_SVC,
    check_seed,
    random_stream,
    svc_seed,
)

__all__ = ["FaceModel", "RobotModel", "CloudSVM", "CLOUD_MODELS"]


class FaceModel(Protocol):
    """Anything that maps embeddings to ``(prediction, confidence)``."""

    def predict(self, embedding: np.ndarray | torch.Tensor) -> tuple[np.ndarray, np.ndarray]: ...


def _fit_probability_svc(x: np.ndarray, y: np.ndarray, c: float, random_state: int) -> SVC:
    """A linear SVC with libsvm's (Platt + pairwise coupling) probability estimates."""
    try:
        svc = SVC(kernel="linear", C=c, probability=True, random_state=random_state)
    except TypeError as exc:  # scikit-learn >= 1.11 removed the parameter
        raise RuntimeError(
            "offbench's face models need SVC(probability=True), which this scikit-learn no longer "
            "has; install scikit-learn < 1.11"
        ) from exc
    with warnings.catch_warnings():
        # Deprecated in scikit-learn 1.9; its replacement calibrates differently (module docstring).
        warnings.filterwarnings("ignore", message=r".*`probability` parameter", category=FutureWarning)
        svc.fit(x, y)
    return svc


def _as_matrix(embedding: np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(embedding, torch.Tensor):
        embedding = embedding.detach().cpu().numpy()
    x = np.asarray(embedding, dtype=np.float64)
    return x.reshape(1, -1) if x.ndim == 1 else x


class _SVMModel:
    """Shared prediction code of the robot's and the cloud's SVM."""

    svc: SVC

    @property
    def classes(self) -> np.ndarray:
        """The identity ids the SVM knows (``int64``)."""
        return self.svc.classes_.astype(np.int64)

    def predict(self, embedding: np.ndarray | torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Classify embeddings.

        The prediction is the class of largest probability (libsvm's own ``predict`` can disagree
        with its probabilities; taking the argmax keeps the confidence the probability of the
        label output).

        Args:
            embedding: ``[n, dim]`` (or ``[dim]``) array or tensor.

        Returns:
            ``(pred, conf)``: ``[n]`` int64 identity ids and ``[n]`` float32 max probabilities.
        """
        x = _as_matrix(embedding)
        if x.shape[0] == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float32)
        proba = self.svc.predict_proba(x)
        best = proba.argmax(axis=1)
        conf = np.clip(proba[np.arange(len(best)), best], 0.0, 1.0)
        return self.classes[best], conf.astype(np.float32)


class RobotModel(_SVMModel):
    """The robot's on-board face classifier: a linear SVC on train images of the seen identities.

    Its classes are the global identity ids of the seen identities, so it is always wrong on an
    unseen face.

    Args:
        data: the face embeddings.
        train_images: train-split images per seen identity to fit on (all of them if fewer).
        c: the SVC's ``C``.
        seed: picks the images and seeds libsvm's internal cross-validation.

    Attributes:
        svc: the fitted ``sklearn.svm.SVC``.
        train_rows: rows of ``data`` it was fitted on (ascending).
        random_state: the ``random_state`` given to the SVC.
    """

    def __init__(
        self, data: FaceEmbeddings, *, train_images: int = 22, c: float = 1.0, seed: int = 0
    ) -> None:
        seed = check_seed(seed)
        is_int = isinstance(train_images, (int, np.integer)) and not isinstance(train_images, bool)
        if not is_int or train_images < 1:
            raise ValueError(f"train_images must be an integer >= 1, got {train_images!r}")
        rng = random_stream(seed, STREAM_ROBOT_ROWS)
        rows = []
        pool = data.rows("train", seen=True)
        for k in np.unique(data.identity[pool]):
            own = pool[data.identity[pool] == k]
            if len(own) > train_images:
                own = rng.choice(own, int(train_images), replace=False)
            rows.append(own)
        if len(rows) < 2:
            raise ValueError(
                f"the robot's SVM needs at least two seen identities with train images, got {len(rows)}"
            )
        self.train_rows = np.sort(np.concatenate(rows))
        self.train_images = int(train_images)
        self.c = float(c)
        self.seed = seed
        self.random_state = svc_seed(seed, STREAM_ROBOT_SVC)
        self.svc = _fit_probability_svc(
            data.embedding[self.train_rows], data.identity[self.train_rows], self.c, self.random_state
        )

    @classmethod
    def from_config(cls, data: FaceEmbeddings, cfg: FaceDataConfig) -> RobotModel:
        """The robot model with the config's training parameters."""
        return cls(data, train_images=cfg.robot_train_images, c=cfg.svm_c, seed=cfg.seed)

    def describe(self) -> dict[str, Any]:
        """JSON-serialisable parameters (for provenance)."""
        return {
            "model": "SVC(kernel='linear', probability=True)",
            "train_images": self.train_images,
            "num_train": int(len(self.train_rows)),
            "C": self.c,
            "seed": self.seed,
            "random_state": self.random_state,
        }


class CloudSVM(_SVMModel):
    """The "svm-all" cloud model: a linear SVC with probabilities on every train-split image.

    Args:
        data: the face embeddings (needs train images of at least two identities).
        c: the SVC's ``C``.
        seed: seeds libsvm's internal cross-validation.
    """

    def __init__(self, data: FaceEmbeddings, *, c: float = 1.0, seed: int = 0) -> None:
        seed = check_seed(seed)
        rows = data.rows("train")
        if len(np.unique(data.identity[rows])) < 2:
            raise ValueError("the cloud SVM needs train images of at least two identities")
        self.train_rows = rows
        self.c = float(c)
        self.seed = seed
        self.random_state = svc_seed(seed, STREAM_CLOUD_SVC)
        self.svc = _fit_probability_svc(
            data.embedding[rows], data.identity[rows], self.c, self.random_state
        )

    def describe(self) -> dict[str, Any]:
        """JSON-serialisable parameters (for provenance)."""
        return {
            "model": "SVC(kernel='linear', probability=True)",
            "num_train": int(len(self.train_rows)),
            "C": self.c,
            "seed": self.seed,
            "random_state": self.random_state,
        }
