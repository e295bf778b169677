"""MCAP logs of twin runs: crash-safe writer, Foxglove 3D transforms, self-describing metadata, reader.

Two channels, JSON messages with ``jsonschema`` schemas, log time = t in ns from the start:

* ``/rotpend/tick`` (schema ``rotpend.Tick``), one message per 5 ms tick, with groups
  ``t`` (s); ``state`` (true dtheta1, dtheta2 rad/s, theta1, theta2 rad, T N m);
  ``sensors`` (v_theta1, v_theta2 V, null for ideal sensors; calibrated theta1, theta2 rad);
  ``control`` (u: saturated controller command, u_applied: motor input incl. disturbance,
  torque N m, tau_disturbance N m); ``estimate`` (observer x_hat, same fields as state);
  ``controller`` (the controller's ``internals()``). In Foxglove: plot ``/rotpend/tick.state.theta1``.
* ``/tf`` (``foxglove.FrameTransforms``): world -> link1 -> link2 at 50 Hz (every 4th tick; the
  3D panel needs no more), computed from the two angles.

Numbers are written by ``orjson`` (shortest round-trip text, NaN as null), so a log reads back
bit for bit; Python's own float formatting costs ~1 us per number, orjson ~0.1 us.

Metadata ``rotpend.run`` holds the run settings, the controller name and settings, the model's
source and the initial full physics state (JSON); metadata ``rotpend.status`` is written on a clean
close; the attachment ``model.xml`` holds the MJCF text. Together they let ``rotpend replay``
rebuild the run.

Crash safety: a chunk is closed every 0.25 s of log time (or 256 KiB) and written straight to an
unbuffered file, so a SIGKILLed run loses at most the open chunk, 0.25 s of log. :func:`read_log`
reads a truncated file with mcap's StreamReader (every complete record) and warns with
:class:`LogRecoveryWarning`.
"""

from __future__ import annotations

import json
import math
import os
import struct
import warnings
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np
import orjson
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

CHUNK_SIZE = 256 * 1024  # bytes; chunks are normally closed by CHUNK_SPAN first (~35 KB)
CHUNK_SPAN = 0.25  # s of log time per chunk at most: what a SIGKILL may lose
TF_RATE = 50.0  # Hz of /tf messages
COMPRESSION_LEVEL = 1  # zstd; -1 is ~10% faster (our chunks, measured) for a 1.6x larger file
TF_TOPIC = "/tf"
MAGIC = b"\x89MCAP0\r\n"
_OP_MESSAGE = int(Opcode.MESSAGE)
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_OP_MESSAGE_INDEX = int(Opcode.MESSAGE_INDEX)
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, byte length of the entries
# Chunk record up to its compression string: opcode, record length, message start and end time,
# uncompressed size and CRC, byte length of the compression name (then the name, the records' length, records)
_CHUNK_HEAD = struct.Struct("<BQQQQII")
STATE_FIELDS = ("dtheta1", "dtheta2", "theta1", "theta2", "T")
SENSOR_FIELDS = ("v_theta1", "v_theta2", "theta1", "theta2")
CONTROL_FIELDS = ("u", "u_applied", "torque", "tau_disturbance")
FRAME_SCHEMA = "foxglove.FrameTransforms"
_NUMPY = orjson.OPT_SERIALIZE_NUMPY
_dumps = orjson.dumps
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
_TOPICS = {TICK_TOPIC: "rotpend.Tick", TF_TOPIC: FRAME_SCHEMA}


