"""``rotpend diagnose DATA --model M``: where the model fails, the residual tests, which effect is missing.

:func:`diagnose` gathers, on the current model (each run simulated from rest at its first reading):

- where it fails (:mod:`identification.residuals`): error per experiment/signal/window, residual
  binned against angle, velocity and command, around velocity reversals, near the sensors' wrap
  points and dead zones, flat reading bands, free-swing decay envelopes (measured and model), the
  lag of the input cross-correlation peak;
- the residual tests per driven run: whiteness, input cross-correlation (99% band), model error
  model;
- the search for the missing effect (identification.diagnosis.search: score test, refits, one
  likelihood-ratio test) and its decision;
- optionally a SINDy-style sparse regression of the acceleration residual of each freely swinging
  joint on a library of terms (:func:`sparse_discrepancy`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from identification import residuals as res
from identification.compare import Comparison, HeldOutNRMSE, compare, held_out_line, held_out_nrmse, open_loop
from identification.diagnosis.search import Search
from identification.diagnosis.select import Decision
from identification.diagnosis.text import describe, implausible_note
from identification.experiments import Experiment
from twin.effects import EFFECTS


@dataclass(frozen=True)
class SparseTerm:
    """One active term of the sparse discrepancy model: name and coefficient (rad/s^2 per unit)."""

    name: str
    coefficient: float


@dataclass(frozen=True)
class SparseDiscrepancy:
    """STLSQ fit of the acceleration residual of one joint: active terms and explained variance."""

    joint: str
    terms: tuple[SparseTerm, ...]
    explained: float


@dataclass(frozen=True)
class Diagnosis:
    """Everything ``diagnose`` found; see the module docstring."""

    comparison: Comparison = field(repr=False)
    breakdown: res.ErrorBreakdown
    binned: tuple[res.BinnedResidual, ...]
    reversals: tuple[tuple[str, res.WindowContrast], ...]
    bands: tuple[tuple[str, res.WindowContrast], ...]
    flat: tuple[tuple[str, res.FlatBand], ...]
    decay: tuple[tuple[str, res.DecayEnvelope, res.DecayEnvelope], ...]
    tests: tuple[tuple[str, res.CorrelationTest, res.ModelErrorModel | None], ...]
    delay: res.DelayEstimate | None
    search: Search | None
    sparse: tuple[SparseDiscrepancy, ...] = ()
    test_nrmse: HeldOutNRMSE | None = None  # the model under test's (None: no open-loop test runs)

    @property
    def verdict(self) -> str:
        """The decision in words (made from the values, never parsed back)."""
        if self.search is None:
            return "candidates not evaluated"
        note = implausible_note(self.search.decision)
        return describe(self.search.decision) + (f" {note}" if note else "")


def _wrap_points(spec: mujoco.MjSpec, joint: str) -> list[tuple[float, float]]:
    """Bands (rad of the wrapped angle) around the sensor's voltage wrap and its own dead zone."""
    out = []
    numerics = {n.name: np.asarray(n.data, dtype=float) for n in spec.numerics}
    gamma = numerics.get(f"sensor_{joint}_gamma")
    vmax = numerics.get("sensor_vmax")
    if gamma is not None and vmax is not None and gamma[1] != 0:
        theta = float(np.mod((vmax[0] - gamma[0]) / gamma[1], 2 * math.pi))
        out.append((max(0.0, theta - 0.1), min(2 * math.pi, theta + 0.1)))
    zone = numerics.get(f"effect_deadzone_{joint}")
    if zone is None:
        zone = numerics.get(f"sensor_{joint}_deadzone")
    if zone is not None and len(zone) >= 2:
        out.append((float(zone[0]) - 0.05, float(zone[1]) + 0.05))
    return out


