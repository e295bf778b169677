"""Black-box ARX model of a closed-loop record (seed §4): ``rotpend arx DATA``.

Model (MATLAB ``arx`` convention, multi-output with scalar orders)::

    A(q) y(t) = B(q) u(t) + e(t)
    A(q) = I + A_1 q^-1 + ... + A_na q^-na                      (ny x ny matrices)
    B(q) = B_nk q^-nk + ... + B_(nk+nb-1) q^-(nk+nb-1)           (ny x nu matrices)

so each output's regressor holds ``na`` past values of *every* output and ``nb`` past inputs
delayed by ``nk`` samples: y(t) = -sum_i A_i y(t-i) + sum_j B_(nk+j) u(t-nk-j) + e(t). Here u is
the normalized motor command (nu = 1) and y = (theta1, theta2) in rad (ny = 2), sampled at h.
The coefficients are the linear least-squares solution (``numpy.linalg.lstsq``) over the samples
t = n0 ... N-1, n0 = max(na, nk + nb - 1). No mean or trend is removed unless ``--detrend``: the
record is taken at the up-up equilibrium, where y = 0, u = 0 is the operating point.

The seed does not state the orders it gave MATLAB's ``arx``; the default here is na = 2, nb = 2,
nk = 1 (the smallest with two past angles per output, i.e. room for an angle and a rate, and no
direct feedthrough, which a 5 ms loop whose command is computed from the same sample cannot
have). ``--select`` picks (na, nb, nk) by AIC = N log det(Lambda) + 2 d over a small grid
(na 1..4, nb 1..4, nk 1..2) on a common sample range, and prints the grid.

Two figures per output, fit% = 100 (1 - NRMSE) with NRMSE = ||y - y_hat|| / ||y - mean(y)||
(identification.metrics), over t >= n0:

- **one-step-ahead prediction**: y_hat(t) from the *measured* past outputs and inputs;
- **simulation** (MATLAB ``compare``'s default, infinite horizon): the model run on the recorded u
  alone, its own past outputs fed back, started from the first n0 measured samples.

The closed loop runs around an unstable equilibrium, so a faithful open-loop model is unstable
(up-up has a pole at about +10.6 rad/s, z = 1.05 at 5 ms) and its simulation on the recorded
command diverges; the poles of the identified model (eigenvalues of its companion matrix, roots
of det A(z)) are reported with the stability verdict. A simulation that grows beyond
``DIVERGED`` times the measured range is stopped and its fit% reported as diverged.

The white-box model (``--model``, default the shipped twin) is scored on the same record by
re-running the record's controller, built by :func:`twin.controllers.make_controller` from the
settings stored in the dataset, in the 5 ms loop against the model
(:func:`identification.compare.simulate_experiments`, i.e. :func:`twin.loop.run_loop`, started at
rest from the first measured angles). This is a closed-loop simulation: it is not driven by the
recorded command, so it cannot follow the noise-driven wander of the record, only its transient.

Validation: the record is split in halves; the ARX model estimated on the first half is scored on
the second (prediction and simulation, started from the second half's first n0 samples), and so is
the white-box simulation over the same samples. The seed's reported "goodness of fit" (57.02 %
theta1, 67.66 % theta2, MATLAB ``compare`` fit% on its own 10 s record) is printed beside.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from identification.dataset import Dataset
from identification.experiments import Experiment
from identification.metrics import fit_percent
from twin.errors import DatasetError, OptionError, ParameterError, show
from twin.files import atomic_output

DEFAULT_ORDERS = (2, 2, 1)
SELECT_GRID = {"na": (1, 2, 3, 4), "nb": (1, 2, 3, 4), "nk": (1, 2)}
SEED_FIT_PERCENT = {"theta1": 57.02, "theta2": 67.66}  # seed §4, MATLAB compare fit%
DIVERGED = 1e3  # a simulation beyond this many times the measured range is stopped as diverged


@dataclass(frozen=True)
class ArxOrders:
    """ARX orders: ``na`` >= 0 past outputs, ``nb`` >= 1 past inputs, delay ``nk`` >= 0 samples."""

    na: int
    nb: int
    nk: int

    def __post_init__(self) -> None:
        for name, low in (("na", 0), ("nb", 1), ("nk", 0)):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
                raise ParameterError(f"ARX order {name} = {show(value)}: must be an integer")
            if value < low:
                raise ParameterError(f"ARX order {name} = {value}: must be >= {low}")

    @property
    def start(self) -> int:
        """n0: the first sample with a full regressor."""
        return max(self.na, self.nk + self.nb - 1)

    def as_tuple(self) -> tuple[int, int, int]:
        return (int(self.na), int(self.nb), int(self.nk))


@dataclass(frozen=True)
class ArxModel:
    """An estimated ARX model (MATLAB convention, see the module docstring).

    ``A`` (na, ny, ny): A_1 ... A_na; ``B`` (nb, ny, nu): B_nk ... B_(nk+nb-1); ``noise``
    (ny, ny) the residual covariance Lambda (rad^2); ``h`` the sample period (s); ``samples`` the
    number of equations the estimate used.
    """

    orders: ArxOrders
    A: np.ndarray
    B: np.ndarray
    noise: np.ndarray
    h: float
    samples: int

    def __post_init__(self) -> None:
        na, nb = self.orders.na, self.orders.nb
        ny = self.noise.shape[0]
        if self.A.shape != (na, ny, ny) or self.B.shape[:2] != (nb, ny) or self.noise.shape != (ny, ny):
            raise ValueError(f"ARX model shapes: A {self.A.shape}, B {self.B.shape}, noise {self.noise.shape}")
        if not (np.all(np.isfinite(self.A)) and np.all(np.isfinite(self.B))):
            raise ValueError("ARX model: non-finite coefficients")

    @property
    def ny(self) -> int:
        return self.noise.shape[0]

    @property
    def nu(self) -> int:
        return self.B.shape[2]

    def parameter_count(self) -> int:
        return self.A.size + self.B.size


def _as_2d(x: np.ndarray, what: str) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise ValueError(f"ARX: {what} must be (N,) or (N, n), got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"ARX: {what} has non-finite values")
    return x


def _regressors(u: np.ndarray, y: np.ndarray, orders: ArxOrders, start: int) -> np.ndarray:
    """Phi (N - start, na ny + nb nu): rows [y(t-1) .. y(t-na), u(t-nk) .. u(t-nk-nb+1)]."""
    n = len(y)
    blocks = [y[start - i : n - i] for i in range(1, orders.na + 1)]
    blocks += [u[start - orders.nk - j : n - orders.nk - j] for j in range(orders.nb)]
    return np.hstack(blocks) if blocks else np.zeros((n - start, 0))


def estimate_arx(
    u: np.ndarray, y: np.ndarray, *, orders: ArxOrders, h: float, start: int | None = None
) -> ArxModel:
    """Least-squares ARX fit of u (N, nu) -> y (N, ny) over samples t = start ... N-1.

    ``start`` defaults to the orders' n0; a larger one (common to several orders) makes AIC values
    comparable. Raises ValueError when there are not more equations than coefficients per output.
    """
    u, y = _as_2d(u, "u"), _as_2d(y, "y")
    if len(u) != len(y):
        raise ValueError(f"ARX: u has {len(u)} samples, y has {len(y)}")
    start = orders.start if start is None else start
    if start < orders.start:
        raise ValueError(f"ARX: start {start} is before the first full regressor {orders.start}")
    ny, nu = y.shape[1], u.shape[1]
    ncoef = orders.na * ny + orders.nb * nu
    rows = len(y) - start
    if rows <= ncoef:
        raise DatasetError(
            f"ARX orders {orders.as_tuple()}: {rows} samples cannot determine {ncoef} coefficients per output"
        )
    phi = _regressors(u, y, orders, start)
    theta, *_ = np.linalg.lstsq(phi, y[start:], rcond=None)
    residual = y[start:] - phi @ theta
    noise = residual.T @ residual / rows
    A = np.stack([-theta[i * ny : (i + 1) * ny].T for i in range(orders.na)]) if orders.na else np.zeros((0, ny, ny))
    off = orders.na * ny
    B = np.stack([theta[off + j * nu : off + (j + 1) * nu].T for j in range(orders.nb)])
    return ArxModel(orders=orders, A=A, B=B, noise=noise, h=float(h), samples=rows)


def predict_one_step(model: ArxModel, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """One-step-ahead prediction (N, ny) from measured past y and u; rows before n0 are NaN."""
    u, y = _as_2d(u, "u"), _as_2d(y, "y")
    start = model.orders.start
    out = np.full(y.shape, np.nan)
    out[start:] = _regressors(u, y, model.orders, start) @ _theta(model)
    return out


def _theta(model: ArxModel) -> np.ndarray:
    rows = [-a.T for a in model.A] + [b.T for b in model.B]
    return np.vstack(rows) if rows else np.zeros((0, model.ny))


@dataclass(frozen=True)
class Simulation:
    """Pure simulation: ``y`` (N, ny), NaN from ``diverged_at`` (sample index) on if it diverged."""

    y: np.ndarray
    diverged_at: int | None


def simulate_arx(model: ArxModel, u: np.ndarray, y_initial: np.ndarray, *, bound: float = math.inf) -> Simulation:
    """Run the model on inputs u (N, nu) from the measured first n0 outputs ``y_initial`` (n0, ny).

    Past outputs are the model's own. The run stops (rest NaN) when |y_hat| exceeds ``bound``.
    """
    u = _as_2d(u, "u")
    start = model.orders.start
    y0 = np.asarray(y_initial, dtype=float).reshape(-1, model.ny)
    if len(y0) < start:
        raise ValueError(f"ARX simulation needs {start} initial samples, got {len(y0)}")
    n = len(u)
    y = np.full((n, model.ny), np.nan)
    y[:start] = y0[:start]
    na, nb, nk = model.orders.na, model.orders.nb, model.orders.nk
    for t in range(start, n):
        acc = np.zeros(model.ny)
        for i in range(na):
            acc -= model.A[i] @ y[t - 1 - i]
        for j in range(nb):
            acc += model.B[j] @ u[t - nk - j]
        if not np.all(np.abs(acc) <= bound):
            return Simulation(y=y, diverged_at=t)
        y[t] = acc
    return Simulation(y=y, diverged_at=None)


def arx_poles(model: ArxModel) -> np.ndarray:
    """Poles z (na ny,) of the model: eigenvalues of the companion matrix of A(q) (roots of det A(z))."""
    na, ny = model.orders.na, model.ny
    if na == 0:
        return np.zeros(0, dtype=complex)
    companion = np.zeros((na * ny, na * ny))
    companion[:ny] = np.hstack([-a for a in model.A])
    companion[ny:, :-ny] = np.eye((na - 1) * ny)
    return np.linalg.eigvals(companion)


def aic(model: ArxModel) -> float:
    """Akaike's criterion N log det(Lambda) + 2 d (d = number of coefficients)."""
    sign, logdet = np.linalg.slogdet(model.noise)
    if sign <= 0:
        return -math.inf
    return float(model.samples * logdet + 2 * model.parameter_count())


