"""The noise floor of the data and the cost of a model's predictions in units of it.

Every diagnosis statistic is a sum of squared residuals divided by the sensor noise variance of
each signal, estimated from the data alone (:func:`noise_floor`): a model at the noise floor then
scores one noise variance per residual, whatever the rig's sensors.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from identification.experiments import Experiment


def noise_floor(experiments: Sequence[Experiment]) -> dict[str, float]:
    """Sensor noise standard deviation (rad) per output joint, from the data alone.

    Third differences of a smooth motion sampled at 5 ms are far below the noise (jerk h^3 ~ 1e-4
    rad), while white noise gives var(diff3) = 20 sigma^2; a median absolute deviation makes the
    estimate robust to the few samples at impacts. Quantization adds its lsb^2/12, as it should.
    """
    pooled: dict[str, list[np.ndarray]] = {}
    for exp in experiments:
        for name in exp.free_outputs:
            pooled.setdefault(name, []).append(np.diff(exp.y[:, exp.outputs.index(name)], n=3))
    out = {}
    for name, parts in pooled.items():
        d3 = np.concatenate(parts)
        mad = float(np.median(np.abs(d3 - np.median(d3))))
        sigma = 1.4826 * mad / math.sqrt(20.0)
        if sigma == 0:
            sigma = float(np.std(d3)) / math.sqrt(20.0)
        out[name] = max(sigma, 1e-9)
    return out


def relative_weights(floor: Mapping[str, float]) -> dict[str, float]:
    """Each joint's weight 1 / noise sd relative to the least noisy joint's, to three significant
    digits: the weights of a fit whose objective only their ratios matter to (a least-squares fit
    without priors, as the staged identification's). A floor from third differences of some ten
    thousand samples is good to about 1 %, so the digits dropped carry nothing the data support,
    and joints whose sensors are alike weigh exactly 1 (a fit in rad, bit for bit)."""
    least = min(floor.values())
    return {j: float(f"{least / s:.3g}") for j, s in floor.items()}


def residuals(
    experiments: Sequence[Experiment], predictions: Sequence[np.ndarray], floor: Mapping[str, float]
) -> list[tuple[str, str, np.ndarray]]:
    """(experiment, joint, residual in noise units (N,)) per experiment and free signal; a sample
    whose prediction is not finite counts as 10 rad off."""
    out = []
    for exp, pred in zip(experiments, predictions, strict=True):
        for name in exp.free_outputs:
            col = exp.outputs.index(name)
            r = exp.y[:, col] - pred[:, col]
            r = np.where(np.isfinite(r), r, 10.0) / floor.get(name, 1.0)
            out.append((exp.name, name, r))
    return out


def correlation_time(parts: Sequence[np.ndarray]) -> float:
    """Integrated autocorrelation time (samples, >= 1) of residual segments: the median over
    segments of 1 + 2 sum of the autocorrelation up to its first drop below 0.05 (at most 200 lags).

    n / tau is the effective number of independent residuals: a wrong model's residuals are not
    white, and a likelihood-ratio test that counted every sample would see any change as significant.
    """
    taus = []
    for r in parts:
        r = r - r.mean()
        v = float(r @ r)
        if v == 0 or len(r) < 60 or not math.isfinite(v):
            continue
        lags = min(200, len(r) // 4)
        acf = np.array([float(r[k:] @ r[: len(r) - k]) / v for k in range(1, lags)])
        cut = np.flatnonzero(acf < 0.05)
        acf = acf[: cut[0]] if len(cut) else acf
        taus.append(1.0 + 2.0 * float(acf.sum()))
    return max(1.0, float(np.median(taus))) if taus else 1.0


@dataclass(frozen=True)
class Scores:
    """Cost of a model on a set of runs, residuals in noise units.

    ``chi2``: the sum of squared residuals; ``n``: their count; ``tau``: their correlation time
    (samples, :func:`correlation_time`); ``nrmse``: NRMSE per (experiment, joint);
    ``mean_nrmse``: their mean over finite values; ``signal_mse``: the mean squared residual per
    (experiment, joint).
    """

    chi2: float
    n: int
    tau: float
    mean_nrmse: float
    nrmse: Mapping[tuple[str, str], float] = field(repr=False)
    signal_mse: Mapping[tuple[str, str], float] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if not (self.n > 0 and self.chi2 >= 0 and self.tau >= 1):
            raise ValueError(f"Scores: chi2 {self.chi2!r}, n {self.n!r}, tau {self.tau!r} out of range")

    @property
    def mse(self) -> float:
        """Mean squared residual in noise variances (1 at the noise floor)."""
        return self.chi2 / self.n

    @property
    def median_mse(self) -> float:
        """The median over signals of each one's mean squared residual (noise variances): the
        typical signal's error, which one run that the model cannot start right does not decide."""
        return float(np.median(list(self.signal_mse.values()))) if self.signal_mse else self.mse

    @property
    def n_eff(self) -> float:
        """Effective number of independent residuals, n / tau."""
        return self.n / self.tau


def score(
    experiments: Sequence[Experiment], predictions: Sequence[np.ndarray], floor: Mapping[str, float]
) -> Scores:
    """Scores of ``predictions`` (one (N_i, ny) array per experiment) against ``experiments``."""
    parts = residuals(experiments, predictions, floor)
    if not parts:
        raise ValueError("score: no free signal to score")
    nrmses = {}
    for exp, pred in zip(experiments, predictions, strict=True):
        for name in exp.free_outputs:
            col = exp.outputs.index(name)
            y = exp.y[:, col]
            scale = float(np.linalg.norm(y - y.mean()))
            err = float(np.linalg.norm(np.nan_to_num(y - pred[:, col], nan=10.0)))
            nrmses[(exp.name, name)] = err / scale if scale > 0 else float("nan")
    finite = [v for v in nrmses.values() if math.isfinite(v)]
    return Scores(
        chi2=float(sum(float(r @ r) for _, _, r in parts)),
        n=sum(len(r) for _, _, r in parts),
        tau=correlation_time([r for _, _, r in parts]),
        mean_nrmse=float(np.mean(finite)) if finite else float("nan"),
        nrmse=nrmses,
        signal_mse={(e, j): float(r @ r) / len(r) for e, j, r in parts},
    )
