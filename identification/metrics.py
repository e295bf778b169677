"""Fit figures named as in the seed (NOTES erratum 5): NRMSE (0 is perfect) and fit% = 100 (1 - NRMSE)."""

from __future__ import annotations

import numpy as np


def nrmse(y: np.ndarray, y_hat: np.ndarray) -> float:
    """||y - y_hat|| / ||y - mean(y)|| over one signal (MATLAB goodnessOfFit 'NRMSE' cost).

    A constant measured signal has no variance to normalize by: NaN is returned so that it is not
    mistaken for a perfect fit.
    """
    y = np.asarray(y, dtype=float)
    y_hat = np.asarray(y_hat, dtype=float)
    if y.shape != y_hat.shape:
        raise ValueError(f"nrmse: shapes differ, {y.shape} vs {y_hat.shape}")
    scale = float(np.linalg.norm(y - y.mean()))
    if scale == 0.0:
        return float("nan")
    return float(np.linalg.norm(y - y_hat)) / scale


def fit_percent(y: np.ndarray, y_hat: np.ndarray) -> float:
    """MATLAB compare's fit% = 100 (1 - NRMSE)."""
    return 100.0 * (1.0 - nrmse(y, y_hat))
