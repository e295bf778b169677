"""Parameters: exact MJCF round trip, identifiable <-> physical split, refusal of impossible values."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from twin.errors import ParameterError
from twin.model import DEFAULT_MODEL, load_spec
from twin.parameters import (
    IdentifiableParameters,
    PhysicalParameters,
    read_identifiable,
    read_parameters,
    save_model,
    to_xml,
    write_parameters,
)

# Seed Table 4, the values model/rotpend.xml must carry.
TABLE4 = dict(l1=0.0897, m1=0.2, c1=0.01, I1=0.01076, b1=5.33518, m2=0.087972, c2=0.07, I2=0.0001,
              b2=0.00004, km=39.2954, tau_e=0.01)


def test_shipped_model_carries_table4(spec):
    p = read_parameters(spec)
    for name, value in TABLE4.items():
        assert getattr(p, name) == value, name
    assert p.g == 9.81


def _odd_parameters(p: PhysicalParameters) -> PhysicalParameters:
    """Values with all 17 significant digits, so any rounding on the way shows."""
    return dataclasses.replace(
        p, l1=0.089712345678901, m1=0.2012345678901234, c1=-0.0101234567890123, I1=0.010761234567890,
        b1=5.335181234567891, m2=0.087972123456789, c2=0.070123456789012, I2=0.000101234567890123,
        b2=4.0123456789e-5, km=39.29541234567891, tau_e=0.010123456789012,
    )


def test_round_trip_is_exact_through_plain_mujoco(spec, tmp_path):
    wanted = _odd_parameters(read_parameters(spec))
    write_parameters(spec, wanted)
    path = save_model(spec, tmp_path / "written.xml")
    model = mujoco.MjModel.from_xml_path(str(path))  # plain mujoco loads it
    assert model.dof_damping[model.joint("theta1").dofadr[0]] == wanted.b1
    assert model.body("link2").mass[0] == wanted.m2
    assert model.actuator("motor").dynprm[0] == wanted.tau_e
    again = read_parameters(mujoco.MjSpec.from_file(str(path)))
    assert again == wanted  # bit for bit, every field
    assert read_parameters(load_spec(path)).identifiable() == wanted.identifiable()
    assert not (tmp_path / "written.xml.part").exists()


def test_to_xml_leaves_the_spec_setting_alone(spec):
    spec.compiler.savecompiled = True
    text = to_xml(spec)
    assert spec.compiler.savecompiled is True
    assert "5.33518" in text


def test_keyframes_survive_the_round_trip_exactly(spec):
    model = mujoco.MjModel.from_xml_string(to_xml(spec))
    assert model.key("down_down").qpos[0] == -math.pi


def test_identifiable_combinations(spec):
    p = read_parameters(spec)
    q = p.identifiable()
    assert pytest.approx(p.m1 * p.c1**2 + p.m2 * p.l1**2 + p.I1, rel=1e-15) == q.P1
    assert pytest.approx(p.m2 * p.c2**2 + p.I2, rel=1e-15) == q.P2  # c2 squared (NOTES erratum 1)
    assert pytest.approx(p.m2 * p.l1 * p.c2, rel=1e-15) == q.P3
    assert q.g1 == pytest.approx((p.m1 * p.c1 + p.m2 * p.l1) * p.g, rel=1e-15)
    assert q.g2 == pytest.approx(p.m2 * p.c2 * p.g, rel=1e-15)
    assert read_identifiable(spec) == q
    assert list(q.as_dict()) == ["P1", "P2", "P3", "g1", "g2", "b1", "b2", "km", "tau_e"]


def test_split_and_recombine(spec):
    p = read_parameters(spec)
    back = p.identifiable().to_physical(p)
    for name in TABLE4:
        assert getattr(back, name) == pytest.approx(getattr(p, name), rel=1e-12), name
    # a different combination split with the prior's masses reproduces the combination
    q0 = p.identifiable()
    q = dataclasses.replace(q0, P1=q0.P1 * 1.05, P2=q0.P2 * 1.1, P3=q0.P3 * 1.02, g1=q0.g1 * 0.97, g2=q0.g2 * 1.03)
    assert np.allclose(q.to_physical(p).identifiable().vector(), q.vector(), rtol=1e-12, atol=0)


def test_l2_does_not_enter_the_dynamics(spec):
    p = read_parameters(spec)
    assert dataclasses.replace(p, l2=0.5).identifiable() == p.identifiable()


def test_split_refuses_a_negative_inertia(spec):
    p = read_parameters(spec)
    q = dataclasses.replace(p.identifiable(), P2=1e-5)  # less than m2 c2^2
    with pytest.raises(ParameterError, match="I2"):
        q.to_physical(p)


@pytest.mark.parametrize(
    ("name", "value", "why"),
    [
        ("m1", 0.0, "> 0"),
        ("m2", -0.1, "> 0"),
        ("I1", 0.0, "> 0"),
        ("I2", -1e-4, "> 0"),
        ("tau_e", 0.0, "> 0"),
        ("km", -1.0, "> 0"),
        ("b1", -0.1, ">= 0"),
        ("b2", -1e-6, ">= 0"),
        ("c2", math.nan, "finite"),
        ("l1", math.inf, "finite"),
    ],
)
def test_impossible_values_are_refused(spec, name, value, why):
    p = read_parameters(spec)
    with pytest.raises(ParameterError) as err:
        dataclasses.replace(p, **{name: value})
    message = str(err.value)
    assert f"parameter {name} = {value!r}" in message
    assert why in message


def test_zero_damping_is_allowed(spec):
    assert dataclasses.replace(read_parameters(spec), b2=0.0).b2 == 0.0


@pytest.mark.parametrize(("name", "value"), [("P1", 0.0), ("P2", -1.0), ("tau_e", math.nan), ("b1", -2.0)])
def test_identifiable_refuses_impossible_values(spec, name, value):
    q = read_identifiable(spec)
    with pytest.raises(ParameterError, match=f"parameter {name} = "):
        dataclasses.replace(q, **{name: value})
    assert isinstance(q, IdentifiableParameters)


@pytest.mark.parametrize(
    ("edit", "name"),
    [
        (lambda s: setattr(s.joint("theta1"), "damping", [-1.0, 0.0, 0.0]), "b1"),
        (lambda s: setattr(s.actuator("motor"), "dynprm", [0.0] * 10), "tau_e"),
        (lambda s: setattr(s.body("link1"), "mass", math.nan), "m1"),
    ],
)
def test_reading_a_model_with_impossible_values_is_refused(spec, edit, name):
    edit(spec)
    with pytest.raises(ParameterError, match=f"parameter {name} = "):
        read_parameters(spec)


def test_default_model_path_exists():
    assert DEFAULT_MODEL.is_file()
