"""The robot's and the cloud's scan classifiers (real scikit-learn models).

* **Robot**: a multinomial logistic regression on the robot's five geometric features of its
  downsampled scan (:func:`~offbench.envs.lidar.features.robot_features`), standardised first:
  30 weights, a dot product per class per scan, small enough for any robot.
* **Cloud**: a histogram gradient-boosted tree ensemble (200 rounds of 31-leaf trees per class)
  on the 31 features of the full scan (:func:`~offbench.envs.lidar.features.cloud_features`).

Both are fitted on the ``fit`` drives only, which no trace of the ``train``, ``val`` or ``test``
splits comes from. A model's prediction is the class of largest probability and its confidence
that probability. Fitting runs on one thread (``threadpoolctl``), so the models are the same on
any machine load and any core count.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pandas as pd
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from threadpoolctl import threadpool_limits

from offbench.envs.lidar.world import CLASS_NAMES

__all__ = ["ModelConfig", "ScanClassifier", "fit_robot_model", "fit_cloud_model"]


@dataclass(frozen=True)
class ModelConfig:
    """Hyperparameters of the two classifiers.

    Attributes:
        robot_c: inverse L2 strength of the robot's logistic regression.
        cloud_rounds: boosting rounds of the cloud's ensemble.
        cloud_learning_rate: its learning rate.
        cloud_leaves: leaves per tree.
    """

    robot_c: float = 1.0
    cloud_rounds: int = 200
    cloud_learning_rate: float = 0.1
    cloud_leaves: int = 31

    def __post_init__(self) -> None:
        if self.robot_c <= 0 or self.cloud_learning_rate <= 0:
            raise ValueError("robot_c and cloud_learning_rate must be > 0")
        if self.cloud_rounds < 1 or self.cloud_leaves < 2:
            raise ValueError("cloud_rounds must be >= 1 and cloud_leaves >= 2")

    def to_dict(self) -> dict:
        """Plain-dict form (cache keys, provenance)."""
        return asdict(self)


class ScanClassifier:
    """A fitted classifier over named feature columns of a scan table.

    Args:
        estimator: a fitted scikit-learn classifier with ``predict_proba``.
        columns: the scan table columns it reads, in order.
        name: ``"robot"`` or ``"cloud"`` (for metadata).
    """

    def __init__(self, estimator: Any, columns: list[str], name: str) -> None:
        self.estimator = estimator
        self.columns = list(columns)
        self.name = name

    def predict(self, table: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
        """Prediction and confidence per row: the most probable class and its probability.

        Returns:
            ``(pred int64 [N], conf float32 [N])``; classes the fit data lacked get probability 0.
        """
        with threadpool_limits(1):
            proba = self.estimator.predict_proba(table[self.columns].to_numpy(np.float64))
        full = np.zeros((len(table), len(CLASS_NAMES)))
        full[:, np.asarray(self.estimator.classes_, dtype=np.int64)] = proba
        pred = full.argmax(axis=1).astype(np.int64)
        conf = full[np.arange(len(table)), pred].astype(np.float32)
        return pred, np.clip(conf, 0.0, 1.0)

    def describe(self) -> dict[str, Any]:
        """What the model is (for provenance)."""
        return {"name": self.name, "estimator": repr(self.estimator), "features": self.columns}


def _fit_rows(table: pd.DataFrame, columns: list[str]) -> tuple[np.ndarray, np.ndarray]:
    fit = table[table["split"] == "fit"]
    if len(fit) == 0:
        raise ValueError("the scan table has no 'fit' drives to train the robot and cloud models on")
    labels = fit["label"].to_numpy(np.int64)
    if len(np.unique(labels)) < 2:
        raise ValueError("the 'fit' drives hold a single class: the models cannot be trained")
    return fit[columns].to_numpy(np.float64), labels


def fit_robot_model(table: pd.DataFrame, columns: list[str], cfg: ModelConfig, seed: int) -> ScanClassifier:
    """The robot's logistic regression, fitted on the table's ``fit`` rows."""
    x, y = _fit_rows(table, columns)
    estimator = make_pipeline(StandardScaler(), LogisticRegression(C=cfg.robot_c, max_iter=2000, random_state=seed))
    with threadpool_limits(1):
        estimator.fit(x, y)
    return ScanClassifier(estimator, columns, "robot")


def fit_cloud_model(table: pd.DataFrame, columns: list[str], cfg: ModelConfig, seed: int) -> ScanClassifier:
    """The cloud's gradient-boosted trees, fitted on the table's ``fit`` rows."""
    x, y = _fit_rows(table, columns)
    estimator = HistGradientBoostingClassifier(
        max_iter=cfg.cloud_rounds,
        learning_rate=cfg.cloud_learning_rate,
        max_leaf_nodes=cfg.cloud_leaves,
        early_stopping=False,
        random_state=seed,
    )
    with threadpool_limits(1):
        estimator.fit(x, y)
    return ScanClassifier(estimator, columns, "cloud")
