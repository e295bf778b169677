"""MCAP logs of twin runs: crash-safe writer, Foxglove 3D transforms, self-describing metadata, reader.

Two channels, JSON messages with ``jsonschema`` schemas, log time = t in ns from the start:

* ``/rotpend/tick`` (schema ``rotpend.Tick``), one message per 5 ms tick, with groups
  ``t`` (s); ``state`` (true dtheta1, dtheta2 rad/s, theta1, theta2 rad, T N m);
  ``sensors`` (v_theta1, v_theta2 V, null for ideal sensors; calibrated theta1, theta2 rad);
  ``control`` (u: saturated controller command, u_applied: motor input incl. disturbance,
  torque N m, tau_disturbance N m); ``estimate`` (observer x_hat, same fields as state);
  ``controller`` (the controller's ``internals()``). In Foxglove: plot ``/rotpend/tick.state.theta1``.
* ``/tf`` (``foxglove.FrameTransforms``): world -> link1 -> link2 per tick, for the 3D panel.

One message per tick rather than one per group: the Python mcap writer costs ~40 us per message,
which would dominate a 5 ms tick that takes ~50 us to simulate.

Metadata ``rotpend.run`` holds the run settings, the controller name and settings, the model's
source and the initial full physics state (JSON); metadata ``rotpend.status`` is written on a clean
close; the attachment ``model.xml`` holds the MJCF text. Together they let ``rotpend replay``
rebuild the run.

Crash safety: chunks are closed every ``chunk_size`` bytes (32 KiB, well under one simulated
second of messages) and written straight to an unbuffered file, so a SIGKILLed run loses at most
the open chunk. :func:`read_log` reads a truncated file with mcap's StreamReader (every complete
record) and warns with :class:`LogRecoveryWarning`.
"""

# printf-style formatting of the per-tick JSON is ~2x faster than str.format/json.dumps
# ruff: noqa: UP031
from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from twin.errors import LogError

CHUNK_SIZE = 32 * 1024
STATE_FIELDS = ("dtheta1", "dtheta2", "theta1", "theta2", "T")
FRAME_SCHEMA = "foxglove.FrameTransforms"
REQUIRED_GROUPS = ("state", "control")
_LINKS = ("link1", "link2")


class LogRecoveryWarning(UserWarning):
    """A log was truncated or damaged; the intact part was read."""


_STATE_PROPS = {
    "dtheta1": "link 1 velocity, rad/s", "dtheta2": "link 2 velocity (relative), rad/s",
    "theta1": "link 1 angle from up, rad", "theta2": "link 2 angle relative to link 1, rad",
    "T": "motor torque, N m",
}


def _group(props: Mapping[str, str], *, extra: bool = False) -> dict[str, object]:
    out: dict[str, object] = {
        "type": "object",
        "properties": {name: {"type": ["number", "null"], "description": d} for name, d in props.items()},
    }
    if extra:
        out["additionalProperties"] = {"type": ["number", "null"]}
    return out


GROUPS = ("state", "sensors", "control", "estimate", "controller")
_TICK_SCHEMA = {
    "title": "rotpend.Tick",
    "description": "one 5 ms control-loop tick of the rotpend twin",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "time since start, s"},
        "state": _group(_STATE_PROPS) | {"description": "true state (never seen by the controller)"},
        "sensors": _group({
            "v_theta1": "raw sensor voltage, V (null: ideal sensor)", "v_theta2": "raw sensor voltage, V",
            "theta1": "calibrated unwrapped angle, rad", "theta2": "calibrated unwrapped angle, rad"}),
        "control": _group({
            "u": "controller command after saturation, normalized",
            "u_applied": "motor input incl. input disturbance, normalized",
            "torque": "motor torque, N m", "tau_disturbance": "applied disturbance torque, N m"}),
        "estimate": _group(_STATE_PROPS) | {"description": "observer estimate, if the controller has one"},
        "controller": _group({}, extra=True) | {"description": "the controller's internals()"},
    },
    "required": ["t", "state", "control"],
}
_FRAME_SCHEMA = {
    "title": FRAME_SCHEMA, "type": "object",
    "properties": {"transforms": {"type": "array", "items": {
        "type": "object",
        "properties": {
            "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
            "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
            "translation": {"type": "object", "properties": {a: {"type": "number"} for a in "xyz"}},
            "rotation": {"type": "object", "properties": {a: {"type": "number"} for a in "xyzw"}},
        }}}},
}
TICK_TOPIC = "/rotpend/tick"
_SCHEMAS: dict[str, bytes] = {"rotpend.Tick": json.dumps(_TICK_SCHEMA).encode(),
                              FRAME_SCHEMA: json.dumps(_FRAME_SCHEMA).encode()}
