"""Plots of the workbench (matplotlib, Agg backend, headless): PNG files for the report.

- :func:`plot_comparison`: per experiment, measured against simulated angles with the residual
  beneath;
- :func:`plot_before_after`: the same for two models at once (before in grey, after in colour);
- :func:`plot_residual_tests`: autocorrelation and input cross-correlation with the 99% band, and
  the model error model's frequency response with its bound;
- :func:`plot_binned`: residual RMS against angle / velocity / command;
- :func:`plot_decay`: free-swing decay envelopes;
- :func:`plot_ranking`: test NRMSE per candidate effect;
- :func:`plot_control`: a closed-loop run's angles and command on a shared time axis;
- :func:`plot_error_by_round`: NRMSE per experiment/signal for each model of the demo's rounds.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def _signal_axes(n: int) -> tuple[object, np.ndarray]:
    """A figure with one column per signal: the signals on top (2/3), their residuals beneath."""
    return plt.subplots(
        2, n, figsize=(5.5 * n, 4.2), sharex=True, squeeze=False, gridspec_kw={"height_ratios": [2, 1]}
    )


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def _save(fig: plt.Figure, path: Path, *, dpi: int = 80) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def plot_comparison(
    comparison, out_dir: str | Path, *, prefix: str = "compare", max_plots: int = 12
) -> list[Path]:
    """One PNG per experiment (worst NRMSE first, at most ``max_plots``): y and y_hat, residual beneath."""
    from identification.report import nrmse_label

    out_dir = Path(out_dir)
    label = nrmse_label(getattr(comparison, "initial", "given"))
    worst = {}
    for s in comparison.scores:
        worst[s.experiment] = max(worst.get(s.experiment, 0.0), s.nrmse if np.isfinite(s.nrmse) else 0.0)
    order = sorted(
        range(len(comparison.experiments)), key=lambda i: -worst.get(comparison.experiments[i].name, 0)
    )
    paths = []
    for i in order[:max_plots]:
        exp, pred = comparison.experiments[i], comparison.predictions[i]
        free = exp.free_outputs
        fig, axes = _signal_axes(len(free))
        for k, name in enumerate(free):
            col = exp.outputs.index(name)
            axes[0, k].plot(exp.t, exp.y[:, col], "k", lw=1, label="measured")
            axes[0, k].plot(exp.t, pred[:, col], "C0", lw=1, label="simulated")
            s = comparison.score(exp.name, name)
            axes[0, k].set_title(
                f"{exp.name} {name}: {label} {s.nrmse:.3f}, fit {s.fit_percent:.1f}%", fontsize=9
            )
            axes[0, k].set_ylabel("rad")
            axes[0, k].legend(fontsize=7, loc="best")
            axes[1, k].plot(exp.t, exp.y[:, col] - pred[:, col], "C3", lw=0.8)
            axes[1, k].axhline(0, color="0.6", lw=0.5)
            axes[1, k].set_ylabel("residual (rad)")
            axes[1, k].set_xlabel("t (s)")
        fig.tight_layout()
        paths.append(_save(fig, out_dir / f"{prefix}_{_safe(exp.name)}.png"))
    return paths


def plot_before_after(
    before, after, out_dir: str | Path, *, prefix: str = "before_after", max_plots: int = 4
) -> list[Path]:
    """Experiments with the largest NRMSE drop: measured, before (grey) and after (colour), residuals."""
    out_dir = Path(out_dir)
    gains = []
    for i, exp in enumerate(before.experiments):
        drop = 0.0
        for name in exp.free_outputs:
            b, a = before.score(exp.name, name).nrmse, after.score(exp.name, name).nrmse
            if np.isfinite(b) and np.isfinite(a):
                drop = max(drop, b - a)
        gains.append((drop, i))
    gains.sort(reverse=True)
    paths = []
    for _, i in gains[:max_plots]:
        exp = before.experiments[i]
        pb, pa = before.predictions[i], after.predictions[i]
        free = exp.free_outputs
        fig, axes = _signal_axes(len(free))
        for k, name in enumerate(free):
            col = exp.outputs.index(name)
            b, a = before.score(exp.name, name), after.score(exp.name, name)
            axes[0, k].plot(exp.t, exp.y[:, col], "k", lw=1, label="measured")
            axes[0, k].plot(exp.t, pb[:, col], color="0.6", lw=1, label=f"before (NRMSE from rest {b.nrmse:.3f})")
            axes[0, k].plot(exp.t, pa[:, col], "C2", lw=1, label=f"after (NRMSE from rest {a.nrmse:.3f})")
            axes[0, k].set_title(f"{exp.name} ({exp.split}) {name}", fontsize=9)
            axes[0, k].set_ylabel("rad")
            axes[0, k].legend(fontsize=7, loc="best")
            axes[1, k].plot(exp.t, exp.y[:, col] - pb[:, col], color="0.6", lw=0.8)
            axes[1, k].plot(exp.t, exp.y[:, col] - pa[:, col], "C2", lw=0.8)
            axes[1, k].set_ylabel("residual (rad)")
            axes[1, k].set_xlabel("t (s)")
        fig.tight_layout()
        paths.append(_save(fig, out_dir / f"{prefix}_{_safe(exp.name)}.png"))
    return paths


def plot_residual_tests(tests: Sequence[tuple[str, object, object | None]], path: str | Path) -> Path:
    """Rows of (label, CorrelationTest, ModelErrorModel or None): auto, cross, |G| with bound."""
    rows = max(1, len(tests))
    fig, axes = plt.subplots(rows, 3, figsize=(13, 2.6 * rows), squeeze=False)
    for r, (label, test, mem) in enumerate(tests):
        ax = axes[r, 0]
        ax.vlines(test.lags, 0.0, test.auto, color="C0", lw=1.2)
        ax.axhspan(-test.band, test.band, color="C1", alpha=0.25)
        ax.set_title(f"{label}: residual autocorrelation", fontsize=9)
        ax = axes[r, 1]
        if test.cross is not None:
            ax.vlines(test.lags, 0.0, test.cross, color="C0", lw=1.2)
            ax.axhspan(-test.band, test.band, color="C1", alpha=0.25)
        ax.set_title(f"{label}: cross-correlation e(t), u(t-k)", fontsize=9)
        ax.set_xlabel("lag k (samples)")
        ax = axes[r, 2]
        if mem is not None:
            ax.semilogy(mem.freqs, mem.magnitude, "C0", label="|G| model error model")
            ax.semilogy(mem.freqs, np.maximum(mem.bound, 1e-12), "C1--", label="2.58 std")
            ax.legend(fontsize=7)
        ax.set_title(f"{label}: model error model", fontsize=9)
        ax.set_xlabel("Hz")
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_binned(binned: Sequence[object], path: str | Path, *, columns: int = 3) -> Path:
    """Residual RMS per bin, one panel per BinnedResidual, ``columns`` panels a row."""
    n = max(1, len(binned))
    cols = min(columns, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for k, ax in enumerate(axes.flat):
        if k >= len(binned):
            ax.set_visible(False)
            continue
        b = binned[k]
        centres = 0.5 * (b.edges[1:] + b.edges[:-1])
        ax.bar(centres, np.nan_to_num(b.rms), width=np.diff(b.edges) * 0.9, color="C3")
        ax.set_title(f"residual RMS vs {b.variable}", fontsize=11)
        ax.set_xlabel(b.variable, fontsize=10)
        ax.set_ylabel("RMS residual (rad)", fontsize=10)
        ax.tick_params(labelsize=9)
    fig.tight_layout()
    return _save(fig, Path(path), dpi=90)


def plot_control(result, path: str | Path, *, title: str, target: Sequence[float] | None = None) -> Path:
    """A closed-loop run (twin.loop.LoopResult): theta1, theta2 (rad) and the command u beneath,
    one panel each on a shared time axis; ``target`` (theta1, theta2) drawn dashed."""
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 6.0), sharex=True)
    theta = result.theta
    for k, (ax, name) in enumerate(zip(axes[:2], ("theta1", "theta2"), strict=True)):
        ax.plot(result.t, theta[:, k], "C0", lw=1.2)
        if target is not None:
            ax.axhline(target[k], color="0.5", ls="--", lw=0.9, label="set point")
            ax.legend(fontsize=9, loc="best")
        ax.set_ylabel(f"{name} (rad)", fontsize=10)
    axes[2].step(result.t, result.u, "C3", lw=1.0, where="post")
    axes[2].set_ylabel("u (command)", fontsize=10)
    axes[2].set_xlabel("t (s)", fontsize=10)
    for ax in axes:
        ax.grid(True, lw=0.4, color="0.85")
        ax.tick_params(labelsize=9)
    axes[0].set_title(title, fontsize=11)
    fig.tight_layout()
    return _save(fig, Path(path), dpi=90)


def plot_error_by_round(
    rows: Sequence[tuple[str, Sequence[float]]], models: Sequence[str], path: str | Path, *, title: str
) -> Path:
    """Grouped bars of NRMSE per experiment/signal (``rows``: name, one value per model) for each
    model in ``models`` (the identified model first, then each round's), on a log axis."""
    n, m = len(rows), len(models)
    fig, ax = plt.subplots(figsize=(10, 0.32 * n * max(1, m) / 2 + 1.6))
    y = np.arange(n)
    height = 0.8 / max(1, m)
    colours = ["0.6"] + [f"C{k}" for k in range(m)]
    for j, label in enumerate(models):
        vals = [max(float(v[j]), 1e-4) if np.isfinite(v[j]) else np.nan for _, v in rows]
        ax.barh(y + (j - (m - 1) / 2) * height, vals, height=height, color=colours[j], label=label)
    ax.set_yticks(y, [name for name, _ in rows], fontsize=9)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("NRMSE (log scale; 0 is perfect)", fontsize=10)
    ax.set_title(title, fontsize=11)
    ax.grid(True, axis="x", which="both", lw=0.4, color="0.85")
    ax.legend(fontsize=9, loc="lower right")
    fig.tight_layout()
    return _save(fig, Path(path), dpi=90)


def plot_decay(envelopes: Sequence[tuple[str, object]], path: str | Path) -> Path:
    """Free-swing peak amplitudes against time, one line per (label, DecayEnvelope)."""
    fig, ax = plt.subplots(figsize=(6, 3.4))
    for label, env in envelopes:
        if len(env.amplitude):
            ax.plot(env.t, env.amplitude, "o-", ms=3, lw=1, label=f"{label} ({env.law})")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("peak amplitude (rad)")
    ax.set_title("free-swing decay envelope: linear = dry, exponential = viscous", fontsize=9)
    if envelopes:
        ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_ranking(labels: Sequence[str], values: Sequence[float], baseline: float, path: str | Path, *,
                 xlabel: str = "test NRMSE, x0 fitted (each open-loop test run from an initial state fitted to it)",
                 baseline_label: str = "current model", highlight: str | None = None) -> Path:  # fmt: skip
    """Horizontal bars of one value per candidate (``xlabel``), ``baseline`` as a dashed line, the
    bar of the label ``highlight`` (the accepted candidate, if any) in green."""
    fig, ax = plt.subplots(figsize=(6.5, 0.35 * len(labels) + 1.2))
    y = np.arange(len(labels))
    ax.barh(y, values, color=["C2" if label == highlight else "C0" for label in labels])
    ax.axvline(baseline, color="k", ls="--", lw=1, label=baseline_label)
    ax.set_yticks(y, labels, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel(xlabel)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_rounds(labels: Sequence[str], values: Sequence[float], path: str | Path, *, ylabel: str) -> Path:
    """The error of each round's model (``labels``: the input first), on a log axis."""
    fig, ax = plt.subplots(figsize=(6.5, 3.2))
    x = np.arange(len(values))
    ax.plot(x, values, "o-", color="C0")
    for xi, v in zip(x, values, strict=True):
        ax.annotate(f"{v:.4f}", (xi, v), textcoords="offset points", xytext=(0, 6), ha="center", fontsize=8)
    ax.set_xticks(x, labels, fontsize=8, rotation=15)
    ax.set_yscale("log")
    ax.set_ylabel(ylabel, fontsize=9)
    ax.grid(True, which="both", lw=0.4, color="0.85")
    fig.tight_layout()
    return _save(fig, Path(path))