def select_orders(
    u: np.ndarray, y: np.ndarray, *, h: float, grid: dict[str, Sequence[int]] | None = None
) -> tuple[ArxOrders, list[tuple[ArxOrders, float]]]:
    """Orders with the least AIC over ``grid`` (default SELECT_GRID), all fitted from a common start."""
    grid = grid or SELECT_GRID
    candidates = [ArxOrders(na, nb, nk) for na in grid["na"] for nb in grid["nb"] for nk in grid["nk"]]
    start = max(o.start for o in candidates)
    table = [(o, aic(estimate_arx(u, y, orders=o, h=h, start=start))) for o in candidates]
    best = min(table, key=lambda row: row[1])[0]
    return best, table


# -- scoring a record ---------------------------------------------------------------------------


def _fits(y: np.ndarray, y_hat: np.ndarray, names: Sequence[str], start: int) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for k, name in enumerate(names):
        if not np.all(np.isfinite(y_hat[start:, k])):
            out[name] = None
            continue
        out[name] = fit_percent(y[start:, k], y_hat[start:, k])
    return out


def _bound(y: np.ndarray) -> float:
    return DIVERGED * max(float(np.max(np.abs(y))), 1e-3)


@dataclass(frozen=True)
class SegmentScore:
    """fit% per output (None: diverged) over one stretch of the record, with how it was obtained."""

    prediction: dict[str, float | None]
    simulation: dict[str, float | None]
    diverged_at: float | None  # s from the start of the stretch, or None
    white_box: dict[str, float | None] | None

    def as_dict(self) -> dict[str, object]:
        return {
            "arx_one_step_prediction": self.prediction,
            "arx_simulation": self.simulation,
            "arx_simulation_diverged_at_s": self.diverged_at,
            "white_box_simulation": self.white_box,
        }


