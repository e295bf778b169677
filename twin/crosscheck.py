"""``rotpend crosscheck``: the MuJoCo twin against the analytic Lagrangian model on the same MJCF.

Three comparisons, each with a tolerance argued from numerics or the sensor, not tuned to pass:

1. Instantaneous dynamics. ``mj_forward`` at random states and inputs gives (theta1'', theta2'')
   from ``qacc`` and T' = km * act' (the motor's filter state is act = T / km); the analytic f gives
   the same. Both solve the same 2x2 mass-matrix system, so they agree to round-off:
   ``eps_mach * cond(M) * (cancellation between torque, damping and gravity terms)``, measured near
   1e-14. The tolerance 1e-10 is four decades above that and four below what a parameter off by
   1e-6 relative would show.
2. Linearization at the four equilibria. MuJoCo's discrete one-step map (A, B at the model's
   timestep, state ordering (qpos tangent, qvel, act) mapped to x = (dtheta1, dtheta2, theta1,
   theta2, T) by joint and actuator name) against the analytic (A, B) made discrete exactly:
   ``expm([[A, B], [0, 0]] h)``. The twin integrates with RK4, whose one-step map is
   R(hA) = I + hA + (hA)^2/2 + (hA)^3/6 + (hA)^4/24, not e^{hA}. In the analytic modal basis
   (V^-1 Phi V) each mode's multiplier therefore differs from e^{lambda h} by
   |R(lambda h) - e^{lambda h}|: that is each mode's tolerance (0.019 for the -489 rad/s mode at
   2.5 ms, ~1e-10 for the slow modes), plus the finite-difference floor. A second check compares
   MuJoCo's map to the analytic R(hA) directly, to finite-difference precision.
   ``mujoco.mjd_transitionFD`` refuses the RK4 integrator (MuJoCo 4.0.1), so the RK4 map is
   differenced here by central differences of ``mj_step``; that differencing is validated against
   ``mjd_transitionFD`` on an implicitfast copy of the same model.
3. Trajectories. Free motion from a few states and a chirp, 2 s, sampled at 5 ms: the twin against
   a DOP853 solution of f (rtol 1e-11). Tolerance: a tenth of one ADC count of the angle sensors
   (2 pi / 2^bits, ``sensor_bits`` in the MJCF). Then the chirp run at three timesteps, halving,
   with the observed order log2(e(h) / e(h/2)); RK4 must show >= 3.5.

Where the MJCF has physics the analytic model lacks (extra joints such as a backlash hinge, dry
friction, polynomial damping, armature, springs, limits, actuator delay, another motor type), the
comparisons it spoils are skipped and the reason printed, instead of failing with a large error.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from twin import analytic
from twin.errors import ModelError, ParameterError
from twin.model import ACTUATOR, EQUILIBRIA, JOINTS, Twin, load_spec
from twin.parameters import IdentifiableParameters, read_identifiable
from twin.rig import rig_of
from twin.signals import SAMPLE_PERIOD, chirp, time_grid
from twin.simulate import simulate

INSTANT_TOL = 1e-10
FD_EPS = 1e-6
FD_TOL = 1e-6
ORDER_MIN = 3.5
TRAJ_FRACTION_OF_COUNT = 0.1
CONVERGENCE_STEPS = (0.0025, 0.00125, 0.000625)
FREE_STARTS: tuple[tuple[float, float], ...] = (
    (-math.pi, math.pi / 4),
    (-math.pi, -3 * math.pi / 4),
    (-math.pi + 1.0, 0.0),
)
CHIRP_START = (-math.pi + 0.5, 0.3)


@dataclass(frozen=True)
class Check:
    """One pass/fail figure. ``passed`` is None when the check was skipped (``note`` says why)."""

    name: str
    value: float | None
    tolerance: float
    passed: bool | None
    note: str = ""


@dataclass(frozen=True)
class EquilibriumRow:
    """Linearization figures at one equilibrium (eigenvalues in rad/s, continuous time)."""

    name: str
    eig_analytic: tuple[complex, ...]
    eig_mujoco: tuple[complex, ...]
    stable_analytic: bool
    stable_mujoco: bool | None
    ctrb_rank: int
    obsv_rank: int
    ctrb_rank_mujoco: int | None
    obsv_rank_mujoco: int | None
    modal_deviation: float | None
    modal_tolerance: float | None
    modal_passed: bool | None
    rk4_map_error: float | None
    A_rel_error: float | None = None
    B_rel_error: float | None = None


@dataclass(frozen=True)
class Report:
    model: str
    timestep: float
    integrator: str
    unmodelled: tuple[str, ...]
    checks: tuple[Check, ...]
    equilibria: tuple[EquilibriumRow, ...]
    trajectories: tuple[dict, ...] = field(default_factory=tuple)
    convergence: tuple[dict, ...] = field(default_factory=tuple)

    @property
    def passed(self) -> bool:
        return all(c.passed is not False for c in self.checks)


# -- what the analytic model lacks ---------------------------------------------------------------
def unmodelled_effects(model: mujoco.MjModel) -> tuple[str, ...]:
    """Effects present in the compiled model that the analytic model of twin.analytic lacks."""
    found: list[str] = []
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)]
    extra = [n or f"#{j}" for j, n in enumerate(names) if n not in JOINTS]
    if extra:
        found.append(f"extra joints {', '.join(extra)}")
    missing = [n for n in JOINTS if n not in names]
    if missing:
        found.append(f"no joint {', '.join(missing)}")
    if model.njnt and np.any(model.jnt_type != int(mujoco.mjtJoint.mjJNT_HINGE)):
        found.append("non-hinge joints")
    for label, values in (
        ("frictionloss (dry friction)", model.dof_frictionloss),
        ("polynomial damping", model.dof_dampingpoly),
        ("armature", model.dof_armature),
        ("joint stiffness", model.jnt_stiffness),
    ):
        if np.any(np.asarray(values) != 0):
            found.append(label)
    if np.any(model.jnt_limited):
        found.append("joint limits")
    if model.nu != 1 or mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, ACTUATOR) < 0:
        found.append(f"actuators other than one named {ACTUATOR!r}")
    for a in range(model.nu):
        if int(model.actuator_dyntype[a]) not in (int(mujoco.mjtDyn.mjDYN_FILTER), int(mujoco.mjtDyn.mjDYN_FILTEREXACT)):
            found.append("motor dynamics other than a first-order filter")
        if int(model.actuator_gaintype[a]) != int(mujoco.mjtGain.mjGAIN_FIXED) or int(model.actuator_biastype[a]) != 0:
            found.append("motor gain/bias other than a fixed gain")
        if model.actuator_delay[a] > 0 or np.any(model.actuator_history[a] > 0):
            found.append("actuator delay")
        if np.any(model.actuator_gear[a, 1:] != 0) or model.actuator_gear[a, 0] != 1:
            found.append("actuator gear != 1")
        if np.any(model.actuator_damping[a] != 0) or np.any(model.actuator_armature[a] != 0):
            found.append("actuator damping/armature")
    if np.any((model.geom_contype != 0) | (model.geom_conaffinity != 0)) or model.npair:
        found.append("contacts")
    found.extend(_geometry_the_reader_ignores(model))
    return tuple(dict.fromkeys(found))


def _geometry_the_reader_ignores(model: mujoco.MjModel) -> list[str]:
    """Off-plane geometry that twin.parameters does not read (it reads z offsets and y moments)."""
    found = []
    for j in range(model.njnt):
        axis = model.jnt_axis[j] / np.linalg.norm(model.jnt_axis[j])
        if not np.allclose(np.abs(axis), [0.0, 1.0, 0.0], atol=1e-12) or np.any(model.jnt_pos[j] != 0):
            found.append("a joint axis off y or a joint offset from its body origin")
            break
    identity = np.array([1.0, 0.0, 0.0, 0.0])
    bodies = rig_of(model).bodies
    for i, name in enumerate(bodies):
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if np.any(model.body_ipos[b, :2] != 0):
            found.append(f"{name}: centre of mass off the link axis")
        if not np.allclose(model.body_quat[b], identity) and model.body_jntnum[b]:
            found.append(f"{name}: body frame rotated")
        if not np.allclose(model.body_iquat[b], identity) and np.ptp(model.body_inertia[b]) > 0:
            found.append(f"{name}: rotated anisotropic inertia")
        if i == 1 and np.any(model.body_pos[b, :2] != 0):
            found.append(f"{name} hinge off the {bodies[0]} axis")
    g = model.opt.gravity
    if g[0] != 0 or g[1] != 0:
        found.append("gravity not along z")
    return found


# -- 1. instantaneous dynamics -------------------------------------------------------------------
def _mujoco_derivative(twin: Twin, data: mujoco.MjData, x: np.ndarray, u: float) -> np.ndarray:
    """(theta1'', theta2'', T') from mj_forward at state x and command u, shape (3,)."""
    twin.set_state(data, x, u=u)
    act_adr = int(twin.model.actuator_actadr[twin.actuator_id])
    return np.array(
        [
            data.qacc[twin.dof_adr(twin.joints[0])],
            data.qacc[twin.dof_adr(twin.joints[1])],
            twin.gain * data.act_dot[act_adr],
        ]
    )


def random_states(p: IdentifiableParameters, n: int, *, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n random states (n, 5) and commands (n,): angles over a turn, |w| <= 15 rad/s, |T| <= km."""
    rng = np.random.default_rng(seed)
    x = np.column_stack(
        [
            rng.uniform(-15, 15, n),
            rng.uniform(-15, 15, n),
            rng.uniform(-math.pi, math.pi, n),
            rng.uniform(-math.pi, math.pi, n),
            rng.uniform(-p.km, p.km, n),
        ]
    )
    return x, rng.uniform(-1, 1, n)


def instantaneous_errors(
    twin: Twin, p: IdentifiableParameters, *, n: int = 2000, seed: int = 0
) -> dict[str, float]:
    """Max pointwise relative error of theta1'', theta2'', T' over n random states and inputs.

    The relative error of sample k is |mj - f| / max(|f|, 1e-6 max_k |f|) (the floor keeps a
    near-zero reference from dividing by ~0). Returns {"ddtheta1": ., "ddtheta2": ., "dT": .}.
    """
    data = mujoco.MjData(twin.model)
    xs, us = random_states(p, n, seed=seed)
    mj = np.array([_mujoco_derivative(twin, data, x, u) for x, u in zip(xs, us, strict=True)])
    ref = np.array([analytic.f(x, u, p)[[0, 1, 4]] for x, u in zip(xs, us, strict=True)])
    floor = 1e-6 * np.max(np.abs(ref), axis=0)
    rel = np.abs(mj - ref) / np.maximum(np.abs(ref), floor)
    return dict(zip(("ddtheta1", "ddtheta2", "dT"), np.max(rel, axis=0).tolist(), strict=True))


# -- 2. linearization ---------------------------------------------------------------------------
def step_jacobians(model: mujoco.MjModel, data: mujoco.MjData, *, eps: float = FD_EPS) -> tuple[np.ndarray, np.ndarray]:
    """Central differences of one ``mj_step`` at ``data``'s state: A (n, n), B (n, nu).

    MuJoCo's ordering: n = 2 nv + na, (qpos tangent, qvel, act), as ``mjd_transitionFD``. ``data``
    is left as it was.
    """
    nv, na, nu = model.nv, model.na, model.nu
    n = 2 * nv + na
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    saved = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, saved, spec)
    qpos0, ctrl0 = data.qpos.copy(), data.ctrl.copy()

    def next_state(dx: np.ndarray, du: np.ndarray) -> np.ndarray:
        mujoco.mj_setState(model, data, saved, spec)
        mujoco.mj_integratePos(model, data.qpos, dx[:nv], 1.0)
        data.qvel[:] += dx[nv : 2 * nv]
        data.act[:] += dx[2 * nv :]
        data.ctrl[:] = ctrl0 + du
        mujoco.mj_step(model, data)
        out = np.empty(n)
        dq = np.empty(nv)
        mujoco.mj_differentiatePos(model, dq, 1.0, qpos0, data.qpos)
        out[:nv], out[nv : 2 * nv], out[2 * nv :] = dq, data.qvel, data.act
        return out

    A = np.empty((n, n))
    B = np.empty((n, nu))
    zero_x, zero_u = np.zeros(n), np.zeros(nu)
    for i in range(n):
        e = np.zeros(n)
        e[i] = eps
        A[:, i] = (next_state(e, zero_u) - next_state(-e, zero_u)) / (2 * eps)
    for j in range(nu):
        e = np.zeros(nu)
        e[j] = eps
        B[:, j] = (next_state(zero_x, e) - next_state(zero_x, -e)) / (2 * eps)
    mujoco.mj_setState(model, data, saved, spec)
    data.ctrl[:] = ctrl0
    mujoco.mj_forward(model, data)
    return A, B


def validate_step_jacobians(twin: Twin) -> float:
    """Max |A, B| difference of :func:`step_jacobians` vs ``mjd_transitionFD`` (implicitfast copy)."""
    model = copy.deepcopy(twin.model)
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    implicit = Twin(model=model, fixed=twin.fixed, source=twin.source)
    data = mujoco.MjData(model)
    implicit.set_state(data, np.array([0.7, -1.3, 0.4, -2.0, 0.3 * implicit.gain]), u=0.2)
    n = 2 * model.nv + model.na
    A_ref, B_ref = np.zeros((n, n)), np.zeros((n, model.nu))
    mujoco.mjd_transitionFD(model, data, FD_EPS, True, A_ref, B_ref, None, None)
    A, B = step_jacobians(model, data)
    return float(max(np.abs(A - A_ref).max(), np.abs(B - B_ref).max()))


def discrete_linearization(twin: Twin, x0: np.ndarray, u0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo's one-step A (5, 5), B (5, 1) at (x0, u0) in x = (dtheta1, dtheta2, theta1, theta2, T).

    Rows/columns are picked by joint dof address and actuator act address; the act coordinate is
    scaled by km to torque.
    """
    model = twin.model
    data = mujoco.MjData(model)
    twin.set_state(data, np.asarray(x0, dtype=float), u=u0)
    A, B = step_jacobians(model, data)
    nv = model.nv
    act = 2 * nv + int(model.actuator_actadr[twin.actuator_id])
    d1, d2 = (twin.dof_adr(j) for j in twin.joints)
    idx = [nv + d1, nv + d2, d1, d2, act]
    scale = np.array([1.0, 1.0, 1.0, 1.0, twin.gain])
    Ax = A[np.ix_(idx, idx)] * scale[:, None] / scale[None, :]
    Bx = B[idx][:, [twin.actuator_id]] * scale[:, None]
    return Ax, Bx


def _augment(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    n, m = B.shape
    out = np.zeros((n + m, n + m))
    out[:n, :n], out[:n, n:] = A, B
    return out


def rk4_factor(z: np.ndarray) -> np.ndarray:
    """RK4's amplification R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24 (elementwise, or a matrix power series)."""
    if np.ndim(z) == 2:
        z2 = z @ z
        return np.eye(len(z)) + z + z2 / 2 + z2 @ z / 6 + z2 @ z2 / 24
    return 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24


def _match(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Order b to pair with a (least total distance)."""
    cost = np.abs(a[:, None] - b[None, :])
    from scipy.optimize import linear_sum_assignment

    _, cols = linear_sum_assignment(cost)
    return b[cols]


def _sorted(values: np.ndarray) -> np.ndarray:
    return values[np.lexsort((values.imag, values.real))]


def equilibrium_row(twin: Twin | None, p: IdentifiableParameters, name: str) -> EquilibriumRow:
    """Analytic and (if ``twin`` is given) MuJoCo linearization figures at one equilibrium."""
    x0 = analytic.equilibrium_state(name)
    Ac, Bc = analytic.linearize(p, x0)
    eig_c = _sorted(np.linalg.eigvals(Ac).astype(complex))
    row = {
        "name": name,
        "eig_analytic": tuple(eig_c.tolist()),
        "stable_analytic": bool(np.all(eig_c.real < 0)),
        "ctrb_rank": analytic.controllability_rank(Ac, Bc),
        "obsv_rank": analytic.observability_rank(Ac),
    }
    if twin is None:
        return EquilibriumRow(eig_mujoco=(), stable_mujoco=None, ctrb_rank_mujoco=None, obsv_rank_mujoco=None,
                              modal_deviation=None, modal_tolerance=None, modal_passed=None,
                              rk4_map_error=None, **row)
    h = twin.model.opt.timestep
    Ad, Bd = discrete_linearization(twin, x0)
    aug = _augment(Ac, Bc)
    lam, V = np.linalg.eig(aug)
    Vinv = np.linalg.inv(V)
    phi_mj = _augment(Ad, Bd)
    phi_mj[-1, -1] = 1.0
    modal = Vinv @ phi_mj @ V
    import scipy.linalg

    phi_exact = scipy.linalg.expm(aug * h)
    exact = np.diag(Vinv @ phi_exact @ V)
    amp = np.abs(rk4_factor(lam * h) - exact)
    deviation = np.abs(np.diag(modal) - exact)
    tolerance = amp + FD_TOL
    off_diagonal = np.abs(modal - np.diag(np.diag(modal))).max()
    rk4_map = Vinv @ (phi_mj - rk4_factor(aug * h)) @ V
    z = np.linalg.eigvals(Ad).astype(complex)
    eig_mj = _match(eig_c, np.log(z) / h)
    return EquilibriumRow(
        eig_mujoco=tuple(eig_mj.tolist()),
        stable_mujoco=bool(np.all(np.abs(z) < 1)),
        ctrb_rank_mujoco=analytic.controllability_rank(Ad, Bd),
        obsv_rank_mujoco=analytic.observability_rank(Ad),
        modal_deviation=float(deviation.max()),
        modal_tolerance=float(tolerance.max()),
        modal_passed=bool(np.all(deviation <= tolerance) and off_diagonal <= FD_TOL),
        rk4_map_error=float(np.abs(rk4_map).max()),
        A_rel_error=float(np.abs(Ad - phi_exact[:5, :5]).max() / np.abs(phi_exact[:5, :5]).max()),
        B_rel_error=float(np.abs(Bd - phi_exact[:5, 5:]).max() / np.abs(phi_exact[:5, 5:]).max()),
        **row,
    )


def _integrator(model: mujoco.MjModel) -> str:
    return mujoco.mjtIntegrator(model.opt.integrator).name.removeprefix("mjINT_")


def _fast_mode_note(row: EquilibriumRow, h: float) -> str:
    lam = min(row.eig_analytic, key=lambda v: v.real)
    amp = abs(rk4_factor(lam * h) - np.exp(lam * h))
    return (f"fastest mode {lam.real:.1f} rad/s: |R(lh)-e^(lh)| = {amp:.4g}; the deviation equals it "
            "because MuJoCo's map is RK4's R(hA) (next check)")


# -- 3. trajectories ----------------------------------------------------------------------------
def _adc_count(spec: mujoco.MjSpec) -> tuple[float, str]:
    numeric = spec.numeric("sensor_bits")
    if numeric is None:
        return 2 * math.pi / 2**12, "no numeric sensor_bits in the model: a 12-bit sensor assumed"
    return 2 * math.pi / 2 ** float(numeric.data[0]), ""


def trajectory_runs(duration: float = 2.0) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(label, x0 (5,), u (N,)) for the free-motion starts and the chirp, sampled at 5 ms."""
    t = time_grid(duration)
    runs = []
    for q1, q2 in FREE_STARTS:
        runs.append((f"free ({q1:+.3f}, {q2:+.3f})", np.array([0.0, 0.0, q1, q2, 0.0]), np.zeros_like(t)))
    q1, q2 = CHIRP_START
    runs.append((f"chirp ({q1:+.3f}, {q2:+.3f})", np.array([0.0, 0.0, q1, q2, 0.0]), chirp(t, amplitude=0.3)))
    return runs


def _with_timestep(spec: mujoco.MjSpec, timestep: float, source: str) -> Twin:
    copy = spec.copy()
    copy.option.timestep = timestep
    return Twin.from_spec(copy, source=source)


def trajectory_errors(
    spec: mujoco.MjSpec, twin: Twin, p: IdentifiableParameters, *, duration: float = 2.0,
    timesteps: tuple[float, ...] = CONVERGENCE_STEPS, progress: bool = False,
) -> tuple[list[dict], list[dict]]:
    """Max angle errors (rad) of the twin vs the DOP853 analytic solution, and the chirp's convergence."""
    runs = trajectory_runs(duration)
    results, convergence = [], []
    for label, x0, u in runs:
        if progress:
            print(f"crosscheck: reference solution for {label} ...", file=sys.stderr)
        t = np.arange(len(u)) * SAMPLE_PERIOD
        ref = analytic.simulate(p, x0, t, u)
        traj = simulate(twin, x0, u)
        results.append({"run": label, "duration_s": float(t[-1]),
                        "max_angle_error_rad": float(np.abs(traj.y - ref[:, 2:4]).max())})
        if label.startswith("chirp"):
            previous = None
            for h in timesteps:
                err = float(np.abs(simulate(_with_timestep(spec, h, twin.source), x0, u).y - ref[:, 2:4]).max())
                order = None if previous is None else math.log2(previous / err)
                convergence.append({"timestep_s": h, "max_angle_error_rad": err, "observed_order": order})
                previous = err
    return results, convergence


# -- everything ---------------------------------------------------------------------------------
def crosscheck(
    path: str | Path | None = None, *, params: IdentifiableParameters | None = None, n_random: int = 2000,
    duration: float = 2.0, trajectories: bool = True, progress: bool = False,
) -> Report:
    """Run all checks on the MJCF at ``path``.

    ``params`` overrides the analytic side's parameters (default: read from the same MJCF); a test
    uses it to show that a wrong parameter fails. ``trajectories=False`` leaves out part 3.
    """
    spec = load_spec(path)
    source = str(path) if path is not None else "model/rotpend.xml"
    twin = Twin.from_spec(spec, source=source)
    try:
        p = params if params is not None else read_identifiable(spec)
    except (ModelError, ParameterError) as err:
        return _not_rotpend_form(source, twin, str(err))
    effects = unmodelled_effects(twin.model)
    skip = f"skipped: the model has {'; '.join(effects)}, which the analytic model lacks" if effects else ""
    if progress:
        print("crosscheck: instantaneous dynamics ...", file=sys.stderr)
    checks = _instant_checks(twin, p, n_random=n_random, skip=skip)
    if progress:
        print("crosscheck: linearization ...", file=sys.stderr)
    rows = [equilibrium_row(None if effects else twin, p, name) for name in EQUILIBRIA]
    checks += _linear_checks(twin, rows, skip=skip)
    count, count_note = _adc_count(spec)
    traj_tol = TRAJ_FRACTION_OF_COUNT * count
    traj: list[dict] = []
    conv: list[dict] = []
    if effects:
        checks.append(Check("trajectories vs analytic", None, traj_tol, None, skip))
    elif trajectories:
        traj, conv = trajectory_errors(spec, twin, p, duration=duration, progress=progress)
        checks += _trajectory_checks(twin, traj, conv, tol=traj_tol, note=count_note)
    return Report(model=source, timestep=float(twin.model.opt.timestep), integrator=_integrator(twin.model),
                  unmodelled=effects, checks=tuple(checks), equilibria=tuple(rows),
                  trajectories=tuple(traj), convergence=tuple(conv))

def _instant_checks(twin: Twin, p: IdentifiableParameters, *, n_random: int, skip: str) -> list[Check]:
    """Part 1: MuJoCo's accelerations and power against the analytic model's at random states
    (one skipped check when ``skip`` says why)."""
    if skip:
        return [Check("instantaneous (ddtheta1, ddtheta2, dT) max rel error", None, INSTANT_TOL, None, skip)]
    inst = instantaneous_errors(twin, p, n=n_random)
    return [Check(f"instantaneous {key} max rel error ({n_random} states)", value, INSTANT_TOL, value <= INSTANT_TOL)
            for key, value in inst.items()]  # fmt: skip


def _linear_checks(twin: Twin, rows: Sequence[EquilibriumRow], *, skip: str) -> list[Check]:
    """Part 2: the step differencing against mjd_transitionFD, and per equilibrium the modal
    multipliers, the RK4 map, stability and ranks against the analytic linearization."""
    if skip:
        return [Check("linearization vs MuJoCo", None, FD_TOL, None, skip)]
    fd = validate_step_jacobians(twin)
    checks = [Check("step differencing vs mjd_transitionFD (implicitfast copy)", fd, FD_TOL, fd <= FD_TOL)]
    rk4 = twin.model.opt.integrator == int(mujoco.mjtIntegrator.mjINT_RK4)
    not_rk4 = f"skipped: the tolerance is RK4's, the model integrates with {_integrator(twin.model)}"
    for row in rows:
        if rk4:
            checks.append(Check(f"{row.name}: modal multipliers vs e^(lh), per mode <= |R(lh)-e^(lh)| + FD",
                                row.modal_deviation, row.modal_tolerance, row.modal_passed,
                                _fast_mode_note(row, twin.model.opt.timestep)))
            checks.append(Check(f"{row.name}: MuJoCo map vs analytic RK4 map R(hA)", row.rk4_map_error,
                                FD_TOL, row.rk4_map_error <= FD_TOL))
        else:
            checks.append(Check(f"{row.name}: linearization vs analytic", None, FD_TOL, None, not_rk4))
        agree = (
            row.stable_mujoco == row.stable_analytic
            and row.ctrb_rank == row.ctrb_rank_mujoco
            and row.obsv_rank == row.obsv_rank_mujoco
        )
        checks.append(Check(f"{row.name}: stability and ranks agree", 0.0 if agree else 1.0, 0.0, agree))
    return checks


def _trajectory_checks(twin: Twin, traj: Sequence[dict], conv: Sequence[dict], *, tol: float,
                       note: str) -> list[Check]:  # fmt: skip
    """Part 3: each trajectory's largest angle error, and (RK4) the chirp's smallest observed
    convergence order."""
    checks = [Check(f"trajectory {r['run']} max angle error (rad)", r["max_angle_error_rad"], tol,
                    r["max_angle_error_rad"] <= tol, note) for r in traj]  # fmt: skip
    orders = [c["observed_order"] for c in conv if c["observed_order"] is not None]
    if twin.model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4:
        worst = min(orders)
        checks.append(Check("chirp convergence: min observed order (RK4)", worst, ORDER_MIN, worst >= ORDER_MIN))
    return checks



def _not_rotpend_form(source: str, twin: Twin, reason: str) -> Report:
    """The report for a model outside the rotpend form: the analytic model has no parameters for it,
    so every comparison is skipped, once, with the reason."""
    why = f"not the rotpend form the analytic model describes ({reason}; joints {', '.join(twin.joints)})"
    check = Check("analytic comparison (dynamics, linearization, trajectories)", None, INSTANT_TOL, None,
                  f"skipped: the model is {why}")
    return Report(model=source, timestep=float(twin.model.opt.timestep), integrator=_integrator(twin.model),
                  unmodelled=(why,), checks=(check,), equilibria=())


# -- output -------------------------------------------------------------------------------------
def _fmt_number(v: float) -> str:
    return f"{v:+.2f}" if abs(v) >= 0.1 else f"{v:+.3f}"


def _fmt_eig(values: tuple[complex, ...]) -> str:
    parts = []
    for v in values:
        if abs(v.imag) < 1e-9:
            parts.append(_fmt_number(v.real))
        elif v.imag > 0:
            parts.append(f"{_fmt_number(v.real)}±{abs(v.imag):.2f}j")
    return "{" + ", ".join(parts) + "}"


def _linearization_lines(report: Report) -> list[str]:
    lines: list[str] = []
    lines.append("Linearization at the equilibria (continuous-time eigenvalues, rad/s; MuJoCo's from log(z)/h)")
    header = f"{'equilibrium':<10} {'source':<8} {'eigenvalues':<56} {'stable':<6} {'ctrb':>4} {'obsv':>4}"
    lines.append(header)
    lines.append("-" * len(header))
    for r in report.equilibria:
        lines.append(f"{r.name:<10} {'analytic':<8} {_fmt_eig(r.eig_analytic):<56} {'yes' if r.stable_analytic else 'no':<6}"
                     f" {r.ctrb_rank:>4} {r.obsv_rank:>4}")
        if r.eig_mujoco:
            lines.append(f"{'':<10} {'MuJoCo':<8} {_fmt_eig(r.eig_mujoco):<56} "
                         f"{'yes' if r.stable_mujoco else 'no':<6} {r.ctrb_rank_mujoco:>4} {r.obsv_rank_mujoco:>4}")
    rows_mj = [r for r in report.equilibria if r.eig_mujoco]
    if rows_mj:
        fast = min(rows_mj[0].eig_analytic, key=lambda v: v.real).real
        fast_mj = min(rows_mj[0].eig_mujoco, key=lambda v: v.real).real
        lines.append(f"(the discrete map moves the fast pole: {fast:.1f} -> {fast_mj:.1f} rad/s at "
                     f"h = {report.timestep * 1e3:g} ms, {report.integrator}; the 5 ms sampling cannot resolve it)")
    return lines


def format_report(report: Report) -> str:
    lines = [f"crosscheck of {report.model} (timestep {report.timestep * 1e3:g} ms, {report.integrator})"]
    if report.unmodelled and report.equilibria:
        lines.append("NOTE: the model has effects the analytic model lacks: " + "; ".join(report.unmodelled))
        lines.append("      comparisons with MuJoCo are skipped; the analytic linearization is shown alone.")
    lines.append("")
    if report.equilibria:
        lines += _linearization_lines(report)
    if report.trajectories:
        lines.append("")
        lines.append("Trajectories, 5 ms samples, vs DOP853 (rtol 1e-11) of the analytic model")
        for t in report.trajectories:
            lines.append(f"  {t['run']:<28} {t['duration_s']:.2f} s   max angle error {t['max_angle_error_rad']:.2e} rad")
        lines.append("Convergence (chirp run)")
        for c in report.convergence:
            order = "" if c["observed_order"] is None else f"   order {c['observed_order']:.2f}"
            lines.append(f"  h = {c['timestep_s'] * 1e3:6.3f} ms   max angle error {c['max_angle_error_rad']:.2e} rad{order}")
    lines.append("")
    lines.append(f"{'check':<72} {'value':>10} {'tolerance':>10}  result")
    for c in report.checks:
        value = "-" if c.value is None else f"{c.value:.2e}"
        result = "SKIP" if c.passed is None else ("ok" if c.passed else "FAIL")
        lines.append(f"{c.name:<72} {value:>10} {c.tolerance:>10.2e}  {result}")
        if c.note:
            lines.append(f"    {c.note}")
    lines.append("")
    skipped = sum(c.passed is None for c in report.checks)
    verdict = "passed" if report.passed else "FAILED"
    lines.append(f"crosscheck: {verdict}" + (f" ({skipped} checks skipped)" if skipped else ""))
    return "\n".join(lines)


def _complex_list(values: tuple[complex, ...]) -> list[list[float]]:
    return [[v.real, v.imag] for v in values]


def report_dict(report: Report) -> dict:
    """The report as plain JSON types; eigenvalues as [re, im] pairs."""
    out = asdict(report)
    out["passed"] = report.passed
    for row in out["equilibria"]:
        row["eig_analytic"] = _complex_list(row["eig_analytic"])
        row["eig_mujoco"] = _complex_list(row["eig_mujoco"])
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", type=Path, default=None, help="MJCF file (default: model/rotpend.xml)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON instead of the table")


def run(args: argparse.Namespace) -> int:
    report = crosscheck(args.model, progress=not args.json)
    if args.json:
        json.dump(report_dict(report), sys.stdout, indent=2)
        print()
    else:
        print(format_report(report))
    return 0 if report.passed else 1


__all__ = ["Check", "EquilibriumRow", "Report", "crosscheck", "format_report", "report_dict",
           "unmodelled_effects"]
