"""How well a confidence map ranks pixels by their error: sparsification curves and their AUC.

Keep the most confident share ``s`` of the pixels and measure the mean error of what is kept,
for ``s`` from 1/steps to 1: a confidence that ranks well lowers the error as ``s`` shrinks. The
oracle ranks by the error itself (the lowest curve any ranking can reach); a confidence that
carries no information stays at the mean error. Areas under the curves (the mean over ``s``)
summarise it: ``auc`` against ``oracle_auc`` and ``random_auc`` (= the mean error).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Sparsification:
    """shares: (S,) kept shares; curve / oracle: (S,) mean error of the kept pixels."""

    shares: np.ndarray
    curve: np.ndarray
    oracle: np.ndarray

    @property
    def auc(self) -> float:
        return float(self.curve.mean())

    @property
    def oracle_auc(self) -> float:
        return float(self.oracle.mean())

    @property
    def random_auc(self) -> float:
        return float(self.curve[-1])

    @property
    def gain(self) -> float:
        """Share of the possible improvement over no ranking that the confidence reaches:
        1 = the oracle, 0 = no better than random, negative = worse than random."""
        room = self.random_auc - self.oracle_auc
        return float((self.random_auc - self.auc) / room) if room > 0 else float("nan")


def sparsification(error: np.ndarray, confidence: np.ndarray, steps: int = 20) -> Sparsification:
    """Curves of ``error`` (N,) kept by descending ``confidence`` (N,) and by ascending error.

    Ties in confidence are broken by a stable sort (pixel order), so a constant confidence
    keeps pixels in their given order.
    """
    error = np.asarray(error, np.float64).ravel()
    confidence = np.asarray(confidence, np.float64).ravel()
    if error.shape != confidence.shape or not len(error):
        raise ValueError("error and confidence need the same, non-zero number of pixels")
    by_conf = np.cumsum(error[np.argsort(-confidence, kind="stable")])
    by_error = np.cumsum(np.sort(error))
    shares = np.arange(1, steps + 1) / steps
    counts = np.maximum(1, np.round(shares * len(error)).astype(np.int64))
    return Sparsification(shares, by_conf[counts - 1] / counts, by_error[counts - 1] / counts)
