"""Input signals u(t) for the twin (normalized command, |u| <= 1), sampled on a time grid."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from twin.errors import DatasetError, ParameterError, show

SAMPLE_PERIOD = 0.005  # s, the lab's h (seed 2.2)


def time_grid(duration: float, h: float = SAMPLE_PERIOD) -> np.ndarray:
    """t = 0, h, ..., duration (inclusive when it lands on the grid), shape (N,)."""
    if not np.isfinite(duration) or duration <= 0:
        raise ParameterError(f"duration = {show(duration)}: must be > 0 s")
    return np.arange(round(duration / h) + 1) * h


def step(t: np.ndarray, *, amplitude: float = 0.3, t0: float = 0.5) -> np.ndarray:
    return np.where(t >= t0, amplitude, 0.0)


def sine(t: np.ndarray, *, amplitude: float = 0.3, frequency: float = 1.0) -> np.ndarray:
    return amplitude * np.sin(2 * np.pi * frequency * t)


def chirp(t: np.ndarray, *, amplitude: float = 0.3, f0: float = 0.2, f1: float = 5.0) -> np.ndarray:
    """Linear chirp from f0 to f1 Hz over the span of t."""
    span = max(float(t[-1] - t[0]), 1e-12)
    phase = 2 * np.pi * (f0 * t + 0.5 * (f1 - f0) * t**2 / span)
    return amplitude * np.sin(phase)


def sine_ramp(t: np.ndarray, *, amplitude: float = 0.5, frequency: float = 1.0) -> np.ndarray:
    """Sine whose amplitude grows linearly from 0 to ``amplitude`` over the span of t."""
    span = max(float(t[-1] - t[0]), 1e-12)
    return amplitude * (t - t[0]) / span * np.sin(2 * np.pi * frequency * t)


def waveform(t: np.ndarray, *, amplitude: float = 0.3, frequency: float = 0.5) -> np.ndarray:
    """Square wave of the given amplitude and frequency."""
    return amplitude * np.sign(np.sin(2 * np.pi * frequency * t) + 1e-12)


SIGNALS = {"step": step, "sine": sine, "chirp": chirp, "sine_ramp": sine_ramp, "waveform": waveform}


def read_input_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a CSV with columns t,u (header required); returns (t, u), validated."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError("input file not found", path=path)
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None or "t" not in header or "u" not in header:
            raise DatasetError(f"header must contain columns t,u, got {header}", path=path, line=1)
        it, iu = header.index("t"), header.index("u")
        ts, us = [], []
        for lineno, row in enumerate(reader, start=2):
            try:
                ts.append(float(row[it]))
                us.append(float(row[iu]))
            except (ValueError, IndexError):
                raise DatasetError(f"cannot read t,u from {row}", path=path, line=lineno) from None
    t, u = np.array(ts), np.array(us)
    if len(t) < 2:
        raise DatasetError("needs at least two samples", path=path)
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(u))):
        bad = int(np.argmax(~(np.isfinite(t) & np.isfinite(u)))) + 2
        raise DatasetError("non-finite value", path=path, line=bad)
    dt = np.diff(t)
    if np.any(dt <= 0):
        raise DatasetError("time is not increasing", path=path, line=int(np.argmax(dt <= 0)) + 3)
    return t, u
