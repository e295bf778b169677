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

import itertools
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
    Chunk,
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
COMPRESSION_LEVEL = 1  # zstd; -1 halves the compression time for a 1.5x larger file
TF_TOPIC = "/tf"
MAGIC = b"\x89MCAP0\r\n"
_OP_MESSAGE = int(Opcode.MESSAGE)
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_OP_MESSAGE_INDEX = int(Opcode.MESSAGE_INDEX)
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, byte length of the entries
STATE_FIELDS = ("dtheta1", "dtheta2", "theta1", "theta2", "T")
FRAME_SCHEMA = "foxglove.FrameTransforms"
_NUMPY = orjson.OPT_SERIALIZE_NUMPY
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
        self._template: bytes | None = None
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

    def _message_template(self) -> bytes:
        if self._template is None:
            parts = []
            for name, parent, (pos, _q) in zip(_LINKS, self.parents, self.poses((0.0, 0.0)), strict=True):
                translation = orjson.dumps({"x": pos[0], "y": pos[1], "z": pos[2]})
                parts.append(b'{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":"' + parent.encode()
                             + b'","child_frame_id":"' + name.encode() + b'","translation":' + translation
                             + b',"rotation":{"x":%s,"y":%s,"z":%s,"w":%s}}')
            self._template = b'{"transforms":[' + b",".join(parts) + b"]}"
        return self._template

    def json(self, theta: tuple[float, float], t_ns: int) -> bytes:
        """The FrameTransforms message at log time t_ns for hinge angles ``theta``."""
        return self.batch([t_ns], [theta])[0]

    def batch(self, t_ns: Sequence[int], theta: Sequence[tuple[float, float]]) -> list[bytes]:
        """FrameTransforms messages for many ticks, the numbers of all of them in one orjson call."""
        template = self._message_template()
        (_p1, q1, a1), (_p2, q2, a2) = self._links
        cos, sin = math.cos, math.sin
        rows = []
        for th1, th2 in theta:
            c1, s1, c2, s2 = cos(0.5 * th1), sin(0.5 * th1), cos(0.5 * th2), sin(0.5 * th2)
            rows.append((c1 * q1[1] + s1 * a1[1], c1 * q1[2] + s1 * a1[2], c1 * q1[3] + s1 * a1[3], c1 * q1[0] + s1 * a1[0],
                         c2 * q2[1] + s2 * a2[1], c2 * q2[2] + s2 * a2[2], c2 * q2[3] + s2 * a2[3], c2 * q2[0] + s2 * a2[0]))
        out = []
        for t, row in zip(t_ns, orjson.dumps(rows)[2:-2].split(b"],["), strict=True):
            sec, nsec = divmod(t, 1_000_000_000)
            r = row.split(b",")
            out.append(template % (sec, nsec, r[0], r[1], r[2], r[3], sec, nsec, r[4], r[5], r[6], r[7]))
        return out


def _model_text(source: str | os.PathLike[str] | None) -> str:
    if source is not None and Path(source).is_file():
        return Path(source).read_text()
    return ""