def _score(
    model: ArxModel, u: np.ndarray, y: np.ndarray, names: Sequence[str], white: np.ndarray | None
) -> tuple[SegmentScore, np.ndarray, Simulation]:
    start = model.orders.start
    pred = predict_one_step(model, u, y)
    sim = simulate_arx(model, u, y[:start], bound=_bound(y))
    return (
        SegmentScore(
            prediction=_fits(y, pred, names, start),
            simulation=_fits(y, sim.y, names, start),
            diverged_at=None if sim.diverged_at is None else sim.diverged_at * model.h,
            white_box=None if white is None else _fits(y, white, names, start),
        ),
        pred,
        sim,
    )


def closed_loop_record(dataset: Dataset, name: str | None) -> Experiment:
    """The closed-loop record ``name`` (default: the first) of a loaded dataset."""
    records = dataset.of_kind("closed_loop")
    path = dataset.path
    if not records:
        raise DatasetError("no closed-loop record (kind = \"closed_loop\") in the dataset: ARX needs one", path=path)
    if name is None:
        return records[0]
    for exp in records:
        if exp.name == name:
            return exp
    names = ", ".join(e.name for e in records)
    raise DatasetError(f"--experiment {name!r}: no closed-loop record of that name (closed-loop: {names})", path=path)