class _Frames:
    """Foxglove transforms world -> link1 -> link2 computed from the two hinge angles.

    Each link body's pose in its parent is its fixed offset (``body_pos``, ``body_quat``) followed
    by the rotation of its hinge about the hinge axis by the joint angle, so the transform needs
    one sin/cos pair per link instead of ``mj_kinematics`` and quaternion algebra. Valid when
    each link body has exactly that one hinge at its origin (the shipped model); otherwise
    ``ok`` is False and no /tf is written.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        self.parents = ["world", *_LINKS[:-1]]
        self._links: list[tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]] = []
        self.ok = True
        for name in _LINKS:
            bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "theta" + name[-1])
            if (bid < 0 or jid < 0 or int(model.body_jntnum[bid]) != 1 or int(model.jnt_bodyid[jid]) != bid
                    or model.jnt_type[jid] != mujoco.mjtJoint.mjJNT_HINGE or np.any(model.jnt_pos[jid] != 0)):
                self.ok = False
                return
            q = model.body_quat[bid].copy()
            qa = np.zeros(4)
            mujoco.mju_mulQuat(qa, q, np.array([0.0, *model.jnt_axis[jid]]))
            self._links.append((tuple(model.body_pos[bid].tolist()), tuple(q.tolist()), tuple(qa.tolist())))
        # what message() refills: the timestamp (shared by both transforms) and the rotations; the
        # translations are constant
        self._stamp = {"sec": 0, "nsec": 0}
        self._rotations = tuple({"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0} for _ in _LINKS)
        self._message = {"transforms": [
            {"timestamp": self._stamp, "parent_frame_id": parent, "child_frame_id": name,
             "translation": {"x": pos[0], "y": pos[1], "z": pos[2]}, "rotation": rotation}
            for name, parent, (pos, _q, _qa), rotation in zip(_LINKS, self.parents, self._links, self._rotations,
                                                               strict=True)]}
        # q_body and q_axis of each link in message order x, y, z, w, flat, for message()
        self._factors = tuple(v for _pos, q, qa in self._links for quat in (q, qa) for v in (*quat[1:], quat[0]))

    def poses(self, theta: tuple[float, float]) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
        """(translation xyz, quaternion wxyz) of each link in its parent for hinge angles ``theta`` (rad).

        The rotation is q_body (cos(a/2), sin(a/2) axis) = cos(a/2) q_body + sin(a/2) q_axis with
        q_axis = q_body (0, axis) precomputed.
        """
        out = []
        for (pos, q, qa), angle in zip(self._links, theta, strict=True):
            c, s = math.cos(0.5 * angle), math.sin(0.5 * angle)
            out.append((pos, (c * q[0] + s * qa[0], c * q[1] + s * qa[1], c * q[2] + s * qa[2], c * q[3] + s * qa[3])))
        return out

    def json(self, theta: tuple[float, float], t_ns: int) -> bytes:
        """The FrameTransforms message at log time t_ns for hinge angles ``theta``."""
        return self.message(theta[0], theta[1], t_ns)

    def message(self, theta1: float, theta2: float, t_ns: int) -> bytes:
        """The FrameTransforms message at log time t_ns: the rotations of :meth:`poses`, one orjson call.

        The message is the same few dicts refilled, so it costs its numbers, not its structure.
        """
        qx, qy, qz, qw, ax, ay, az, aw, px, py, pz, pw, bx, by, bz, bw = self._factors
        stamp, (r1, r2) = self._stamp, self._rotations
        stamp["sec"], stamp["nsec"] = divmod(t_ns, 1_000_000_000)
        c, s = math.cos(0.5 * theta1), math.sin(0.5 * theta1)
        r1["x"], r1["y"], r1["z"], r1["w"] = c * qx + s * ax, c * qy + s * ay, c * qz + s * az, c * qw + s * aw
        c, s = math.cos(0.5 * theta2), math.sin(0.5 * theta2)
        r2["x"], r2["y"], r2["z"], r2["w"] = c * px + s * bx, c * py + s * by, c * pz + s * bz, c * pw + s * bw
        return _dumps(self._message)


def _model_text(source: str | os.PathLike[str] | None) -> str:
    if source is not None and Path(source).is_file():
        return Path(source).read_text()
    return ""


class _Mcap:
    """A lean MCAP writer (the format of the ``mcap`` package, which reads it) for our two channels.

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
        self._record(Header(profile="", library="rotpend"))
        self.schemas = [Schema(id=i + 1, name=name, encoding="jsonschema", data=data)
                        for i, (name, data) in enumerate(_SCHEMAS.items())]
        schema_ids = {s.name: s.id for s in self.schemas}
        self.channels = [Channel(id=i + 1, topic=topic, message_encoding="json", schema_id=schema_ids[schema],
                                 metadata={}) for i, (topic, schema) in enumerate(_TOPICS.items())]
        self.channel_ids = {c.topic: c.id for c in self.channels}
        for record in (*self.schemas, *self.channels):
            self._record(record)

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


_Tick = tuple[float, tuple[float, ...], tuple[float, ...], tuple[float, ...], float, float, float,
              tuple[float, ...] | None, dict[str, float]]  # t, x, v, y, u, u_applied, tau, estimate, internals


class _TickGroups:
    """The dicts of a /rotpend/tick message, made once and refilled for every tick (:meth:`LoopLogger._write_pending`).

    ``plain`` and the ``with_*`` messages share the group dicts and differ only in the optional
    ``estimate`` and ``controller`` groups, so every message has its groups in the schema's order.
    """

    def __init__(self) -> None:
        self.state: dict[str, object] = dict.fromkeys(STATE_FIELDS)
        self.sensors: dict[str, object] = dict.fromkeys(SENSOR_FIELDS)
        self.control: dict[str, object] = dict.fromkeys(CONTROL_FIELDS)
        self.estimate: dict[str, object] = dict.fromkeys(STATE_FIELDS)
        self.plain: dict[str, object] = {"t": 0.0, "state": self.state, "sensors": self.sensors,
                                         "control": self.control}
        self.with_estimate = self.plain | {"estimate": self.estimate}
        self.with_controller = self.plain | {"controller": {}}
        self.with_both = self.with_estimate | {"controller": {}}