class _Mcap:
    """A lean MCAP writer (the format of the ``mcap`` package, which reads it) for our two channels.

    The ``mcap`` Writer spends ~10 us per ``add_message`` (a record object, a BytesIO with seeks,
    statistics) and buffers a 1 MiB chunk in memory; here a message is one ``struct.pack`` onto a
    bytearray. Chunks are closed every ``chunk_span`` s of log time or ``chunk_size`` bytes and
    written straight to an unbuffered file, so a SIGKILLed run loses at most the open chunk.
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
        self._chunk = bytearray()
        self._index: dict[int, list[int]] = {}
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
        """Append a message (log time = publish time = t_ns) to the open chunk."""
        chunk = self._chunk
        if not chunk:
            self._chunk_start = t_ns
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = []
        index.append(t_ns)
        index.append(len(chunk))
        chunk += _MESSAGE_HEAD.pack(_OP_MESSAGE, 22 + len(data), channel_id, 0, t_ns, t_ns)
        chunk += data
        self._chunk_end = t_ns
        if len(chunk) >= self.chunk_size or t_ns - self._chunk_start >= self._span_ns:
            self.end_chunk()

    def add_batch(self, messages: Sequence[tuple[int, int, bytes]]) -> None:
        """Append (channel id, t_ns, data) messages to the open chunk, then close it."""
        chunk, index, pack = self._chunk, self._index, _MESSAGE_HEAD.pack
        if not chunk and messages:
            self._chunk_start = messages[0][1]
        for channel_id, t_ns, data in messages:
            entries = index.get(channel_id)
            if entries is None:
                entries = index[channel_id] = []
            entries += (t_ns, len(chunk))
            chunk += pack(_OP_MESSAGE, 22 + len(data), channel_id, 0, t_ns, t_ns)
            chunk += data
        if messages:
            self._chunk_end = max(self._chunk_end, max(t for _c, t, _d in messages))
        self.end_chunk()

    def end_chunk(self) -> None:
        """Compress and write the open chunk and its message indexes."""
        raw = self._chunk
        if not raw:
            return
        compressed = self._compressor.compress(raw) if self._compressor is not None else bytes(raw)
        chunk = Chunk(compression=self._compression, data=compressed, message_start_time=self._chunk_start,
                      message_end_time=self._chunk_end, uncompressed_crc=zlib.crc32(raw), uncompressed_size=len(raw))
        builder = RecordBuilder()
        chunk.write(builder)
        chunk_length = builder.count
        offsets: dict[int, int] = {}
        indexes = [builder.end()]
        position = self._offset + chunk_length
        for channel_id, flat in self._index.items():
            offsets[channel_id] = position
            entries = np.array(flat, dtype="<u8").tobytes()  # (log time, offset in the chunk) pairs
            indexes.append(_INDEX_HEAD.pack(_OP_MESSAGE_INDEX, 6 + len(entries), channel_id, len(entries)))
            indexes.append(entries)
            position += _INDEX_HEAD.size + len(entries)
            self._counts[channel_id] = self._counts.get(channel_id, 0) + len(flat) // 2
        index_length = position - self._offset - chunk_length
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=self._chunk_start, message_end_time=self._chunk_end,
            chunk_start_offset=self._offset, chunk_length=chunk_length, message_index_offsets=offsets,
            message_index_length=index_length, compression=self._compression, compressed_size=len(compressed),
            uncompressed_size=len(raw)))
        self._first = self._chunk_start if self._first is None else min(self._first, self._chunk_start)
        self._last = self._chunk_end if self._last is None else max(self._last, self._chunk_end)
        self._write(b"".join(indexes))
        self._chunk = bytearray()
        self._index = {}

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


def _tick_template(has_estimate: bool, internals: tuple[str, ...]) -> bytes:
    """The tick message with a ``%s`` for each number, in the order :meth:`LoopLogger.tick` lists them.

    Formatting one list with orjson and splitting it is ~1.5 us cheaper than a nested dict per tick.
    """
    def group(name: str, fields: tuple[str, ...]) -> bytes:
        return b'"' + name.encode() + b'":{' + b",".join(orjson.dumps(f) + b":%s" for f in fields) + b"}"

    parts = [b'"t":%s', group("state", STATE_FIELDS), group("sensors", ("v_theta1", "v_theta2", "theta1", "theta2")),
             group("control", ("u", "u_applied", "torque", "tau_disturbance"))]
    if has_estimate:
        parts.append(group("estimate", STATE_FIELDS))
    if internals:
        parts.append(group("controller", internals))
    return b"{" + b",".join(parts) + b"}"


class LoopLogger:
    """Logs a :func:`twin.loop.run_loop` run to MCAP: one /rotpend/tick message per 5 ms tick, /tf at 50 Hz.

    The file is written in place (not via a temporary) so that a killed run leaves a readable log.
    ``tf_rate`` (Hz) decimates the Foxglove transforms: a 3D view needs no more than 50 frames a
    second, and at 200 Hz they would cost as much as the tick messages.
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
        self._keys: tuple[bool, tuple[str, ...]] | None = None
        self._template = b""
        self._fields = 0
        self._pending: list[list[float]] = []
        self._pending_tf: list[tuple[int, float, float]] = []
        self._batch = 1
        self.ticks = 0

    def start(self, *, twin: object, controller: object, initial_state: np.ndarray, run: Mapping[str, object]) -> None:
        self._mcap = _Mcap(self.path, chunk_size=self.chunk_size, chunk_span=self.chunk_span)
        model = twin.model  # type: ignore[attr-defined]
        self._frames = _Frames(model)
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
        """One tick: x (5,) true state, v (2,) V (NaN: ideal sensor), y (2,) rad, estimate (5,) or None."""
        m = self._mcap
        if m is None:
            raise LogError(f"{self.path}: LoopLogger.start() was not called")
        keys = (estimate is not None, tuple(internals))
        if keys != self._keys:
            self._write_pending()
            self._keys, self._template = keys, _tick_template(*keys)
            self._fields = self._template.count(b"%s")
        row = [t, *x, v[0], v[1], y[0], y[1], u, u_applied, x[4], tau]
        if estimate is not None:
            row += estimate
        if internals:
            row += internals.values()
        self._pending.append(row)
        if k % self._tf_every == 0 and self._frames.ok:  # type: ignore[union-attr]
            self._pending_tf.append((len(self._pending) - 1, x[2], x[3]))
        self.ticks = k + 1
        if len(self._pending) >= self._batch:
            self._write_pending()

    def _write_pending(self) -> None:
        """Format the pending ticks (one orjson call for all) and add them, each followed by its /tf."""
        pending, tf = self._pending, self._pending_tf
        if not pending:
            return
        self._pending, self._pending_tf = [], []
        m = self._mcap
        assert m is not None
        times = [round(row[0] * 1e9) for row in pending]
        frames = self._frames.batch([times[i] for i, _a, _b in tf], [(a, b) for _i, a, b in tf]) if tf else []  # type: ignore[union-attr]
        tf_at = {i: frame for (i, _a, _b), frame in zip(tf, frames, strict=True)}
        template, fields, tick_id, tf_id = self._template, self._fields, self._tick_id, self._tf_id
        n = len(pending)
        values = orjson.dumps(list(itertools.chain.from_iterable(pending)), option=_NUMPY)[1:-1].split(b",")
        if len(values) == n * fields:
            # the whole batch in one %-format; newlines never occur in the JSON text, so they split it
            texts = ((template + b"\n") * n % tuple(values)).split(b"\n")[:n]
        else:  # an internal that is not a plain number: format tick by tick
            texts = [template % tuple(orjson.dumps(v, option=_NUMPY) for v in row) for row in pending]
        messages = list(zip(itertools.repeat(tick_id), times, texts))
        for i, frame in sorted(tf_at.items(), reverse=True):  # each /tf right after its tick
            messages.insert(i + 1, (tf_id, times[i], frame))
        m.add_batch(messages)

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
