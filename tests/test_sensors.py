"""Sensor chain: wrap, dead zone, noise, quantization, two-point calibration and unwrapping."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from twin.errors import ModelError
from twin.model import DEFAULT_MODEL, load_spec
from twin.sensors import (
    SensorChain,
    Unwrapper,
    angles_from_voltage,
    calibrate,
    calibrate_chain,
    measure,
    sensor_chain_from_model,
    voltage,
)

VMAX = 4.9
GAMMA1 = VMAX / (2 * math.pi)


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(DEFAULT_MODEL))


def test_chain_read_from_mjcf_by_name(model: mujoco.MjModel) -> None:
    chain = sensor_chain_from_model(model, "theta1")
    assert chain.gamma0 == pytest.approx(model.numeric("sensor_theta1_gamma").data[0])
    assert chain.gamma1 == pytest.approx(model.numeric("sensor_theta1_gamma").data[1])
    assert chain.vmax == pytest.approx(model.numeric("sensor_vmax").data[0])
    assert chain.deadzone == pytest.approx(tuple(model.numeric("sensor_theta1_deadzone").data))
    assert chain.bits == int(model.numeric("sensor_bits").data[0])
    # seed 2.2: the dead zone is [0.47 pi, 0.58 pi]
    assert chain.deadzone == pytest.approx((0.47 * math.pi, 0.58 * math.pi), abs=1e-6)


def test_missing_numeric_is_a_model_error() -> None:
    spec = load_spec()
    spec.delete(spec.numeric("sensor_theta2_gamma"))
    with pytest.raises(ModelError, match="sensor_theta2_gamma"):
        sensor_chain_from_model(spec.compile(), "theta2")


@pytest.mark.parametrize(
    "kwargs",
    [
        {"gamma1": 0.0},
        {"gamma1": 1.0},  # one turn would span 6.3 V > vmax
        {"gamma0": 5.0},
        {"noise": -1e-3},
        {"deadzone": (2.0, 1.0)},
        {"bits": 0},
        {"vmax": float("nan")},
    ],
)
def test_invalid_chain_rejected(kwargs: dict) -> None:
    base = {"gamma0": 1.0, "gamma1": GAMMA1, "vmax": VMAX}
    base.update(kwargs)
    with pytest.raises(ValueError):
        SensorChain(**base)


def test_voltage_wraps_in_range_and_is_periodic() -> None:
    chain = SensorChain(gamma0=3.479, gamma1=GAMMA1, vmax=VMAX)
    theta = np.linspace(-20, 20, 4001)
    v = voltage(chain, theta)
    assert np.all((v >= 0) & (v < VMAX))
    np.testing.assert_allclose(voltage(chain, theta + 2 * math.pi), v, atol=1e-12)
    # one wrap per turn: the voltage drops by ~vmax once every 2 pi
    drops = np.sum(np.diff(v) < -VMAX / 2)
    assert drops == pytest.approx(40 / (2 * math.pi), abs=1)


def test_dead_zone_clamps_to_lower_edge(model: mujoco.MjModel) -> None:
    chain = sensor_chain_from_model(model, "theta1")
    lo, hi = chain.deadzone
    inside = np.linspace(lo, hi - 1e-9, 50)
    v_in = voltage(SensorChain(chain.gamma0, chain.gamma1, chain.vmax, chain.deadzone), inside)
    assert np.ptp(v_in) == 0.0
    assert v_in[0] == pytest.approx((chain.gamma0 + chain.gamma1 * lo) % chain.vmax)
    # the same band one turn away is clamped too (dead zone of the *wrapped* angle)
    v_turn = voltage(SensorChain(chain.gamma0, chain.gamma1, chain.vmax, chain.deadzone), inside - 2 * math.pi)
    np.testing.assert_allclose(v_turn, v_in, atol=1e-12)


def test_quantization_to_adc_counts() -> None:
    chain = SensorChain(gamma0=1.0, gamma1=GAMMA1, vmax=VMAX, bits=12)
    v = voltage(chain, np.linspace(-3, 3, 999))
    counts = v / chain.lsb
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)
    exact = voltage(SensorChain(gamma0=1.0, gamma1=GAMMA1, vmax=VMAX), np.linspace(-3, 3, 999))
    # round-to-nearest: at most half a count, away from the wrap point where v may jump by vmax
    err = np.abs(v - exact)
    err = np.minimum(err, VMAX - err)
    assert err.max() <= chain.lsb / 2 + 1e-12


def test_noise_statistics() -> None:
    chain = SensorChain(gamma0=1.0, gamma1=GAMMA1, vmax=VMAX, noise=0.01)
    theta = np.full(20000, 1.0)
    v = voltage(chain, theta, rng=np.random.default_rng(3))
    # std of a 20000-sample estimate is known to ~0.5 %; 5 % is far outside chance
    assert np.std(v) == pytest.approx(0.01, rel=0.05)
    np.testing.assert_array_equal(voltage(chain, theta), voltage(chain, theta, rng=None))


def test_calibration_handles_the_wrap() -> None:
    for gamma0 in (0.2, 2.0, 3.479, 4.8):
        chain = SensorChain(gamma0=gamma0, gamma1=GAMMA1, vmax=VMAX)
        v0, vpi = voltage(chain, np.array([0.0, math.pi]))
        g0, g1 = calibrate(float(v0), float(vpi), vmax=VMAX)
        assert g0 == pytest.approx(gamma0, abs=1e-12)
        assert g1 == pytest.approx(GAMMA1, rel=1e-12)
    falling = SensorChain(gamma0=2.0, gamma1=-GAMMA1, vmax=VMAX)
    assert calibrate_chain(falling)[1] == pytest.approx(-GAMMA1, rel=1e-12)
    with pytest.raises(ValueError, match="v_at_pi"):
        calibrate(1.0, 7.0, vmax=VMAX)


def test_round_trip_unwraps_several_turns(model: mujoco.MjModel) -> None:
    chain = sensor_chain_from_model(model, "theta2")
    ideal = SensorChain(chain.gamma0, chain.gamma1, chain.vmax)
    t = np.linspace(0, 10, 5001)
    theta = -math.pi + 3.0 * np.sin(1.3 * t) + 0.8 * t  # several wraps, both directions
    est = measure(ideal, theta, initial=-math.pi)
    # the MJCF rounds gamma1 to 6 digits, so one voltage period is not exactly 2 pi: the inverse is
    # off by at most that mismatch (1.8e-6 rad for 0.779859 V/rad)
    mismatch = abs(2 * math.pi - ideal.period)
    np.testing.assert_allclose(est, theta, atol=mismatch + 1e-9)
    exact = SensorChain(chain.gamma0, GAMMA1, chain.vmax)
    np.testing.assert_allclose(measure(exact, theta, initial=-math.pi), theta, atol=1e-9)
    # the online unwrapper agrees sample by sample with the vectorized one
    g0, g1 = calibrate_chain(ideal)
    online = Unwrapper(g0, g1, vmax=ideal.vmax, initial=-math.pi)
    v = voltage(ideal, theta)
    np.testing.assert_allclose([online.update(x) for x in v], est, atol=1e-12)


def test_initial_picks_the_branch() -> None:
    chain = SensorChain(gamma0=3.479, gamma1=GAMMA1, vmax=VMAX)
    theta = np.full(5, -math.pi + 0.1)
    v = voltage(chain, theta)
    assert angles_from_voltage(v, chain.gamma0, chain.gamma1, vmax=VMAX, initial=-math.pi)[0] == pytest.approx(
        -math.pi + 0.1
    )
    assert angles_from_voltage(v, chain.gamma0, chain.gamma1, vmax=VMAX, initial=math.pi)[0] == pytest.approx(
        math.pi + 0.1
    )


def test_realistic_chain_error_bounded_outside_dead_zone(model: mujoco.MjModel) -> None:
    chain = sensor_chain_from_model(model, "theta1")
    rng = np.random.default_rng(0)
    t = np.linspace(0, 5, 1001)
    theta = 0.3 * np.sin(2 * t)  # around up: far from the dead zone at ~pi/2
    est = measure(chain, theta, rng=rng, initial=0.0)
    # one count (1.5e-3 rad) plus a calibration error of a few noise sigmas times |theta|/pi
    per_rad = chain.noise / chain.gamma1
    bound = chain.lsb / chain.gamma1 + 5 * per_rad * 3
    assert np.max(np.abs(est - theta)) < bound
    # inside the dead zone the reading sticks at its lower edge
    lo, hi = chain.deadzone
    stuck = measure(chain, np.linspace(lo + 0.01, hi - 0.01, 20), initial=1.5)
    assert np.ptp(stuck) == 0.0
    assert stuck[0] == pytest.approx(lo, abs=chain.lsb / chain.gamma1)
