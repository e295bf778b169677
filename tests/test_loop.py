"""The 5 ms loop: ZOH, saturation, sensors, disturbances, failing controllers."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from twin.controllers import make_controller
from twin.errors import ControllerError, SimulationError
from twin.loop import InputStep, TorqueImpulse, parse_disturbance, run_loop
from twin.model import Twin
from twin.sensors import Unwrapper, calibrate_chain, sensor_chain_from_model, voltage
from twin.simulate import simulate


@pytest.fixture(scope="module")
def twin() -> Twin:
    return Twin.from_file()


class _Schedule:
    name = "schedule"

    def __init__(self, u: np.ndarray) -> None:
        self.u = u
        self.k = 0
        self.seen: list[np.ndarray] = []

    def reset(self) -> None:
        self.k = 0

    def step(self, t: float, y: np.ndarray) -> float:
        self.seen.append(np.array(y))
        value = float(self.u[self.k])
        self.k += 1
        return value

    def internals(self) -> dict[str, float]:
        return {"k": float(self.k)}

    def settings(self) -> dict[str, object]:
        return {}


def test_open_loop_schedule_matches_rollout_simulate(twin: Twin) -> None:
    u = 0.3 * np.sin(np.arange(401) * 0.005 * 5) + 2.0 * (np.arange(401) > 300)  # saturates at the end
    x0 = np.array([0, 0, -math.pi + 0.3, 0.2, 0.0])
    result = run_loop(twin, _Schedule(u), x0=x0, duration=2.0)
    reference = simulate(twin, x0, np.clip(u, -1, 1))
    np.testing.assert_allclose(result.x, reference.x, atol=1e-12)  # same integrator, same ZOH
    assert result.u.max() == 1.0


def test_controller_sees_sensor_readings_not_state(twin: Twin) -> None:
    ctrl = _Schedule(np.zeros(201))
    result = run_loop(twin, ctrl, x0=np.array([0, 0, 0.1, -0.1, 0.0]), duration=1.0, sensor="realistic", seed=1)
    seen = np.array(ctrl.seen)
    np.testing.assert_array_equal(seen, result.y)
    assert 0 < np.max(np.abs(seen - result.theta)) < 0.01  # quantized + noisy, not the truth


def test_disturbances_act(twin: Twin) -> None:
    x0 = np.array([0, 0, -math.pi, 0, 0.0])
    kick = run_loop(twin, make_controller("none"), x0=x0, duration=1.0, disturbances=(TorqueImpulse(0.1, 0.002),))
    assert np.max(np.abs(kick.theta[:, 1])) > 0.05
    assert kick.tau.sum() * 0.005 == pytest.approx(0.002)
    step = run_loop(twin, make_controller("none"), x0=x0, duration=1.0, disturbances=(InputStep(0.5, 0.1),))
    assert np.count_nonzero(step.t >= 0.5) == 101  # the ticks from 0.5 s to 1 s
    assert np.all(step.u_applied[step.t >= 0.5] == 0.1) and np.all(step.u == 0)
    assert parse_disturbance("impulse:1:0.002") == TorqueImpulse(1.0, 0.002)
    with pytest.raises(ValueError, match="disturbance"):
        parse_disturbance("kick:1")


@pytest.mark.parametrize("bad", [RuntimeError("boom"), math.nan])
def test_failing_controller_stops_with_partial_result(twin: Twin, bad: object) -> None:
    class Bad(_Schedule):
        def step(self, t: float, y: np.ndarray) -> float:
            if t >= 0.1:
                if isinstance(bad, Exception):
                    raise bad
                return bad  # type: ignore[return-value]
            return 0.0

    with pytest.raises(ControllerError, match="schedule") as info:
        run_loop(twin, Bad(np.zeros(1)), x0=np.zeros(5), duration=1.0)
    assert len(info.value.result.t) == 20  # type: ignore[attr-defined]


def test_realistic_sensors_match_the_sensor_module(twin: Twin) -> None:
    """The loop's scalar sensor path gives the same voltages and angles as twin.sensors, draw for draw."""
    x0 = np.array([0, 0, -math.pi + 0.4, 0.3, 0.0])
    result = run_loop(twin, _Schedule(0.2 * np.ones(201)), x0=x0, duration=1.0, sensor="realistic", seed=7)
    rng = np.random.default_rng(7)
    chains = [sensor_chain_from_model(twin.model, joint) for joint in ("theta1", "theta2")]
    unwrappers = []
    for chain, start in zip(chains, x0[2:4], strict=True):
        g0, g1 = calibrate_chain(chain, rng=rng)
        unwrappers.append(Unwrapper(g0, g1, vmax=chain.vmax, initial=float(start)))
    assert len(result.theta) == 201  # 1 s of 5 ms ticks, both ends
    for k, theta in enumerate(result.theta):
        v = [float(voltage(c, np.array([q]), rng=rng)[0]) for c, q in zip(chains, theta, strict=True)]
        assert result.v[k].tolist() == v
        assert result.y[k].tolist() == [w.update(vi) for w, vi in zip(unwrappers, v, strict=True)]


