"""Loading the MJCF (and refusing bad ones), named state access, held joints."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from twin.errors import ModelError
from twin.model import DEFAULT_MODEL, EQUILIBRIA, Twin, fix_joints, load_spec
from twin.parameters import read_parameters, save_model
from twin.signals import chirp, time_grid
from twin.simulate import simulate


def test_missing_model_file(tmp_path):
    missing = tmp_path / "nope.xml"
    with pytest.raises(ModelError, match=r"nope\.xml: model file not found"):
        load_spec(missing)
    with pytest.raises(ModelError, match="not found"):
        Twin.from_file(missing)


@pytest.mark.parametrize(
    "text",
    [
        "<mujoco><worldbody><body></mujoco>",  # not XML
        "<mujoco><worldbody><geom type='sphere' size='-1'/></worldbody></mujoco>",  # invalid model
        "this is not a model",
        "",
    ],
)
def test_invalid_mjcf(tmp_path, text):
    path = tmp_path / "bad.xml"
    path.write_text(text)
    with pytest.raises(ModelError) as err:
        load_spec(path)
    message = str(err.value)
    assert message.startswith(f"{path}: invalid MJCF")
    assert "\n" not in message


def test_model_without_the_named_elements(tmp_path):
    path = tmp_path / "other.xml"
    path.write_text("<mujoco><worldbody><body name='link1'><joint name='theta1'/>"
                    "<geom size='0.1'/></body></worldbody></mujoco>")
    with pytest.raises(ModelError, match="link2"):
        read_parameters(load_spec(path))


def test_keyframes_are_the_equilibria():
    twin = Twin.from_file()
    data = mujoco.MjData(twin.model)
    assert twin.model.nkey == len(EQUILIBRIA) == 4  # up-up, up-down, down-up, down-down
    for name, angles in EQUILIBRIA.items():
        mujoco.mj_resetDataKeyframe(twin.model, data, twin.model.key(name).id)
        mujoco.mj_forward(twin.model, data)
        assert tuple(twin.outputs(data)) == angles


def test_centre_of_mass_convention():
    """Link 1's COM sits at (-c1 sin theta1, c1 cos theta1) in the x-z plane (NOTES)."""
    twin = Twin.from_file()
    p = read_parameters(load_spec())
    data = mujoco.MjData(twin.model)
    theta1 = 0.4
    twin.set_state(data, np.array([0.0, 0.0, theta1, 0.0, 0.0]))
    com = data.xipos[twin.model.body("link1").id]
    assert com[0] == pytest.approx(-p.c1 * math.sin(theta1), abs=1e-15)
    assert com[2] == pytest.approx(p.c1 * math.cos(theta1), abs=1e-15)


def test_set_state_round_trips_through_named_accessors():
    twin = Twin.from_file()
    data = mujoco.MjData(twin.model)
    x = np.array([0.3, -1.2, 0.5, -2.5, 7.0])
    twin.set_state(data, x, u=0.25)
    assert np.allclose(twin.state(data), x, rtol=1e-15, atol=0)
    assert data.ctrl[twin.actuator_id] == 0.25
    with pytest.raises(ValueError, match="shape"):
        twin.set_state(data, np.zeros(4))


def test_state_read_back_from_rollout_matches_mj_forward():
    twin = Twin.from_file()
    u = chirp(time_grid(0.5))
    traj = simulate(twin, np.array([0.5, -1.0, -2.5, 0.3, 3.0]), u)
    data = mujoco.MjData(twin.model)
    twin.set_state(data, traj.x[0], u=u[0])
    assert len(u) == len(traj.x) == 101  # 0.5 s of 5 ms samples, both ends
    for k in range(len(u) - 1):
        data.ctrl[twin.actuator_id] = u[k]
        for _ in range(2):
            mujoco.mj_step(twin.model, data)
        assert np.array_equal(twin.state(data), traj.x[k + 1])


@pytest.mark.parametrize("held", [-math.pi, 0.3, -2.0])
def test_fix_joints_holds_link1_exactly(held):
    free = Twin.from_file()
    fixed = Twin.from_file(fixed={"theta1": held})
    assert not fixed.has_joint("theta1") and not fixed.has_motor
    assert fixed.model.nq == 1 and fixed.model.nkey == 0
    d_free, d_fixed = mujoco.MjData(free.model), mujoco.MjData(fixed.model)
    theta2 = 0.7
    free.set_state(d_free, np.array([0.0, 0.0, held, theta2, 0.0]))
    fixed.set_state(d_fixed, np.array([0.0, 0.0, 123.0, theta2, 0.0]))  # held angle ignores the state
    assert fixed.angle(d_fixed, "theta1") == held
    assert fixed.velocity(d_fixed, "theta1") == 0.0
    for body in ("link1", "link2"):
        assert np.allclose(d_fixed.xpos[fixed.model.body(body).id], d_free.xpos[free.model.body(body).id],
                           rtol=0, atol=1e-15)
        assert np.allclose(d_fixed.xmat[fixed.model.body(body).id], d_free.xmat[free.model.body(body).id],
                           rtol=0, atol=1e-15)
    traj = simulate(fixed, np.array([0.0, 0.0, held, theta2, 0.0]), np.zeros(200))
    assert np.all(traj.x[:, 2] == held) and np.all(traj.x[:, 0] == 0.0)
    assert np.ptp(traj.x[:, 3]) > 0.1  # link 2 swings


def test_fix_joints_holds_link2_exactly():
    fixed = Twin.from_file(fixed={"theta2": 0.5})
    data = mujoco.MjData(fixed.model)
    traj = simulate(fixed, np.array([0.0, 0.0, -math.pi, 0.0, 0.0]), np.full(100, 0.2))
    assert np.all(traj.x[:, 3] == 0.5)
    assert fixed.has_motor and traj.x[-1, 2] != -math.pi
    fixed.set_state(data, traj.x[-1])
    assert fixed.outputs(data)[1] == 0.5


def test_fix_joints_refuses_unknown_joint(spec):
    with pytest.raises(ModelError, match="theta3"):
        fix_joints(spec, {"theta3": 0.0})


def test_written_model_loads_as_a_twin(spec, tmp_path):
    path = save_model(spec, tmp_path / "copy.xml")
    twin = Twin.from_file(path)
    assert twin.model.opt.timestep == Twin.from_file(DEFAULT_MODEL).model.opt.timestep
