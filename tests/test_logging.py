"""MCAP logs: content, Foxglove transforms, self-description, SIGKILL recovery, bad files."""

from __future__ import annotations

import json
import math
import os
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader
from mcap_ros1.decoder import DecoderFactory

from twin.controllers import make_controller
from twin.errors import LogError
from twin.logging import (
    CHUNK_SPAN,
    LogRecoveryWarning,
    LoopLogger,
    _angle_columns,
    _Frames,
    read_dataset_arrays,
    read_log,
)
from twin.loop import TorqueImpulse, run_loop
from twin.model import Twin


@pytest.fixture(scope="module")
def logged(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    path = tmp_path_factory.mktemp("log") / "run.mcap"
    twin = Twin.from_file()
    result = run_loop(twin, make_controller("lqr"), x0=np.array([0, 0, 0.1, 0, 0.0]), duration=2.0,
                      sensor="realistic", logger=LoopLogger(path), disturbances=(TorqueImpulse(1.0, 1e-4),))
    return path, result


def test_log_holds_every_tick_exactly(logged: tuple[Path, object]) -> None:
    path, result = logged
    log = read_log(path)
    assert not log.recovered
    np.testing.assert_array_equal(log.state(), result.x)
    np.testing.assert_array_equal(log.field("control", "u"), result.u)
    np.testing.assert_array_equal(log.field("sensors", "v_theta1"), result.v[:, 0])
    np.testing.assert_array_equal(log.field("estimate", "theta1"), result.estimate[:, 2])
    np.testing.assert_array_equal(log.field("controller", "u_unsaturated"), result.internals["u_unsaturated"])
    t, u, q1, q2 = read_dataset_arrays(path)
    np.testing.assert_array_equal(q1, result.y[:, 0])
    assert len(t) == len(u) == len(q2) == len(result.t)


def test_log_is_self_describing_and_foxglove_ready(logged: tuple[Path, object]) -> None:
    path, result = logged
    log = read_log(path)
    assert "<mujoco" in log.model_xml
    name, settings = log.controller
    assert name == "lqr" and settings["R"] == 350.0
    assert log.run["sensor"]["mode"] == "realistic"
    with path.open("rb") as fh:  # our writer's records, indexes and CRCs as the mcap package checks them
        records = list(StreamReader(fh, validate_crcs=True).records)
        assert sum(isinstance(r, Message) for r in records) == summary_count(path)
    with path.open("rb") as fh:
        reader = make_reader(fh, validate_crcs=True, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        assert schemas == {"tf2_msgs/TFMessage": "ros1msg", "rotpend/Tick": "ros1msg"}
        encodings = {c.topic: c.message_encoding for c in summary.channels.values()}
        assert encodings == {"/tf": "ros1", "/rotpend/tick": "ros1"}
        tf = [m.decoded_message for m in reader.iter_decoded_messages(topics=["/tf"])]
    assert len(tf) == (len(result.t) + 3) // 4  # 50 Hz: every 4th 5 ms tick
    frames = [(x.header.frame_id, x.child_frame_id) for x in tf[0].transforms]
    assert frames == [("world", "link1"), ("link1", "link2")]
    assert tf[1].transforms[0].header.stamp.to_nsec() == 20_000_000  # the tick's time
    # link2 sits l1 = 0.0897 m along link 1 whatever the angles
    last = tf[-1].transforms[1].transform.translation
    assert np.hypot(last.x, last.z) == pytest.approx(0.0897, abs=1e-9)


def summary_count(path: Path) -> int:
    with path.open("rb") as fh:
        return make_reader(fh).get_summary().statistics.message_count


_KILLED_RUN = """
import os, sys, numpy as np
from twin.controllers import make_controller
from twin.logging import LoopLogger
from twin.loop import run_loop
from twin.model import Twin

progress = os.open(sys.argv[2], os.O_WRONLY | os.O_CREAT)

class Slow:
    name = "slow"
    def __init__(self): self.inner = make_controller("lqr")
    def reset(self): self.inner.reset()
    def step(self, t, y):
        if abs(t - 2.0) < 1e-9:
            print("READY", flush=True)
        if t >= 2.0:
            import time; time.sleep(0.002)
        os.pwrite(progress, repr(t).ljust(32).encode(), 0)  # the tick being computed, for the test
        return self.inner.step(t, y)
    def internals(self): return self.inner.internals()
    def settings(self): return {}

run_loop(Twin.from_file(), Slow(), x0=np.array([0, 0, 0.1, 0, 0.0]), duration=600.0, logger=LoopLogger(sys.argv[1]))
"""


def test_sigkilled_run_is_recovered(tmp_path: Path) -> None:
    path, progress = tmp_path / "killed.mcap", tmp_path / "progress"
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_RUN, str(path), str(progress)], stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "READY"
        time.sleep(1.0)  # ~1 s of wall time at >= 2 ms per tick: a few hundred more ticks
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        if proc.stdout is not None:
            proc.stdout.close()
    last_tick = float(progress.read_text())
    with pytest.warns(LogRecoveryWarning, match="truncated"):
        log = read_log(path)
    t = log.field("state", "t")
    assert log.recovered
    assert t[-1] >= 2.0  # everything logged before the controller slowed down is there
    np.testing.assert_allclose(np.diff(t), 0.005, atol=1e-12)  # no holes
    # only the open chunk is lost: at most CHUNK_SPAN (0.25 s) of log before the tick being computed
    assert last_tick - t[-1] <= CHUNK_SPAN + 1e-9, (last_tick, t[-1])
    with path.open("rb") as fh:
        assert os.path.getsize(path) > 0 and fh.read(8) == b"\x89MCAP0\r\n"


def test_truncated_and_bad_files(tmp_path: Path, logged: tuple[Path, object]) -> None:
    path, result = logged
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.warns(LogRecoveryWarning):
        log = read_log(cut)
    n = len(log.field("state", "t"))
    assert 0 < n < len(result.t)
    np.testing.assert_array_equal(log.state(), result.x[:n])
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(LogError, match="not an MCAP file"):
        read_log(bad)
    with pytest.raises(LogError, match="not found"):
        read_log(tmp_path / "missing.mcap")
    head = tmp_path / "head.mcap"
    head.write_bytes(data[:200])
    with pytest.warns(LogRecoveryWarning), pytest.raises(LogError, match="missing required"):
        read_log(head)


def test_unknown_schema_is_rejected(tmp_path: Path) -> None:
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema(name="someone.Else", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/rotpend/tick", message_encoding="json", schema_id=sid)
        w.add_message(cid, log_time=0, publish_time=0, data=b'{"t":0}')
        w.finish()
    with pytest.raises(LogError, match=r"unknown schema 'someone\.Else'"):
        read_log(path)


def test_simulate_writes_mcap(tmp_path: Path) -> None:
    from twin.cli import main

    out = tmp_path / "sim.mcap"
    assert main(["simulate", "--duration", "1", "--out", str(out)]) == 0
    t, u, q1, q2 = read_dataset_arrays(out)
    assert len(t) == len(u) == len(q2) == 201 and np.isfinite(q1).all()


def test_tf_from_angles_matches_mujoco_kinematics() -> None:
    """The /tf poses equal MuJoCo's body poses (parent frame) at arbitrary angles."""
    twin = Twin.from_file()
    model = twin.model
    data = mujoco.MjData(model)
    frames = _Frames(model, _angle_columns(twin))
    assert frames._hinges is not None  # the closed form holds for the shipped model
    ids = [model.body(name).id for name in ("link1", "link2")]
    for theta in ((0.0, 0.0), (0.3, -1.2), (-math.pi, 2.5), (7.0, -9.0)):
        twin.set_state(data, np.array([0, 0, *theta, 0.0]))
        mujoco.mj_kinematics(model, data)
        message = tf_message(frames.messages([(0.0, 0.0, *theta, 0.0)], [5_000_000])[0])
        (p1, q1), (p2, q2) = ((_xyz(tf.transform.translation), _wxyz(tf.transform.rotation))
                              for tf in message.transforms)
        np.testing.assert_allclose(p1, data.xpos[ids[0]], atol=1e-15)
        np.testing.assert_allclose(q1, data.xquat[ids[0]], atol=1e-15)
        rel = np.zeros(4)
        inv = np.zeros(4)
        mujoco.mju_negQuat(inv, data.xquat[ids[0]])
        mujoco.mju_mulQuat(rel, inv, data.xquat[ids[1]])
        rel_pos = np.zeros(3)
        mujoco.mju_rotVecQuat(rel_pos, data.xpos[ids[1]] - data.xpos[ids[0]], inv)
        np.testing.assert_allclose(q2, rel, atol=1e-15)
        np.testing.assert_allclose(p2, rel_pos, atol=1e-15)


def _xyz(v: object) -> np.ndarray:
    return np.array([v.x, v.y, v.z])  # type: ignore[attr-defined]


def _wxyz(q: object) -> np.ndarray:
    return np.array([q.w, q.x, q.y, q.z])  # type: ignore[attr-defined]


def tf_message(data: bytes) -> object:
    """A /tf message decoded by mcap's ROS 1 decoder from the schema the log carries."""
    from mcap.records import Schema

    from twin.logging import _FRAME_SCHEMA, FRAME_SCHEMA

    decode = DecoderFactory().decoder_for("ros1", Schema(id=1, name=FRAME_SCHEMA, encoding="ros1msg",
                                                          data=_FRAME_SCHEMA.encode()))
    assert decode is not None
    return decode(data)


def test_internals_that_are_not_numbers_still_log(tmp_path: Path) -> None:
    """A plug-in's odd internals (an int, a key that disappears mid-run) are logged as numbers / null."""

    class Odd:
        name = "odd"

        def __init__(self) -> None:
            self.k = 0

        def reset(self) -> None:
            self.k = 0

        def step(self, t: float, y: np.ndarray) -> float:
            self.k += 1
            return 0.0

        def internals(self) -> dict[str, object]:
            return {"k": self.k, "phase": 1.5} if self.k < 30 else {"k": self.k}

        def settings(self) -> dict[str, object]:
            return {}

    path = tmp_path / "odd.mcap"
    run_loop(Twin.from_file(), Odd(), x0=np.zeros(5), duration=0.5, logger=LoopLogger(path))
    log = read_log(path)
    k = log.field("controller", "k")
    np.testing.assert_array_equal(k, np.arange(1, 102))
    phase = log.field("controller", "phase")
    assert len(phase) == len(k)
    assert np.all(phase[:29] == 1.5) and np.all(np.isnan(phase[29:]))



def test_messages_hold_exactly_the_logged_values(tmp_path: Path) -> None:
    """Each message, in file order, is its tick's values in the schema's layout; each due /tf follows its tick.

    The controller's internals change their keys and order and its estimate comes and goes
    within chunks, the sensors are realistic and the run ends inside a chunk, so every message
    variant and a partial last chunk are written.
    """

    class Changing:
        name = "changing"

        def __init__(self) -> None:
            self.inner = make_controller("lqr")
            self.k = 0

        def reset(self) -> None:
            self.inner.reset()
            self.k = 0

        def step(self, t: float, y: np.ndarray) -> float:
            self.k += 1
            return self.inner.step(t, y)

        @property
        def estimate(self) -> np.ndarray | None:
            return self.inner.estimate if self.k % 37 < 20 else None

        def internals(self) -> dict[str, object]:
            raw = self.inner.internals()["u_unsaturated"]
            return [{"u_unsaturated": raw, "k": self.k}, {"k": self.k, "u_unsaturated": raw}, {}][self.k // 45 % 3]

        def settings(self) -> dict[str, object]:
            return {}

    class Recording(LoopLogger):
        """Keeps a copy of each tick the loop hands to write()."""

        def __init__(self, path: Path) -> None:
            super().__init__(path)
            self.calls: list[dict[str, object]] = []

        def write(self, **kw: object) -> None:  # type: ignore[override]
            for k in range(kw["start"], kw["stop"]):  # type: ignore[call-overload]
                y1, y2, v1, v2 = kw["y"][k]  # type: ignore[index]
                u, applied = kw["u"][k]  # type: ignore[index]
                self.calls.append({"k": k, "t": kw["t"][k], "x": kw["x"][k], "v": (v1, v2), "y": (y1, y2),  # type: ignore[index]
                                   "u": u, "u_applied": applied, "tau": kw["tau"][k], "estimate": kw["estimate"][k],  # type: ignore[index]
                                   "internals": dict(kw["internals"][k])})  # type: ignore[index]
            super().write(**kw)  # type: ignore[arg-type]

    def pairs(value: object) -> object:
        """``value`` as json.loads(..., object_pairs_hook=list) returns its JSON: objects as (key, value) lists
        (so the order counts), NaN as null."""
        if isinstance(value, dict):
            return [(k, pairs(v)) for k, v in value.items()]
        if isinstance(value, list):
            return [pairs(v) for v in value]
        return None if isinstance(value, float) and math.isnan(value) else value

    twin = Twin.from_file()
    path = tmp_path / "exact.mcap"
    logger = Recording(path)
    run_loop(twin, Changing(), x0=np.array([0, 0, 0.1, 0, 0.0]), duration=0.62, sensor="realistic",
             logger=logger, disturbances=(TorqueImpulse(0.1, 1e-4),))
    fields = ("dtheta1", "dtheta2", "theta1", "theta2", "T")
    frames = _Frames(twin.model, _angle_columns(twin))
    expected = []
    for call in logger.calls:
        x, v, y, e = call["x"], call["v"], call["y"], call["estimate"]
        tick = {"t": call["t"], "state": dict(zip(fields, x, strict=True)),
                "sensors": {"v_theta1": v[0], "v_theta2": v[1], "theta1": y[0], "theta2": y[1]},
                "control": {"u": call["u"], "u_applied": call["u_applied"], "torque": x[4],
                            "tau_disturbance": call["tau"]}}
        if e is not None:
            tick["estimate"] = dict(zip(fields, e, strict=True))
        if call["internals"]:
            tick["controller"] = call["internals"]
        t_ns = round(call["t"] * 1e9)
        expected.append(("/rotpend/tick", t_ns, pairs(tick)))
        if call["k"] % 4 == 0:
            sec, nsec = divmod(t_ns, 1_000_000_000)
            poses = [(_xyz(tf.transform.translation), _wxyz(tf.transform.rotation))
                     for tf in tf_message(frames.messages([x], [t_ns])[0]).transforms]
            transforms = [
                {"header": {"seq": 0, "stamp": (sec, nsec), "frame_id": parent}, "child_frame_id": child,
                 "transform": {"translation": dict(zip("xyz", pos.tolist(), strict=True)),
                               "rotation": {"x": q[1], "y": q[2], "z": q[3], "w": q[0]}}}
                for parent, child, (pos, q) in zip(("world", "link1"), ("link1", "link2"), poses, strict=True)]
            expected.append(("/tf", t_ns, pairs({"transforms": transforms})))
    ros1 = DecoderFactory()  # mcap's own ROS 1 decoder (genpy classes made from our schema): not our reader
    got = []
    with path.open("rb") as fh:
        for schema, c, m in make_reader(fh, validate_crcs=True).iter_messages(log_time_order=False):
            decode = ros1.decoder_for(c.message_encoding, schema)
            assert decode is not None
            got.append((c.topic, m.log_time, m.publish_time, m.sequence, ros_pairs(decode(m.data))))
    assert len(logger.calls) == 125 and len(got) == 125 + 32
    variants = {tuple(k for k, _v in message) for topic, _t, message in expected if topic == "/rotpend/tick"}  # type: ignore[attr-defined]
    assert len(variants) == 4  # with and without estimate and controller
    with path.open("rb") as fh:
        tick_channels = [c for c in make_reader(fh).get_summary().channels.values() if c.topic == "/rotpend/tick"]
    layouts = {(call["estimate"] is not None, tuple(call["internals"])) for call in logger.calls}
    assert len(tick_channels) == len(layouts) == 6  # one per layout: estimate or not x three internals key lists
    for (topic, t_ns, message), (got_topic, log_time, publish_time, sequence, data) in zip(expected, got, strict=True):
        assert (got_topic, log_time, publish_time, sequence) == (topic, t_ns, t_ns, 0)
        assert data == message  # the same numbers bit for bit, the same groups and fields in the same order


def ros_pairs(message: object) -> object:
    """A decoded ROS 1 message as (field, value) lists in its definition's order, NaN as None, a time
    as (sec, nsec)."""
    if hasattr(message, "to_nsec"):
        return (message.secs, message.nsecs)
    if hasattr(message, "__slots__"):
        return [(name, ros_pairs(getattr(message, name))) for name in message.__slots__]
    if isinstance(message, list):
        return [ros_pairs(v) for v in message]
    return None if isinstance(message, float) and math.isnan(message) else message


def test_internal_names_that_ros_cannot_take_are_renamed_once() -> None:
    from twin.logging import _field_names

    assert _field_names(("u_unsaturated", "e", "x.y", "2nd", "x_y", "_i")) == (
        "u_unsaturated", "e", "x_y", "x2nd", "x_y_2", "x_i")


def test_json_tick_messages_are_read(tmp_path: Path) -> None:
    """Ticks in the JSON encoding (schema rotpend.Tick, message encoding json) read as columns."""
    from mcap.writer import Writer

    path = tmp_path / "json.mcap"
    ticks = [{"t": 0.005 * k, "state": {"dtheta1": 0.1 * k, "dtheta2": 0.0, "theta1": 1.0, "theta2": -1.0, "T": 0.0},
              "control": {"u": 0.5, "u_applied": 0.5, "torque": 0.0, "tau_disturbance": 0.0}} for k in range(5)]
    ticks[2]["controller"] = {"e": 3.0}
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema(name="rotpend.Tick", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/rotpend/tick", message_encoding="json", schema_id=sid)
        for tick in ticks:
            t_ns = round(tick["t"] * 1e9)
            w.add_message(cid, log_time=t_ns, publish_time=t_ns, data=json.dumps(tick).encode())
        w.finish()
    log = read_log(path)
    np.testing.assert_array_equal(log.field("state", "dtheta1"), [0.1 * k for k in range(5)])
    np.testing.assert_array_equal(log.field("controller", "e"), [3.0])
    assert log.field("controller", "t")[0] == 0.01


def test_a_controller_that_reuses_its_internals_dict_logs_each_tick(tmp_path: Path) -> None:
    """The loop keeps a copy of each tick's internals: a plug-in that hands out one dict and keeps
    changing it gets every tick's value in the log and the result, not the last one."""

    class Reusing:
        name = "reusing"

        def __init__(self) -> None:
            self.values = {"k": 0.0}

        def reset(self) -> None:
            self.values["k"] = 0.0

        def step(self, t: float, y: np.ndarray) -> float:
            self.values["k"] += 1.0
            return 0.0

        def internals(self) -> dict[str, float]:
            return self.values

        def settings(self) -> dict[str, object]:
            return {}

    path = tmp_path / "reuse.mcap"
    result = run_loop(Twin.from_file(), Reusing(), x0=np.zeros(5), duration=0.5, logger=LoopLogger(path))
    np.testing.assert_array_equal(result.internals["k"], np.arange(1, 102))
    np.testing.assert_array_equal(read_log(path).field("controller", "k"), np.arange(1, 102))


@pytest.mark.parametrize(
    ("definition", "data", "error"),
    [
        (b"int32 t\n", struct.pack("<i", 0), "not float64 fields in groups"),
        (b"float64 t\nrotpend/State state\n" + b"=" * 80 + b"\nMSG: rotpend/State\nfloat64 theta1\n",
         struct.pack("<3d", 0.0, 1.0, 2.0), r"corrupt message .* \(24 bytes, its schema says 16\)"),
    ],
    ids=["foreign definition", "message of the wrong size"],
)
def test_binary_ticks_that_do_not_fit_their_schema_are_rejected(tmp_path: Path, definition: bytes, data: bytes,
                                                                error: str) -> None:
    from mcap.writer import Writer

    path = tmp_path / "odd.mcap"
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema(name="rotpend/Tick", encoding="ros1msg", data=definition)
        cid = w.register_channel(topic="/rotpend/tick", message_encoding="ros1", schema_id=sid)
        w.add_message(cid, log_time=0, publish_time=0, data=data)
        w.finish()
    with pytest.raises(LogError, match=error):
        read_log(path)


def _decoded_tf(path: Path) -> list[tuple[int, object]]:
    """(log time, message) of each /tf message, decoded by mcap's ROS 1 decoder."""
    with path.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        return [(m.message.log_time, m.decoded_message) for m in reader.iter_decoded_messages(topics=["/tf"])]


def _compose(transforms: Sequence[object]) -> tuple[np.ndarray, np.ndarray]:
    """World pose (position, quaternion w x y z) of the last frame of a world -> ... chain of transforms."""
    pos, quat = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
    for tf in transforms:
        step, turned, product = _xyz(tf.transform.translation), np.zeros(3), np.zeros(4)  # type: ignore[attr-defined]
        mujoco.mju_rotVecQuat(turned, step, quat)
        mujoco.mju_mulQuat(product, quat, _wxyz(tf.transform.rotation))  # type: ignore[attr-defined]
        pos, quat = pos + turned, product
    return pos, quat


def test_a_model_with_backlash_logs_tf_from_its_kinematics(tmp_path: Path) -> None:
    """Backlash adds a second hinge to link 1's body; /tf is still written, and link 2's world pose
    composed from it is MuJoCo's body pose at the logged angles, however the link angle splits into
    rotor and play (two turns about one axis and anchor)."""
    from twin.effects import add_effect
    from twin.model import BACKLASH_SUFFIX, load_spec

    spec = load_spec()
    add_effect(spec, "backlash", 0.02, joint="theta1")
    twin = Twin.from_spec(spec)
    assert twin.has_joint("theta1" + BACKLASH_SUFFIX)
    path = tmp_path / "backlash.mcap"
    result = run_loop(twin, make_controller("none"), x0=np.array([0, 0, -2.5, 0.8, 0.0]), duration=0.5,
                      logger=LoopLogger(path))
    log = read_log(path)
    assert log.metadata["rotpend.run"]["tf_every_ticks"] == "4"
    tf = _decoded_tf(path)
    assert len(tf) == (len(result.t) + 3) // 4 == 26
    model, data = twin.model, mujoco.MjData(twin.model)
    last = model.nbody - 1
    rotor, play, elbow = (twin.qpos_adr(j) for j in ("theta1", "theta1" + BACKLASH_SUFFIX, "theta2"))
    x = log.state()
    for k, (t_ns, message) in enumerate(tf):
        assert t_ns == round(log.field("state", "t")[4 * k] * 1e9)
        assert [(f.header.frame_id, f.child_frame_id) for f in message.transforms] == [
            ("world", "link1"), ("link1", model.body(last).name)]
        theta1, theta2 = x[4 * k, 2], x[4 * k, 3]
        data.qpos[rotor], data.qpos[play], data.qpos[elbow] = theta1 - 0.013, 0.013, theta2
        mujoco.mj_kinematics(model, data)
        pos, quat = _compose(message.transforms)
        np.testing.assert_allclose(pos, data.xpos[last], rtol=0, atol=1e-12)
        sign = np.sign(np.dot(quat, data.xquat[last]))
        np.testing.assert_allclose(sign * quat, data.xquat[last], rtol=0, atol=1e-12)


@pytest.mark.parametrize("build", ["shipped", "backlash", "acrobot2"])
def test_tf_closed_form_equals_mj_kinematics(build: str) -> None:
    """The /tf messages from the hinge closed form equal those from mj_kinematics (the general path)
    for the shipped model, one with backlash and another rig's MJCF with other body and joint names."""
    from twin.effects import add_effect
    from twin.model import load_spec

    if build == "acrobot2":
        model = mujoco.MjModel.from_xml_path(str(Path(__file__).parent / "data" / "acrobot2.xml"))
        angles = tuple((2 + i, int(model.joint(name).qposadr[0])) for i, name in enumerate(("q_shoulder", "q_elbow")))
        names = [("world", "upper"), ("upper", "lower")]
    else:
        spec = load_spec()
        if build == "backlash":
            add_effect(spec, "backlash", 0.05, joint="theta1")
        twin = Twin.from_spec(spec)
        model, angles = twin.model, _angle_columns(twin)
        names = [("world", "link1"), ("link1", "link2")]
    fast, general = _Frames(model, angles), _Frames(model, angles, closed_form=False)
    assert fast._hinges is not None and general._hinges is None
    assert fast.names == general.names == names
    states = np.random.default_rng(3).uniform(-10, 10, (40, 5)).tolist()
    t_ns = [20_000_000 * k for k in range(40)]
    a, b = fast.messages(states, t_ns), general.messages(states, t_ns)
    assert len(a) == len(b) == 40
    for x, y in zip(a, b, strict=True):
        mx, my = tf_message(x), tf_message(y)
        assert [(f.header.frame_id, f.child_frame_id, f.header.stamp) for f in mx.transforms] == \
            [(f.header.frame_id, f.child_frame_id, f.header.stamp) for f in my.transforms]
        for fx, fy in zip(mx.transforms, my.transforms, strict=True):
            np.testing.assert_allclose(_xyz(fx.transform.translation), _xyz(fy.transform.translation), atol=1e-15)
            qx, qy = _wxyz(fx.transform.rotation), _wxyz(fy.transform.rotation)
            np.testing.assert_allclose(np.sign(np.dot(qx, qy)) * qx, qy, atol=1e-15)


def test_header_profile_and_wall_clock_start(tmp_path: Path) -> None:
    """The MCAP header says ros1 (the channels' encoding) and the run metadata holds the wall-clock start
    (UTC ISO 8601 and ns since the epoch), so two logs can be lined up; log times start at 0."""
    import datetime

    from mcap.records import Header

    path = tmp_path / "run.mcap"
    before = time.time_ns()
    run_loop(Twin.from_file(), make_controller("none"), x0=np.zeros(5), duration=0.1, logger=LoopLogger(path))
    after = time.time_ns()
    with path.open("rb") as fh:
        header = next(r for r in StreamReader(fh).records if isinstance(r, Header))
    assert header.profile == "ros1"
    meta = read_log(path).metadata["rotpend.run"]
    start_ns = int(meta["start_time_ns"])
    assert before <= start_ns <= after
    stamp = datetime.datetime.fromisoformat(meta["start_time_utc"])
    assert stamp.utcoffset() == datetime.timedelta(0)
    epoch = datetime.datetime(1970, 1, 1, tzinfo=datetime.UTC)
    assert (stamp - epoch) // datetime.timedelta(microseconds=1) == start_ns // 1000  # one instant
    assert read_log(path).field("state", "t")[0] == 0.0


def test_tf_of_a_model_outside_the_hinge_form_comes_from_mj_kinematics(tmp_path: Path) -> None:
    """A hinge whose anchor is off its body's origin moves the body as it turns: the closed form does
    not hold, is refused by its check, and /tf comes from mj_kinematics; link 2's world pose composed
    from the logged /tf is MuJoCo's."""
    from twin.model import load_spec

    spec = load_spec()
    spec.joint("theta2").pos = [0.0, 0.0, 0.03]
    twin = Twin.from_spec(spec)
    frames = _Frames(twin.model, _angle_columns(twin))
    assert frames._hinges is None and frames.names == [("world", "link1"), ("link1", "link2")]
    path = tmp_path / "anchor.mcap"
    run_loop(twin, make_controller("none"), x0=np.array([0, 0, -2.0, 1.0, 0.0]), duration=0.2, logger=LoopLogger(path))
    tf, x = _decoded_tf(path), read_log(path).state()
    assert len(tf) == 11
    model, data = twin.model, mujoco.MjData(twin.model)
    for k, (_t, message) in enumerate(tf):
        data.qpos[twin.qpos_adr("theta1")], data.qpos[twin.qpos_adr("theta2")] = x[4 * k, 2], x[4 * k, 3]
        mujoco.mj_kinematics(model, data)
        pos, quat = _compose(message.transforms)
        np.testing.assert_allclose(pos, data.xpos[-1], rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.sign(np.dot(quat, data.xquat[-1])) * quat, data.xquat[-1], rtol=0, atol=1e-12)


def test_simulate_of_a_backlash_model_logs_tf(tmp_path: Path) -> None:
    """`rotpend simulate --out x.mcap` of a model with backlash (an MJCF file, as add-effect writes it)
    has /tf at 50 Hz with link 2's pose from MuJoCo's kinematics at the logged angles."""
    from twin.cli import main
    from twin.effects import add_effect
    from twin.model import load_spec

    spec = load_spec()
    add_effect(spec, "backlash", 0.02, joint="theta1")
    model_path = tmp_path / "backlash.xml"
    model_path.write_text(spec.to_xml())
    out = tmp_path / "sim.mcap"
    assert main(["simulate", "--model", str(model_path), "--input", "sine", "--duration", "1", "--out", str(out)]) == 0
    tf, x = _decoded_tf(out), read_log(out).state()
    assert len(tf) == 51 and len(x) == 201
    twin = Twin.from_file(model_path)
    model, data = twin.model, mujoco.MjData(twin.model)
    for k, (_t, message) in enumerate(tf):
        data.qpos[twin.qpos_adr("theta1")], data.qpos[twin.qpos_adr("theta2")] = x[4 * k, 2], x[4 * k, 3]
        mujoco.mj_kinematics(model, data)
        pos, _quat = _compose(message.transforms)
        np.testing.assert_allclose(pos, data.xpos[-1], rtol=0, atol=1e-12)