def test_overlapping_impulses_on_both_joints(twin: Twin) -> None:
    """Per-tick schedules: overlapping impulses add on their dofs and stop exactly after their width."""
    x0 = np.array([0, 0, -math.pi, 0, 0.0])
    dist = (TorqueImpulse(0.1, 1e-3, "theta1", 0.02), TorqueImpulse(0.11, 2e-4, "theta2", 0.01))
    result = run_loop(twin, make_controller("none"), x0=x0, duration=0.5, disturbances=dist)
    expected = [sum(d.torque(t) for d in dist) for t in result.t]
    assert result.tau.tolist() == expected
    assert result.tau.sum() * 0.005 == pytest.approx(1e-3 + 2e-4)
    single = run_loop(twin, make_controller("none"), x0=x0, duration=0.5, disturbances=dist[:1])
    assert not np.array_equal(single.theta[:, 1], result.theta[:, 1])
    np.testing.assert_array_equal(single.theta[result.t <= 0.11], result.theta[result.t <= 0.11])


def _mujoco_time(messages: list[str]) -> float:
    """The time MuJoCo's divergence warning names ("... The simulation is unstable. Time = 0.0050.")."""
    assert len(messages) == 1 and "unstable" in messages[0]
    return float(re.search(r"Time = ([0-9.]+)", messages[0]).group(1).rstrip("."))  # type: ignore[union-attr]


def _unstable() -> Twin:
    """The shipped model with a negative link-1 damping written into the compiled model (the loader
    refuses it in an MJCF): the motionless state's pole at -b1/I1 becomes a fast unstable one."""
    unstable = Twin.from_file()
    unstable.model.dof_damping[unstable.dof_adr("theta1")] = -5.0
    return unstable


def test_a_loop_that_diverges_stops_with_a_simulation_error(tmp_path) -> None:
    """MuJoCo resets a diverging simulation to qpos0 and carries on; the loop stops at the reset with
    SimulationError naming the model file and MuJoCo's time, keeps the ticks before in the result and
    the log (closed, status stopped)."""
    from twin.logging import LoopLogger, read_log
    from twin.mjwarnings import collected_warnings

    path = tmp_path / "run.mcap"
    with collected_warnings() as messages, pytest.raises(SimulationError) as caught:
        run_loop(_unstable(), make_controller("none"), x0=np.array([0, 0, -3.0, 0.1, 0.0]), duration=1.0,
                 logger=LoopLogger(path))
    t_reset = _mujoco_time(messages)
    message = str(caught.value)
    assert "rotpend.xml" in message and f"diverged at t = {t_reset:.4f} s" in message and "\n" not in message
    result = caught.value.result  # type: ignore[attr-defined]
    assert len(result.t) == round(t_reset / 0.005) + 1 and result.t[-1] <= t_reset
    log = read_log(path)
    assert log.metadata["rotpend.status"]["status"] == f"stopped: {message}"
    np.testing.assert_array_equal(log.state(), result.x)


def test_a_diverging_loop_runs_on_when_the_caller_scores_it() -> None:
    """check_divergence=False (identification scoring a trial model) gives the whole reset run."""
    from twin.mjwarnings import collected_warnings

    with collected_warnings() as messages:
        result = run_loop(_unstable(), make_controller("none"), x0=np.array([0, 0, -3.0, 0.1, 0.0]), duration=1.0,
                          check_divergence=False)
    assert len(messages) == 1 and len(result.t) == 201


def test_simulate_that_diverges_is_an_error() -> None:
    from twin.mjwarnings import collected_warnings

    with collected_warnings() as messages, pytest.raises(SimulationError) as caught:
        simulate(_unstable(), np.array([0, 0, -3.0, 0.1, 0.0]), np.zeros(201))
    assert f"diverged at t = {_mujoco_time(messages):.4f} s" in str(caught.value)
    assert "rotpend.xml" in str(caught.value)


def test_a_divergence_in_the_first_step_is_caught(twin: Twin) -> None:
    """A reset in the very first physics step leaves data.time on schedule; MuJoCo's warning counters
    still tell it."""
    from twin.mjwarnings import collected_warnings

    with collected_warnings() as messages, pytest.raises(SimulationError, match=r"diverged at t = 0\.0000 s"):
        run_loop(twin, make_controller("none"), x0=np.array([1e11, 0, -3.0, 0.1, 0.0]), duration=0.1)
    assert _mujoco_time(messages) == 0.0
