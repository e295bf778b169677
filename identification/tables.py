"""Fit tables as the seed reports them (Tables 1-3: averages per signal; Tables 6-8: per experiment).

Both figures are named as what they are (NOTES erratum 5): NRMSE = ||y - y_hat|| / ||y - mean(y)||
(0 is perfect) and fit% = 100 (1 - NRMSE) (MATLAB compare). Only joints that move in a run are
scored; a held joint carries no information.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from identification.experiments import Experiment
from identification.metrics import fit_percent, nrmse


@dataclass(frozen=True)
class FitRow:
    """One experiment and signal: NRMSE (dimensionless, 0 perfect) and fit% (100 perfect)."""

    experiment: str
    kind: str
    split: str
    signal: str
    nrmse: float
    fit_percent: float


@dataclass(frozen=True)
class FitTable:
    """Rows of one stage (e.g. "link 2: free swings") with per-signal, per-split averages."""

    title: str
    rows: tuple[FitRow, ...]

    def averages(self) -> list[dict[str, object]]:
        """[{signal, split, n, nrmse, fit_percent}] averaged over experiments (seed Tables 1-3)."""
        out = []
        for signal in dict.fromkeys(r.signal for r in self.rows):
            for split in ("train", "test"):
                vals = [r.nrmse for r in self.rows if r.signal == signal and r.split == split]
                vals = [v for v in vals if math.isfinite(v)]
                if vals:
                    mean = float(np.mean(vals))
                    out.append(
                        {"signal": signal, "split": split, "n": len(vals), "nrmse": mean, "fit_percent": 100 * (1 - mean)}
                    )
        return out

    def as_dict(self) -> dict[str, object]:
        return {
            "title": self.title,
            "rows": [r.__dict__ for r in self.rows],
            "averages": self.averages(),
        }

    def format(self) -> str:
        lines = [self.title, f"  {'experiment':24s} {'split':5s} {'signal':7s} {'NRMSE':>9s} {'fit%':>8s}"]
        for r in self.rows:
            lines.append(
                f"  {r.experiment:24s} {r.split:5s} {r.signal:7s} {r.nrmse:9.4f} {r.fit_percent:8.2f}"
            )
        for a in self.averages():
            lines.append(
                f"  {'average':24s} {a['split']:5s} {a['signal']:7s} {a['nrmse']:9.4f} {a['fit_percent']:8.2f}"
                f"  (n={a['n']})"
            )
        return "\n".join(lines)


def fit_table(title: str, experiments: Sequence[Experiment], predictions: Sequence[np.ndarray]) -> FitTable:
    """Score each experiment's free signals against its prediction (N, ny)."""
    rows = []
    for exp, y_hat in zip(experiments, predictions, strict=True):
        for name in exp.free_outputs:
            c = exp.outputs.index(name)
            rows.append(
                FitRow(
                    experiment=exp.name,
                    kind=exp.kind,
                    split=exp.split,
                    signal=name,
                    nrmse=nrmse(exp.y[:, c], y_hat[:, c]),
                    fit_percent=fit_percent(exp.y[:, c], y_hat[:, c]),
                )
            )
    return FitTable(title=title, rows=tuple(rows))