class LoopLogger:
    """Logs a :func:`twin.loop.run_loop` run to MCAP: one /rotpend/tick message per 5 ms tick, /tf at 50 Hz.

    The file is written in place (not via a temporary) so that a killed run leaves a readable log.
    ``tf_rate`` (Hz) decimates the Foxglove transforms: a 3D view needs no more than 50 frames a
    second, and at 200 Hz they would cost as much as the tick messages.

    :meth:`tick` keeps the tick's values; every ``chunk_span`` s of ticks (``chunk_size`` is not
    checked), :meth:`_write_pending` formats them (the same group dicts refilled, one
    ``orjson.dumps`` per message: no dict building, no text assembly in Python) with their /tf
    and writes them as one chunk.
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
        self._tf_ok = False
        self._tf_every = 1
        self._groups = _TickGroups()
        self._pending: list[_Tick] = []  # the ticks of the open chunk
        self._pending_tf: list[int] = []  # indexes in _pending of the ticks that get a /tf
        self._batch = 1
        self.ticks = 0

    def start(self, *, twin: object, controller: object, initial_state: np.ndarray, run: Mapping[str, object]) -> None:
        self._mcap = _Mcap(self.path, chunk_size=self.chunk_size, chunk_span=self.chunk_span)
        model = twin.model  # type: ignore[attr-defined]
        self._frames = _Frames(model)
        self._tf_ok = self._frames.ok
        h = float(run.get("h", 0.005))  # type: ignore[arg-type]
        self._tf_every = max(1, round(1.0 / (self.tf_rate * h)))
        self._batch = max(1, round(self.chunk_span / h))
        self._tick_id = self._mcap.channel_ids[TICK_TOPIC]
        self._tf_id = self._mcap.channel_ids[TF_TOPIC]
        settings = controller.settings() if hasattr(controller, "settings") else {}
        meta = {
            "controller": str(getattr(controller, "name", type(controller).__name__)),
            "controller_settings": json.dumps(settings),
            "run": json.dumps(dict(run)),
            "model_source": str(getattr(twin, "source", "")),
            "timestep": repr(float(model.opt.timestep)),
            "initial_state": json.dumps([float(v) for v in initial_state]),
            "state_fields": ",".join(STATE_FIELDS),
            "tf_every_ticks": str(self._tf_every),
        }
        self._mcap.add_metadata("rotpend.run", meta)
        text = _model_text(getattr(twin, "source", None))
        if text:
            self._mcap.add_attachment("model.xml", "application/xml", text.encode())

    def tick(
        self, *, k: int, t: float, x: Sequence[float], v: Sequence[float], y: Sequence[float], u: float,
        u_applied: float, tau: float, estimate: Sequence[float] | None, internals: Mapping[str, float],
        data: object = None,
    ) -> None:
        """One tick: x (5,) true state, v (2,) V (NaN: ideal sensor), y (2,) rad, estimate (5,) or None.

        The values are kept (tuples of the sequences, a copy of ``internals``, so later changes to
        the arguments do not reach the log) and written with the rest of the chunk.
        """
        if self._mcap is None:
            raise LogError(f"{self.path}: LoopLogger.start() was not called")
        pending = self._pending
        pending.append((t, tuple(x), tuple(v), tuple(y), u, u_applied, tau,
                        None if estimate is None else tuple(estimate), dict(internals)))
        if self._tf_ok and k % self._tf_every == 0:
            self._pending_tf.append(len(pending) - 1)
        self.ticks = k + 1
        if len(pending) >= self._batch:
            self._write_pending()

    def _write_pending(self) -> None:
        """Write the pending ticks as one chunk, each followed by its /tf if due.

        One loop over the chunk formats each tick (the same dicts refilled, one ``orjson.dumps``),
        packs its record header and notes its index entry. (Doing this in each tick() call instead
        measured a little slower in the closed loop, and the per-message ``_Mcap.add`` calls cost more.)
        """
        pending, tf = self._pending, self._pending_tf
        if not pending:
            return
        m = self._mcap
        assert m is not None
        self._pending, self._pending_tf = [], []
        g = self._groups
        state, sensors, control, est = g.state, g.sensors, g.control, g.estimate
        plain, with_estimate, with_controller, with_both = g.plain, g.with_estimate, g.with_controller, g.with_both
        dumps, option, pack, op, head = _dumps, _NUMPY, _MESSAGE_HEAD.pack, _OP_MESSAGE, _MESSAGE_HEAD.size
        tick_id, tf_id, frame = self._tick_id, self._tf_id, self._frames.message  # type: ignore[union-attr]
        tf_due = iter(tf)
        next_tf = next(tf_due, -1)
        parts: list[bytes] = []
        ticks: list[int] = []  # the /rotpend/tick index: log time, offset, ...
        frames: list[int] = []  # the /tf index
        add, note = parts.append, ticks.append
        offset = 0
        for i, (t, x, v, y, u, u_applied, tau, estimate, internals) in enumerate(pending):
            # the fields of STATE_FIELDS, SENSOR_FIELDS, CONTROL_FIELDS spelled out: one dict store each
            state["dtheta1"], state["dtheta2"], state["theta1"], state["theta2"], state["T"] = x
            sensors["v_theta1"], sensors["v_theta2"] = v
            sensors["theta1"], sensors["theta2"] = y
            control["u"], control["u_applied"], control["torque"], control["tau_disturbance"] = u, u_applied, x[4], tau
            if estimate is not None:
                est["dtheta1"], est["dtheta2"], est["theta1"], est["theta2"], est["T"] = estimate
            if internals:
                message = with_both if estimate is not None else with_controller
                message["controller"] = internals
            else:
                message = with_estimate if estimate is not None else plain
            message["t"] = t
            text = dumps(message, option=option)
            t_ns = round(t * 1e9)
            note(t_ns)
            note(offset)
            size = len(text)
            add(pack(op, 22 + size, tick_id, 0, t_ns, t_ns))
            add(text)
            offset += head + size
            if i == next_tf:
                text = frame(x[2], x[3], t_ns)
                frames.append(t_ns)
                frames.append(offset)
                size = len(text)
                add(pack(op, 22 + size, tf_id, 0, t_ns, t_ns))
                add(text)
                offset += head + size
                next_tf = next(tf_due, -1)
        index = {tick_id: ticks, tf_id: frames} if frames else {tick_id: ticks}
        times = ticks[0::2]
        m.write_chunk(b"".join(parts), min(times), max(times), index)

    def close(self, *, status: str = "ok") -> None:
        if self._mcap is None:
            return
        self._write_pending()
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
            "state_fields": ",".join(STATE_FIELDS), "tf_every_ticks": str(tf_every),
        }
        m.add_metadata("rotpend.run", meta)
        m.add_attachment("model.xml", "application/xml", _model_text(source).encode())
        frames = _Frames(twin.model)
        tick_id, tf_id = m.channel_ids[TICK_TOPIC], m.channel_ids[TF_TOPIC]
        for k, (tk, xk, uk) in enumerate(zip(t_arr.tolist(), x_arr.tolist(), u_arr.tolist(), strict=True)):
            t_ns = round(tk * 1e9)
            m.add(tick_id, t_ns, orjson.dumps({
                "t": tk, "state": dict(zip(STATE_FIELDS, xk, strict=True)),
                "control": {"u": uk, "u_applied": uk, "torque": xk[4], "tau_disturbance": 0.0}}))
            if k % tf_every == 0 and frames.ok:
                m.add(tf_id, t_ns, frames.json((xk[2], xk[3]), t_ns))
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

    def state(self) -> np.ndarray:
        """True state (N, 5) from the ``state`` group."""
        return np.column_stack([self.field("state", n) for n in STATE_FIELDS])


def _decode(path: Path, schemas: dict[int, Schema], channels: dict[int, Channel], messages: list[Message]
            ) -> dict[str, dict[str, np.ndarray]]:
    """Columns of the tick messages: per group, its ``t`` and one (N_group,) array per field (NaN: null/absent)."""
    rows: dict[str, list[tuple[float, dict[str, object]]]] = {group: [] for group in GROUPS}
    checked: set[int] = set()
    for msg in messages:
        channel = channels.get(msg.channel_id)
        if channel is None:
            raise LogError(f"{path}: message on unknown channel id {msg.channel_id}")
        if channel.topic != TICK_TOPIC:
            continue
        if channel.id not in checked:
            schema = schemas.get(channel.schema_id)
            if schema is None or schema.name != _TOPICS[TICK_TOPIC] or channel.message_encoding != "json":
                got = schema.name if schema is not None else "none"
                raise LogError(f"{path}: channel {TICK_TOPIC!r} has unknown schema {got!r} "
                               f"(encoding {channel.message_encoding!r}); expected {_TOPICS[TICK_TOPIC]!r}/json")
            checked.add(channel.id)
        try:
            item = orjson.loads(msg.data)
            t = float(item["t"])
        except (orjson.JSONDecodeError, ValueError, KeyError, TypeError):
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