_TOPICS = {TICK_TOPIC: "rotpend.Tick", "/tf": FRAME_SCHEMA}
_STATE_TEMPLATE = '"state":{"dtheta1":%r,"dtheta2":%r,"theta1":%r,"theta2":%r,"T":%r}'
_CONTROL_TEMPLATE = '"control":{"u":%r,"u_applied":%r,"torque":%r,"tau_disturbance":%r}'


def _num(value: float) -> str:
    """Exact JSON text for a float (repr round-trips); null for NaN/inf."""
    value = float(value)
    return repr(value) if math.isfinite(value) else "null"


class _Frames:
    """Transforms world -> link1 -> link2 from MuJoCo's body poses, as Foxglove JSON."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) for name in _LINKS]
        self.parents = ["world", *_LINKS[:-1]]
        self.ok = all(i >= 0 for i in self.ids)
        self._q = np.zeros(4)
        self._qi = np.zeros(4)
        self._p = np.zeros(3)

    def json(self, data: mujoco.MjData, t_ns: int) -> str:
        mujoco.mj_kinematics(self.model, data)  # after mj_step the poses are those of the step's start
        sec, nsec = divmod(t_ns, 1_000_000_000)
        parts = []
        prev = None
        for name, parent, bid in zip(_LINKS, self.parents, self.ids, strict=True):
            if prev is None:
                p, q = data.xpos[bid], data.xquat[bid]
            else:
                mujoco.mju_negQuat(self._qi, data.xquat[prev])
                mujoco.mju_mulQuat(self._q, self._qi, data.xquat[bid])
                mujoco.mju_rotVecQuat(self._p, data.xpos[bid] - data.xpos[prev], self._qi)
                p, q = self._p, self._q
            parts.append(
                '{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":"%s","child_frame_id":"%s",'
                '"translation":{"x":%r,"y":%r,"z":%r},"rotation":{"x":%r,"y":%r,"z":%r,"w":%r}}'
                % (sec, nsec, parent, name, float(p[0]), float(p[1]), float(p[2]),
                   float(q[1]), float(q[2]), float(q[3]), float(q[0]))
            )
            prev = bid
        return '{"transforms":[' + ",".join(parts) + "]}"


def _model_text(source: str | os.PathLike[str] | None) -> str:
    if source is not None and Path(source).is_file():
        return Path(source).read_text()
    return ""


class _Unbuffered:
    """Write-through file for the mcap Writer (which would wrap a raw file in a never-flushed buffer)."""

    def __init__(self, path: Path) -> None:
        self._fh = open(path, "wb", buffering=0)  # noqa: SIM115 - closed in close()

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            view = view[self._fh.write(view):]
        return len(data)

    def tell(self) -> int:
        return self._fh.tell()

    def flush(self) -> None:
        return None

    def close(self) -> None:
        self._fh.close()


class _Mcap:
    """An MCAP writer on an unbuffered file with small chunks (crash-safe) and our channels."""

    def __init__(self, path: str | os.PathLike[str], *, chunk_size: int = CHUNK_SIZE) -> None:
        self.path = Path(path)
        self._fh = _Unbuffered(self.path)
        self.writer = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library="rotpend")
        schema_ids = {name: self.writer.register_schema(name=name, encoding="jsonschema", data=data)
                      for name, data in _SCHEMAS.items()}
        self.channels = {topic: self.writer.register_channel(topic=topic, message_encoding="json",
                                                             schema_id=schema_ids[schema])
                         for topic, schema in _TOPICS.items()}

    def add(self, topic: str, t_ns: int, text: str) -> None:
        self.writer.add_message(self.channels[topic], log_time=t_ns, publish_time=t_ns, data=text.encode())

    def close(self) -> None:
        try:
            self.writer.finish()
        finally:
            self._fh.close()


class LoopLogger:
    """Logs a :func:`twin.loop.run_loop` run to MCAP, one set of messages per 5 ms tick.

    The file is written in place (not via a temporary) so that a killed run leaves a readable log.
    """

    def __init__(self, path: str | os.PathLike[str], *, chunk_size: int = CHUNK_SIZE) -> None:
        self.path = Path(path)
        if not self.path.parent.exists():
            raise LogError(f"{self.path}: folder {self.path.parent} does not exist")
        self.chunk_size = chunk_size
        self._mcap: _Mcap | None = None
        self._frames: _Frames | None = None
        self.ticks = 0

    def start(self, *, twin: object, controller: object, initial_state: np.ndarray, run: Mapping[str, object]) -> None:
        self._mcap = _Mcap(self.path, chunk_size=self.chunk_size)
        model = twin.model  # type: ignore[attr-defined]
        self._frames = _Frames(model)
        meta = {
            "controller": str(getattr(controller, "name", type(controller).__name__)),
            "controller_settings": json.dumps(controller.settings() if hasattr(controller, "settings") else {}),
            "run": json.dumps(dict(run)),
            "model_source": str(getattr(twin, "source", "")),
            "timestep": repr(float(model.opt.timestep)),
            "initial_state": json.dumps([float(v) for v in initial_state]),
            "state_fields": ",".join(STATE_FIELDS),
        }
        self._mcap.writer.add_metadata("rotpend.run", meta)
        text = _model_text(getattr(twin, "source", None))
        if text:
            self._mcap.writer.add_attachment(create_time=0, log_time=0, name="model.xml",
                                             media_type="application/xml", data=text.encode())

    def tick(
        self, *, k: int, t: float, x: np.ndarray, v: np.ndarray, y: np.ndarray, u: float, u_applied: float,
        tau: float, estimate: np.ndarray | None, internals: Mapping[str, float], data: mujoco.MjData,
    ) -> None:
        m = self._mcap
        assert m is not None, "LoopLogger.start() not called"
        t_ns = round(t * 1e9)
        xl = x.tolist()
        parts = ['{"t":' + _num(t), _STATE_TEMPLATE % tuple(xl),
                 '"sensors":{"v_theta1":%s,"v_theta2":%s,"theta1":%r,"theta2":%r}'
                 % (_num(v[0]), _num(v[1]), float(y[0]), float(y[1])),
                 _CONTROL_TEMPLATE % (float(u), float(u_applied), xl[4], float(tau))]
        if estimate is not None:
            parts.append('"estimate":{"dtheta1":%s,"dtheta2":%s,"theta1":%s,"theta2":%s,"T":%s}'
                         % tuple(_num(e) for e in estimate))
        if internals:
            parts.append('"controller":' + json.dumps(internals))
        m.add(TICK_TOPIC, t_ns, ",".join(parts) + "}")
        if self._frames is not None and self._frames.ok:
            m.add("/tf", t_ns, self._frames.json(data, t_ns))
        self.ticks = k + 1

    def close(self, *, status: str = "ok") -> None:
        if self._mcap is None:
            return
        self._mcap.writer.add_metadata("rotpend.status", {"status": status, "ticks": str(self.ticks)})
        self._mcap.close()
        self._mcap = None


def write_trajectory_mcap(path: str | os.PathLike[str], trajectory: object, *, model_path: object = None) -> None:
    """Write an open-loop :class:`twin.simulate.Trajectory` as MCAP (state, control, /tf), atomically."""
    from twin.model import DEFAULT_MODEL, Twin

    path = Path(path)
    source = Path(model_path) if model_path is not None else DEFAULT_MODEL
    twin = Twin.from_file(source)
    tmp = path.with_suffix(path.suffix + ".part")
    m = _Mcap(tmp)
    try:
        t_arr = np.asarray(trajectory.t)  # type: ignore[attr-defined]
        x_arr = np.asarray(trajectory.x)  # type: ignore[attr-defined]
        u_arr = np.asarray(trajectory.u)  # type: ignore[attr-defined]
        data = mujoco.MjData(twin.model)
        twin.set_state(data, x_arr[0], u=float(u_arr[0]))
        meta = {
            "controller": "open_loop", "controller_settings": "{}",
            "run": json.dumps({"x0": x_arr[0].tolist(), "duration": float(t_arr[-1]),
                               "h": float(t_arr[1] - t_arr[0]) if len(t_arr) > 1 else 0.005,
                               "sensor": {"mode": "ideal"}, "seed": 0, "disturbances": []}),
            "model_source": str(source), "timestep": repr(float(twin.model.opt.timestep)),
            "initial_state": json.dumps(twin.initial_state_vector(data).tolist()),
            "state_fields": ",".join(STATE_FIELDS),
        }
        m.writer.add_metadata("rotpend.run", meta)
        m.writer.add_attachment(create_time=0, log_time=0, name="model.xml", media_type="application/xml",
                                data=_model_text(source).encode())
        frames = _Frames(twin.model)
        for tk, xk, uk in zip(t_arr, x_arr, u_arr, strict=True):
            t_ns = round(float(tk) * 1e9)
            xl = xk.tolist()
            m.add(TICK_TOPIC, t_ns, ",".join([
                '{"t":' + _num(tk), _STATE_TEMPLATE % tuple(xl),
                _CONTROL_TEMPLATE % (float(uk), float(uk), xl[4], 0.0)]) + "}")
            twin.set_state(data, xk)
            if frames.ok:
                m.add("/tf", t_ns, frames.json(data, t_ns))
        m.writer.add_metadata("rotpend.status", {"status": "ok", "ticks": str(len(t_arr))})
    finally:
        m.close()
    tmp.replace(path)


# -- reading -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LogData:
    """A log read back: ``topics[group][field]`` arrays (N,) for the groups of ``/rotpend/tick``
    (state, sensors, control, estimate, controller; each with its own ``t``), metadata, attachments."""

    path: Path
    topics: dict[str, dict[str, np.ndarray]]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    recovered: bool = False
    problems: tuple[str, ...] = field(default_factory=tuple)

    def field(self, topic: str, name: str) -> np.ndarray:
        if topic not in self.topics:
            raise LogError(f"{self.path}: no {topic!r} data in the log")
        if name not in self.topics[topic]:
            raise LogError(f"{self.path}: {topic!r} data has no field {name!r}")
        return self.topics[topic][name]

    @property
    def run(self) -> dict[str, object]:
        return json.loads(self.metadata.get("rotpend.run", {}).get("run", "{}"))

    @property
    def controller(self) -> tuple[str, dict[str, object]]:
        meta = self.metadata.get("rotpend.run", {})
        return meta.get("controller", ""), json.loads(meta.get("controller_settings", "{}"))

    @property
    def initial_state(self) -> np.ndarray | None:
        text = self.metadata.get("rotpend.run", {}).get("initial_state")
        return None if text is None else np.asarray(json.loads(text), dtype=float)

    @property
    def model_xml(self) -> str | None:
        data = self.attachments.get("model.xml")
        return None if data is None else data.decode()

    def state(self) -> np.ndarray:
        """True state (N, 5) from the ``state`` group."""
        return np.column_stack([self.field("state", n) for n in STATE_FIELDS])


def _decode(path: Path, schemas: dict[int, Schema], channels: dict[int, Channel], messages: list[Message]
            ) -> dict[str, dict[str, np.ndarray]]:
    groups: dict[str, dict[str, list[float]]] = {}
    count = 0
    for msg in messages:
        channel = channels.get(msg.channel_id)
        if channel is None:
            raise LogError(f"{path}: message on unknown channel id {msg.channel_id}")
        if channel.topic != TICK_TOPIC:
            continue
        schema = schemas.get(channel.schema_id)
        if schema is None or schema.name != _TOPICS[TICK_TOPIC] or channel.message_encoding != "json":
            got = schema.name if schema is not None else "none"
            raise LogError(f"{path}: channel {TICK_TOPIC!r} has unknown schema {got!r} "
                           f"(encoding {channel.message_encoding!r}); expected {_TOPICS[TICK_TOPIC]!r}/json")
        try:
            item = json.loads(msg.data)
            t = float(item["t"])
        except (ValueError, UnicodeDecodeError, KeyError, TypeError):
            raise LogError(f"{path}: corrupt message on {TICK_TOPIC!r} at log time {msg.log_time} ns") from None
        for group in GROUPS:
            values = item.get(group)
            if not isinstance(values, dict):
                continue
            columns = groups.setdefault(group, {"t": []})
            columns["t"].append(t)
            n = len(columns["t"])
            for name, value in values.items():
                column = columns.setdefault(name, [math.nan] * (n - 1))
                column.extend([math.nan] * (n - 1 - len(column)))
                column.append(math.nan if value is None else float(value))
        count += 1
    out: dict[str, dict[str, np.ndarray]] = {}
    for group, columns in groups.items():
        n = len(columns["t"])
        out[group] = {k: np.asarray(v + [math.nan] * (n - len(v))) for k, v in columns.items()}
    return out


def read_log(path: str | os.PathLike[str], *, require: tuple[str, ...] = REQUIRED_GROUPS) -> LogData:
    """Read a rotpend MCAP log; a truncated file is read up to its last complete record, with a warning.

    Raises LogError (one line) for a missing file, a file that is not MCAP, an unknown schema on a
    rotpend topic, or missing required channels.
    """
    path = Path(path)
    if not path.is_file():
        raise LogError(f"{path}: log file not found")
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, bytes] = {}
    recovered = False
    problems: list[str] = []
    with path.open("rb") as fh:
        if fh.read(8) != b"\x89MCAP0\r\n":
            raise LogError(f"{path}: not an MCAP file (bad magic)")
        fh.seek(0)
        try:
            reader = make_reader(fh)
            summary = reader.get_summary()
            if summary is None:
                raise McapError("no summary")
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if schema is not None:
                    schemas[schema.id] = schema
                channels[channel.id] = channel
                messages.append(message)
            for schema_id, schema in summary.schemas.items():
                schemas.setdefault(schema_id, schema)
            for channel_id, channel in summary.channels.items():
                channels.setdefault(channel_id, channel)
            for meta in reader.iter_metadata():
                metadata[meta.name] = dict(meta.metadata)
            for att in reader.iter_attachments():
                attachments[att.name] = bytes(att.data)
        except Exception as err:  # any failure of the indexed reader: fall back to a linear scan
            recovered = True
            problems.append(f"indexed read failed ({type(err).__name__}: {str(err).strip()[:80]})")
            schemas, channels, messages, metadata, attachments = {}, {}, [], {}, {}
            fh.seek(0)
            try:
                for record in StreamReader(fh, skip_magic=False).records:
                    if isinstance(record, Schema):
                        schemas[record.id] = record
                    elif isinstance(record, Channel):
                        channels[record.id] = record
                    elif isinstance(record, Message):
                        messages.append(record)
                    elif isinstance(record, Metadata):
                        metadata[record.name] = dict(record.metadata)
                    elif isinstance(record, Attachment):
                        attachments[record.name] = bytes(record.data)
            except Exception as err2:  # the damaged tail: keep everything read before it
                problems.append(f"stopped at a damaged record ({type(err2).__name__})")
    messages.sort(key=lambda m: (m.log_time, m.channel_id))
    topics = _decode(path, schemas, channels, messages)
    if recovered:
        span = max((float(v["t"][-1]) for v in topics.values() if "t" in v and len(v["t"])), default=0.0)
        warnings.warn(
            f"{path}: log is truncated or damaged; recovered {len(messages)} messages up to t = {span:.3f} s "
            f"({'; '.join(problems)})",
            LogRecoveryWarning,
            stacklevel=2,
        )
    missing = [topic for topic in require if topic not in topics]
    if missing:
        raise LogError(f"{path}: missing required channel or group(s) {', '.join(missing)}")
    if require:
        n = min(len(topics[topic]["t"]) for topic in require)
        for topic in require:
            topics[topic] = {k: v[:n] for k, v in topics[topic].items()}
    return LogData(path=path, topics=topics, metadata=metadata, attachments=attachments,
                   recovered=recovered, problems=tuple(problems))


def read_dataset_arrays(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t, u, theta1, theta2), each (N,), from a rotpend MCAP log, for dataset import.

    u is the motor input (``u_applied``: the controller's command plus any input disturbance);
    the angles are what the sensors reported (group ``sensors``, calibrated) when logged, else
    the true angles (group ``state``, e.g. ``rotpend simulate --out x.mcap``).
    """
    log = read_log(path)
    t = log.field("control", "t")
    u = log.field("control", "u_applied")
    source = "sensors" if "sensors" in log.topics else "state"
    n = min(len(t), len(log.field(source, "t")))
    return t[:n], u[:n], log.field(source, "theta1")[:n], log.field(source, "theta2")[:n]