@dataclass(frozen=True)
class ArxReport:
    """Everything ``rotpend arx`` prints: model, poles, full-record and validation scores."""

    experiment: str
    outputs: tuple[str, ...]
    model: ArxModel
    poles: np.ndarray
    full: SegmentScore
    validation: SegmentScore
    validation_model: ArxModel
    split_index: int
    selection: tuple[tuple[ArxOrders, float], ...]
    white_box_note: str
    white_box_poles: np.ndarray | None  # continuous-time poles (rad/s) of the white box linearized there
    detrended: bool
    samples: int  # N of the record
    validation_len: int  # samples in the validation half

    @property
    def stable(self) -> bool:
        return bool(np.all(np.abs(self.poles) < 1.0))

    def as_dict(self) -> dict[str, object]:
        h = self.model.h
        unstable = [z for z in self.poles if abs(z) >= 1.0]
        return {
            "experiment": self.experiment,
            "outputs": list(self.outputs),
            "convention": "MATLAB arx: A(q) y(t) = B(q) u(t) + e(t), A = I + A1 q^-1 + ..., B = B_nk q^-nk + ...",
            "orders": dict(zip(("na", "nb", "nk"), self.model.orders.as_tuple(), strict=True)),
            "order_choice": "aic" if self.selection else "given",
            "aic_grid": [
                {"na": o.na, "nb": o.nb, "nk": o.nk, "aic": v} for o, v in self.selection
            ],
            "detrended": self.detrended,
            "fit_percent_definition": "100 (1 - ||y - y_hat|| / ||y - mean(y)||)",
            "full_record": {"scored_samples": [self.model.orders.start, self.samples], **self.full.as_dict()},
            "validation": {
                "estimation_samples": [0, self.split_index],
                "validation_samples": [self.split_index, self.split_index + self.validation_len],
                **self.validation.as_dict(),
            },
            "stability": {
                "stable": self.stable,
                "max_abs_pole": float(np.max(np.abs(self.poles))) if len(self.poles) else 0.0,
                "poles_z": [[float(z.real), float(z.imag)] for z in self.poles],
                "unstable_poles_continuous_rad_s": [
                    [float(c.real), float(c.imag)] for c in (np.log(complex(z)) / h for z in unstable)
                ],
            },
            "white_box_note": self.white_box_note,
            "white_box_linearized_poles_rad_s": None if self.white_box_poles is None else [
                [float(c.real), float(c.imag)] for c in self.white_box_poles
            ],
            "seed_reference_fit_percent": dict(SEED_FIT_PERCENT),
            "coefficients": {"A": self.model.A.tolist(), "B": self.model.B.tolist()},
        }


