"""``rotpend diagnose DATA --model M``: where the model fails, the residual tests, which effect is missing.

:func:`diagnose` gathers, on the current model (each run simulated from rest at its first reading):

- where it fails (:mod:`identification.residuals`): error per experiment/signal/window, residual
  binned against angle, velocity and command, around velocity reversals, near the sensors' wrap
  points and dead zones, flat reading bands, free-swing decay envelopes (measured and model), the
  lag of the input cross-correlation peak;
- the residual tests per driven run: whiteness, input cross-correlation (99% band), model error
  model;
- the candidate ranking (:mod:`identification.candidates`) and its verdict;
- optionally a SINDy-style sparse regression of the link-2 acceleration residual of the free
  swings on a library of terms (:func:`sparse_discrepancy`).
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
from identification.candidates import PARAMETERS_ONLY, CandidateResult, Ranking, evaluate_candidates
from identification.compare import Comparison, HeldOutNRMSE, compare, held_out_line, held_out_nrmse, open_loop
from identification.experiments import Experiment
from twin.effects import EFFECTS
from twin.errors import OptionError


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
    ranking: Ranking | None
    sparse: tuple[SparseDiscrepancy, ...] = ()
    test_nrmse: HeldOutNRMSE | None = None  # the model under test's (None: no open-loop test runs)

    @property
    def verdict(self) -> str:
        return self.ranking.verdict if self.ranking is not None else "candidates not evaluated"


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
    names = ("v", "sign(v)", "v|v|", "v^3", "sin(theta)", "cos(theta)", "1")
    X = np.vstack(rows)
    b = np.concatenate(target)
    norms = np.linalg.norm(X, axis=0)
    norms[norms == 0] = 1.0
    Xs = X / norms
    active = np.ones(X.shape[1], dtype=bool)
    coef = np.zeros(X.shape[1])
    for _ in range(10):
        sol, *_ = np.linalg.lstsq(Xs[:, active], b, rcond=None)
        coef[:] = 0.0
        coef[active] = sol
        big = np.abs(coef) >= threshold * np.max(np.abs(coef)) if np.any(coef) else active
        if np.array_equal(big, active):
            break
        active = big
    fitted = Xs @ coef
    total = float(np.sum((b - b.mean()) ** 2))
    explained = 1.0 - float(np.sum((b - fitted) ** 2)) / total if total > 0 else 0.0
    terms = tuple(
        SparseTerm(n, float(c / s)) for n, c, s, a in zip(names, coef, norms, active, strict=True) if a
    )
    return SparseDiscrepancy(joint=joint, terms=terms, explained=explained)


def diagnose(
    spec: mujoco.MjSpec,
    experiments: Sequence[Experiment],
    *,
    model_name: str = "<spec>",
    candidates: bool = True,
    effects: Sequence[str] | None = None,
    refit_top: int = 3,
    workers: int = 2,
    sparse: bool = False,
    progress: bool = True,
    max_nfev: int = 8,
    start: mujoco.MjSpec | None = None,
    polish: int = 4,
    refit_at_floor: bool = False,
    widen: bool = True,
    staged_parameters_only: CandidateResult | None = None,
) -> Diagnosis:
    """Where the model fails, the residual tests and (with ``candidates``) the ranking of effects.

    Candidate refits re-run the staged identification from the combinations of ``start`` (None:
    ``spec``'s own) plus ``polish`` polish iterations (identification.candidates.refit_candidate);
    a model at the noise floor is neither screened nor refitted unless ``refit_at_floor``; with ``widen``,
    when no refitted candidate explains the error every other screened one is refitted too;
    ``staged_parameters_only`` (a CandidateResult) saves the parameters-only candidate's staged
    refit when it was made before (identification.candidates.evaluate_candidates).
    """
    experiments = tuple(experiments)
    comp = compare(spec, experiments, model_name=model_name, initial="rest")
    preds = comp.predictions
    breakdown = res.error_breakdown(experiments, preds, window=1.0)
    joints = sorted({j for e in experiments for j in e.free_outputs})
    binned, reversals, bands, flat = [], [], [], []
    for joint in joints:
        pooled = _pooled(experiments, preds, joint)
        if pooled is None:
            continue
        y, e, v, u = pooled
        wrapped = np.mod(y + math.pi, 2 * math.pi) - math.pi
        binned.append(res.binned_residual(f"{joint} (rad)", wrapped, e, bins=12, range_=(-math.pi, math.pi)))
        binned.append(res.binned_residual(f"d{joint}/dt (rad/s)", np.clip(v, -15, 15), e, bins=12))
        if np.any(u != 0):
            binned.append(res.binned_residual(f"u ({joint} residual)", u, e, bins=10, range_=(-1.0, 1.0)))
        per_run = []
        for exp, pred in zip(experiments, preds, strict=True):
            if joint in exp.free_outputs:
                col = exp.outputs.index(joint)
                per_run.append((exp.y[:, col], exp.y[:, col] - pred[:, col], exp.h))
        inside = [res.reversal_residual(y_, e_, h=h_) for y_, e_, h_ in per_run]
        reversals.append((joint, _merge("velocity reversals", inside)))
        wraps = _wrap_points(spec, joint)
        if wraps:
            near = [
                res.band_residual(y_, e_, bands=wraps, what="near sensor wrap / dead zone")
                for y_, e_, _ in per_run
            ]
            bands.append((joint, _merge("near sensor wrap / dead zone", near)))
        flat.extend((joint, b) for b in res.flat_bands(experiments, joint))
    decay = []
    for exp, pred in zip(experiments, preds, strict=True):
        if exp.kind != "free_swing":
            continue
        for joint in exp.free_outputs:
            col = exp.outputs.index(joint)
            centre = float(np.median(exp.y[-max(1, len(exp.t) // 10) :, col]))
            centre = round(centre / math.pi) * math.pi  # rest angle: a multiple of pi (down for a free link)
            m = res.decay_envelope(exp.t, exp.y[:, col], centre=centre, min_amp=0.02)
            s = res.decay_envelope(exp.t, pred[:, col], centre=centre, min_amp=0.02)
            decay.append((f"{exp.name} {joint}", m, s))
    tests = []
    delays = []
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
    delay = max(delays, key=lambda d: abs(d.peak) / d.band) if delays else None
    held = None
    if open_loop([e for e in experiments if e.split == "test"]):
        held = held_out_nrmse(spec, experiments)
    ranking = None
    if candidates:
        ranking = evaluate_candidates(
            spec, experiments, effects=effects, refit_top=refit_top, workers=workers, progress=progress,
            max_nfev=max_nfev, start=start, polish=polish, refit_at_floor=refit_at_floor,
            widen=widen, staged_parameters_only=staged_parameters_only, current=held,
        )  # fmt: skip
    sp = ()
    if sparse:
        found = sparse_discrepancy(experiments, preds)
        sp = (found,) if found is not None else ()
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
        ranking=ranking,
        sparse=sp,
        test_nrmse=held,
    )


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
    lines.append("where it fails (RMS residual, rad):")
    for c in d.breakdown.cells[:6]:
        lines.append(
            f"  {c.experiment:<20} {c.split:<5} {c.signal:<7} {c.rms:.4f}  worst 1 s window "
            f"{c.worst_window[0]:.1f}-{c.worst_window[1]:.1f} s: {c.worst_rms:.4f}"
        )
    for kind, v in sorted(d.breakdown.by_kind.items(), key=lambda kv: -kv[1]):
        lines.append(f"  by kind {kind:<11} {v:.4f}")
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
    lines.append("")
    lines.append("residual tests (driven runs; 99% band, lags +-25):")
    for label, t, mem in d.tests:
        extra = (
            f", model error model falsifies {100 * mem.falsified_fraction:.0f}% of 0-100 Hz" if mem else ""
        )
        lines.append(
            f"  {label:<24} autocorr outside {100 * t.auto_outside:3.0f}%  cross outside {100 * t.cross_outside:3.0f}%"
            f" (peak lag {t.cross_peak_lag}){extra}"
        )
    if d.ranking is not None:
        lines.append("")
        lines.append("candidate effects (refitted on train, scored on test; best first):")
        lines.append(
            f"  {'candidate':<28} {'size':>12} {'test NRMSE':>10} {'test MSE/noise':>14} {'BIC(train)':>11}"
        )
        lines.append(
            f"  {'(current model)':<28} {'':>12} {d.ranking.current_test.mean_nrmse:10.4f} "
            f"{1 + d.ranking.current_test.excess:14.2f}"
        )
        for r in d.ranking.results:
            unit = EFFECTS[r.candidate.effect].unit if r.candidate.effect != PARAMETERS_ONLY else ""
            size = f"{r.value:.4g}" if r.candidate.effect != PARAMETERS_ONLY else "-"
            lines.append(
                f"  {r.label:<28} {size:>12} {r.test.mean_nrmse:10.4f} {1 + r.test.excess:14.2f} {r.bic:11.0f}  {unit}"
            )
        refit = {r.label for r in d.ranking.results}
        rest = [s for s in d.ranking.screens if s.candidate.label not in refit]
        if d.ranking.not_refitted:
            lines.append(f"  none screened or refitted: {d.ranking.not_refitted} (--refit-at-floor screens and "
                         "refits anyway)")  # fmt: skip
        elif d.ranking.widened:
            lines.append(f"  no candidate the screen chose explained the error: the other {d.ranking.widened} "
                         "were refitted too (--no-widen stops at the screen's choice)")  # fmt: skip
        elif rest:
            lines.append(
                "  screened out (one Gauss-Newton step did not reach the top): "
                + ", ".join(s.candidate.label for s in rest)
            )
    for sp in d.sparse:
        terms = ", ".join(f"{t.coefficient:+.3g} {t.name}" for t in sp.terms)
        lines.append("")
        lines.append(
            f"sparse regression of the {sp.joint} acceleration residual: {terms} (explains {100 * sp.explained:.0f}%)"
        )
    return lines


def as_dict(d: Diagnosis) -> dict[str, object]:
    def num(x: float) -> float | None:
        return float(x) if x is not None and math.isfinite(x) else None

    out: dict[str, object] = {
        "verdict": d.verdict,
        "test_nrmse": d.test_nrmse.as_dict() if d.test_nrmse is not None else None,
        "missing": None,
        "comparison": d.comparison.as_dict(),
        "where": {
            "cells": [
                {
                    "experiment": c.experiment,
                    "split": c.split,
                    "signal": c.signal,
                    "rms_rad": num(c.rms),
                    "worst_window_s": list(c.worst_window),
                    "worst_rms_rad": num(c.worst_rms),
                }
                for c in d.breakdown.cells
            ],
            "by_kind_rms_rad": {k: num(v) for k, v in d.breakdown.by_kind.items()},
            "reversals": {j: {"ratio": num(w.ratio), "events": w.events} for j, w in d.reversals},
            "sensor_bands": {j: {"ratio": num(w.ratio)} for j, w in d.bands},
            "flat_bands": [{"joint": j, "lo": b.lo, "hi": b.hi, "crossings": b.crossings} for j, b in d.flat],
            "binned": [
                {
                    "variable": b.variable,
                    "edges": b.edges.tolist(),
                    "rms": [num(x) for x in b.rms],
                    "concentration": num(b.concentration),
                }
                for b in d.binned
            ],
            "decay": [
                {
                    "run": label,
                    "measured": m.law,
                    "model": s.law,
                    "measured_terms": m.terms,
                    "exponent": num(m.exponent),
                }
                for label, m, s in d.decay
            ],
            "delay": None
            if d.delay is None
            else {"lag": d.delay.lag, "seconds": d.delay.seconds, "peak": d.delay.peak, "band": d.delay.band},
        },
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
    if d.ranking is not None:
        rk = d.ranking
        if rk.missing is not None:
            out["missing"] = {
                "effect": rk.missing.candidate.effect,
                "joint": rk.missing.candidate.joint,
                "value": rk.missing.value,
                "stderr": num(rk.missing.stderr),
            }
        out["ranking"] = {
            "current": {
                "test_nrmse": num(rk.current_test.mean_nrmse),
                "test_mse_over_noise": num(1 + rk.current_test.excess),
            },
            "noise_floor_rad": rk.floor,
            "seconds": rk.seconds,
            "candidates": [
                {
                    "effect": r.candidate.effect,
                    "joint": r.candidate.joint,
                    "value": r.value,
                    "stderr": num(r.stderr),
                    "parameters": r.parameters,
                    "test_nrmse": num(r.test.mean_nrmse),
                    "train_nrmse": num(r.train.mean_nrmse),
                    "test_mse_over_noise": num(1 + r.test.excess),
                    "bic_train": num(r.bic),
                }
                for r in rk.results
            ],
            "screened": [
                {"candidate": s.candidate.label, "predicted_typical_train_mse_over_noise": s.predicted} for s in rk.screens
            ],
            "not_refitted": rk.not_refitted or None,
            "widened": rk.widened,
        }
    if d.sparse:
        out["sparse"] = [
            {"joint": s.joint, "terms": {t.name: t.coefficient for t in s.terms}, "explained": s.explained}
            for s in d.sparse
        ]
    return out


def labelled_verdict(verdict: str) -> str:
    """The verdict with its NRMSE named for what it is: the candidates' score, each test run from
    an initial state fitted to it (identification.report.TEST_X0_FITTED)."""
    from identification.report import TEST_X0_FITTED

    return verdict.replace("test NRMSE ", f"{TEST_X0_FITTED}: ")


def report_sections(d: Diagnosis, out_dir: Path, *, prefix: str = "diagnose"):
    """Report sections (with plots written to ``out_dir``) for a diagnosis."""
    from identification import plots
    from identification.report import MSE_NOISE, TEST_X0_FITTED, Card, Section, Table, effect_place

    sections = []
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
            text=summary_lines(d)[2 : summary_lines(d).index("")] if "" in summary_lines(d)[2:] else [],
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
    if d.ranking is not None:
        rk = d.ranking
        rows = [
            [
                f"model under test ({Path(d.comparison.model).name})",
                "",
                "",
                f"{rk.current_test.mean_nrmse:.4f}",
                f"{1 + rk.current_test.excess:.2f}",
                "",
            ]
        ]
        cards = []
        for k, r in enumerate(rk.results):
            eff = r.candidate.effect
            unit = EFFECTS[eff].unit if eff != PARAMETERS_ONLY else ""
            rows.append(
                [
                    r.label,
                    f"{r.value:.4g} {unit}" if eff != PARAMETERS_ONLY else "-",
                    ", ".join(f"{p}={v:.4g}" for p, v in r.parameters.items()),
                    f"{r.test.mean_nrmse:.4f}",
                    f"{1 + r.test.excess:.2f}",
                    f"{r.bic:.0f}",
                ]
            )
            if eff != PARAMETERS_ONLY:
                card = EFFECTS[eff]
                cards.append(
                    Card(
                        title=f"{k + 1}. {effect_place(eff, r.candidate.joint)}: {r.value:.4g} {card.unit}",
                        entries=[
                            ("Effect", card.title),
                            ("Physics", card.physics),
                            ("Signature in data", card.signature),
                            ("In the MJCF", card.mjcf),
                            (
                                "Refit",
                                f"{TEST_X0_FITTED} {rk.current_test.mean_nrmse:.4f} -> {r.test.mean_nrmse:.4f}",
                            ),
                        ],
                        highlight=rk.missing is not None and r is rk.missing,
                    )
                )
        ranked_images = []
        if rk.results:
            img = plots.plot_ranking(
                [r.label for r in rk.results],
                [r.test.mean_nrmse for r in rk.results],
                rk.current_test.mean_nrmse,
                out_dir / f"{prefix}_ranking.png",
            )
            ranked_images.append((img, f"{TEST_X0_FITTED} per refitted candidate"))
        sections.append(
            Section(
                heading="Which physical effect is missing",
                verdict=labelled_verdict(rk.verdict),
                text=[
                    ("" if rk.not_refitted else
                     "Every candidate was screened (one linearized least-squares step from the model under test), and the "
                     "best were refitted: the effect added to a copy of the model and every combination re-identified with "
                     "it on the train runs (the staged identification from the start values, and a polish of the model "
                     "under test; the one that fits train better is kept), then scored on the test runs. ")
                    + "Noise floor (from third differences of the data): "
                    + ", ".join(f"{j} {1000 * s:.2f} mrad" for j, s in rk.floor.items())
                    + f". Candidates are scored by {TEST_X0_FITTED} and {MSE_NOISE} (defined at the top of the page)."
                ]
                + ([f"None was screened or refitted: {rk.not_refitted}."] if rk.not_refitted else [])
                + ([f"No candidate the screen chose explained the error, so the other {rk.widened} were refitted "
                    "too before the verdict."] if rk.widened else []),
                tables=[
                    Table(
                        [
                            "candidate",
                            "size",
                            "refitted parameters",
                            TEST_X0_FITTED,
                            MSE_NOISE,
                            "BIC (train)",
                        ],
                        rows,
                    )
                ],
                cards=cards,
                images=ranked_images,
            )
        )
    return sections


# -- CLI ------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", help="dataset folder (dataset.toml)")
    parser.add_argument("--model", required=True, help="MJCF model to diagnose")
    parser.add_argument("--json", action="store_true", help="print the findings as JSON")
    parser.add_argument("--report", metavar="DIR", help="write plots and an HTML report to DIR")
    parser.add_argument("--effects", help="comma-separated effect names to try (default: the whole library)")
    parser.add_argument(
        "--refit-top", type=int, default=3, help="screened candidates refitted in full (default 3)"
    )
    parser.add_argument("--workers", type=int, default=2, help="parallel refits (default 2)")
    parser.add_argument("--no-widen", action="store_true",
                        help="when no refitted candidate explains the error, say so instead of refitting the "
                        "candidates the screen ranked lower")  # fmt: skip
    parser.add_argument("--refit-at-floor", action="store_true",
                        help="screen and refit the candidates even when the model is at the noise floor (the "
                        "verdict is then fixed; the refits only fill the ranking table)")  # fmt: skip
    parser.add_argument("--sparse", action="store_true", help="also run the sparse (SINDy-style) regression")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr (results and errors only)")
    parser.add_argument(
        "--start",
        default=None,
        help="combinations the candidate refits start from: twin (the shipped model's; the default for the "
        "shipped model), model (the model under test's; the default for any other), table4, table9 (the "
        "seed's tables) or an MJCF file",
    )


def is_shipped(model: str | Path | None) -> bool:
    """Whether ``model`` is the shipped model: its file, or an MJCF with the same content."""
    from twin.model import DEFAULT_MODEL, load_spec

    if model is None or Path(model).resolve() == DEFAULT_MODEL:
        return True
    return load_spec(model).to_xml() == load_spec().to_xml()


def default_start(model: str | Path | None) -> str:
    """``--start``'s default: the shipped model's combinations (``twin``) for the shipped model,
    the model under test's own (``model``) for any other: another rig's, or one fitted to data."""
    return "twin" if is_shipped(model) else "model"


def start_spec(name: str | None, spec: mujoco.MjSpec, *, model: str | Path | None = None) -> mujoco.MjSpec | None:
    """The start of the candidate refits for ``--start NAME`` (None: :func:`default_start` of the
    file ``model``) on ``spec``; the result None means the model under test's own combinations.
    The shipped rig's values (twin, the seed's tables) are refused for a model of another rig
    (other bodies, joints or actuators)."""
    from identification.staged import START_TABLES, gap_closed, shipped_rig, start_parameters
    from twin.model import load_spec
    from twin.parameters import write_parameters

    name = default_start(model) if name is None else name
    if name == "model":
        return None
    if name not in ("twin", *START_TABLES) and not Path(name).is_file():
        raise OptionError(f"--start {name!r}: not twin, model, {', '.join(START_TABLES)} or an MJCF file")
    if name in ("twin", *START_TABLES) and not shipped_rig(spec):
        raise OptionError(f"--start {name}: the shipped rig's values do not apply to {model or 'this model'}")
    if name == "twin":
        return load_spec()
    if name in START_TABLES:  # the table's rigid-drive values, so written into the model with any gap closed
        out = gap_closed(spec).copy()
        write_parameters(out, start_parameters(name, spec))
        return out
    return load_spec(name)


def run(args: argparse.Namespace) -> int:
    from identification.compare import load_inputs

    spec, experiments = load_inputs(args.data, args.model)
    effects = [e.strip() for e in args.effects.split(",")] if args.effects else None
    if args.refit_top < 1 or args.workers < 1:
        raise OptionError("--refit-top and --workers must be >= 1")
    d = diagnose(
        spec,
        experiments,
        model_name=str(args.model),
        effects=effects,
        refit_top=args.refit_top,
        workers=args.workers,
        sparse=args.sparse,
        start=start_spec(args.start, spec, model=args.model),
        refit_at_floor=args.refit_at_floor,
        widen=not args.no_widen,
        progress=not args.quiet,
    )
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
