"""twin.mjwarnings: an unstable simulation's warning is collected inside the block, MuJoCo's own
handling is back outside it, and a fit counts the trial points that diverged."""

from __future__ import annotations

import mujoco
import numpy as np

from twin.mjwarnings import collected_warnings

_STIFF = """<mujoco><option timestep="0.01" integrator="RK4"/><worldbody><body>
<joint name="j" type="hinge" damping="1e6"/><geom size="0.1" mass="1"/></body></worldbody></mujoco>"""


def _diverge(model: mujoco.MjModel, nthread: int) -> None:
    """Four runs of a hinge whose damping makes RK4 at 10 ms blow up in the first step."""
    from mujoco import rollout

    sig = mujoco.mjtState.mjSTATE_FULLPHYSICS
    data = mujoco.MjData(model)
    data.qvel[0] = 1.0
    s0 = np.empty(mujoco.mj_stateSize(model, sig))
    mujoco.mj_getState(model, data, s0, sig)
    rollout.rollout([model] * 4, [mujoco.MjData(model) for _ in range(nthread)], np.tile(s0, (4, 1)), nstep=5)


def test_warnings_are_collected_from_rollout_threads_and_the_handler_restored(tmp_path, monkeypatch, capfd):
    monkeypatch.chdir(tmp_path)
    model = mujoco.MjModel.from_xml_string(_STIFF)
    before = mujoco.get_mju_user_warning()
    with collected_warnings() as warned:
        _diverge(model, nthread=2)
    assert len(warned) == 4 and all("unstable" in w for w in warned)
    assert mujoco.get_mju_user_warning() is before
    assert "unstable" not in capfd.readouterr().err
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    _diverge(model, nthread=1)  # outside the block MuJoCo warns as before
    assert "unstable" in capfd.readouterr().err