def _pooled(experiments: Sequence[Experiment], predictions: Sequence[np.ndarray], joint: str):
    ys, es, vs, us = [], [], [], []
    for exp, pred in zip(experiments, predictions, strict=True):
        if joint not in exp.free_outputs:
            continue
        col = exp.outputs.index(joint)
        y = exp.y[:, col]
        ys.append(y)
        es.append(y - pred[:, col])
        vs.append(res.velocity(y, exp.h))
        us.append(exp.u[:, 0] if exp.u.shape[1] else np.zeros(len(y)))
    if not ys:
        return None
    return np.concatenate(ys), np.concatenate(es), np.concatenate(vs), np.concatenate(us)


_SPARSE_TERMS = ("v", "sign(v)", "v|v|", "v^3", "sin(theta)", "cos(theta)", "1")


def _acceleration_residuals(experiments: Sequence[Experiment], predictions: Sequence[np.ndarray], *, joint: str,
                            smooth: int) -> tuple[np.ndarray, np.ndarray] | None:  # fmt: skip
    """(X (n, 7), b (n,)): the library of :data:`_SPARSE_TERMS` on the measured motion of ``joint``
    in the free swings and the acceleration residual a_meas - a_model (rad/s^2) at every sample
    (:func:`sparse_discrepancy`); None without a free swing of ``joint``."""
    rows, target = [], []
    kernel = np.ones(smooth) / smooth
    for exp, pred in zip(experiments, predictions, strict=True):
        if exp.kind != "free_swing" or joint not in exp.free_outputs:
            continue
        col = exp.outputs.index(joint)
        y = np.convolve(exp.y[:, col], kernel, mode="valid")
        p = np.convolve(pred[:, col], kernel, mode="valid")
        if len(y) < 10:
            continue
        v = np.gradient(y, exp.h)
        a = np.gradient(v, exp.h) - np.gradient(np.gradient(p, exp.h), exp.h)
        sl = slice(3, -3)
        rows.append(
            np.column_stack([v, np.sign(v), v * np.abs(v), v**3, np.sin(y), np.cos(y), np.ones_like(v)])[sl]
        )
        target.append(a[sl])
    if not rows:
        return None
    return np.vstack(rows), np.concatenate(target)