def analyze(
    exp: Experiment,
    *,
    orders: ArxOrders | None,
    white_box: np.ndarray | None,
    white_box_note: str = "",
    white_box_poles: np.ndarray | None = None,
    detrend: bool = False,
) -> ArxReport:
    """Fit ARX on the record (orders given, or by AIC when None) and score it against the data.

    ``white_box`` is the white-box model's simulated y (N, ny) on the record, or None;
    ``white_box_poles`` its continuous-time poles at the record's equilibrium (for the report).
    """
    cols = [exp.outputs.index(n) for n in exp.free_outputs]
    names = tuple(exp.free_outputs)
    y = exp.y[:, cols]
    u = exp.u
    white = None if white_box is None else np.asarray(white_box, dtype=float)[:, cols]
    if detrend:
        half = len(y) // 2
        y = y - y[:half].mean(axis=0)
        u = u - u[:half].mean(axis=0)
        if white is not None:
            white = white - exp.y[:half, cols].mean(axis=0)
    selection: list[tuple[ArxOrders, float]] = []
    if orders is None:
        orders, selection = select_orders(u, y, h=exp.h)
    model = estimate_arx(u, y, orders=orders, h=exp.h)
    full, _, _ = _score(model, u, y, names, white)
    half = len(y) // 2
    vmodel = estimate_arx(u[:half], y[:half], orders=orders, h=exp.h)
    validation, _, _ = _score(vmodel, u[half:], y[half:], names, None if white is None else white[half:])
    return ArxReport(
        experiment=exp.name,
        outputs=names,
        model=model,
        poles=arx_poles(model),
        full=full,
        validation=validation,
        validation_model=vmodel,
        split_index=half,
        selection=tuple(selection),
        white_box_note=white_box_note,
        white_box_poles=white_box_poles,
        detrended=detrend,
        validation_len=len(y) - half,
        samples=len(y),
    )


def white_box_simulation(spec: mujoco.MjSpec, exp: Experiment) -> tuple[np.ndarray | None, str]:
    """y_hat (N, ny) of the white-box model on a closed-loop record, controller in the loop, and a note."""
    from identification.compare import simulate_experiments

    if not exp.controller:
        return None, f"{exp.name} stores no controller settings: no closed-loop white-box simulation"
    y_hat = simulate_experiments(spec, [exp])[0]
    name = dict(exp.controller).get("name", "?")
    return y_hat, (
        f"white box: controller {name!r} (dataset settings) in the loop against the model, "
        "ideal sensors, started at rest from the first measured angles (the record stores no gains: "
        "the controller is designed on the model under test)"
    )


def white_box_poles(spec: mujoco.MjSpec, exp: Experiment) -> np.ndarray | None:
    """Poles (rad/s) of the white box linearized at the equilibrium the record's controller holds."""
    from twin.analytic import equilibrium_state, linearize
    from twin.controllers import CONTROLLERS, controller_equilibrium
    from twin.parameters import read_identifiable

    settings = dict(exp.controller or {})
    name = str(settings.get("name", ""))
    if name not in CONTROLLERS:
        return None
    equilibrium = str(settings.get("equilibrium", controller_equilibrium(name)))
    A, _ = linearize(read_identifiable(spec), equilibrium_state(equilibrium))
    return np.linalg.eigvals(A)


# -- output -------------------------------------------------------------------------------------


def _aic_table(selection: Sequence[tuple[ArxOrders, float]]) -> list[str]:
    """The AIC grid as rows na, columns (nb, nk), values AIC - min(AIC) (0 marks the choice)."""
    best = min(v for _, v in selection)
    cols = sorted({(o.nb, o.nk) for o, _ in selection})
    lines = ["  orders chosen by AIC = N log det(Lambda) + 2 d; AIC - min(AIC) over the grid:",
             "    " + " " * 5 + "".join(f"{f'nb={nb},nk={nk}':>13}" for nb, nk in cols)]
    for na in sorted({o.na for o, _ in selection}):
        cells = {(o.nb, o.nk): v - best for o, v in selection if o.na == na}
        lines.append(f"    na={na}" + "".join(f"{cells[c]:>13.1f}" if c in cells else " " * 13 for c in cols))
    return lines


