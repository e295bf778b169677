"""The angle-sensor chain of the rig (seed §2.2): angle -> wrapped voltage -> calibrated angle.

Physical sensor, per joint (:class:`SensorChain`, read from the MJCF custom numerics)::

    phi = theta mod 2 pi                       wrapped angle in [0, 2 pi)
    phi = lo            if lo <= phi < hi      dead zone: the reading is clamped at its lower edge
    v   = (gamma0 + gamma1 phi) mod vmax       affine map, wrapped into [0, vmax) V
    v   = clip(v + noise, 0, vmax)             Gaussian noise (std ``noise`` V), ADC input range
    v   = round(v / lsb) lsb                   ADC with lsb = vmax / 2**bits (if ``bits``)

What a controller (or a dataset) sees is the calibrated, unwrapped angle: a two-point calibration
(:func:`calibrate`, readings at theta = 0 and theta = pi) gives (gamma0, gamma1), the inverse map
gives one angle per voltage period vmax / |gamma1| (about 2 pi), and :class:`Unwrapper` picks the
branch nearest the previous sample (the first one nearest ``initial``). Inside the dead zone the
calibrated angle sticks at ``lo``; the seed chose not to "stretch" the map over it.

The ideal sensor is the identity (the default for runs); the chain is used for "realistic" runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from twin.errors import ModelError, ParameterError, show

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class SensorChain:
    """One angle sensor: v = gamma0 + gamma1 * theta (V, V/rad) wrapped into [0, vmax) V.

    ``deadzone`` is (lo, hi) in rad of the wrapped angle in [0, 2 pi), or None; ``noise`` is the
    voltage noise standard deviation in V; ``bits`` the ADC resolution over [0, vmax], or None.
    """

    gamma0: float
    gamma1: float
    vmax: float = 4.9
    deadzone: tuple[float, float] | None = None
    noise: float = 0.0
    bits: int | None = None

    def __post_init__(self) -> None:
        for name in ("gamma0", "gamma1", "vmax", "noise"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ParameterError(f"sensor {name} = {show(value)}: must be a finite number")
        if self.vmax <= 0:
            raise ParameterError(f"sensor vmax = {show(self.vmax)}: must be > 0 V")
        if self.gamma1 == 0:
            raise ParameterError("sensor gamma1 = 0: the voltage must change with the angle")
        if abs(self.gamma1) * TWO_PI > self.vmax * (1 + 1e-6):
            raise ParameterError(
                f"sensor gamma1 = {show(self.gamma1)} V/rad: one turn spans {abs(self.gamma1) * TWO_PI:.4g} V, "
                f"more than vmax = {self.vmax} V"
            )
        if not 0 <= self.gamma0 < self.vmax:
            raise ParameterError(f"sensor gamma0 = {show(self.gamma0)}: must be in [0, vmax = {self.vmax}) V")
        if self.noise < 0:
            raise ParameterError(f"sensor noise = {show(self.noise)}: must be >= 0 V")
        if self.deadzone is not None:
            lo, hi = self.deadzone
            if not (0 <= lo < hi <= TWO_PI):
                raise ParameterError(f"sensor deadzone = {show(self.deadzone)}: need 0 <= lo < hi <= 2 pi rad")
        if self.bits is not None and (not isinstance(self.bits, int) or not 1 <= self.bits <= 32):
            raise ParameterError(f"sensor bits = {show(self.bits)}: must be an integer in 1..32 or None")

    @property
    def lsb(self) -> float | None:
        """One ADC count in V, or None without quantization."""
        return None if self.bits is None else self.vmax / 2**self.bits

    @property
    def period(self) -> float:
        """Angle span of one voltage period, rad (2 pi when gamma1 = vmax / 2 pi)."""
        return self.vmax / abs(self.gamma1)


def _numeric(model: mujoco.MjModel, name: str, size: int) -> np.ndarray:
    try:
        data = np.asarray(model.numeric(name).data, dtype=float)
    except KeyError:
        raise ModelError(f"model has no custom numeric {name!r} (sensor chain)") from None
    if data.size < size:
        raise ModelError(f"custom numeric {name!r} has {data.size} values, expected {size}")
    return data[:size]


def sensor_chain_from_model(model: mujoco.MjModel, joint: str) -> SensorChain:
    """The chain of the sensor on ``joint`` (theta1 or theta2) from the MJCF custom numerics.

    Reads sensor_<joint>_gamma "gamma0 gamma1", sensor_<joint>_deadzone "lo hi" (optional: no
    dead zone if absent), sensor_vmax, sensor_noise and sensor_bits (optional; 0 = no ADC).
    """
    gamma0, gamma1 = _numeric(model, f"sensor_{joint}_gamma", 2)
    vmax = float(_numeric(model, "sensor_vmax", 1)[0])
    try:
        lo, hi = _numeric(model, f"sensor_{joint}_deadzone", 2)
        deadzone: tuple[float, float] | None = (float(lo), float(hi))
    except ModelError:
        deadzone = None
    try:
        noise = float(_numeric(model, "sensor_noise", 1)[0])
    except ModelError:
        noise = 0.0
    try:
        bits_value = float(_numeric(model, "sensor_bits", 1)[0])
    except ModelError:
        bits_value = 0.0
    if bits_value != round(bits_value):
        raise ModelError(f"custom numeric 'sensor_bits' = {bits_value}: must be an integer")
    bits = int(bits_value) if bits_value > 0 else None
    try:
        return SensorChain(
            gamma0=float(gamma0), gamma1=float(gamma1), vmax=vmax, deadzone=deadzone, noise=noise, bits=bits
        )
    except ValueError as err:
        raise ModelError(f"sensor chain of {joint}: {err}") from None


def voltage(chain: SensorChain, theta: np.ndarray, *, rng: np.random.Generator | None = None) -> np.ndarray:
    """Raw sensor voltage (V) for angles ``theta`` (rad), same shape; noise only if ``rng`` is given."""
    theta = np.asarray(theta, dtype=float)
    phi = np.mod(theta, TWO_PI)
    if chain.deadzone is not None:
        lo, hi = chain.deadzone
        phi = np.where((phi >= lo) & (phi < hi), lo, phi)
    v = np.mod(chain.gamma0 + chain.gamma1 * phi, chain.vmax)
    if rng is not None and chain.noise > 0:
        v = v + rng.normal(0.0, chain.noise, size=v.shape)
    v = np.clip(v, 0.0, chain.vmax)
    if chain.lsb is not None:
        top = 2**chain.bits - 1  # type: ignore[operator]
        v = np.clip(np.round(v / chain.lsb), 0, top) * chain.lsb
    return v


def calibrate(v_at_0: float, v_at_pi: float, *, vmax: float, direction: int = 1) -> tuple[float, float]:
    """Two-point calibration (gamma0 V, gamma1 V/rad) from readings at theta = 0 and theta = pi.

    The two readings may straddle the voltage wrap; the difference is taken modulo vmax. When one
    turn spans the whole range the change over pi is vmax / 2 either way, so the sign cannot be
    read off the two numbers: ``direction`` (+1: voltage rises with theta, the rig's sensors; -1:
    falls) chooses it.
    """
    if direction not in (1, -1):
        raise ParameterError(f"calibration direction = {show(direction)}: must be +1 or -1")
    for name, value in (("v_at_0", v_at_0), ("v_at_pi", v_at_pi)):
        if not math.isfinite(value) or not 0 <= value <= vmax:
            raise ParameterError(f"calibration reading {name} = {show(value)}: must be in [0, {vmax}] V")
    rise = (v_at_pi - v_at_0) % vmax if direction == 1 else -((v_at_0 - v_at_pi) % vmax)
    if rise == 0:
        raise ParameterError("calibration readings at 0 and pi are equal: the sensor does not respond")
    return float(v_at_0), float(rise / math.pi)


class Unwrapper:
    """Online inverse of the calibrated map: one voltage in, one continuous angle (rad) out.

    theta = (v - gamma0) / gamma1 + k P with P = vmax / |gamma1| and k chosen so that theta is the
    branch nearest the previous output (nearest ``initial`` for the first sample).
    """

    def __init__(self, gamma0: float, gamma1: float, *, vmax: float, initial: float) -> None:
        if gamma1 == 0 or not math.isfinite(gamma1):
            raise ParameterError(f"calibration gamma1 = {show(gamma1)}: must be finite and non-zero")
        self.gamma0 = float(gamma0)
        self.gamma1 = float(gamma1)
        self.period = float(vmax) / abs(self.gamma1)
        self._initial = float(initial)
        self._previous = float(initial)

    def reset(self, initial: float | None = None) -> None:
        if initial is not None:
            self._initial = float(initial)
        self._previous = self._initial

    def update(self, v: float) -> float:
        raw = (float(v) - self.gamma0) / self.gamma1
        theta = raw + self.period * round((self._previous - raw) / self.period)
        self._previous = theta
        return theta


def angles_from_voltage(
    v: np.ndarray, gamma0: float, gamma1: float, *, vmax: float, initial: float
) -> np.ndarray:
    """Calibrated, unwrapped angles (rad) from voltages ``v`` (N,) V: the vectorized :class:`Unwrapper`."""
    v = np.asarray(v, dtype=float)
    if v.ndim != 1:
        raise ValueError(f"voltages must have shape (N,), got {v.shape}")
    if v.size == 0:
        return v.copy()
    if gamma1 == 0 or not math.isfinite(gamma1):
        raise ParameterError(f"calibration gamma1 = {show(gamma1)}: must be finite and non-zero")
    period = vmax / abs(gamma1)
    raw = (v - gamma0) / gamma1
    step = np.diff(raw, prepend=float(initial))
    step -= period * np.round(step / period)
    return float(initial) + np.cumsum(step)


def calibrate_chain(chain: SensorChain, *, rng: np.random.Generator | None = None) -> tuple[float, float]:
    """Calibrate a chain the way the lab did: read it at theta = 0 and theta = pi (noisy if rng)."""
    v0, vpi = voltage(chain, np.array([0.0, math.pi]), rng=rng)
    return calibrate(float(v0), float(vpi), vmax=chain.vmax, direction=1 if chain.gamma1 > 0 else -1)


def measure(
    chain: SensorChain,
    theta: np.ndarray,
    *,
    rng: np.random.Generator | None = None,
    initial: float,
    calibration: tuple[float, float] | None = None,
) -> np.ndarray:
    """What a controller or dataset sees for true angles ``theta`` (N,) rad: voltage, then calibrated angle.

    ``calibration`` is (gamma0, gamma1); by default the chain is calibrated by :func:`calibrate_chain`
    with the same ``rng`` (so a noisy chain also gets a slightly wrong calibration, as on the rig).
    ``initial`` (rad) picks the branch of the first sample: the pose the run is known to start in.
    """
    theta = np.asarray(theta, dtype=float)
    gamma0, gamma1 = calibration if calibration is not None else calibrate_chain(chain, rng=rng)
    v = voltage(chain, theta, rng=rng)
    return angles_from_voltage(v, gamma0, gamma1, vmax=chain.vmax, initial=initial)