def _thresholded_least_squares(Xs: np.ndarray, b: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """(coefficients, active mask) of sequentially thresholded least squares on the standardized
    library ``Xs``: terms below ``threshold`` of the largest coefficient dropped and the rest
    refitted until the active set settles (at most ten passes)."""
    active = np.ones(Xs.shape[1], dtype=bool)
    coef = np.zeros(Xs.shape[1])
    for _ in range(10):
        sol, *_ = np.linalg.lstsq(Xs[:, active], b, rcond=None)
        coef[:] = 0.0
        coef[active] = sol
        big = np.abs(coef) >= threshold * np.max(np.abs(coef)) if np.any(coef) else active
        if np.array_equal(big, active):
            break
        active = big
    return coef, active


def sparse_discrepancy(
    experiments: Sequence[Experiment],
    predictions: Sequence[np.ndarray],
    *,
    joint: str = "theta2",
    threshold: float = 0.05,
    smooth: int = 5,
) -> SparseDiscrepancy | None:
    """SINDy-style sparse regression of the acceleration residual of ``joint`` in the free swings.

    Accelerations are second differences of the (moving-average smoothed, ``smooth`` samples)
    measured and simulated angles; the residual a_meas - a_model is regressed on the library
    [v, sign(v), v|v|, v^3, sin(theta), cos(theta), 1] of the measured motion by sequentially
    thresholded least squares: terms whose standardized contribution is below ``threshold`` of
    the largest are dropped and the rest refitted (Brunton et al. 2016; Kaheman et al. 2019).
    """
    found = _acceleration_residuals(experiments, predictions, joint=joint, smooth=smooth)
    if found is None:
        return None
    X, b = found
    norms = np.linalg.norm(X, axis=0)
    norms[norms == 0] = 1.0
    Xs = X / norms
    coef, active = _thresholded_least_squares(Xs, b, threshold)
    fitted = Xs @ coef
    total = float(np.sum((b - b.mean()) ** 2))
    explained = 1.0 - float(np.sum((b - fitted) ** 2)) / total if total > 0 else 0.0
    terms = tuple(
        SparseTerm(n, float(c / s)) for n, c, s, a in zip(_SPARSE_TERMS, coef, norms, active, strict=True) if a
    )
    return SparseDiscrepancy(joint=joint, terms=terms, explained=explained)


def diagnose(
    spec: mujoco.MjSpec,
    experiments: Sequence[Experiment],
    *,
    model_name: str = "<spec>",
    candidates: bool = True,
    effects: Sequence[str] | None = None,
    reference: mujoco.MjSpec | None = None,
    executor=None,
    sparse: bool = False,
    progress: bool = True,
    max_nfev: int = 8,
) -> Diagnosis:
    """Where the model fails, the residual tests and (with ``candidates``) the search for the
    missing effect (identification.diagnosis.search.search; ``reference``: the priors' centre,
    default ``spec``; ``executor``: where the refits run, default here)."""
    experiments = tuple(experiments)
    comp = compare(spec, experiments, model_name=model_name, initial="rest")
    preds = comp.predictions
    breakdown = res.error_breakdown(experiments, preds, window=1.0)
    binned, reversals, bands, flat = _every_joints_evidence(spec, experiments, preds)
    decay = _decay_envelopes(experiments, preds)
    tests, delay = _input_tests(experiments, preds)
    held = None
    if open_loop([e for e in experiments if e.split == "test"]):
        held = held_out_nrmse(spec, experiments)
    found = None
    if candidates:
        from identification.diagnosis.search import search

        found = search(spec, experiments, reference=reference, effects=effects, executor=executor,
                       max_nfev=max_nfev, quiet=not progress)  # fmt: skip
    return Diagnosis(
        comparison=comp,
        breakdown=breakdown,
        binned=tuple(binned),
        reversals=tuple(reversals),
        bands=tuple(bands),
        flat=tuple(flat),
        decay=tuple(decay),
        tests=tuple(tests),
        delay=delay,
        search=found,
        sparse=_sparse_per_joint(experiments, preds) if sparse else (),
        test_nrmse=held,
    )


def _every_joints_evidence(spec: mujoco.MjSpec, experiments: Sequence[Experiment], preds: Sequence[np.ndarray]):
    """:func:`_joint_evidence` of every joint a run reads, its four lists joined."""
    binned, reversals, bands, flat = [], [], [], []
    for joint in sorted({j for e in experiments for j in e.free_outputs}):
        b, r, w, f = _joint_evidence(spec, experiments, preds, joint)
        binned += b
        reversals += r
        bands += w
        flat += f
    return binned, reversals, bands, flat


def _sparse_per_joint(experiments: Sequence[Experiment], preds: Sequence[np.ndarray]) -> tuple[SparseDiscrepancy, ...]:
    """:func:`sparse_discrepancy` of every joint that swings freely in some run."""
    joints = sorted({j for e in experiments if e.kind == "free_swing" for j in e.free_outputs})
    found = (sparse_discrepancy(experiments, preds, joint=j) for j in joints)
    return tuple(r for r in found if r is not None)


def _joint_evidence(spec: mujoco.MjSpec, experiments: Sequence[Experiment], preds: Sequence[np.ndarray], joint: str):
    """``joint``'s residual binned against its angle, velocity and the command, around velocity
    reversals, near sensor wrap points and in flat bands: four lists (empty when no run reads it)."""
    pooled = _pooled(experiments, preds, joint)
    if pooled is None:
        return [], [], [], []
    y, e, v, u = pooled
    wrapped = np.mod(y + math.pi, 2 * math.pi) - math.pi
    binned = [res.binned_residual(f"{joint} (rad)", wrapped, e, bins=12, range_=(-math.pi, math.pi)),
              res.binned_residual(f"d{joint}/dt (rad/s)", np.clip(v, -15, 15), e, bins=12)]  # fmt: skip
    if np.any(u != 0):
        binned.append(res.binned_residual(f"u ({joint} residual)", u, e, bins=10, range_=(-1.0, 1.0)))
    per_run = []
    for exp, pred in zip(experiments, preds, strict=True):
        if joint in exp.free_outputs:
            col = exp.outputs.index(joint)
            per_run.append((exp.y[:, col], exp.y[:, col] - pred[:, col], exp.h))
    inside = [res.reversal_residual(y_, e_, h=h_) for y_, e_, h_ in per_run]
    reversals = [(joint, _merge("velocity reversals", inside))]
    bands = []
    wraps = _wrap_points(spec, joint)
    if wraps:
        near = [res.band_residual(y_, e_, bands=wraps, what="near sensor wrap / dead zone") for y_, e_, _ in per_run]
        bands.append((joint, _merge("near sensor wrap / dead zone", near)))
    return binned, reversals, bands, [(joint, b) for b in res.flat_bands(experiments, joint)]


def _decay_envelopes(experiments: Sequence[Experiment], preds: Sequence[np.ndarray]) -> list:
    """(run and joint, measured envelope, simulated envelope) of every free swing's free joints,
    about its rest angle (the multiple of pi nearest the last tenth's median)."""
    decay = []
    for exp, pred in zip(experiments, preds, strict=True):
        if exp.kind != "free_swing":
            continue
        for joint in exp.free_outputs:
            col = exp.outputs.index(joint)
            centre = float(np.median(exp.y[-max(1, len(exp.t) // 10) :, col]))
            centre = round(centre / math.pi) * math.pi
            m = res.decay_envelope(exp.t, exp.y[:, col], centre=centre, min_amp=0.02)
            sim = res.decay_envelope(exp.t, pred[:, col], centre=centre, min_amp=0.02)
            decay.append((f"{exp.name} {joint}", m, sim))
    return decay


def _input_tests(experiments: Sequence[Experiment], preds: Sequence[np.ndarray]):
    """The residual tests against the input of every driven open-loop run (first free joint):
    (run and joint, correlation test, model-error model) per run, and the input delay whose
    cross-correlation peak stands furthest above its band (None without such runs)."""
    tests, delays = [], []
    for exp, pred in zip(experiments, preds, strict=True):
        if exp.kind in ("free_swing", "closed_loop") or not exp.u.shape[1] or not np.any(exp.u[:, 0]):
            continue
        for joint in exp.free_outputs[:1]:
            col = exp.outputs.index(joint)
            e = exp.y[:, col] - pred[:, col]
            if len(e) < 200 or np.std(e) == 0:
                continue
            t = res.correlation_test(e, exp.u[:, 0])
            mem = res.model_error_model(exp.u[:, 0], e, h=exp.h, order=20)
            tests.append((f"{exp.name} {joint}", t, mem))
            delays.append(res.input_delay(exp.u[:, 0], np.gradient(e), h=exp.h))
    return tests, (max(delays, key=lambda d: abs(d.peak) / d.band) if delays else None)


def _merge(what: str, parts: Sequence[res.WindowContrast]) -> res.WindowContrast:
    """Pool window contrasts of several runs (RMS weighted by their sample fractions)."""
    if not parts:
        return res.WindowContrast(what, 0.0, 0.0, 0.0, 0)
    fin = [p.rms_inside**2 * p.fraction_inside for p in parts]
    fout = [p.rms_outside**2 * (1 - p.fraction_inside) for p in parts]
    w_in = sum(p.fraction_inside for p in parts)
    w_out = sum(1 - p.fraction_inside for p in parts)
    return res.WindowContrast(
        what,
        math.sqrt(sum(fin) / w_in) if w_in > 0 else 0.0,
        math.sqrt(sum(fout) / w_out) if w_out > 0 else 0.0,
        w_in / len(parts),
        sum(p.events for p in parts),
    )


# -- text / JSON ---------------------------------------------------------------------------------
def summary_lines(d: Diagnosis) -> list[str]:
    """Plain-text findings, most useful first."""
    lines = [f"verdict: {d.verdict}", ""]
    if d.test_nrmse is not None:
        lines[1:1] = [f"model under test: {held_out_line(d.test_nrmse)}"]
    lines += _where_lines(d) + _evidence_lines(d)
    lines.append("")
    lines += _residual_test_lines(d)
    if d.search is not None:
        lines += search_lines(d.search)
    for sp in d.sparse:
        terms = ", ".join(f"{t.coefficient:+.3g} {t.name}" for t in sp.terms)
        lines.append("")
        lines.append(
            f"sparse regression of the {sp.joint} acceleration residual: {terms} (explains {100 * sp.explained:.0f}%)"
        )
    return lines


def _where_lines(d: Diagnosis) -> list[str]:
    """Where the residual is largest: by experiment and signal, then by kind of run."""
    lines = ["where it fails (RMS residual, rad):"]
    for c in d.breakdown.cells[:6]:
        lines.append(
            f"  {c.experiment:<20} {c.split:<5} {c.signal:<7} {c.rms:.4f}  worst 1 s window "
            f"{c.worst_window[0]:.1f}-{c.worst_window[1]:.1f} s: {c.worst_rms:.4f}"
        )
    for kind, v in sorted(d.breakdown.by_kind.items(), key=lambda kv: -kv[1]):
        lines.append(f"  by kind {kind:<11} {v:.4f}")
    return lines


def _evidence_lines(d: Diagnosis) -> list[str]:
    """What the residual correlates with: velocity reversals, the sensors' bands and dead zones,
    the state and command bins, the free swings' decay laws, the input's cross-correlation."""
    lines = []
    for joint, w in d.reversals:
        lines.append(
            f"  {joint}: residual near velocity reversals {w.ratio:.2f}x elsewhere ({w.events} reversals)"
        )
    for joint, w in d.bands:
        lines.append(f"  {joint}: residual near sensor wrap/dead zone {w.ratio:.2f}x elsewhere")
    for joint, b in d.flat:
        lines.append(
            f"  {joint}: flat readings (dead zone) in [{b.lo:.3f}, {b.hi:.3f}] rad of the wrapped angle, "
            f"{b.crossings} crossings"
        )
    for b in d.binned:
        lo, hi = b.worst_bin
        lines.append(
            f"  residual vs {b.variable}: worst bin [{lo:.2f}, {hi:.2f}], {b.concentration:.2f}x the overall RMS"
        )
    laws: dict[tuple[str, str], int] = {}
    for _, m, s in d.decay:
        if m.law != "none":
            laws[(m.law, s.law)] = laws.get((m.law, s.law), 0) + 1
    for (m, s), k in sorted(laws.items(), key=lambda kv: -kv[1]):
        lines.append(f"  free-swing decay: measured {m}, model {s} ({k} swings)")
    if d.delay is not None:
        lines.append(
            f"  input cross-correlation peak at lag {d.delay.lag} ({1000 * d.delay.seconds:.0f} ms), "
            f"{abs(d.delay.peak) / d.delay.band:.1f}x the 99% band"
        )
    return lines


def _residual_test_lines(d: Diagnosis) -> list[str]:
    lines = ["residual tests (driven runs; 99% band, lags +-25):"]
    for label, t, mem in d.tests:
        extra = (
            f", model error model falsifies {100 * mem.falsified_fraction:.0f}% of 0-100 Hz" if mem else ""
        )
        lines.append(
            f"  {label:<24} autocorr outside {100 * t.auto_outside:3.0f}%  cross outside {100 * t.cross_outside:3.0f}%"
            f" (peak lag {t.cross_peak_lag}){extra}"
        )
    return lines


def search_lines(found: Search) -> list[str]:
    """The score test and the refits as text lines."""
    lines = ["", "score test at the null refit (chi2(1) in effective samples; best first):"]
    for sc in found.screens:
        lines.append(f"  {sc.candidate.label:<28} {sc.statistic:12.1f}")
    lines.append("")
    lines.append(f"refits (MAP, train windows; LR against the null, critical {found.decision.threshold:.1f} for an effect):")
    lines.append(f"  {'candidate':<28} {'size':>12} {'LR':>10} {'test MSE/noise':>14}")
    lines.append(f"  {'(null: parameters only)':<28} {'':>12} {'':>10} {found.null.test_mse:14.2f}")
    from identification.diagnosis.select import statistic_of

    for r in found.refits:
        mse = f"{r.test_mse:14.2f}" if r.test is not None else f"{'-':>14}"
        lines.append(f"  {r.label:<28} {r.value:12.4g} {statistic_of(r, found.null):10.1f} {mse}  "
                     f"{r.added.unit}")  # type: ignore[union-attr]  # fmt: skip
    lines.append("  (test MSE: the null and the accepted refit, the two the decision reads on the test runs)")
    return lines


def _num(x: float | None) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def as_dict(d: Diagnosis) -> dict[str, object]:
    """The diagnosis as JSON-ready values (NaN as None): the verdict, the test NRMSE, where the
    error sits, the residual tests, the search's decision when one ran and the sparse terms."""
    out: dict[str, object] = {
        "verdict": d.verdict,
        "test_nrmse": d.test_nrmse.as_dict() if d.test_nrmse is not None else None,
        "missing": None,
        "comparison": d.comparison.as_dict(),
        "where": _where_dict(d),
        "tests": [
            {
                "run": label,
                "auto_outside": t.auto_outside,
                "cross_outside": t.cross_outside,
                "cross_peak_lag": t.cross_peak_lag,
                "band": t.band,
                "mem_falsified_fraction": mem.falsified_fraction if mem else None,
            }
            for label, t, mem in d.tests
        ],
    }
    if d.search is not None:
        out.update(search_dict(d.search))
    if d.sparse:
        out["sparse"] = [
            {"joint": s.joint, "terms": {t.name: t.coefficient for t in s.terms}, "explained": s.explained}
            for s in d.sparse
        ]
    return out


def _where_dict(d: Diagnosis) -> dict[str, object]:
    """Where the error sits: per cell, per experiment kind, at reversals, in sensor bands, binned
    by state, in the decay laws and the input-output delay."""
    return {
        "cells": [
            {
                "experiment": c.experiment,
                "split": c.split,
                "signal": c.signal,
                "rms_rad": _num(c.rms),
                "worst_window_s": list(c.worst_window),
                "worst_rms_rad": _num(c.worst_rms),
            }
            for c in d.breakdown.cells
        ],
        "by_kind_rms_rad": {k: _num(v) for k, v in d.breakdown.by_kind.items()},
        "reversals": {j: {"ratio": _num(w.ratio), "events": w.events} for j, w in d.reversals},
        "sensor_bands": {j: {"ratio": _num(w.ratio)} for j, w in d.bands},
        "flat_bands": [{"joint": j, "lo": b.lo, "hi": b.hi, "crossings": b.crossings} for j, b in d.flat],
        "binned": [
            {"variable": b.variable, "edges": b.edges.tolist(), "rms": [_num(x) for x in b.rms],
             "concentration": _num(b.concentration)}
            for b in d.binned
        ],
        "decay": [
            {"run": label, "measured": m.law, "model": s.law, "measured_terms": m.terms,
             "exponent": _num(m.exponent)}
            for label, m, s in d.decay
        ],
        "delay": None
        if d.delay is None
        else {"lag": d.delay.lag, "seconds": d.delay.seconds, "peak": d.delay.peak, "band": d.delay.band},
    }


def search_dict(found: Search) -> dict[str, object]:
    """The search's decision, screens and refits as JSON-ready values."""
    from identification.diagnosis.select import decision_dict, statistic_of

    num = _num
    dec = found.decision
    return {
        "decision": decision_dict(dec),
        "missing": None if not dec.missing else {"effect": dec.effect, "joint": dec.joint, "value": dec.size,
                                                  "interval": [num(v) for v in dec.interval]},
        "noise_floor_rad": found.floor,
        "seconds": found.seconds,
        "null": {"test_mse_over_noise": num(found.null.test_mse), "parameters": dict(found.null.parameters),
                 "prior_z": dict(found.null.prior_z)},
        "screens": [{"candidate": sc.candidate.label, "statistic": num(sc.statistic), "size": num(sc.size)}
                    for sc in found.screens],
        "refits": [{"effect": r.added.effect, "joint": r.added.joint, "value": r.value, "stderr": num(r.stderr),  # type: ignore[union-attr]
                    "statistic": num(statistic_of(r, found.null)), "test_mse_over_noise": num(r.test_mse),
                    "train_mse_over_noise": num(r.train.mse), "parameters": dict(r.parameters)}
                   for r in found.refits],
    }  # fmt: skip


def report_sections(d: Diagnosis, out_dir: Path, *, prefix: str = "diagnose"):
    """Report sections (with plots written to ``out_dir``) for a diagnosis."""
    from identification.report import Section, Table

    sections = []
    images = _evidence_images(d, out_dir, prefix)
    where_rows = [
        [
            c.experiment,
            c.split,
            c.signal,
            f"{c.rms:.4f}",
            f"{c.worst_window[0]:.1f}-{c.worst_window[1]:.1f}",
            f"{c.worst_rms:.4f}",
        ]
        for c in d.breakdown.cells[:12]
    ]
    sections.append(
        Section(
            heading="Where the model fails",
            text=[line.strip() for line in _evidence_lines(d)],
            tables=[
                Table(
                    ["experiment", "split", "signal", "RMS (rad)", "worst window (s)", "worst RMS"],
                    where_rows,
                    caption="largest residuals first",
                )
            ],
            images=images,
        )
    )
    if d.search is not None:
        sections.append(search_section(d.search, out_dir, prefix=prefix))
    return sections


def _evidence_images(d: Diagnosis, out_dir: Path, prefix: str) -> list[tuple[Path, str]]:
    """The evidence's plots (binned residual, decay envelopes, residual tests) with their captions."""
    from identification import plots

    images = []
    if d.binned:
        images.append(
            (
                plots.plot_binned(d.binned, out_dir / f"{prefix}_binned.png"),
                "residual RMS against angle, velocity and command",
            )
        )
    if d.decay:
        images.append(
            (
                plots.plot_decay([(lab, m) for lab, m, _ in d.decay[:8]], out_dir / f"{prefix}_decay.png"),
                "measured free-swing decay envelopes",
            )
        )
    if d.tests:
        images.append(
            (
                plots.plot_residual_tests(d.tests[:4], out_dir / f"{prefix}_tests.png"),
                "residual tests: autocorrelation, input cross-correlation (99% band shaded), model error model",
            )
        )
    return images


def search_section(found: Search, out_dir: Path, *, prefix: str = "diagnose",
                   heading: str = "Which physical effect is missing", decision: Decision | None = None):  # fmt: skip
    """The report section of a search: the decision (``decision``, default the search's: an improve
    round's reports the joint refit's size), the refits and a card for the accepted effect."""
    from identification import plots
    from identification.diagnosis.select import statistic_of
    from identification.report import MSE_NOISE, Card, Section, Table, effect_place

    rows = [["null: parameters only", "-", "-", f"{found.null.test_mse:.2f}"]]
    rows += [[r.label, f"{r.value:.4g} {r.added.unit}", f"{statistic_of(r, found.null):.1f}",  # type: ignore[union-attr]
              f"{r.test_mse:.2f}" if r.test is not None else "-"]
             for r in found.refits]  # fmt: skip
    decision = decision if decision is not None else found.decision
    cards = []
    if decision.missing:
        card = EFFECTS[decision.effect]  # type: ignore[index]
        cards.append(Card(title=f"{effect_place(card.name, decision.joint)}: {decision.size:.4g} {card.unit}",
                          entries=[("Effect", card.title), ("Physics", card.physics),
                                   ("Signature in data", card.signature), ("In the MJCF", card.mjcf)],
                          highlight=True))  # fmt: skip
    images = []
    if found.screens:
        img = plots.plot_ranking([sc.candidate.label for sc in found.screens], [sc.statistic for sc in found.screens],
                                 found.decision.threshold, out_dir / f"{prefix}_ranking.png",
                                 xlabel="score statistic at the null refit (chi2(1), effective samples)",
                                 baseline_label="acceptance level", highlight=found.accepted.label if found.accepted else None)  # fmt: skip
        images.append((img, "score test of every candidate (green: the effect the refits' test accepted); the dashed "
                            "line is that test's acceptance level"))  # fmt: skip
    text = ["Every candidate effect was score-tested at the null refit (the model's own parameters refitted under "
            "their priors on the multiple-shooting windows of the train runs), the best ones refitted with every "
            "parameter, and one likelihood-ratio test decided. Noise floor (from third differences of the data): "
            + ", ".join(f"{j} {1000 * sd:.2f} mrad" for j, sd in found.floor.items()) + ". The held-out column (every test "
            "sample's squared residual over the noise variance, averaged) is filled for the null and the accepted "
            "refit, the two the decision reads on the test runs; the decision reads the median over signals of each "
            "one's mean, which one run the model misses does not dominate."]  # fmt: skip
    note = implausible_note(decision)
    if note:
        text.append(note)
    if decision is not found.decision:
        text.append("The table's sizes are the candidates' refits, each stopped on its iteration budget; the size "
                    "above is that of the joint refit of every parameter and effect, the model this round writes.")  # fmt: skip
    return Section(heading=heading, verdict=describe(decision), text=text,
                   tables=[Table(["candidate", "size", "LR", MSE_NOISE], rows)], cards=cards, images=images)  # fmt: skip


# -- CLI ------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", help="dataset folder (dataset.toml)")
    parser.add_argument("--model", required=True, help="MJCF model to diagnose")
    parser.add_argument("--json", action="store_true", help="print the findings as JSON")
    parser.add_argument("--report", metavar="DIR", help="write plots and an HTML report to DIR")
    parser.add_argument("--effects", help="comma-separated effect names to try (default: the whole library)")
    parser.add_argument("--workers", type=int, default=2, help="local worker processes for the refits (default 2)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run the refits on a Dask scheduler (pip install -e \".[dask]\")")  # fmt: skip
    parser.add_argument("--priors", metavar="MJCF", help="model whose values centre the priors (default: --model)")
    parser.add_argument("--sparse", action="store_true", help="also run the sparse (SINDy-style) regression")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr (results and errors only)")


def run(args: argparse.Namespace) -> int:
    from identification.compare import load_inputs
    from identification.diagnosis.candidate import parse_effects
    from identification.diagnosis.executor import executor_for
    from twin.model import load_spec

    effects = parse_effects(args.effects)  # before any work: the option is part of the input
    spec, experiments = load_inputs(args.data, args.model)
    reference = load_spec(args.priors) if args.priors else None
    with executor_for(workers=args.workers, scheduler=args.scheduler) as ex:
        d = diagnose(spec, experiments, model_name=str(args.model), effects=effects, reference=reference,
                     executor=ex, sparse=args.sparse, progress=not args.quiet)  # fmt: skip
    if args.report:
        from identification.compare import comparison_section
        from identification.plots import plot_comparison
        from identification.report import write_report

        out = Path(args.report)
        out.mkdir(parents=True, exist_ok=True)
        images = plot_comparison(d.comparison, out, max_plots=6)
        page = write_report(
            out / "diagnose.html",
            title=f"rotpend diagnose: {Path(args.model).name}",
            sections=[comparison_section(d.comparison, images=images), *report_sections(d, out)],
        )
        print(f"report: {page}", file=sys.stderr)
    if args.json:
        print(json.dumps(as_dict(d), indent=2, default=float))
    else:
        print("\n".join(summary_lines(d)))
    return 0
