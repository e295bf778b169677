"""The dataset format: a folder with ``dataset.toml`` and one file per experiment.

``dataset.toml``::

    [dataset]                       # optional: metadata, kept in Dataset.metadata
    name = "rig-2024-05"
    h = 0.005                       # optional sample period (s): regular files must match it;
                                    # for irregular time it is the nominal period
    resample = 0.005                # optional: resample every run onto this regular grid (s)
    max_gap = 0.05                  # optional: a longer time step is a gap (default GAP_RATIO x median)

    [dataset.columns]               # optional default column map (file column -> MJCF name)
    time = "t"
    inputs = { u = "motor" }        # command columns -> actuator names
    outputs = { theta1 = "theta1", theta2 = "theta2" }   # angle columns (rad) -> joint names
    voltages = { v1 = "theta1", v2 = "theta2" }          # or raw sensor voltages -> joint names

    [dataset.calibration.theta1]    # needed for voltage columns: v = gamma0 + gamma1 theta
    gamma = [3.479, 0.779859]       # V, V/rad (twin.sensors.calibrate gives them)
    vmax = 4.9                      # V, the wrap of the raw voltage

    [[experiment]]
    name = "swing_01"
    file = "swing_01.csv"           # .csv, .mat (scipy.io) or .mcap (a twin log)
    kind = "free_swing"             # identification.experiments.KINDS
    split = "train"                 # optional: train / test, assigned if missing (see below)
    fixed = { theta1 = -3.141593 }  # optional: joints held during the run (rad)
    initial = { theta1 = -3.14 }    # optional: start angle for unwrapping voltages (rad)
    controller = { name = "lqr" }   # optional: settings of the controller of a closed-loop record
    columns = { ... }               # optional: this experiment's column map (same keys as above)
    resample = 0.005                # optional: as in [dataset], for this run
    max_gap = 0.05                  # optional: as in [dataset], for this run

Without a column map the rotpend defaults apply: ``t,u,theta1,theta2`` (u drives actuator
``motor``). Voltage columns are calibrated on import with the given gammas and unwrapped
(twin.sensors.angles_from_voltage), the first sample on the branch nearest ``initial`` (default:
the held angle if the joint is fixed, else the principal branch). A held joint's column may be
absent from the file.

Missing splits are assigned per kind in file order: every third run (the 3rd, 6th, ...) is a test
run, the rest train (about 2/3 train, 1/3 test; a kind with fewer than three runs is all train).

Time: a regular run is simulated on its grid. A run with irregular time (a logger's jitter) is
simulated at its recorded times (identification.experiments.schedule), or, with ``resample = H``,
resampled onto the grid t0 + k H (:func:`resample`: angles by cubic spline, inputs held); the
Experiment records it (``resampled_from``). A step longer than ``max_gap`` (default
:data:`GAP_RATIO` median steps) is a gap: the run is split there into pieces ``<name>.part1``, ...,
each simulated from its own initial state.

Validation refuses, with a DatasetError naming the file and line (or the dataset.toml field):
unknown or missing fields, unknown kinds or splits, duplicate names, missing files or columns,
non-numeric or non-finite values, non-increasing (repeated or backward) time, a regular period other
than ``h`` (or irregular time whose median step is not within a factor 2 of it),
commands outside the actuator's ctrlrange, joints or actuators the model lacks, and angles that
look like degrees (a held angle beyond 2 pi; a column spanning more than 4 pi or stepping by more than
a coarse sensor's count: :func:`_check_degrees`, :func:`_check_units`). Nothing is dropped or clipped,
and nothing resampled unless ``resample`` asks for it.
"""

from __future__ import annotations

import csv
import itertools
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from identification.experiments import KINDS, SPLITS, Experiment, is_regular
from twin.errors import DatasetError, one_line, show
from twin.files import atomic_write
from twin.model import load_spec

MANIFEST = "dataset.toml"
DEFAULT_COLUMNS: Mapping[str, object] = {
    "time": "t",
    "inputs": {"u": "motor"},
    "outputs": {"theta1": "theta1", "theta2": "theta2"},
}
_EXPERIMENT_FIELDS = {
    "name", "file", "kind", "split", "fixed", "initial", "controller", "columns", "resample", "max_gap",
}  # fmt: skip
_COLUMN_FIELDS = {"time", "inputs", "outputs", "voltages"}
_TIME_RTOL = 1e-6  # relative jitter of the sample period allowed (text rounding of t)
GAP_RATIO = 10.0
"""A time step longer than this many median steps is a gap: samples were lost there.

A logger's jitter stays within a few median steps (steps of 1.2 to 8.4 ms around 5 ms are at most
1.7 times the median), and a run's inputs are held from one sample to the next; across a step ten
times the typical one the command is unknown, and holding the last one would feed the model a
command it may never have had for that long. Such a run is split there into pieces, each simulated
from its own estimated initial state; ``max_gap`` (s) in dataset.toml sets the threshold instead.
"""
_TIMING_FIELDS = ("resample", "max_gap")  # per dataset ([dataset]) or per experiment
_MIN_SEGMENT = 3  # samples: a piece between gaps needs a first angle and a velocity to start from
_DEGREE_SPAN = 4 * math.pi  # rad: an open-loop angle column spanning more looks like degrees
_COARSEST_SENSOR = 2 * math.pi / 256  # rad: one count of a 256-count encoder (1.4 degrees)
_UNIT_RATIO = math.sqrt(180 / math.pi)  # halfway, in log scale, between the same unit and degrees