def _complex(c: complex) -> str:
    return f"{c.real:+.2f}" if abs(c.imag) < 5e-3 else f"{c.real:+.2f}{c.imag:+.2f}j"


def _pct(v: float | None) -> str:
    return "diverged" if v is None else f"{v:8.2f}"


def format_report(report: ArxReport, *, dataset: str, model_name: str) -> str:
    """The table ``rotpend arx`` prints."""
    o = report.model.orders
    lines = [f"ARX on {report.experiment} of {dataset}: {report.samples} samples at h = {report.model.h * 1e3:g} ms"]
    lines.append("  model: A(q) y(t) = B(q) u(t) + e(t) (MATLAB arx), y = (" + ", ".join(report.outputs) + "), u = command")
    if report.selection:
        lines.extend(_aic_table(report.selection))
    else:
        lines.append("  orders given (the seed did not state the orders it used)")
    lines.append(f"  orders na={o.na} nb={o.nb} nk={o.nk}; {report.model.parameter_count()} coefficients"
                 + ("; means of the first half removed" if report.detrended else ""))
    zmax = float(np.max(np.abs(report.poles))) if len(report.poles) else 0.0
    if report.stable:
        lines.append(f"  identified model is STABLE (max |z| = {zmax:.4f})")
    else:
        unstable = [np.log(complex(z)) / report.model.h for z in report.poles if abs(z) >= 1.0]
        desc = ", ".join(_complex(c) for c in unstable)
        lines.append(f"  identified model is UNSTABLE (max |z| = {zmax:.4f}; s = {desc} rad/s): "
                     "its simulation on the recorded command diverges")
    if report.white_box_poles is not None:
        fast = [c for c in report.white_box_poles if c.real > 0]
        lines.append("  white box linearized at the record's equilibrium: unstable pole(s) "
                     + (", ".join(f"{_complex(c)} rad/s (|z| = {np.exp(c.real * report.model.h):.4f})" for c in fast)
                        or "none"))
    head = f"  {'fit% = 100 (1 - NRMSE)':<44}" + "".join(f"{n:>10}" for n in report.outputs)
    for title, score in (("whole record (estimation data)", report.full),
                         (f"validation: 2nd half, ARX from 1st half ({report.split_index} samples)", report.validation)):
        lines.append(f"  {title}")
        lines.append(head)
        rows = [("ARX one-step-ahead prediction", score.prediction),
                ("ARX simulation (compare's default)", score.simulation)]
        if score.white_box is not None:
            rows.append((f"white box {model_name} (closed-loop sim)", score.white_box))
        for label, fits in rows:
            lines.append(f"    {label:<42}" + "".join(f"{_pct(fits[n]):>10}" for n in report.outputs))
        if score.diverged_at is not None:
            lines.append(f"    (ARX simulation diverged at t = {score.diverged_at:.3f} s of this stretch)")
    lines.append("    seed §4 'goodness of fit' (MATLAB compare)  " + "".join(
        f"{SEED_FIT_PERCENT.get(n, math.nan):>10.2f}" for n in report.outputs) + "   (its own record)")
    lines.append(f"  {report.white_box_note}")
    return "\n".join(lines)


