"""MCAP logs of twin runs: crash-safe writer, Foxglove 3D transforms, self-describing metadata, reader.

Two topics, ROS 1 messages (``ros1`` message encoding, ``ros1msg`` schemas; Foxglove and the
``mcap`` tools read them without ROS), log time = t in ns from the start:

* ``/rotpend/tick`` (schema ``rotpend/Tick``), one message per 5 ms tick: float64 ``t`` (s) and
  groups ``state`` (true dtheta1, dtheta2 rad/s, theta1, theta2 rad, T N m);
  ``sensors`` (v_theta1, v_theta2 V, NaN for ideal sensors; calibrated theta1, theta2 rad);
  ``control`` (u: saturated controller command, u_applied: motor input incl. disturbance,
  torque N m, tau_disturbance N m); ``estimate`` (observer x_hat, same fields as state);
  ``controller`` (the controller's ``internals()``). In Foxglove: plot ``/rotpend/tick.state.theta1``.
  All fields are float64, so a message is its values packed little-endian (one ``struct.pack``,
  bit for bit what was logged); each set of groups and internals keys is a channel of its own
  (:class:`_TickLayout`).
* ``/tf`` (``tf2_msgs/TFMessage``): every named body of the model in its parent (world -> link1 ->
  link2 for the shipped model) at 50 Hz (every 4th tick; the 3D panel needs no more), from MuJoCo's
  kinematics at the logged angles (:class:`_Frames`).

The reader also accepts an alternative JSON encoding of the ticks: channel ``/rotpend/tick`` with
message encoding ``json`` and schema ``rotpend.Tick``, each message an object ``{"t": ..., group: {field:
value}}`` (:func:`_decode_json`).

Metadata ``rotpend.run`` holds the run settings, the controller name and settings, the model's
source, the initial full physics state (JSON) and the wall-clock start (``start_time_utc``, ISO 8601,
and ``start_time_ns`` since the Unix epoch: log times count from 0, these line logs up); the MCAP
header's profile is ``ros1``; metadata ``rotpend.status`` is written on a clean
close; the attachment ``model.xml`` holds the MJCF text. Together they let ``rotpend replay``
rebuild the run.

Crash safety: a chunk is closed every 0.25 s of log time (or 256 KiB) and written straight to an
unbuffered file, so a SIGKILLed run loses at most the open chunk, 0.25 s of log. :func:`read_log`
reads a truncated file with mcap's StreamReader (every complete record) and warns with
:class:`LogRecoveryWarning`.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import re
import struct
import time
import warnings
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import StreamReader

from twin.errors import LogError
from twin.model import JOINTS

CHUNK_SIZE = 256 * 1024  # bytes; chunks are normally closed by CHUNK_SPAN first (~35 KB)
CHUNK_SPAN = 0.25  # s of log time per chunk at most: what a SIGKILL may lose
TF_RATE = 50.0  # Hz of /tf messages
COMPRESSION_LEVEL = -1  # zstd; on our chunks half the time of level 1 for a 3% larger file (measured)
TF_TOPIC = "/tf"
PROFILE = "ros1"  # the MCAP profile: every channel is ROS 1 (ros1msg schemas, ros1 messages)
MAGIC = b"\x89MCAP0\r\n"
_OP_MESSAGE = int(Opcode.MESSAGE)
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_OP_MESSAGE_INDEX = int(Opcode.MESSAGE_INDEX)
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, byte length of the entries
# Chunk record up to its compression string: opcode, record length, message start and end time,
# uncompressed size and CRC, byte length of the compression name (then the name, the records' length, records)
_CHUNK_HEAD = struct.Struct("<BQQQQII")


def state_fields(joints: Sequence[str]) -> tuple[str, ...]:
    """Field names of a logged state x over ``joints``: d<joint> each, <joint> each, T."""
    return (*(f"d{j}" for j in joints), *joints, "T")


def sensor_fields(joints: Sequence[str]) -> tuple[str, ...]:
    """Field names of the sensors group over ``joints``: v_<joint> each (V), then <joint> each (rad)."""
    return (*(f"v_{j}" for j in joints), *joints)


STATE_FIELDS = state_fields(JOINTS)
SENSOR_FIELDS = sensor_fields(JOINTS)
CONTROL_FIELDS = ("u", "u_applied", "torque", "tau_disturbance")
FRAME_SCHEMA = "tf2_msgs/TFMessage"
REQUIRED_GROUPS = ("state", "control")


class LogRecoveryWarning(UserWarning):
    """A log was truncated or damaged; the intact part was read."""


_STATE_PROPS = {
    "dtheta1": "link 1 velocity, rad/s", "dtheta2": "link 2 velocity (relative), rad/s",
    "theta1": "link 1 angle from up, rad", "theta2": "link 2 angle relative to link 1, rad",
    "T": "motor torque, N m",
}
_SENSOR_PROPS = {
    "v_theta1": "raw sensor voltage, V (NaN: ideal sensor)", "v_theta2": "raw sensor voltage, V",
    "theta1": "calibrated unwrapped angle, rad", "theta2": "calibrated unwrapped angle, rad",
}
_CONTROL_PROPS = {
    "u": "controller command after saturation, normalized",
    "u_applied": "motor input incl. input disturbance, normalized",
    "torque": "motor torque, N m", "tau_disturbance": "applied disturbance torque, N m",
}
GROUPS = ("state", "sensors", "control", "estimate", "controller")
TICK_SCHEMA = "rotpend/Tick"
_JSON_TICK_SCHEMA = "rotpend.Tick"  # the JSON tick encoding the reader accepts besides rotpend/Tick
_GROUP_TYPES = {"state": "rotpend/State", "sensors": "rotpend/Sensors", "control": "rotpend/Control",
                "estimate": "rotpend/State", "controller": "rotpend/Controller"}
_GROUP_NOTES = {"state": "true state (never seen by the controller)", "sensors": "what the sensors read",
                "control": "command, motor input, torques", "estimate": "observer estimate",
                "controller": "the controller's internals()"}
_ROS1_SEPARATOR = "=" * 80
_ROS1_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")


def _field_names(keys: Sequence[str]) -> tuple[str, ...]:
    """ROS 1 field names for a controller's internals keys: a key that is a valid name (a letter,
    then letters, digits, _) as it is, any other with its other characters as ``_`` and an ``x``
    before a leading non-letter; a clash gets ``_2``, ``_3``, ..."""
    out: list[str] = []
    for key in keys:
        name = key if _ROS1_NAME.fullmatch(key) else re.sub(r"[^A-Za-z0-9_]", "_", key)
        if not _ROS1_NAME.match(name):
            name = "x" + name
        base, n = name, 2
        while name in out:
            name, n = f"{base}_{n}", n + 1
        out.append(name)
    return tuple(out)


@dataclass(frozen=True)
class _TickLayout:
    """The fields of one kind of ``/rotpend/tick`` message, all float64, in message order.

    A tick message is ROS 1 serialized (message encoding ``ros1``, schema ``rotpend/Tick`` in
    ``ros1msg``): with float64 fields only, that is the values packed little-endian, one
    ``struct.pack`` per message. The groups a message has (``sensors``; ``estimate`` and
    ``controller`` when the controller gives them, with its internals' keys) fix its layout;
    each layout is a schema and a channel of its own on the topic, so a controller whose
    internals change keys mid-run still logs every tick whole.
    """

    sensors: bool
    estimate: bool
    controller: tuple[str, ...]
    joints: tuple[str, ...] = JOINTS

    @property
    def groups(self) -> dict[str, tuple[str, ...]]:
        """group -> its field names, in message order (``t`` comes first, outside the groups)."""
        out = {"state": state_fields(self.joints)}
        if self.sensors:
            out["sensors"] = sensor_fields(self.joints)
        out["control"] = CONTROL_FIELDS
        if self.estimate:
            out["estimate"] = state_fields(self.joints)
        if self.controller:
            out["controller"] = _field_names(self.controller)
        return out

    @property
    def size(self) -> int:
        """Number of float64 values in a message."""
        return 1 + sum(len(names) for names in self.groups.values())

    def schema(self) -> bytes:
        """The ``ros1msg`` text: the message definition, then those of its group types."""
        groups = self.groups
        lines = ["# one 5 ms control-loop tick of the rotpend twin", "float64 t  # time since start, s"]
        lines += [f"{_GROUP_TYPES[g]} {g}  # {_GROUP_NOTES[g]}" for g in groups]
        notes = {"state": _STATE_PROPS, "sensors": _SENSOR_PROPS, "control": _CONTROL_PROPS}
        done: set[str] = set()
        for group, names in groups.items():
            kind = _GROUP_TYPES[group]
            if kind in done:
                continue
            done.add(kind)
            props = notes.get(group, {})
            lines += [_ROS1_SEPARATOR, f"MSG: {kind}"]
            lines += [f"float64 {n}" + (f"  # {props[n]}" if n in props else "") for n in names]
        return ("\n".join(lines) + "\n").encode()


def _parse_layout(text: str) -> list[tuple[str, str]] | None:
    """(group, field) of each float64 of a ``rotpend/Tick`` definition as :meth:`_TickLayout.schema`
    writes it, in message order (``("", "t")`` first); None for any other definition."""

    def members(section: str) -> list[tuple[str, str]]:
        out = []
        for line in section.splitlines():
            line = line.split("#", 1)[0].strip()
            if line:
                kind, _, name = line.partition(" ")
                out.append((kind, name.strip()))
        return out

    sections = text.split("\n" + _ROS1_SEPARATOR + "\n")
    types: dict[str, list[str]] = {}
    for section in sections[1:]:
        head, _, body = section.partition("\n")
        fields = members(body)
        if not head.startswith("MSG: ") or any(kind != "float64" for kind, _ in fields):
            return None
        types[head[5:].strip()] = [name for _, name in fields]
    top = members(sections[0])
    if not top or top[0] != ("float64", "t"):
        return None
    out = [("", "t")]
    for kind, group in top[1:]:
        if group not in GROUPS or kind not in types:
            return None
        out += [(group, name) for name in types[kind]]
    return out


_FRAME_SCHEMA = """\
# tf2_msgs/TFMessage: each named body of the model in its parent body
geometry_msgs/TransformStamped[] transforms
================================================================================
MSG: geometry_msgs/TransformStamped
std_msgs/Header header
string child_frame_id
geometry_msgs/Transform transform
================================================================================
MSG: std_msgs/Header
uint32 seq
time stamp
string frame_id
================================================================================
MSG: geometry_msgs/Transform
geometry_msgs/Vector3 translation
geometry_msgs/Quaternion rotation
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
"""
TICK_TOPIC = "/rotpend/tick"


_CHECK_STATES = 8  # random states on which the hinge form of the frames is checked against mj_kinematics
_CHECK_TOLERANCE = 1e-12  # a few hundred float64 roundings of poses of order 1


_HingeForm = tuple[list[bytes], list[int], list[tuple]]
_STAMP = struct.Struct("<II")  # time: sec, nsec
_ROTATION = struct.Struct("<4d")  # geometry_msgs/Quaternion: x, y, z, w


class _Frames:
    """The /tf transforms of every named body in its parent, from MuJoCo's kinematics, for any model.

    Each named body is a frame whose parent is its nearest named ancestor body (``world`` is the
    root). A logged state holds the link angles only: ``angles`` maps state columns to the qpos
    addresses of their hinges, and the rest of qpos stays at ``qpos0``. A backlash hinge (a second
    hinge on the link's body, axis and anchor, see :mod:`twin.effects`) then stays at its qpos0 and
    the body turns by the angle its sensor reads, rotor plus play: two rotations about one axis and
    anchor add.

    :meth:`poses` runs ``mj_kinematics`` per state and makes the world poses parent-relative;
    :attr:`message` packs one state's ROS 1 message from them. When every frame's pose in its parent
    is a fixed offset turned by at most one mapped hinge at the body's origin (the shipped model, with
    or without backlash, and most planar rigs), :attr:`message` takes the rotation in closed form
    instead, q_body (cos(a/2), sin(a/2) axis) = cos(a/2) q_body + sin(a/2) q_body (0, axis) with both
    quaternions precomputed, and joins the message's constant bytes with the packed stamp and
    rotations: one sin/cos pair per frame, ~1.3 us a message against ~7 us through ``mj_kinematics``.
    That form is checked against :meth:`poses` on random states when the frames are built, and not
    used if it differs by more than 1e-12.
    """

    def __init__(self, model: mujoco.MjModel, angles: Sequence[tuple[int, int]] = (), *,
                 closed_form: bool = True) -> None:
        self.model = model
        self._data = mujoco.MjData(model)
        self._angles = tuple(angles)
        name = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or "" for b in range(model.nbody)]
        named = [b for b in range(1, model.nbody) if name[b]]
        parents = []
        for b in named:
            p = int(model.body_parentid[b])
            while p != 0 and not name[p]:
                p = int(model.body_parentid[p])
            parents.append(p)
        self._child, self._parent = np.array(named, dtype=int), np.array(parents, dtype=int)
        self._pairs = list(zip(parents, named, strict=True))
        world = name[0] or "world"
        self.names = [(name[p] if p else world, name[b]) for p, b in zip(parents, named, strict=True)]
        encoded = [(parent.encode(), child.encode()) for parent, child in self.names]
        self._struct = struct.Struct("<I" + "".join(f"IIII{len(p)}sI{len(c)}s7d" for p, c in encoded))
        self._labels = [(len(p), p, len(c), c) for p, c in encoded]
        self._hinges = self._hinge_form() if closed_form else None
        self.message: Callable[[Sequence[float], int], bytes] = (
            self._closed_form(self._hinges) if self._hinges is not None else self._by_kinematics)
        """The message for one state row at log time t (ns)."""

    def poses(self, states: Sequence[Sequence[float]]) -> np.ndarray:
        """(N, frames, 7): translation x, y, z and quaternion w, x, y, z of each frame in its parent for
        ``states`` (N rows), by ``mj_kinematics``."""
        return np.array([self._relative(row) for row in states], dtype=float).reshape(len(states), len(self.names), 7)

    def _relative(self, row: Sequence[float]) -> list[tuple[float, ...]]:
        """Each frame's pose in its parent (x, y, z, qw, qx, qy, qz) for one state: ``mj_kinematics``,
        then q = conj(q_parent) q_child and p = conj(q_parent) (p_child - p_parent) q_parent, in floats
        (a few frames: cheaper than numpy's per-call overhead)."""
        data, q = self._data, self._data.qpos
        for column, adr in self._angles:
            q[adr] = row[column]
        mujoco.mj_kinematics(self.model, data)
        xpos, xquat = data.xpos.tolist(), data.xquat.tolist()
        out = []
        for parent, child in self._pairs:
            w, a, b, c = xquat[parent]
            a, b, c = -a, -b, -c  # the conjugate: the inverse of a unit quaternion
            cw, cx, cy, cz = xquat[child]
            (px, py, pz), (qx, qy, qz) = xpos[parent], xpos[child]
            vx, vy, vz = qx - px, qy - py, qz - pz
            tx, ty, tz = b * vz - c * vy, c * vx - a * vz, a * vy - b * vx  # u x v
            ux, uy, uz = b * tz - c * ty, c * tx - a * tz, a * ty - b * tx  # u x (u x v)
            out.append((vx + 2 * (w * tx + ux), vy + 2 * (w * ty + uy), vz + 2 * (w * tz + uz),
                        w * cw - a * cx - b * cy - c * cz, w * cx + a * cw + b * cz - c * cy,
                        w * cy - a * cz + b * cw + c * cx, w * cz + a * cy - b * cx + c * cw))
        return out

    def messages(self, states: Sequence[Sequence[float]], t_ns: Sequence[int]) -> list[bytes]:
        """The ROS 1 ``tf2_msgs/TFMessage`` of each state, stamped with its log time t_ns."""
        return [self.message(row, t) for row, t in zip(states, t_ns, strict=True)]

    def _by_kinematics(self, row: Sequence[float], t: int) -> bytes:
        """The message for state ``row`` at t ns from :meth:`poses`."""
        sec, nsec = divmod(t, 1_000_000_000)
        args: list[object] = [len(self.names)]
        for labels, (x, y, z, w, *vector) in zip(self._labels, self._relative(row), strict=True):
            args += (0, sec, nsec, *labels, x, y, z, *vector, w)  # the wire's order: x y z, then x y z w
        return self._struct.pack(*args)

    def _closed_form(self, form: _HingeForm) -> Callable[[Sequence[float], int], bytes]:
        """The message function of the hinge form (:meth:`_hinge_form`): its byte pieces with the packed
        stamp and each turned frame's packed rotation in their slots, joined."""
        pieces, stamps, turns = form
        stamp_of, rotation_of, join, cos, sin, copy = _STAMP.pack, _ROTATION.pack, b"".join, math.cos, math.sin, pieces.copy

        def message(row: Sequence[float], t: int) -> bytes:
            stamp = stamp_of(*divmod(t, 1_000_000_000))
            parts = copy()
            for slot in stamps:
                parts[slot] = stamp
            for slot, column, offset, bx, by, bz, bw, ax, ay, az, aw in turns:
                half = 0.5 * (row[column] - offset)
                c, s = cos(half), sin(half)
                parts[slot] = rotation_of(c * bx + s * ax, c * by + s * ay, c * bz + s * az, c * bw + s * aw)
            return join(parts)

        return message

    def _hinge_form(self) -> _HingeForm | None:
        """The :meth:`_closed_form` of the frames: the message as byte pieces (the constant ones: count,
        seq, names, fixed offsets, the rotations of unturned frames), the slots of the stamps, and per
        turned frame its slot, state column, qpos0 there, q_body and q_body (0, axis) in x y z w. None
        when a frame is not a fixed offset turned by at most one mapped hinge at its origin, or the form
        disagrees with :meth:`poses`."""
        model = self.model
        column_of = {adr: column for column, adr in self._angles}
        pieces, stamps, turns = [struct.pack("<I", len(self.names))], [], []
        for b, p, (lp, pn, lc, cn) in zip(self._child.tolist(), self._parent.tolist(), self._labels, strict=True):
            joints = range(int(model.body_jntadr[b]), int(model.body_jntadr[b] + model.body_jntnum[b]))
            mapped = [j for j in joints if int(model.jnt_qposadr[j]) in column_of]
            if int(model.body_parentid[b]) != p or len(mapped) > 1 or model.body_mocapid[b] >= 0:
                return None
            qb = model.body_quat[b]
            rotation = (*qb[1:].tolist(), float(qb[0]))
            stamps.append(len(pieces) + 1)
            pieces += (struct.pack("<I", 0), b"", struct.pack(f"<I{lp}sI{lc}s3d", lp, pn, lc, cn, *model.body_pos[b].tolist()),
                       _ROTATION.pack(*rotation))
            if mapped:
                j = mapped[0]
                if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE or np.any(model.jnt_pos[j] != 0):
                    return None
                qa = np.zeros(4)
                mujoco.mju_mulQuat(qa, qb, np.array([0.0, *model.jnt_axis[j]]))
                adr = int(model.jnt_qposadr[j])
                turns.append((len(pieces) - 1, column_of[adr], float(model.qpos0[adr]), *rotation, *qa[1:].tolist(),
                              float(qa[0])))
        form = (pieces, stamps, turns)
        return form if self._hinge_form_holds(form) else None

    def _hinge_form_holds(self, form: _HingeForm) -> bool:
        width = 1 + max((column for column, _adr in self._angles), default=-1)
        states = np.random.default_rng(0).uniform(-7.0, 7.0, (_CHECK_STATES, width)).tolist()
        got = np.array([[v for v in struct.unpack(self._struct.format, m) if isinstance(v, float)]
                        for m in map(self._closed_form(form), states, [0] * len(states))])
        want = self.poses(states)[..., [0, 1, 2, 4, 5, 6, 3]]
        got = got.reshape(want.shape)
        rotation = np.minimum(np.abs(got[..., 3:] - want[..., 3:]), np.abs(got[..., 3:] + want[..., 3:]))  # q ~ -q
        return bool(np.all(np.abs(got[..., :3] - want[..., :3]) <= _CHECK_TOLERANCE)
                    and np.all(rotation <= _CHECK_TOLERANCE))


def _angle_columns(twin: object) -> tuple[tuple[int, int], ...]:
    """(state column, qpos address) of each link angle of x = (velocities, angles, T) whose hinge
    ``twin`` has (a held joint is welded into the model at its angle)."""
    joints = twin.joints  # type: ignore[attr-defined]
    return tuple((len(joints) + i, twin.qpos_adr(name)) for i, name in enumerate(joints)  # type: ignore[attr-defined]
                 if twin.has_joint(name))  # type: ignore[attr-defined]


def _wall_clock_start() -> dict[str, str]:
    """The wall-clock time now, for the run metadata: log times count from 0 at the run's start, and
    these line two logs up (UTC ISO 8601 to the microsecond, and ns since the Unix epoch)."""
    now = time.time_ns()
    seconds, ns = divmod(now, 1_000_000_000)
    stamp = datetime.datetime.fromtimestamp(seconds, tz=datetime.UTC) + datetime.timedelta(microseconds=ns // 1000)
    return {"start_time_utc": stamp.isoformat(timespec="microseconds"), "start_time_ns": str(now)}


def _model_text(source: str | os.PathLike[str] | None) -> str:
    if source is not None and Path(source).is_file():
        return Path(source).read_text()
    return ""


class _Mcap:
    """A lean MCAP writer (the format of the ``mcap`` package, which reads it) for our channels.

    The ``mcap`` Writer spends ~10 us per ``add_message`` (a record object, a BytesIO with seeks,
    statistics) and buffers a 1 MiB chunk in memory; here a message record is one ``struct.pack``
    for its header, and a chunk's records are joined once. Chunks are closed every ``chunk_span`` s
    of log time or ``chunk_size`` bytes (:meth:`add`), or handed over whole (:meth:`write_chunk`),
    and written straight to an unbuffered file, so a SIGKILLed run loses at most the open chunk.
    Non-message records (header, schemas, channels, metadata, attachments, indexes, summary) use
    the ``mcap.records`` classes, and the summary section is the one ``mcap.writer.Writer.finish``
    writes (schemas, channels, statistics, chunk/attachment/metadata indexes, summary offsets).
    """

    def __init__(
        self, path: str | os.PathLike[str], *, chunk_size: int = CHUNK_SIZE, chunk_span: float = CHUNK_SPAN
    ) -> None:
        self.path = Path(path)
        self._fh = open(self.path, "wb", buffering=0)  # noqa: SIM115 - closed in close()
        self._offset = 0
        self.chunk_size = chunk_size
        self._span_ns = round(chunk_span * 1e9)
        self._compressor = zstandard.ZstdCompressor(level=COMPRESSION_LEVEL) if COMPRESSION_LEVEL is not None else None
        self._compression = "zstd" if self._compressor is not None else ""
        self._parts: list[bytes] = []  # the open chunk: message record header, data, header, data, ...
        self._size = 0  # its byte length
        self._index: dict[int, list[int]] = {}  # its message index: channel id -> log time, offset, ...
        self._chunk_start = self._chunk_end = 0
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._first = self._last = None
        self.closed = False
        self._write(MAGIC)
        self._record(Header(profile=PROFILE, library="rotpend"))
        self.schemas: list[Schema] = []
        self.channels: list[Channel] = []
        self.tf_channel = self.add_channel(TF_TOPIC, FRAME_SCHEMA, "ros1msg", _FRAME_SCHEMA.encode(), "ros1")

    def add_channel(self, topic: str, schema: str, schema_encoding: str, data: bytes, message_encoding: str) -> int:
        """Write a schema and a channel on it now (before any chunk that uses them); returns the channel id."""
        record = Schema(id=len(self.schemas) + 1, name=schema, encoding=schema_encoding, data=data)
        channel = Channel(id=len(self.channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=record.id, metadata={})
        self.schemas.append(record)
        self.channels.append(channel)
        self._record(record)
        self._record(channel)
        return channel.id

    def tick_channel(self, layout: _TickLayout) -> int:
        """A channel for /rotpend/tick messages of ``layout``."""
        return self.add_channel(TICK_TOPIC, TICK_SCHEMA, "ros1msg", layout.schema(), "ros1")

    def _write(self, data: bytes | bytearray) -> None:
        view = memoryview(data)
        while view:
            view = view[self._fh.write(view):]
        self._offset += len(data)

    def _record(self, record: object) -> int:
        """Write one record now; returns its offset."""
        builder = RecordBuilder()
        record.write(builder)  # type: ignore[attr-defined]
        offset = self._offset
        self._write(builder.end())
        return offset

    def add(self, channel_id: int, t_ns: int, data: bytes) -> None:
        """Append a message (log time = publish time = t_ns) to the open chunk; close it if due."""
        parts = self._parts
        if not parts:
            self._chunk_start = t_ns
        entries = self._index.get(channel_id)
        if entries is None:
            entries = self._index[channel_id] = []
        offset = self._size
        entries.append(t_ns)
        entries.append(offset)
        size = len(data)
        parts.append(_MESSAGE_HEAD.pack(_OP_MESSAGE, 22 + size, channel_id, 0, t_ns, t_ns))
        parts.append(data)
        self._size = offset + _MESSAGE_HEAD.size + size
        self._chunk_end = t_ns
        if self._size >= self.chunk_size or t_ns - self._chunk_start >= self._span_ns:
            self.end_chunk()

    def end_chunk(self) -> None:
        """Compress and write the open chunk and its message indexes."""
        if not self._parts:
            return
        raw, index = b"".join(self._parts), self._index
        self._parts, self._size, self._index = [], 0, {}
        self._write_chunk(raw, self._chunk_start, self._chunk_end, index)

    def write_chunk(self, raw: bytes, start: int, end: int, index: Mapping[int, list[int]]) -> None:
        """Write message records packed by the caller as one chunk, after closing any open chunk.

        ``raw``: the records (:data:`_MESSAGE_HEAD` + data each); start, end: their first and last
        log time (ns); ``index``: per channel id, the flat (log time, offset in ``raw``) pairs.
        """
        self.end_chunk()
        self._write_chunk(raw, start, end, index)

    def _write_chunk(self, raw: bytes, start: int, end: int, index: Mapping[int, list[int]]) -> None:
        """Compress ``raw`` (message records spanning log times start..end ns) and write it as a Chunk record,
        followed by one MessageIndex record per channel (``index``: flat log time, offset pairs), in one write."""
        compressed = self._compressor.compress(raw) if self._compressor is not None else raw
        compression = self._compression.encode()
        chunk_length = _CHUNK_HEAD.size + len(compression) + 8 + len(compressed)
        records = [_CHUNK_HEAD.pack(Opcode.CHUNK, chunk_length - 9, start, end, len(raw), zlib.crc32(raw),
                                    len(compression)), compression, struct.pack("<Q", len(compressed)), compressed]
        offsets: dict[int, int] = {}
        position = self._offset + chunk_length
        for channel_id, entries in index.items():
            offsets[channel_id] = position
            flat = struct.pack(f"<{len(entries)}Q", *entries)
            records.append(_INDEX_HEAD.pack(_OP_MESSAGE_INDEX, 6 + len(flat), channel_id, len(flat)))
            records.append(flat)
            position += _INDEX_HEAD.size + len(flat)
            self._counts[channel_id] = self._counts.get(channel_id, 0) + len(entries) // 2
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=self._offset,
            chunk_length=chunk_length, message_index_offsets=offsets,
            message_index_length=position - self._offset - chunk_length, compression=self._compression,
            compressed_size=len(compressed), uncompressed_size=len(raw)))
        self._first = start if self._first is None else min(self._first, start)
        self._last = end if self._last is None else max(self._last, end)
        self._write(b"".join(records))

    def add_metadata(self, name: str, values: Mapping[str, str]) -> None:
        self.end_chunk()
        record = Metadata(name=name, metadata=dict(values))
        builder = RecordBuilder()
        record.write(builder)
        self._metadata_indexes.append(MetadataIndex(offset=self._offset, length=builder.count, name=name))
        self._write(builder.end())

    def add_attachment(self, name: str, media_type: str, data: bytes) -> None:
        self.end_chunk()
        record = Attachment(create_time=0, log_time=0, name=name, media_type=media_type, data=data)
        builder = RecordBuilder()
        record.write(builder)
        self._attachment_indexes.append(AttachmentIndex(
            offset=self._offset, length=builder.count, create_time=0, log_time=0, data_size=len(data),
            name=name, media_type=media_type))
        self._write(builder.end())

    def close(self) -> None:
        """End the data section and write the summary, summary offsets, footer and closing magic."""
        if self.closed:
            return
        self.closed = True
        try:
            self.end_chunk()
            self._record(DataEnd(data_section_crc=0))
            summary_start = self._offset
            builder = RecordBuilder()
            offsets: list[SummaryOffset] = []
            statistics = Statistics(
                attachment_count=len(self._attachment_indexes), channel_count=len(self.channels),
                channel_message_counts=dict(sorted(self._counts.items())), chunk_count=len(self._chunk_indexes),
                message_count=sum(self._counts.values()), message_end_time=self._last or 0,
                message_start_time=self._first or 0, metadata_count=len(self._metadata_indexes),
                schema_count=len(self.schemas))
            groups = ((Opcode.SCHEMA, self.schemas), (Opcode.CHANNEL, self.channels),
                      (Opcode.STATISTICS, [statistics]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                      (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
                      (Opcode.METADATA_INDEX, self._metadata_indexes))
            for opcode, records in groups:
                group_start = builder.count
                for record in records:
                    record.write(builder)  # type: ignore[attr-defined]
                offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start,
                                             group_length=builder.count - group_start))
            summary_offset_start = summary_start + builder.count
            for offset in offsets:
                offset.write(builder)
            summary = builder.end()
            crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start),
                             zlib.crc32(summary))
            self._write(summary)
            self._record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                                summary_crc=crc))
            self._write(MAGIC)
        finally:
            self._fh.close()