@dataclass(frozen=True)
class Dataset:
    """A loaded dataset: ``experiments`` in manifest order, the folder ``path``, ``metadata`` ([dataset])."""

    experiments: tuple[Experiment, ...]
    path: Path
    metadata: Mapping[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        names = [e.name for e in self.experiments]
        if len(set(names)) != len(names):
            raise DatasetError("duplicate experiment names", path=self.path)

    def split(self, which: str) -> tuple[Experiment, ...]:
        """The experiments of split ``which`` ("train" or "test")."""
        if which not in SPLITS:
            raise ValueError(f"split {which!r} is not one of {', '.join(SPLITS)}")
        return tuple(e for e in self.experiments if e.split == which)

    @property
    def train(self) -> tuple[Experiment, ...]:
        return self.split("train")

    @property
    def test(self) -> tuple[Experiment, ...]:
        return self.split("test")

    def of_kind(self, *kinds: str) -> tuple[Experiment, ...]:
        return tuple(e for e in self.experiments if e.kind in kinds)

    def __getitem__(self, name: str) -> Experiment:
        for exp in self.experiments:
            if exp.name == name:
                return exp
        raise KeyError(name)


# -- manifest ---------------------------------------------------------------------------------------
def _experiment_lines(text: str) -> list[int]:
    """1-based line of each ``[[experiment]]`` header, in order."""
    return [
        i
        for i, line in enumerate(text.splitlines(), start=1)
        if re.match(r"\s*\[\[\s*experiment\s*\]\]", line)
    ]


def _field_line(text: str, start: int | None, key: str) -> int | None:
    """Line of ``key = ...`` in the experiment table starting at line ``start`` (or the header)."""
    if start is None:
        return None
    lines = text.splitlines()
    for i in range(start, len(lines)):
        if re.match(r"\s*\[", lines[i]):
            break
        if re.match(rf"\s*{re.escape(key)}\s*=", lines[i]):
            return i + 1
    return start


@dataclass(frozen=True)
class _ColumnMap:
    time: str
    inputs: tuple[tuple[str, str], ...]  # (file column, actuator)
    outputs: tuple[tuple[str, str], ...]  # (file column, joint)
    voltages: bool


def _column_map(raw: object, *, where: str, path: Path, line: int | None) -> _ColumnMap:
    if not isinstance(raw, Mapping):
        raise DatasetError(f"{where}: columns must be a table", path=path, line=line)
    unknown = set(raw) - _COLUMN_FIELDS
    if unknown:
        raise DatasetError(f"{where}: unknown column-map field(s) {sorted(unknown)}", path=path, line=line)
    time = raw.get("time", "t")
    if not isinstance(time, str) or not time:
        raise DatasetError(f"{where}: columns.time must be a column name", path=path, line=line)
    pairs = {}
    for key in ("inputs", "outputs", "voltages"):
        table = raw.get(key, {})
        if not isinstance(table, Mapping) or not all(
            isinstance(k, str) and isinstance(v, str) and k and v for k, v in table.items()
        ):
            raise DatasetError(f"{where}: columns.{key} must map file columns to names", path=path, line=line)
        pairs[key] = tuple(table.items())
    if pairs["outputs"] and pairs["voltages"]:
        raise DatasetError(
            f"{where}: give columns.outputs or columns.voltages, not both", path=path, line=line
        )
    if "inputs" not in raw and "outputs" not in raw and "voltages" not in raw:
        pairs["inputs"] = tuple(DEFAULT_COLUMNS["inputs"].items())  # type: ignore[union-attr]
        pairs["outputs"] = tuple(DEFAULT_COLUMNS["outputs"].items())  # type: ignore[union-attr]
    outputs = pairs["voltages"] or pairs["outputs"]
    if not outputs:
        raise DatasetError(
            f"{where}: the column map names no angle (outputs/voltages) columns", path=path, line=line
        )
    targets = [name for _, name in outputs]
    if len(set(targets)) != len(targets):
        raise DatasetError(f"{where}: two columns map to the same joint", path=path, line=line)
    return _ColumnMap(time=time, inputs=pairs["inputs"], outputs=outputs, voltages=bool(pairs["voltages"]))


def _angle_table(raw: object, *, name: str, where: str, path: Path, line: int | None) -> dict[str, float]:
    if raw is None:
        return {}
    if not isinstance(raw, Mapping):
        raise DatasetError(f"{where}: {name} must be a table of joint = angle (rad)", path=path, line=line)
    out = {}
    for joint, value in raw.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise DatasetError(
                f"{where}: {name}.{joint} = {show(value)} must be a finite number (rad)", path=path, line=line
            )
        if abs(value) > 2 * math.pi:
            raise DatasetError(
                f"{where}: {name}.{joint} = {value} looks like degrees; angles are in rad",
                path=path,
                line=line,
            )
        out[str(joint)] = float(value)
    return out


# -- readers ----------------------------------------------------------------------------------------
def _read_csv(path: Path) -> tuple[dict[str, np.ndarray], int]:
    """Columns by header name; the second value is the line number of the first data row."""
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise DatasetError("empty file, expected a header row", path=path, line=1)
        header = [h.strip() for h in header]
        if len(set(header)) != len(header):
            raise DatasetError(f"duplicate column in header {header}", path=path, line=1)
        rows = []
        for lineno, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                raise DatasetError("empty line", path=path, line=lineno)
            if len(row) != len(header):
                raise DatasetError(f"{len(row)} values, header has {len(header)}", path=path, line=lineno)
            try:
                values = [float(c) for c in row]
            except ValueError:
                raise DatasetError(f"non-numeric value in {row}", path=path, line=lineno) from None
            bad = [h for h, v in zip(header, values, strict=True) if not math.isfinite(v)]
            if bad:
                raise DatasetError(f"non-finite value in column {bad[0]!r}", path=path, line=lineno)
            rows.append(values)
    data = np.array(rows, dtype=float).reshape(len(rows), len(header))
    return {h: data[:, i] for i, h in enumerate(header)}, 2


def _read_mat(path: Path) -> tuple[dict[str, np.ndarray], int | None]:
    from scipy.io import loadmat

    try:
        raw = loadmat(str(path), squeeze_me=True)
    except (ValueError, OSError, NotImplementedError) as err:
        raise DatasetError(f"cannot read MATLAB file: {err}", path=path) from None
    out = {}
    for key, value in raw.items():
        if key.startswith("__"):
            continue
        array = np.asarray(value)
        if array.dtype.kind in "fiu" and array.ndim == 1:
            out[key] = array.astype(float)
    for key, array in out.items():
        bad = ~np.isfinite(array)
        if bad.any():
            raise DatasetError(
                f"variable {key!r}: non-finite value at index {int(np.argmax(bad)) + 1}", path=path
            )
    return out, None


def _read_mcap(path: Path) -> tuple[dict[str, np.ndarray], int | None]:
    """t, u, theta1, theta2 of a twin MCAP log (twin.logging.read_dataset_arrays)."""
    from twin.logging import read_dataset_arrays

    try:
        t, u, theta1, theta2 = read_dataset_arrays(path)
    except (ValueError, OSError) as err:
        raise DatasetError(f"cannot read MCAP log: {one_line(err) or type(err).__name__}", path=path) from None
    if len(t) == 0:
        raise DatasetError("MCAP log has no t,u,theta1,theta2 samples", path=path)
    return {"t": t, "u": u, "theta1": theta1, "theta2": theta2}, None


_READERS = {".csv": _read_csv, ".mat": _read_mat, ".mcap": _read_mcap}


def _row_line(first: int | None, index: int) -> int | None:
    return None if first is None else first + index


def _check_time(t: np.ndarray, *, path: Path, first: int | None, h: float | None) -> None:
    """Refuse time that does not increase (a repeated or backward time, naming its row), a regular
    grid whose period is not ``h``, and irregular time whose median step is not within a factor of
    2 of ``h`` (for irregular time ``h`` is the nominal period: a logger's steps jitter around it)."""
    if len(t) < 2:
        raise DatasetError("needs at least two samples", path=path)
    dt = np.diff(t)
    back = np.flatnonzero(dt <= 0)
    if back.size:
        i = int(back[0])
        what = "repeats" if dt[i] == 0 else "goes back"
        raise DatasetError(
            f"time is not increasing: it {what} (t = {show(t[i + 1])} after {show(t[i])})",
            path=path,
            line=_row_line(first, i + 1),
        )
    if h is None:
        return
    if is_regular(t):
        if abs(dt[0] - h) > _TIME_RTOL * h + 1e-12:
            raise DatasetError(
                f"sample period {dt[0]:.9g} s differs from dataset.h = {h:.9g} s",
                path=path,
                line=_row_line(first, 1),
            )
        return
    median = float(np.median(dt))
    if not h / 2 <= median <= 2 * h:
        raise DatasetError(
            f"irregular time with a median step of {median:.6g} s, not near the nominal dataset.h = {h:.9g} s",
            path=path,
        )


def _max_gap(t: np.ndarray, given: float | None) -> float:
    """The longest step that is not a gap: ``given`` (max_gap in dataset.toml), else
    :data:`GAP_RATIO` times the median step."""
    return given if given is not None else GAP_RATIO * float(np.median(np.diff(t)))


def _segments(t: np.ndarray, *, max_gap: float, path: Path, first: int | None) -> list[slice]:
    """The pieces of a run between its time gaps (steps longer than ``max_gap``); a piece of fewer
    than :data:`_MIN_SEGMENT` samples is refused, naming the row after its gap."""
    dt = np.diff(t)
    cuts = (np.flatnonzero(dt > max_gap) + 1).tolist()
    bounds = [0, *cuts, len(t)]
    pieces = [slice(a, b) for a, b in itertools.pairwise(bounds)]
    for piece in pieces:
        n = piece.stop - piece.start
        if n < _MIN_SEGMENT:
            raise DatasetError(
                f"time gaps leave a piece of {n} sample(s) at t = {show(t[piece.start])} (a gap is a step over "
                f"max_gap = {max_gap:.6g} s): set max_gap in dataset.toml or remove those rows",
                path=path,
                line=_row_line(first, piece.start),
            )
    return pieces


def resample(
    t: np.ndarray, u: np.ndarray, y: np.ndarray, period: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A run (t (N,), u (N, nu), y (N, ny)) on the regular grid t0 + k period up to its last time.

    Inputs are zero-order held (the command of the last sample at or before each grid time, as the
    rig applied it); angles are interpolated by a not-a-knot cubic spline through the samples,
    whose error on a smooth motion is at most 5/384 s^4 max|q''''| for steps s (4th order: for
    a 10 rad/s swing sampled at 8 ms, ~5e-7 of its amplitude). The spline passes through every
    reading, so noise and quantization are carried to the grid, mixed between neighbouring
    samples, not filtered.
    """
    from scipy.interpolate import CubicSpline

    count = math.floor((t[-1] - t[0]) / period * (1 + 1e-12)) + 1
    grid = t[0] + period * np.arange(count)
    held = np.searchsorted(t, grid + 1e-9 * period, side="right") - 1
    return grid, u[held], CubicSpline(t, y, axis=0)(grid)


def _model_names(spec: mujoco.MjSpec) -> _ModelNames:
    joints = {j.name for j in spec.joints}
    actuators = {a.name for a in spec.actuators}
    ranges = {}
    for a in spec.actuators:
        limited = a.ctrllimited == mujoco.mjtLimited.mjLIMITED_TRUE or (
            a.ctrllimited == mujoco.mjtLimited.mjLIMITED_AUTO and a.ctrlrange[0] < a.ctrlrange[1]
        )
        if limited and a.ctrlrange[0] < a.ctrlrange[1]:
            ranges[a.name] = (float(a.ctrlrange[0]), float(a.ctrlrange[1]))
    return _ModelNames(joints, actuators, ranges)


def _calibration(meta: Mapping[str, object], joint: str, *, path: Path) -> tuple[float, float, float]:
    table = meta.get("calibration", {}) if isinstance(meta, Mapping) else {}
    entry = table.get(joint) if isinstance(table, Mapping) else None
    if not isinstance(entry, Mapping):
        raise DatasetError(f"field dataset.calibration.{joint}: needed for voltage columns", path=path)
    gamma, vmax = entry.get("gamma"), entry.get("vmax", 4.9)
    if (
        not isinstance(gamma, list)
        or len(gamma) != 2
        or not all(isinstance(g, (int, float)) and math.isfinite(g) for g in gamma)
        or gamma[1] == 0
    ):
        raise DatasetError(
            f"field dataset.calibration.{joint}.gamma = {gamma!r}: need [gamma0, gamma1 != 0]", path=path
        )
    if not isinstance(vmax, (int, float)) or not vmax > 0:
        raise DatasetError(f"field dataset.calibration.{joint}.vmax = {show(vmax)}: must be > 0 V", path=path)
    return float(gamma[0]), float(gamma[1]), float(vmax)


def _assign_splits(entries: list[dict[str, object]]) -> None:
    counts: dict[str, int] = {}
    for entry in entries:
        if "split" in entry:
            continue
        kind = str(entry["kind"])
        counts[kind] = counts.get(kind, 0) + 1
        entry["split"] = "test" if counts[kind] % 3 == 0 else "train"


def load_dataset(path: str | Path, *, model_spec: mujoco.MjSpec | None = None) -> Dataset:
    """Load and validate the dataset in folder ``path`` (or its ``dataset.toml``).

    Names of joints and actuators are checked against ``model_spec`` (default: the shipped
    rotpend MJCF). Returns a frozen :class:`Dataset` of identification.experiments.Experiment with
    t (N,) s, u (N, n_inputs), y (N, n_outputs) rad. Raises DatasetError naming file and line.
    """
    folder, manifest, text, doc = _read_manifest(Path(path))
    meta, h, timing = _dataset_table(doc, manifest)
    entries = doc.get("experiment")
    if not isinstance(entries, list) or not entries:
        raise DatasetError("no [[experiment]] tables", path=manifest)
    headers = _experiment_lines(text)
    model = _model_names(model_spec if model_spec is not None else load_spec())
    seen: dict[str, int | None] = {}
    checked = [_checked_entry(entry, i, headers[i] if i < len(headers) else None, text=text, manifest=manifest,
                              model=model, default_map=meta.get("columns", DEFAULT_COLUMNS), timing=timing, seen=seen)
               for i, entry in enumerate(entries)]  # fmt: skip
    _assign_splits(checked)
    pairs = [(e, x) for e in checked for x in _load_experiment(folder, e, meta, h=h, ranges=model.ranges)]
    experiments = tuple(x for _, x in pairs)
    _check_units([e for e, _ in pairs], experiments)
    return Dataset(experiments=experiments, path=folder, metadata=dict(meta))


@dataclass(frozen=True)
class _ModelNames:
    """The model's joint and actuator names and its joints' ranges (:func:`_model_names`)."""

    joints: set[str]
    actuators: set[str]
    ranges: dict[str, tuple[float, float]]


def _read_manifest(path: Path) -> tuple[Path, Path, str, dict]:
    """(folder, manifest file, its text, its TOML) of the dataset at ``path`` (folder or manifest)."""
    folder = path.parent if path.name == MANIFEST else path
    manifest = folder / MANIFEST
    if not manifest.is_file():
        raise DatasetError(f"no {MANIFEST} in the dataset folder", path=folder)
    text = manifest.read_text()
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        found = re.search(r"line (\d+)", str(err))
        raise DatasetError(f"invalid TOML: {err}", path=manifest, line=int(found.group(1)) if found else None) from None
    unknown_top = set(doc) - {"dataset", "experiment"}
    if unknown_top:
        raise DatasetError(f"unknown top-level table(s) {sorted(unknown_top)}", path=manifest)
    return folder, manifest, text, doc


def _dataset_table(doc: Mapping, manifest: Path) -> tuple[Mapping, float | None, dict[str, float | None]]:
    """The [dataset] table, its sample period h (s, None if not given) and its timing fields."""
    meta = doc.get("dataset", {})
    if not isinstance(meta, Mapping):
        raise DatasetError("[dataset] must be a table", path=manifest)
    h = meta.get("h")
    if h is not None and (isinstance(h, bool) or not isinstance(h, (int, float)) or not h > 0):
        raise DatasetError(f"field dataset.h = {show(h)}: must be a positive number (s)", path=manifest)
    return meta, h, {key: _seconds(meta.get(key), f"dataset.{key}", path=manifest) for key in _TIMING_FIELDS}


def _checked_entry(entry: Mapping, i: int, start: int | None, *, text: str, manifest: Path, model: _ModelNames,
                   default_map: object, timing: Mapping[str, float | None],
                   seen: dict[str, int | None]) -> dict[str, object]:  # fmt: skip
    """Experiment table ``i`` (at line ``start``) validated against the model's names, with its
    fixed and initial angles, column map, line and timing; its name entered in ``seen``."""
    line = lambda key: _field_line(text, start, key)  # noqa: E731
    where = f"experiment {i + 1}"
    unknown = set(entry) - _EXPERIMENT_FIELDS
    if unknown:
        raise DatasetError(f"{where}: unknown field(s) {sorted(unknown)}", path=manifest, line=start)
    for key in ("name", "file", "kind"):
        if not isinstance(entry.get(key), str) or not entry[key]:
            raise DatasetError(f"{where}: field {key!r} is missing or not a string", path=manifest, line=start)
    name = entry["name"]
    where = f"experiment {name!r}"
    if name in seen:
        raise DatasetError(f"{where}: duplicate name (first at line {seen[name]})", path=manifest, line=line("name"))
    seen[name] = line("name")
    if entry["kind"] not in KINDS:
        raise DatasetError(f"{where}: kind {entry['kind']!r} is not one of {', '.join(KINDS)}", path=manifest,
                           line=line("kind"))  # fmt: skip
    if "split" in entry and entry["split"] not in SPLITS:
        raise DatasetError(f"{where}: split {entry['split']!r} is not one of {', '.join(SPLITS)}", path=manifest,
                           line=line("split"))  # fmt: skip
    fixed = _angle_table(entry.get("fixed"), name="fixed", where=where, path=manifest, line=line("fixed"))
    for joint in fixed:
        if joint not in model.joints:
            raise DatasetError(f"{where}: fixed joint {joint!r} is not a joint of the model", path=manifest,
                               line=line("fixed"))  # fmt: skip
    initial = _angle_table(entry.get("initial"), name="initial", where=where, path=manifest, line=line("initial"))
    controller = entry.get("controller")
    if controller is not None and not isinstance(controller, Mapping):
        raise DatasetError(f"{where}: controller must be a table", path=manifest, line=line("controller"))
    columns = _column_map(entry.get("columns", default_map), where=where, path=manifest, line=line("columns"))
    _check_columns(columns, model, where=where, manifest=manifest, line=start)
    own = {key: _seconds(entry.get(key), f"{where}: field {key}", path=manifest, line=line(key))
           for key in _TIMING_FIELDS}  # fmt: skip
    chosen = {key: own[key] if own[key] is not None else timing[key] for key in _TIMING_FIELDS}
    return {**entry, "_fixed": fixed, "_initial": initial, "_columns": columns, "_line": start, "_timing": chosen}


def _check_columns(columns, model: _ModelNames, *, where: str, manifest: Path, line: int | None) -> None:
    for _, joint in columns.outputs:
        if joint not in model.joints:
            raise DatasetError(f"{where}: output joint {joint!r} is not in the model", path=manifest, line=line)
    for _, actuator in columns.inputs:
        if actuator not in model.actuators:
            raise DatasetError(f"{where}: input actuator {actuator!r} is not in the model", path=manifest, line=line)


def _seconds(value: object, field: str, *, path: Path, line: int | None = None) -> float | None:
    """A resample/max_gap field: None when absent, else a positive finite number of seconds."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise DatasetError(f"{field} = {show(value)}: must be a positive number (s)", path=path, line=line)
    return float(value)


def _load_experiment(
    folder: Path,
    entry: Mapping[str, object],
    meta: Mapping[str, object],
    *,
    h: float | None,
    ranges: Mapping[str, tuple[float, float]],
) -> list[Experiment]:
    file, data, first = _read_file(folder, entry)
    cmap: _ColumnMap = entry["_columns"]  # type: ignore[assignment]
    t = data[cmap.time]
    _check_time(t, path=file, first=first, h=h)
    u = np.column_stack([data[c] for c, _ in cmap.inputs]) if cmap.inputs else np.zeros((len(t), 0))
    for j, (column, actuator) in enumerate(cmap.inputs):
        if actuator in ranges:
            _check_input(u[:, j], column, actuator, ranges[actuator], path=file, first=first)
    y = np.empty((len(t), len(cmap.outputs)))
    for k, (column, joint) in enumerate(cmap.outputs):
        y[:, k] = _output_angles(data, column, joint, entry, meta, folder=folder, file=file, first=first)
    return _pieces(entry, file, t, u, y, h=h, first=first)


def _read_file(folder: Path, entry: Mapping[str, object]) -> tuple[Path, Mapping[str, np.ndarray], int | None]:
    """The entry's file, its columns by name and the line of its first data row (None for a
    binary file), checked for the columns the entry needs, all of one length."""
    file = folder / str(entry["file"])
    manifest = folder / MANIFEST
    if not file.is_file():
        raise DatasetError(
            f"experiment {entry['name']!r}: file {entry['file']!r} not found",
            path=manifest,
            line=entry["_line"],
        )
    reader = _READERS.get(file.suffix.lower())
    if reader is None:
        raise DatasetError(
            f"experiment {entry['name']!r}: unsupported file type {file.suffix!r} (use .csv, .mat, .mcap)",
            path=manifest,
            line=entry["_line"],
        )
    data, first = reader(file)
    cmap: _ColumnMap = entry["_columns"]  # type: ignore[assignment]
    fixed: dict[str, float] = entry["_fixed"]  # type: ignore[assignment]
    needed = (
        [cmap.time] + [c for c, _ in cmap.inputs] + [c for c, joint in cmap.outputs if joint not in fixed]
    )
    missing = [c for c in needed if c not in data]
    if missing:
        raise DatasetError(
            f"missing column(s) {missing}; found {sorted(data)}",
            path=file,
            line=1 if first is not None else None,
        )
    lengths = {c: len(data[c]) for c in needed}
    if len(set(lengths.values())) != 1:
        raise DatasetError(f"columns differ in length: {lengths}", path=file)
    return file, data, first


def _check_input(u: np.ndarray, column: str, actuator: str, ctrlrange: tuple[float, float], *, path: Path,
                 first: int | None) -> None:  # fmt: skip
    """An input column inside its actuator's ctrlrange (to rounding), else the row outside it."""
    lo, hi = ctrlrange
    bad = np.flatnonzero((u < lo - 1e-12) | (u > hi + 1e-12))
    if bad.size:
        raise DatasetError(
            f"column {column!r} = {u[bad[0]]!r} is outside the ctrlrange [{lo}, {hi}] of {actuator!r}",
            path=path,
            line=_row_line(first, int(bad[0])),
        )


def _output_angles(data: Mapping[str, np.ndarray], column: str, joint: str, entry: Mapping[str, object],
                   meta: Mapping[str, object], *, folder: Path, file: Path, first: int | None) -> np.ndarray:  # fmt: skip
    """One output column as angles (rad): a held joint's fixed angle when the file has no column
    for it, degrees checked, voltages unwrapped through the manifest's calibration."""
    cmap: _ColumnMap = entry["_columns"]  # type: ignore[assignment]
    fixed: dict[str, float] = entry["_fixed"]  # type: ignore[assignment]
    initial: dict[str, float] = entry["_initial"]  # type: ignore[assignment]
    if joint in fixed and column not in data:
        return np.full(len(data[cmap.time]), fixed[joint])
    values = data[column]
    if not cmap.voltages:
        _check_degrees(values, column=column, kind=str(entry["kind"]), path=file)
        return values
    from twin.sensors import angles_from_voltage

    gamma0, gamma1, vmax = _calibration(meta, joint, path=folder / MANIFEST)
    bad = np.flatnonzero((values < 0) | (values > vmax))
    if bad.size:
        raise DatasetError(
            f"column {column!r} = {values[bad[0]]!r} V is outside [0, {vmax}] V",
            path=file,
            line=_row_line(first, int(bad[0])),
        )
    start = initial.get(joint, fixed.get(joint, (values[0] - gamma0) / gamma1))
    return angles_from_voltage(values, gamma0, gamma1, vmax=vmax, initial=start)


def _pieces(
    entry: Mapping[str, object],
    file: Path,
    t: np.ndarray,
    u: np.ndarray,
    y: np.ndarray,
    *,
    h: float | None,
    first: int | None,
) -> list[Experiment]:
    """The run as Experiments: one, or one per piece between time gaps (named ``<name>.part<k>``),
    each resampled onto its ``resample`` grid if the manifest asks for one."""
    cmap: _ColumnMap = entry["_columns"]  # type: ignore[assignment]
    timing: Mapping[str, float | None] = entry["_timing"]  # type: ignore[assignment]
    pieces = [slice(0, len(t))]
    if not is_regular(t):
        pieces = _segments(t, max_gap=_max_gap(t, timing["max_gap"]), path=file, first=first)
    out = []
    for k, piece in enumerate(pieces, start=1):
        tk, uk, yk = t[piece], u[piece], y[piece]
        period, resampled_from = (h if not is_regular(tk) else None), None
        every = timing["resample"]
        if every is not None and not (is_regular(tk) and abs(tk[1] - tk[0] - every) <= _TIME_RTOL * every):
            if tk[-1] - tk[0] < every:
                raise DatasetError(
                    f"a piece of {show(tk[-1] - tk[0])} s at t = {show(tk[0])} is shorter than resample = {every} s",
                    path=file,
                    line=_row_line(first, piece.start),
                )
            resampled_from = float(np.median(np.diff(tk)))
            tk, uk, yk = resample(tk, uk, yk, every)
            period = None
        name = str(entry["name"]) if len(pieces) == 1 else f"{entry['name']}.part{k}"
        out.append(
            Experiment(
                name=name,
                kind=str(entry["kind"]),
                t=tk,
                u=uk,
                y=yk,
                split=str(entry["split"]),
                inputs=tuple(a for _, a in cmap.inputs),
                outputs=tuple(j for _, j in cmap.outputs),
                fixed=entry["_fixed"],  # type: ignore[arg-type]
                source=str(file),
                controller=dict(entry["controller"]) if entry.get("controller") is not None else None,  # type: ignore[arg-type]
                period=period,
                resampled_from=resampled_from,
                segment=(k, len(pieces)) if len(pieces) > 1 else None,
            )
        )
    return out


# -- degrees ----------------------------------------------------------------------------------------
def resolution(values: np.ndarray) -> float | None:
    """The step of a quantized angle column (its sensor's resolution), or None if it shows none.

    A column is quantized when its samples revisit levels (at least one sample in ten repeats a
    value already seen: the joint rests within one step, or swings back through it) and every gap
    between its distinct values is a whole multiple of the smallest one; the smallest gap is then
    the step. A noisy unquantized column, or a ramp that visits each value once, shows no step.
    """
    levels = np.unique(values)
    if len(levels) < 4 or 10 * len(levels) > 9 * len(values):
        return None
    gaps = np.diff(levels)
    gaps = gaps[gaps > 1e-9 * max(1.0, float(np.abs(levels).max()))]  # text rounding of equal levels
    if gaps.size < 3:
        return None
    step = float(gaps.min())
    multiples = gaps / step
    if np.any(np.abs(multiples - np.round(multiples)) > 0.01):
        return None
    return step


def _check_degrees(values: np.ndarray, *, column: str, kind: str, path: Path) -> None:
    """Refuse an angle column that looks like degrees.

    Two scales tell degrees from radians without knowing the motion:

    - the span: open-loop runs of a pendulum do not turn two revolutions (4 pi rad), but 720
      degrees is a modest swing. Closed-loop records are exempt: a controller that lost the
      pendulum may spin link 1 for many turns.
    - the sensor's step (:func:`resolution`), which does not depend on the amplitude of the run:
      a stabilized record of a few degrees spans less than 4 pi in any unit, but a 4096-count
      encoder read in degrees steps by 0.088 per count, coarser than a 256-count encoder's
      2 pi / 256 = 0.0245 rad, the coarsest sensor an identification can use (a step of 1.4
      degrees is as large as the whole motion of a stabilized record). Degrees of a sensor of up to
      256 x 180 / pi ~ 14,700 counts per turn are caught here; finer ones by :func:`_check_units`,
      against the dataset's other runs.

    The speed or acceleration implied by the sample period is not used: it scales with the
    amplitude, so a small record in degrees implies speeds a real rig reaches (a 3-degree LQR
    record: ~70 rad/s), and its bound depends on each rig's motor and inertia.
    """
    span = float(values.max() - values.min())
    if span > _DEGREE_SPAN and kind != "closed_loop":
        raise DatasetError(
            f"column {column!r} spans {span:.4g} (more than 4 pi): looks like degrees; angles are in rad",
            path=path,
        )
    step = resolution(values)
    if step is not None and step > _COARSEST_SENSOR:
        raise DatasetError(
            f"column {column!r} steps by {step:.4g} per sensor count (coarser than a 256-count encoder's "
            f"{_COARSEST_SENSOR:.4g} rad): looks like degrees; angles are in rad",
            path=path,
        )


def _check_units(entries: Sequence[Mapping[str, object]], experiments: Sequence[Experiment]) -> None:
    """Refuse a run whose sensor step on a joint is more than sqrt(180/pi) ~ 7.6 times the median
    step of the dataset's other runs on that joint: the runs of a rig share its sensors, and a
    run read in degrees steps 180/pi = 57 times coarser (angle columns only; voltages are
    calibrated to rad). Runs without a visible step (:func:`resolution`) are not compared."""
    steps: dict[str, list[tuple[int, float]]] = {}
    for i, (entry, exp) in enumerate(zip(entries, experiments, strict=True)):
        cmap: _ColumnMap = entry["_columns"]  # type: ignore[assignment]
        if cmap.voltages:
            continue
        for k, joint in enumerate(exp.outputs):
            step = resolution(exp.y[:, k])
            if step is not None:
                steps.setdefault(joint, []).append((i, step))
    for joint, found in steps.items():
        for i, step in found:
            others = [s for j, s in found if j != i]
            if not others:
                continue
            typical = float(np.median(others))
            if step > _UNIT_RATIO * typical:
                exp = experiments[i]
                column = next(c for c, j in entries[i]["_columns"].outputs if j == joint)  # type: ignore[attr-defined]
                raise DatasetError(
                    f"column {column!r} steps by {step:.4g} per sensor count, {step / typical:.3g} times "
                    f"the {typical:.4g} rad of the dataset's other runs on {joint!r}: looks like degrees; "
                    "angles are in rad",
                    path=Path(exp.source),
                )


# -- writing ----------------------------------------------------------------------------------------
def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"cannot write non-finite {show(value)} to TOML")
        return repr(value)
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
        return f'"{escaped}"'
    if isinstance(value, Mapping):
        inner = ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items())
        return "{ " + inner + " }" if inner else "{}"
    if isinstance(value, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise ValueError(f"cannot write {type(value).__name__} to TOML")


def _toml_key(key: object) -> str:
    key = str(key)
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else _toml_value(key)


def toml_text(
    tables: Mapping[str, Mapping[str, object]],
    arrays: Mapping[str, Sequence[Mapping[str, object]]] | None = None,
) -> str:
    """Write plain tables ([name]) and arrays of tables ([[name]]) as TOML text (values: scalars,
    lists, inline tables). Nested mappings in a plain table become inline tables."""
    out = []
    for name, table in tables.items():
        out.append(f"[{name}]")
        out.extend(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items())
        out.append("")
    for name, rows in (arrays or {}).items():
        for row in rows:
            out.append(f"[[{name}]]")
            out.extend(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in row.items())
            out.append("")
    return "\n".join(out)


def _csv_text(exp: Experiment, columns: Sequence[str]) -> str:
    lines = [",".join(columns)]
    block = np.column_stack([exp.t, exp.u, exp.y])
    lines.extend(",".join(repr(float(v)) for v in row) for row in block)
    return "\n".join(lines) + "\n"


def write_dataset(
    folder: str | Path,
    experiments: Sequence[Experiment],
    *,
    metadata: Mapping[str, object] | None = None,
) -> Path:
    """Write ``experiments`` as a dataset folder (CSV per experiment + dataset.toml); returns the folder.

    Rotpend experiments (inputs ("motor",), outputs (theta1, theta2)) get the default columns
    t,u,theta1,theta2; others get columns named after their actuators and joints and a column
    map. Values are written with full precision, so :func:`load_dataset` reads back the same
    arrays. Each file is written to a temporary name and renamed. Held joints keep their column.
    """
    folder = Path(folder)
    names = [e.name for e in experiments]
    if len(set(names)) != len(names):
        raise DatasetError("duplicate experiment names", path=folder)
    rows = []
    for exp in experiments:
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", exp.name):
            raise DatasetError(f"experiment name {exp.name!r}: use letters, digits, _ . -", path=folder)
        default = exp.inputs == ("motor",) and exp.outputs == ("theta1", "theta2")
        inputs = ["u"] if default else list(exp.inputs)
        columns = ["t", *inputs, *exp.outputs]
        if len(set(columns)) != len(columns):
            raise DatasetError(f"experiment {exp.name!r}: actuator and joint names collide", path=folder)
        file = f"{exp.name}.csv"
        atomic_write(folder / file, _csv_text(exp, columns))
        row: dict[str, object] = {"name": exp.name, "file": file, "kind": exp.kind, "split": exp.split}
        if exp.fixed:
            row["fixed"] = dict(exp.fixed)
        if exp.controller is not None:
            row["controller"] = dict(exp.controller)
        if not default:
            row["columns"] = {
                "time": "t",
                "inputs": {a: a for a in exp.inputs},
                "outputs": {j: j for j in exp.outputs},
            }
        rows.append(row)
    meta = dict(metadata or {})
    if experiments and "h" not in meta:
        meta["h"] = experiments[0].h
    atomic_write(folder / MANIFEST, toml_text({"dataset": meta}, {"experiment": rows}))
    return folder