def plot_report(report: ArxReport, exp: Experiment, white_box: np.ndarray | None, path: Path) -> Path:
    """Measured vs ARX (prediction and simulation) vs white box, one panel per output; atomic write."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [exp.outputs.index(n) for n in report.outputs]
    y = exp.y[:, cols]
    u = exp.u
    if report.detrended:
        half = len(y) // 2
        offset_y, offset_u = y[:half].mean(axis=0), u[:half].mean(axis=0)
    else:
        offset_y, offset_u = np.zeros(y.shape[1]), np.zeros(u.shape[1])
    pred = predict_one_step(report.model, u - offset_u, y - offset_y) + offset_y
    sim = simulate_arx(report.model, u - offset_u, (y - offset_y)[: report.model.orders.start],
                       bound=_bound(y - offset_y)).y + offset_y
    t = exp.t - exp.t[0]
    fig, axes = plt.subplots(len(cols), 1, figsize=(10, 3.2 * len(cols)), sharex=True, squeeze=False)
    for k, (ax, name) in enumerate(zip(axes[:, 0], report.outputs, strict=True)):
        ax.plot(t, y[:, k], color="0.2", lw=1.0, label="measured")
        ax.plot(t, pred[:, k], color="tab:blue", lw=0.8, label=f"ARX 1-step ({_pct(report.full.prediction[name]).strip()}%)")
        ax.plot(t, sim[:, k], color="tab:orange", lw=0.8, label=f"ARX simulation ({_pct(report.full.simulation[name]).strip()}%)")
        if white_box is not None and report.full.white_box is not None:
            ax.plot(t, white_box[:, cols[k]], color="tab:green", lw=1.0,
                    label=f"white box ({_pct(report.full.white_box[name]).strip()}%)")
        lo, hi = float(np.min(y[:, k])), float(np.max(y[:, k]))
        pad = 0.25 * (hi - lo) + 1e-3
        ax.set_ylim(lo - pad, hi + pad)
        ax.set_ylabel(f"{name} (rad)")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    o = report.model.orders
    fig.suptitle(f"ARX({o.na},{o.nb},{o.nk}) on {report.experiment}: measured vs ARX vs white box (fit%)")
    fig.tight_layout()
    try:
        with atomic_output(path) as tmp:
            fig.savefig(tmp, format="png", dpi=80)
    finally:
        plt.close(fig)
    return path


# -- CLI ----------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", help="dataset folder (dataset.toml) or its dataset.toml")
    parser.add_argument("--orders", nargs=3, type=int, metavar=("NA", "NB", "NK"), default=None,
                        help=f"ARX orders (default {' '.join(map(str, DEFAULT_ORDERS))}; the seed did not state its own)")
    parser.add_argument("--select", action="store_true",
                        help="choose the orders by AIC over na 1..4, nb 1..4, nk 1..2 (prints the grid)")
    parser.add_argument("--model", default=None, help="white-box MJCF to compare (default: the shipped twin)")
    parser.add_argument("--experiment", default=None, help="closed-loop record to use (default: the first)")
    parser.add_argument("--detrend", action="store_true", help="remove the first half's means of u and y")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--plot", type=Path, default=None, metavar="OUT.png", help="measured vs ARX vs white box")


def run(args: argparse.Namespace) -> int:
    from identification.dataset import load_dataset
    from twin.model import DEFAULT_MODEL, load_spec

    if args.orders is not None and args.select:
        raise OptionError("--orders and --select: give one or the other")
    orders: ArxOrders | None
    if args.select:
        orders = None
    else:
        raw = args.orders if args.orders is not None else DEFAULT_ORDERS
        try:
            orders = ArxOrders(*raw)
        except ValueError as err:
            raise OptionError(f"--orders {' '.join(map(str, raw))}: {err}") from None
    if args.plot is not None and args.plot.suffix.lower() != ".png":
        raise OptionError(f"--plot {args.plot}: expected a .png file name")
    spec = load_spec(args.model)
    dataset = load_dataset(args.data, model_spec=spec)
    exp = closed_loop_record(dataset, args.experiment)
    print(f"arx: {exp.name}: white-box closed-loop simulation ...", file=sys.stderr, flush=True)
    white, note = white_box_simulation(spec, exp)
    report = analyze(exp, orders=orders, white_box=white, white_box_note=note,
                     white_box_poles=white_box_poles(spec, exp), detrend=args.detrend)
    model_name = Path(args.model).name if args.model else DEFAULT_MODEL.name
    if args.plot is not None:
        plot_report(report, exp, white, args.plot)
        print(f"arx: plot {args.plot}", file=sys.stderr)
    if args.json:
        out = {"dataset": str(dataset.path), "model": model_name, **report.as_dict()}
        print(json.dumps(out, indent=2))
    else:
        print(format_report(report, dataset=str(dataset.path), model_name=model_name))
    return 0