def _numbers(values: Sequence[object]) -> list[float]:
    """``values`` as floats, NaN for anything that is not a number (a plug-in's odd internals)."""
    out = []
    for v in values:
        try:
            out.append(float(v))  # type: ignore[arg-type]
        except (TypeError, ValueError):
            out.append(math.nan)
    return out


class LoopLogger:
    """Logs a :func:`twin.loop.run_loop` run to MCAP: one /rotpend/tick message per 5 ms tick, /tf at 50 Hz.

    The file is written in place (not via a temporary) so that a killed run leaves a readable log.
    ``tf_rate`` (Hz) decimates the transforms: a 3D view needs no more than 50 frames a second,
    and at 200 Hz they would cost as much as the tick messages.

    The loop keeps every tick's values for its result anyway; every :attr:`batch` ticks
    (``chunk_span`` s; ``chunk_size`` is not checked) it hands the new ones to :meth:`write`,
    which packs each tick's message record (header and values, one ``struct.pack``, see
    :class:`_TickLayout`) and its /tf if due, and writes them as one chunk. Nothing is done per
    tick, so logging costs the packing and the compression, not a call per tick.
    """

    def __init__(self, path: str | os.PathLike[str], *, chunk_size: int = CHUNK_SIZE, chunk_span: float = CHUNK_SPAN,
                 tf_rate: float = TF_RATE) -> None:
        self.path = Path(path)
        if not self.path.parent.exists():
            raise LogError(f"{self.path}: folder {self.path.parent} does not exist")
        if not (math.isfinite(tf_rate) and tf_rate > 0):
            raise LogError(f"tf_rate = {tf_rate!r}: must be > 0 Hz")
        self.chunk_size = chunk_size
        self.chunk_span = chunk_span
        self.tf_rate = tf_rate
        self._mcap: _Mcap | None = None
        self._frames: _Frames | None = None
        self._tf_every = 1
        self._tf_id = 0
        self.batch = 1  # ticks per chunk, set by start()
        # (has estimate, internals keys) -> (channel id, record Struct, record content length)
        self._layouts: dict[tuple[bool, tuple[str, ...]], tuple[int, struct.Struct, int]] = {}
        self._joints: tuple[str, ...] = JOINTS
        self.ticks = 0

    def start(self, *, twin: object, controller: object, initial_state: np.ndarray, run: Mapping[str, object]) -> None:
        self._mcap = _Mcap(self.path, chunk_size=self.chunk_size, chunk_span=self.chunk_span)
        model = twin.model  # type: ignore[attr-defined]
        self._joints = tuple(twin.joints)  # type: ignore[attr-defined]
        frames = _Frames(model, _angle_columns(twin))
        self._frames = frames if frames.names else None
        h = float(run.get("h", 0.005))  # type: ignore[arg-type]
        self._tf_every = max(1, round(1.0 / (self.tf_rate * h)))
        self.batch = max(1, round(self.chunk_span / h))
        self._tf_id = self._mcap.tf_channel
        settings = controller.settings() if hasattr(controller, "settings") else {}
        meta = {
            "controller": str(getattr(controller, "name", type(controller).__name__)),
            "controller_settings": json.dumps(settings),
            "run": json.dumps(dict(run)),
            "model_source": str(getattr(twin, "source", "")),
            "timestep": repr(float(model.opt.timestep)),
            "initial_state": json.dumps([float(v) for v in initial_state]),
            "state_fields": ",".join(state_fields(self._joints)),
            "tf_every_ticks": str(self._tf_every),
            **_wall_clock_start(),
        }
        self._mcap.add_metadata("rotpend.run", meta)
        text = _model_text(getattr(twin, "source", None))
        if text:
            self._mcap.add_attachment("model.xml", "application/xml", text.encode())

    def _layout(self, key: tuple[bool, tuple[str, ...]]) -> tuple[int, struct.Struct, int]:
        """Channel, record Struct and record content length of layout ``key``; its schema and channel
        are written the first time."""
        found = self._layouts.get(key)
        if found is None:
            assert self._mcap is not None
            layout = _TickLayout(sensors=True, estimate=key[0], controller=key[1], joints=self._joints)
            found = (self._mcap.tick_channel(layout), struct.Struct(f"<BQHIQQ{layout.size}d"), 22 + 8 * layout.size)
            self._layouts[key] = found
        return found

    def write(
        self, *, t: Sequence[float], x: Sequence[Sequence[float]], y: Sequence[Sequence[float]],
        u: Sequence[Sequence[float]], tau: Sequence[float], estimate: Sequence[Sequence[float] | None],
        internals: Sequence[Mapping[str, float]], start: int, stop: int,
    ) -> None:
        """Write ticks ``start`` .. ``stop`` - 1 of the loop's records as one chunk.

        Per tick k: t[k] s; x[k] the true state (5); y[k] = (theta1, theta2 rad, v_theta1, v_theta2
        V; NaN: ideal sensor); u[k] = (u, u_applied); tau[k] N m; estimate[k] (5) or None;
        internals[k] the controller's dict (an internal that is not a number is logged as NaN).
        """
        m = self._mcap
        if m is None:
            raise LogError(f"{self.path}: LoopLogger.start() was not called")
        if stop <= start:
            return
        frame, tf_every, tf_id = (self._frames.message if self._frames else None), self._tf_every, self._tf_id
        head, op = _MESSAGE_HEAD.pack, _OP_MESSAGE
        parts: list[bytes] = []
        add = parts.append
        index: dict[int, list[int]] = {}
        offset = 0
        key: tuple[bool, tuple[str, ...]] | None = None
        channel, pack, length, entries = 0, _MESSAGE_HEAD.pack, 0, []
        for k, tk, xk, (y1, y2, v1, v2), (uk, ak), dk, ek, ik in zip(
                range(start, stop), t[start:stop], x[start:stop], y[start:stop], u[start:stop], tau[start:stop],
                estimate[start:stop], internals[start:stop], strict=True):
            this = (ek is not None, tuple(ik))
            if this != key:
                key = this
                channel, record, length = self._layout(key)
                pack = record.pack
                entries = index.setdefault(channel, [])
            t_ns = round(tk * 1e9)
            try:
                data = pack(op, length, channel, 0, t_ns, t_ns, tk, *xk, v1, v2, y1, y2, uk, ak, xk[4], dk,
                            *(ek or ()), *ik.values())
            except struct.error:
                values = _numbers((tk, *xk, v1, v2, y1, y2, uk, ak, xk[4], dk, *(ek or ()), *ik.values()))
                data = pack(op, length, channel, 0, t_ns, t_ns, *values)
            entries.append(t_ns)
            entries.append(offset)
            add(data)
            offset += len(data)
            if frame is not None and k % tf_every == 0:
                text = frame(xk, t_ns)
                frames = index.get(tf_id)
                if frames is None:
                    frames = index[tf_id] = []
                frames.append(t_ns)
                frames.append(offset)
                add(head(op, 22 + len(text), tf_id, 0, t_ns, t_ns))
                add(text)
                offset += _MESSAGE_HEAD.size + len(text)
        m.write_chunk(b"".join(parts), round(t[start] * 1e9), round(t[stop - 1] * 1e9), index)
        self.ticks = stop

    def close(self, *, status: str = "ok") -> None:
        if self._mcap is None:
            return
        self._mcap.add_metadata("rotpend.status", {"status": status, "ticks": str(self.ticks)})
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
        h = float(t_arr[1] - t_arr[0]) if len(t_arr) > 1 else 0.005
        tf_every = max(1, round(1.0 / (TF_RATE * h)))
        meta = {
            "controller": "open_loop", "controller_settings": "{}",
            "run": json.dumps({"x0": x_arr[0].tolist(), "duration": float(t_arr[-1]), "h": h,
                               "sensor": {"mode": "ideal"}, "seed": 0, "disturbances": []}),
            "model_source": str(source), "timestep": repr(float(twin.model.opt.timestep)),
            "initial_state": json.dumps(twin.initial_state_vector(data).tolist()),
            "state_fields": ",".join(state_fields(twin.joints)), "tf_every_ticks": str(tf_every),
            **_wall_clock_start(),
        }
        m.add_metadata("rotpend.run", meta)
        m.add_attachment("model.xml", "application/xml", _model_text(source).encode())
        frames = _Frames(twin.model, _angle_columns(twin))
        layout = _TickLayout(sensors=False, estimate=False, controller=(), joints=twin.joints)
        tick_id, tf_id = m.tick_channel(layout), m.tf_channel
        pack = struct.Struct(f"<{layout.size}d").pack
        for k, (tk, xk, uk) in enumerate(zip(t_arr.tolist(), x_arr.tolist(), u_arr.tolist(), strict=True)):
            t_ns = round(tk * 1e9)
            m.add(tick_id, t_ns, pack(tk, *xk, uk, uk, xk[4], 0.0))
            if k % tf_every == 0 and frames.names:
                m.add(tf_id, t_ns, frames.message(xk, t_ns))
        m.add_metadata("rotpend.status", {"status": "ok", "ticks": str(len(t_arr))})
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

    @property
    def state_fields(self) -> tuple[str, ...]:
        """The state's field names as the log's metadata lists them (the shipped model's by default)."""
        text = self.metadata.get("rotpend.run", {}).get("state_fields")
        return tuple(text.split(",")) if text else STATE_FIELDS

    @property
    def joints(self) -> tuple[str, ...]:
        """The logged rig's joints: the angle fields of the state."""
        fields = self.state_fields
        return fields[(len(fields) - 1) // 2 : -1]

    def state(self) -> np.ndarray:
        """True state (N, 2 n + 1) from the ``state`` group."""
        return np.column_stack([self.field("state", n) for n in self.state_fields])


def _decode_json(path: Path, messages: Sequence[Message]) -> dict[str, dict[str, np.ndarray]]:
    """Columns of JSON tick messages (schema ``rotpend.Tick``, message encoding ``json``): one object per
    tick with ``t`` and a field -> number object per group; a field a tick lacks (or null) reads as NaN."""
    rows: dict[str, list[tuple[float, dict[str, object]]]] = {group: [] for group in GROUPS}
    for msg in messages:
        try:
            item = json.loads(msg.data)
            t = float(item["t"])
        except (ValueError, KeyError, TypeError):
            raise LogError(f"{path}: corrupt message on {TICK_TOPIC!r} at log time {msg.log_time} ns") from None
        for group in GROUPS:
            values = item.get(group)
            if isinstance(values, dict):
                rows[group].append((t, values))
    out: dict[str, dict[str, np.ndarray]] = {}
    for group, items in rows.items():
        if not items:
            continue
        names: dict[str, None] = {}
        for _t, values in items:
            names.update(dict.fromkeys(values))
        columns = {"t": np.array([t for t, _v in items], dtype=float)}
        for name in names:
            try:
                columns[name] = np.array([v.get(name) for _t, v in items], dtype=float)  # None -> NaN
            except (TypeError, ValueError):
                raise LogError(f"{path}: {TICK_TOPIC!r} field {group}.{name} is not a number") from None
        out[group] = columns
    return out


def _decode_ros1(path: Path, fields: Sequence[tuple[str, str]], messages: Sequence[Message]
                 ) -> dict[str, dict[str, np.ndarray]]:
    """Columns of ROS 1 tick messages of one layout (``fields`` from :func:`_parse_layout`)."""
    size = 8 * len(fields)
    for msg in messages:
        if len(msg.data) != size:
            raise LogError(f"{path}: corrupt message on {TICK_TOPIC!r} at log time {msg.log_time} ns "
                           f"({len(msg.data)} bytes, its schema says {size})")
    table = np.frombuffer(b"".join(m.data for m in messages), dtype="<f8").reshape(len(messages), len(fields))
    t = table[:, 0].copy()
    out: dict[str, dict[str, np.ndarray]] = {}
    for j, (group, name) in enumerate(fields):
        if group:
            out.setdefault(group, {"t": t})[name] = table[:, j].copy()
    return out


def _decode(path: Path, schemas: dict[int, Schema], channels: dict[int, Channel], messages: list[Message]
            ) -> dict[str, dict[str, np.ndarray]]:
    """Columns of the tick messages: per group, its ``t`` and one (N_group,) array per field (NaN: absent).

    Each channel on the tick topic is decoded by its schema (a layout of its own, see
    :class:`_TickLayout`; or the JSON encoding, :func:`_decode_json`); a group in several channels is merged in time order.
    """
    by_channel: dict[int, list[Message]] = {}
    for msg in messages:
        channel = channels.get(msg.channel_id)
        if channel is None:
            raise LogError(f"{path}: message on unknown channel id {msg.channel_id}")
        if channel.topic == TICK_TOPIC:
            by_channel.setdefault(channel.id, []).append(msg)
    parts: dict[str, list[dict[str, np.ndarray]]] = {group: [] for group in GROUPS}
    for channel_id, items in by_channel.items():
        channel = channels[channel_id]
        schema = schemas.get(channel.schema_id)
        if schema is not None and schema.name == TICK_SCHEMA and schema.encoding == "ros1msg" \
                and channel.message_encoding == "ros1":
            fields = _parse_layout(bytes(schema.data).decode(errors="replace"))
            if fields is None:
                raise LogError(f"{path}: channel {TICK_TOPIC!r} has a {TICK_SCHEMA!r} schema that is not "
                               "float64 fields in groups (not written by rotpend)")
            columns = _decode_ros1(path, fields, items)
        elif schema is not None and schema.name == _JSON_TICK_SCHEMA and channel.message_encoding == "json":
            columns = _decode_json(path, items)
        else:
            got = schema.name if schema is not None else "none"
            raise LogError(f"{path}: channel {TICK_TOPIC!r} has unknown schema {got!r} (encoding "
                           f"{channel.message_encoding!r}); expected {TICK_SCHEMA!r}/ros1 or {_JSON_TICK_SCHEMA!r}/json")
        for group, cols in columns.items():
            parts[group].append(cols)
    out: dict[str, dict[str, np.ndarray]] = {}
    for group, pieces in parts.items():
        if len(pieces) == 1:
            out[group] = pieces[0]
        elif pieces:
            order = np.argsort(np.concatenate([p["t"] for p in pieces]), kind="stable")
            names = dict.fromkeys(name for p in pieces for name in p)
            out[group] = {name: np.concatenate([p.get(name, np.full(len(p["t"]), np.nan)) for p in pieces])[order]
                          for name in names}
    return out


def read_log(path: str | os.PathLike[str], *, require: tuple[str, ...] = REQUIRED_GROUPS) -> LogData:
    """Read a rotpend MCAP log; a truncated file is read up to its last complete record, with a warning.

    Raises LogError (one line) for a missing file, a file that is not MCAP, an unknown schema on a
    rotpend topic, or missing required channels.
    """
    path = Path(path)
    if not path.is_file():
        raise LogError(f"{path}: log file not found")
    problems: list[str] = []
    with path.open("rb") as fh:
        if fh.read(8) != b"\x89MCAP0\r\n":
            raise LogError(f"{path}: not an MCAP file (bad magic)")
        fh.seek(0)
        try:
            records = _indexed_records(fh)
        except Exception as err:  # any failure of the indexed reader: fall back to a linear scan
            problems.append(f"indexed read failed ({type(err).__name__}: {str(err).strip()[:80]})")
            fh.seek(0)
            records = _scanned_records(fh, problems)
    recovered = bool(problems)
    schemas, channels, messages, metadata, attachments = records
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


_Records = tuple[dict[int, "Schema"], dict[int, "Channel"], list["Message"], dict[str, dict[str, str]], dict[str, bytes]]
"""An MCAP file's schemas and channels by id, its messages, metadata by name and attachments by name."""


def _indexed_records(fh) -> _Records:
    """Every record of an MCAP file through its summary and index; raises on any damage."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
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
    metadata = {meta.name: dict(meta.metadata) for meta in reader.iter_metadata()}
    attachments = {att.name: bytes(att.data) for att in reader.iter_attachments()}
    return schemas, channels, messages, metadata, attachments


def _scanned_records(fh, problems: list[str]) -> _Records:
    """Every record of an MCAP file read front to back, up to a damaged one (noted in ``problems``)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, bytes] = {}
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
    except Exception as err:  # the damaged tail: keep everything read before it
        problems.append(f"stopped at a damaged record ({type(err).__name__})")
    return schemas, channels, messages, metadata, attachments


def read_dataset_arrays(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t, u, angle 1, angle 2), each (N,), from a rotpend MCAP log of a two-hinge rig, for dataset import.

    u is the motor input (``u_applied``: the controller's command plus any input disturbance);
    the angles are what the sensors reported (group ``sensors``, calibrated) when logged, else
    the true angles (group ``state``, e.g. ``rotpend simulate --out x.mcap``).
    """
    log = read_log(path)
    t = log.field("control", "t")
    u = log.field("control", "u_applied")
    source = "sensors" if "sensors" in log.topics else "state"
    n = min(len(t), len(log.field(source, "t")))
    first, second = log.joints[:2]
    return t[:n], u[:n], log.field(source, first)[:n], log.field(source, second)[:n]
