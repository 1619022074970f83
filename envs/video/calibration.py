"""Confidences of the robot and cloud models from their detection scores.

A detector gives boxes with scores, not a probability that its face count is right. Each model's
confidence is therefore calibrated (Platt scaling) on the *training* frames only: a logistic
regression of "the frame shows a face" on ``[found, found * best_score]``, where ``found`` says
whether the detector returned a box. The confidence of a prediction is that probability for "one
or more faces" and one minus it for "no face". A detector that returns nothing thus gets the
training rate at which "nothing found" was right, and a strong box a confidence near 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ScoreCalibration"]

_RIDGE = 1e-3  # keeps the fit finite when the training frames separate perfectly


def _design(found: np.ndarray, score: np.ndarray) -> np.ndarray:
    found = np.asarray(found, dtype=np.float64).reshape(-1)
    score = np.asarray(score, dtype=np.float64).reshape(-1)
    return np.stack([np.ones_like(found), found, found * score], axis=1)


@dataclass(frozen=True)
class ScoreCalibration:
    """``p(face | found, score) = sigmoid(b + w_found * found + w_score * found * score)``.

    Attributes:
        coef: ``(b, w_found, w_score)``.
    """

    coef: tuple[float, float, float]

    @classmethod
    def fit(cls, found: np.ndarray, score: np.ndarray, has_face: np.ndarray, iterations: int = 50) -> ScoreCalibration:
        """Fit by Newton's method (deterministic: the same frames give the same coefficients).

        Args:
            found: ``[n]`` whether the detector returned a box.
            score: ``[n]`` its best box score (anything where ``found`` is false).
            has_face: ``[n]`` ground truth: the frame shows at least one face.

        Raises:
            ValueError: for empty or mismatched inputs.
        """
        x = _design(found, score)
        y = np.asarray(has_face, dtype=np.float64).reshape(-1)
        if len(y) == 0 or len(y) != len(x):
            raise ValueError(f"calibration needs matching, non-empty inputs (got {len(x)} and {len(y)})")
        # Centre the score column so Newton steps are well scaled; undo it afterwards.
        shift = float(x[x[:, 1] > 0, 2].mean()) if (x[:, 1] > 0).any() else 0.0
        xs = x.copy()
        xs[:, 2] = np.where(x[:, 1] > 0, x[:, 2] - shift, 0.0)
        w = np.zeros(3)
        ridge = _RIDGE * len(y) * np.diag([0.0, 1.0, 1.0])
        for _ in range(iterations):
            p = 1.0 / (1.0 + np.exp(-(xs @ w)))
            grad = xs.T @ (p - y) + ridge @ w
            hess = (xs * (p * (1.0 - p))[:, None]).T @ xs + ridge + 1e-9 * np.eye(3)
            step = np.linalg.solve(hess, grad)
            w -= step
            if np.abs(step).max() < 1e-10:
                break
        b, w_found, w_score = w
        return cls((float(b), float(w_found - w_score * shift), float(w_score)))

    def face_probability(self, found: np.ndarray, score: np.ndarray) -> np.ndarray:
        """``[n]`` probability that each frame shows a face."""
        z = _design(found, score) @ np.asarray(self.coef)
        return 1.0 / (1.0 + np.exp(-z))

    def confidence(self, predicted: np.ndarray, found: np.ndarray, score: np.ndarray) -> np.ndarray:
        """``[n]`` float32 confidence of each predicted class (0 = no face, else faces)."""
        p = self.face_probability(found, score)
        conf = np.where(np.asarray(predicted) >= 1, p, 1.0 - p)
        return np.clip(conf, 0.0, 1.0).astype(np.float32)

    def to_dict(self) -> dict[str, float]:
        """Plain-dict form for provenance."""
        b, w_found, w_score = self.coef
        return {"intercept": b, "found": w_found, "found_x_score": w_score}
