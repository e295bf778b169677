"""Residual analysis: where a model fails and what kind of error it makes.

Standard tests (as MATLAB ``resid``, Ljung "System Identification" ch. 16):

- :func:`correlation_test`: residual autocorrelation (whiteness) and residual-input
  cross-correlation over lags -25..25 with the 99% band +-2.58/sqrt(N) that holds for white
  residuals independent of the input;
- :func:`model_error_model`: an FIR model from the input to the residual; where its frequency
  response is clearly (2.58 standard errors) non-zero, the model is falsified at that frequency.

"Where it fails" features, each a plain function returning a small frozen dataclass:
:func:`error_breakdown` (per experiment, signal, time window), :func:`binned_residual` (residual
against angle, velocity or command), :func:`reversal_residual` (around velocity reversals),
:func:`band_residual` (near sensor wrap points and dead zones), :func:`flat_bands` (angle bands
where readings are flat), :func:`decay_envelope` (free-swing amplitude against time: linear decay is
dry friction, exponential is viscous, a decay rate that grows with amplitude is quadratic drag) and
:func:`input_delay` (lag of the input cross-correlation peak).

Residual e = y_measured - y_predicted (rad). Velocities are finite differences of the measured
angles, so nothing here needs the model's state.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from identification.experiments import Experiment

BAND_99 = 2.58
DEFAULT_LAGS = 25
TWO_PI = 2.0 * math.pi


def _check_1d(name: str, x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim != 1 or len(x) < 4:
        raise ValueError(f"{name}: needs a 1-D signal of at least 4 samples, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name}: contains NaN or inf")
    return x


def _xcorr(a: np.ndarray, b: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """Normalized cross-correlation r_ab(k) = sum a(t+k) b(t) / (N sa sb) for each lag k."""
    a = a - a.mean()
    b = b - b.mean()
    n = len(a)
    scale = n * a.std() * b.std()
    out = np.zeros(len(lags))
    if scale == 0:
        return out
    for i, k in enumerate(lags):
        if k >= 0:
            out[i] = np.dot(a[k:], b[: n - k]) / scale
        else:
            out[i] = np.dot(a[: n + k], b[-k:]) / scale
    return out


@dataclass(frozen=True)
class CorrelationTest:
    """Residual autocorrelation and residual-input cross-correlation (MATLAB ``resid``).

    ``lags`` (2L+1,) samples; ``auto`` (2L+1,) residual autocorrelation (1 at lag 0); ``cross``
    (2L+1,) r_eu(k) = corr(e(t), u(t - k)): a peak at k > 0 means the part of y coming from
    u(t - k) is not modelled. ``band`` = 2.58/sqrt(N). ``white``/``independent``: no lag (other
    than 0 for ``auto``) outside the band.
    """

    lags: np.ndarray
    auto: np.ndarray
    cross: np.ndarray | None
    band: float
    n: int

    def __post_init__(self) -> None:
        if self.auto.shape != self.lags.shape:
            raise ValueError("CorrelationTest: auto and lags differ in shape")
        if self.cross is not None and self.cross.shape != self.lags.shape:
            raise ValueError("CorrelationTest: cross and lags differ in shape")
        if self.band <= 0 or self.n < 4:
            raise ValueError(f"CorrelationTest: band {self.band} / n {self.n} invalid")

    @property
    def auto_outside(self) -> float:
        """Fraction of the nonzero lags where the autocorrelation leaves the band."""
        mask = self.lags != 0
        return float(np.mean(np.abs(self.auto[mask]) > self.band))

    @property
    def cross_outside(self) -> float:
        if self.cross is None:
            return 0.0
        return float(np.mean(np.abs(self.cross) > self.band))

    @property
    def white(self) -> bool:
        return self.auto_outside == 0.0

    @property
    def independent(self) -> bool:
        return self.cross_outside == 0.0

    @property
    def cross_peak_lag(self) -> int:
        """Lag (samples) of the largest |cross-correlation|; 0 without an input."""
        if self.cross is None:
            return 0
        return int(self.lags[int(np.argmax(np.abs(self.cross)))])


def correlation_test(
    residual: np.ndarray, u: np.ndarray | None = None, *, max_lag: int = DEFAULT_LAGS
) -> CorrelationTest:
    """Whiteness and independence test of one residual signal e (N,) against an input u (N,)."""
    e = _check_1d("residual", residual)
    if max_lag < 1 or max_lag >= len(e) // 2:
        raise ValueError(f"max_lag {max_lag}: must be between 1 and N/2 = {len(e) // 2}")
    lags = np.arange(-max_lag, max_lag + 1)
    auto = _xcorr(e, e, lags)
    if e.std() == 0:
        auto = np.where(lags == 0, 1.0, 0.0)
    cross = None
    if u is not None:
        u = _check_1d("input", u)
        if len(u) != len(e):
            raise ValueError(f"input has {len(u)} samples, residual {len(e)}")
        cross = _xcorr(e, u, lags)
    return CorrelationTest(lags=lags, auto=auto, cross=cross, band=BAND_99 / math.sqrt(len(e)), n=len(e))


@dataclass(frozen=True)
class ModelErrorModel:
    """FIR model e(t) = sum_k g_k u(t - k) + v(t) of the residual (Ljung's model error model).

    ``g`` (order,) coefficients (rad per command unit), ``g_std`` their standard errors;
    ``freqs`` (F,) Hz, ``magnitude`` |G(e^{jwh})| and ``bound`` 2.58 standard errors of it
    (delta method). ``falsified``: frequencies where magnitude > bound. ``explained`` is the
    fraction of residual variance the FIR model explains.
    """

    g: np.ndarray
    g_std: np.ndarray
    freqs: np.ndarray
    magnitude: np.ndarray
    bound: np.ndarray
    explained: float

    def __post_init__(self) -> None:
        if self.g.shape != self.g_std.shape:
            raise ValueError("ModelErrorModel: g and g_std differ in shape")
        if not (self.freqs.shape == self.magnitude.shape == self.bound.shape):
            raise ValueError("ModelErrorModel: frequency arrays differ in shape")

    @property
    def falsified(self) -> np.ndarray:
        return self.magnitude > self.bound

    @property
    def falsified_fraction(self) -> float:
        return float(np.mean(self.falsified))

    @property
    def falsified_range(self) -> tuple[float, float] | None:
        """(lowest, highest) frequency in Hz where the model is falsified, or None."""
        f = self.freqs[self.falsified]
        return (float(f.min()), float(f.max())) if len(f) else None


def model_error_model(
    u: np.ndarray, residual: np.ndarray, *, h: float, order: int = 20, nfreq: int = 64
) -> ModelErrorModel:
    """Fit an FIR model of ``order`` taps from u (N,) to the residual (N,) by least squares.

    The standard errors assume white equation noise, as in Ljung's model-error-model test; the
    frequency grid runs from 0.05 Hz to the Nyquist frequency 1/(2h).
    """
    u = _check_1d("input", u)
    e = _check_1d("residual", residual)
    if len(u) != len(e):
        raise ValueError(f"input has {len(u)} samples, residual {len(e)}")
    if order < 1 or order >= len(e) // 4:
        raise ValueError(f"order {order}: must be between 1 and N/4")
    if h <= 0:
        raise ValueError(f"h = {h}: sample period must be > 0")
    n = len(e)
    phi = np.zeros((n - order + 1, order))
    for k in range(order):
        phi[:, k] = u[order - 1 - k : n - k]
    target = e[order - 1 :] - e[order - 1 :].mean()
    phi = phi - phi.mean(axis=0)
    g, *_ = np.linalg.lstsq(phi, target, rcond=None)
    resid = target - phi @ g
    dof = max(len(target) - order, 1)
    sigma2 = float(resid @ resid) / dof
    gram = phi.T @ phi
    try:
        cov = sigma2 * np.linalg.inv(gram)
    except np.linalg.LinAlgError:
        cov = sigma2 * np.linalg.pinv(gram)
    freqs = np.linspace(0.05, 0.5 / h, nfreq)
    z = np.exp(-1j * 2 * math.pi * np.outer(freqs * h, np.arange(order)))
    G = z @ g
    mag = np.abs(G)
    # d|G|/dg = Re(conj(G) z) / |G|
    with np.errstate(invalid="ignore", divide="ignore"):
        grad = np.real(np.conj(G)[:, None] * z) / np.where(mag > 0, mag, 1.0)[:, None]
    var = np.einsum("fi,ij,fj->f", grad, cov, grad)
    bound = BAND_99 * np.sqrt(np.maximum(var, 0.0))
    total = float(target @ target)
    explained = 1.0 - float(resid @ resid) / total if total > 0 else 0.0
    return ModelErrorModel(
        g=g,
        g_std=np.sqrt(np.maximum(np.diag(cov), 0.0)),
        freqs=freqs,
        magnitude=mag,
        bound=bound,
        explained=explained,
    )


@dataclass(frozen=True)
class ErrorCell:
    """RMS residual (rad) of one experiment and signal, with its worst time window (s)."""

    experiment: str
    kind: str
    split: str
    signal: str
    rms: float
    worst_window: tuple[float, float]
    worst_rms: float

    def __post_init__(self) -> None:
        if self.rms < 0 or self.worst_rms < 0:
            raise ValueError(f"ErrorCell {self.experiment}/{self.signal}: negative RMS")


@dataclass(frozen=True)
class ErrorBreakdown:
    """Error per experiment and signal, sorted worst first, and per-kind RMS (rad)."""

    cells: tuple[ErrorCell, ...]
    by_kind: dict[str, float]

    @property
    def worst(self) -> ErrorCell | None:
        return self.cells[0] if self.cells else None


def error_breakdown(
    experiments: Sequence[Experiment], predictions: Sequence[np.ndarray], *, window: float = 1.0
) -> ErrorBreakdown:
    """RMS residual per experiment and free signal, and the worst ``window``-second stretch."""
    if window <= 0:
        raise ValueError(f"window = {window}: must be > 0 s")
    cells = []
    kind_sq: dict[str, list[float]] = {}
    for exp, pred in zip(experiments, predictions, strict=True):
        e = exp.y - pred
        nwin = max(1, round(window / exp.h))
        for name in exp.free_outputs:
            col = exp.outputs.index(name)
            r = e[:, col]
            sq = r**2
            if len(r) > nwin:
                c = np.concatenate([[0.0], np.cumsum(sq)])
                w = (c[nwin:] - c[:-nwin]) / nwin
                start = int(np.argmax(w))
                worst_rms = math.sqrt(float(w[start]))
            else:
                start, worst_rms = 0, math.sqrt(float(sq.mean()))
            t0 = float(exp.t[start])
            cells.append(
                ErrorCell(
                    experiment=exp.name,
                    kind=exp.kind,
                    split=exp.split,
                    signal=name,
                    rms=math.sqrt(float(sq.mean())),
                    worst_window=(t0, t0 + nwin * exp.h),
                    worst_rms=worst_rms,
                )
            )
            kind_sq.setdefault(exp.kind, []).extend(sq.tolist())
    cells.sort(key=lambda c: -c.rms)
    by_kind = {k: math.sqrt(float(np.mean(v))) for k, v in kind_sq.items()}
    return ErrorBreakdown(cells=tuple(cells), by_kind=by_kind)


def velocity(y: np.ndarray, h: float) -> np.ndarray:
    """Finite-difference velocity (rad/s) of measured angles y (N,) or (N, k) at sample period h."""
    return np.gradient(np.asarray(y, dtype=float), h, axis=0)


@dataclass(frozen=True)
class BinnedResidual:
    """Residual binned against a variable: ``edges`` (B+1,), per bin mean, RMS (rad) and count.

    ``concentration`` is the largest bin RMS over the overall RMS: near 1 the error is spread
    evenly, large values mean it lives in one region of that variable.
    """

    variable: str
    edges: np.ndarray
    mean: np.ndarray
    rms: np.ndarray
    count: np.ndarray

    def __post_init__(self) -> None:
        b = len(self.edges) - 1
        if b < 1 or not (self.mean.shape == self.rms.shape == self.count.shape == (b,)):
            raise ValueError(f"BinnedResidual {self.variable}: inconsistent shapes")

    @property
    def overall_rms(self) -> float:
        n = self.count.sum()
        return math.sqrt(float(np.nansum(self.rms**2 * self.count) / n)) if n else 0.0

    @property
    def concentration(self) -> float:
        overall = self.overall_rms
        return float(np.nanmax(self.rms) / overall) if overall > 0 else 1.0

    @property
    def worst_bin(self) -> tuple[float, float]:
        i = int(np.nanargmax(self.rms))
        return float(self.edges[i]), float(self.edges[i + 1])


def binned_residual(
    variable: str,
    values: np.ndarray,
    residual: np.ndarray,
    *,
    bins: int = 12,
    range_: tuple[float, float] | None = None,
    min_count: int = 10,
) -> BinnedResidual:
    """Bin ``residual`` (N,) by ``values`` (N,) into ``bins`` equal bins (quantile-free, plain).

    Bins with fewer than ``min_count`` samples report NaN mean/RMS.
    """
    values = np.asarray(values, dtype=float).ravel()
    residual = np.asarray(residual, dtype=float).ravel()
    if values.shape != residual.shape:
        raise ValueError(f"binned_residual {variable}: values {values.shape} vs residual {residual.shape}")
    if bins < 1:
        raise ValueError(f"bins = {bins}: must be >= 1")
    lo, hi = range_ if range_ is not None else (float(values.min()), float(values.max()))
    if hi <= lo:
        hi = lo + 1e-9
    edges = np.linspace(lo, hi, bins + 1)
    idx = np.clip(np.digitize(values, edges) - 1, 0, bins - 1)
    mean = np.full(bins, np.nan)
    rms = np.full(bins, np.nan)
    count = np.bincount(idx, minlength=bins).astype(float)
    for b in range(bins):
        if count[b] >= min_count:
            r = residual[idx == b]
            mean[b] = r.mean()
            rms[b] = math.sqrt(float(np.mean(r**2)))
    return BinnedResidual(variable=variable, edges=edges, mean=mean, rms=rms, count=count)


@dataclass(frozen=True)
class WindowContrast:
    """RMS residual inside a set of windows against outside it (rad); ``ratio`` inside/outside."""

    what: str
    rms_inside: float
    rms_outside: float
    fraction_inside: float
    events: int

    @property
    def ratio(self) -> float:
        if self.rms_outside == 0:
            return math.inf if self.rms_inside > 0 else 1.0
        return self.rms_inside / self.rms_outside


def _contrast(what: str, mask: np.ndarray, residual: np.ndarray, events: int) -> WindowContrast:
    inside = residual[mask]
    outside = residual[~mask]
    rms_in = math.sqrt(float(np.mean(inside**2))) if len(inside) else 0.0
    rms_out = math.sqrt(float(np.mean(outside**2))) if len(outside) else 0.0
    return WindowContrast(what, rms_in, rms_out, float(mask.mean()) if len(mask) else 0.0, events)


def reversal_residual(
    y: np.ndarray, residual: np.ndarray, *, h: float, window: float = 0.05, min_speed: float = 0.2
) -> WindowContrast:
    """Residual within ``window`` s of velocity reversals of y (N,) against elsewhere.

    A reversal is a sign change of the finite-difference velocity between speeds above
    ``min_speed`` rad/s (so sensor noise at rest does not count). Backlash and dry friction put
    their error there.
    """
    y = _check_1d("angle", y)
    residual = _check_1d("residual", residual)
    v = velocity(y, h)
    moving = np.abs(v) > min_speed
    idx = np.flatnonzero(moving)
    events = []
    if len(idx) > 1:
        s = np.sign(v[idx])
        flips = np.flatnonzero(s[1:] != s[:-1])
        events = [(idx[i] + idx[i + 1]) // 2 for i in flips]
    mask = np.zeros(len(y), dtype=bool)
    half = max(1, round(window / h))
    for k in events:
        mask[max(0, k - half) : k + half + 1] = True
    return _contrast("velocity reversals", mask, residual, len(events))


def band_residual(
    y: np.ndarray, residual: np.ndarray, *, bands: Sequence[tuple[float, float]], what: str
) -> WindowContrast:
    """Residual while the wrapped angle (y mod 2 pi, rad) lies in any of ``bands`` vs elsewhere."""
    y = _check_1d("angle", y)
    residual = _check_1d("residual", residual)
    wrapped = np.mod(y, TWO_PI)
    mask = np.zeros(len(y), dtype=bool)
    for lo, hi in bands:
        mask |= (wrapped >= lo) & (wrapped <= hi)
    events = int(np.count_nonzero(np.diff(mask.astype(int)) == 1))
    return _contrast(what, mask, residual, events)


@dataclass(frozen=True)
class FlatBand:
    """An angle band [lo, hi] (rad, wrapped into [0, 2 pi)) that readings skip: a dead zone.

    ``crossings`` counts the times the link went through it; ``pileup`` is how many times more
    readings sit just below the band than in the occupied bins around it (a clamped reading piles
    up at ``lo``).
    """

    lo: float
    hi: float
    crossings: int
    pileup: float

    def __post_init__(self) -> None:
        if self.hi < self.lo or self.crossings < 0:
            raise ValueError(f"FlatBand [{self.lo}, {self.hi}]: invalid")

    @property
    def width(self) -> float:
        return self.hi - self.lo


def flat_bands(
    experiments: Sequence[Experiment],
    joint: str,
    *,
    resolution: float = 0.02,
    min_width: float = 0.08,
    min_crossings: int = 2,
    min_pileup: float = 3.0,
) -> tuple[FlatBand, ...]:
    """Fixed angle bands where a joint's readings are flat (a sensor dead zone), pooled over runs.

    Readings of all runs are wrapped into [0, 2 pi) and histogrammed at ``resolution`` rad. A dead
    zone shows as an empty stretch at least ``min_width`` rad wide that the link crossed at least
    ``min_crossings`` times (consecutive readings on both sides of it), with readings piled up
    just below it (the clamp value). Fast motion alone leaves gaps too, but no pile-up.
    """
    wrapped_runs, steps = [], []
    for exp in experiments:
        if joint in exp.free_outputs:
            y = exp.y[:, exp.outputs.index(joint)]
            wrapped_runs.append(np.mod(y, TWO_PI))
            steps.append(np.diff(y))
    if not wrapped_runs:
        return ()
    nb = round(TWO_PI / resolution)
    counts = np.zeros(nb)
    for w in wrapped_runs:
        counts += np.bincount(np.minimum((w / resolution).astype(int), nb - 1), minlength=nb)
    occupied = counts > 0
    out = []
    k = 0
    while k < nb:
        if occupied[k]:
            k += 1
            continue
        j = k
        while j < nb and not occupied[j]:
            j += 1
        if k > 0 and j < nb and (j - k) * resolution >= min_width:
            lo, hi = k * resolution, j * resolution
            crossings = 0
            for w, d in zip(wrapped_runs, steps, strict=True):
                a = w[:-1]
                b = a + d  # the next reading without re-wrapping: a wrap of the angle is no crossing
                crossings += int(np.count_nonzero(((a < lo) & (b >= hi)) | ((b < lo) & (a >= hi))))
            near = counts[max(0, k - 3) : k]  # noise spreads the clamped reading over a bin or two
            peak = max(0, k - 3) + int(np.argmax(near))
            around = np.concatenate([counts[max(0, k - 11) : max(0, k - 3)], counts[j : j + 8]])
            around = around[around > 0]
            pileup = float(counts[peak] / np.mean(around)) if len(around) else 0.0
            if crossings >= min_crossings and pileup >= min_pileup:
                out.append(FlatBand(lo=peak * resolution, hi=hi, crossings=crossings, pileup=pileup))
        k = j
    return tuple(out)


@dataclass(frozen=True)
class DecayEnvelope:
    """Peak amplitudes of a free swing against time and the decay law that fits them.

    ``t`` (P,) s and ``amplitude`` (P,) rad of successive peaks of |y - centre|. ``exponent`` p
    of dA/dt ~ -A^p fitted in log-log (0: dry friction, linear decay; 1: viscous, exponential;
    2: quadratic drag). ``sse`` maps each law ('linear', 'exponential', 'quadratic') to the sum of
    squared amplitude errors of its best fit. ``terms`` splits the decay rate -dA/dt = a + b A + c A^2
    (non-negative least squares over the peaks) into the shares of its dry (a, 'linear'), viscous
    (b A, 'exponential') and quadratic (c A^2) parts, averaged over the swing; ``law`` is the
    largest share. A mix (viscous joint plus dry friction) shows as two sizeable shares.
    """

    t: np.ndarray
    amplitude: np.ndarray
    exponent: float
    sse: dict[str, float]
    law: str
    terms: dict[str, float]

    def __post_init__(self) -> None:
        if self.t.shape != self.amplitude.shape:
            raise ValueError("DecayEnvelope: t and amplitude differ in shape")
        if self.law not in ("linear", "exponential", "quadratic", "none"):
            raise ValueError(f"DecayEnvelope: unknown law {self.law!r}")


def _peaks(t: np.ndarray, x: np.ndarray, min_amp: float) -> tuple[np.ndarray, np.ndarray]:
    """Successive extrema of |x| per half cycle (between zero crossings of x)."""
    sign = np.sign(x)
    cross = np.flatnonzero(sign[1:] * sign[:-1] < 0)
    bounds = np.concatenate([[0], cross + 1, [len(x)]])
    tp, ap = [], []
    for a, b in itertools.pairwise(bounds):
        if b - a < 3:
            continue
        seg = np.abs(x[a:b])
        i = int(np.argmax(seg))
        if 0 < i < len(seg) - 1 and seg[i] > min_amp:
            tp.append(t[a + i])
            ap.append(seg[i])
    return np.array(tp), np.array(ap)


def decay_envelope(t: np.ndarray, y: np.ndarray, *, centre: float, min_amp: float = 0.01) -> DecayEnvelope:
    """Envelope of a free swing y (N,) rad about its rest angle ``centre`` and its decay law.

    Laws, with A0 and the rate fitted by least squares: linear A0 - a t (dry friction), exponential
    A0 exp(-l t) (viscous), quadratic A0 / (1 + q A0 t) (drag ~ v|v|). Fewer than 4 peaks: 'none'.
    """
    t = _check_1d("time", t)
    x = _check_1d("angle", y) - centre
    tp, ap = _peaks(t, x, min_amp)
    if len(ap) < 4:
        return DecayEnvelope(t=tp, amplitude=ap, exponent=float("nan"), sse={}, law="none", terms={})
    tt = tp - tp[0]
    sse: dict[str, float] = {}
    A = np.vstack([np.ones_like(tt), tt]).T
    coef, *_ = np.linalg.lstsq(A, ap, rcond=None)
    sse["linear"] = float(np.sum((A @ coef - ap) ** 2))
    coef, *_ = np.linalg.lstsq(A, np.log(ap), rcond=None)
    sse["exponential"] = float(np.sum((np.exp(A @ coef) - ap) ** 2))
    coef, *_ = np.linalg.lstsq(A, 1.0 / ap, rcond=None)
    inv = A @ coef
    sse["quadratic"] = float(np.sum((1.0 / inv - ap) ** 2)) if np.all(inv > 0) else math.inf
    rate = -np.diff(ap) / np.diff(tp)
    mid = 0.5 * (ap[1:] + ap[:-1])
    ok = rate > 0
    exponent = float("nan")
    if np.count_nonzero(ok) >= 3:
        exponent = float(np.polyfit(np.log(mid[ok]), np.log(rate[ok]), 1)[0])
    basis = np.vstack([np.ones_like(mid), mid, mid**2]).T
    from scipy.optimize import nnls

    coef, _ = nnls(basis, rate)
    share = basis.mean(axis=0) * coef
    total = float(share.sum())
    terms = {
        name: (float(s) / total if total > 0 else 0.0)
        for name, s in zip(("linear", "exponential", "quadratic"), share, strict=True)
    }
    law = max(terms, key=terms.get) if total > 0 else min(sse, key=sse.get)
    return DecayEnvelope(t=tp, amplitude=ap, exponent=exponent, sse=sse, law=law, terms=terms)


@dataclass(frozen=True)
class DelayEstimate:
    """Lag (samples and s) of the residual-input cross-correlation peak and its height/band."""

    lag: int
    seconds: float
    peak: float
    band: float

    @property
    def significant(self) -> bool:
        return abs(self.peak) > self.band


def input_delay(u: np.ndarray, signal: np.ndarray, *, h: float, max_lag: int = DEFAULT_LAGS) -> DelayEstimate:
    """Lag k >= 0 where corr(signal(t), u(t - k)) peaks: the delay the model misses (or has).

    ``signal`` is usually a residual (or a measured velocity to read the plant's own lag).
    """
    test = correlation_test(signal, u, max_lag=max_lag)
    assert test.cross is not None
    pos = test.lags >= 0
    lags, cross = test.lags[pos], test.cross[pos]
    i = int(np.argmax(np.abs(cross)))
    return DelayEstimate(lag=int(lags[i]), seconds=float(lags[i] * h), peak=float(cross[i]), band=test.band)
