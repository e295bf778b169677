"""The analytic model: the seed's stability claims, NOTES' eigenvalue oracles, energy balance."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from twin import analytic
from twin.model import EQUILIBRIA, load_spec
from twin.parameters import read_identifiable

# NOTES "Facts measured with the Table 4 parameters": continuous-time eigenvalues, as printed.
ORACLE = {
    "up_up": ["-488.9", "+10.63", "-10.70", "+0.02", "-100"],
    "down_down": ["-488.9", "-0.04+10.67j", "-0.04-10.67j", "-0.02", "-100"],
}
ORACLE_CONTAINS = {"up_down": "+0.02", "down_up": "+10.63"}


@pytest.fixture(scope="module")
def p():
    return read_identifiable(load_spec())


def _eigenvalues(p, name):
    A, _ = analytic.linearize(p, analytic.equilibrium_state(name))
    return np.linalg.eigvals(A)


def _matches_printed(value: complex, printed: str) -> bool:
    """value rounds to ``printed`` at the printed number of decimals (real and imaginary parts)."""
    target = complex(printed.replace("+-", "-"))
    parts = printed.rstrip("j").replace("+", " +").replace("-", " -").split()
    decimals = [len(s.split(".")[1]) if "." in s else 0 for s in parts]
    half = [0.5 * 10.0 ** -d + 1e-12 for d in decimals]
    ok_real = abs(value.real - target.real) <= half[0]
    ok_imag = abs(value.imag - target.imag) <= (half[1] if len(half) > 1 else 1e-9)
    return ok_real and ok_imag


@pytest.mark.parametrize("name", sorted(ORACLE))
def test_eigenvalues_match_notes(p, name):
    eig = list(_eigenvalues(p, name))
    for printed in ORACLE[name]:
        hit = [v for v in eig if _matches_printed(v, printed)]
        assert len(hit) == 1, f"{name}: no eigenvalue rounds to {printed}: {np.round(eig, 4)}"
        eig.remove(hit[0])


@pytest.mark.parametrize("name", sorted(ORACLE_CONTAINS))
def test_eigenvalue_named_in_notes(p, name):
    assert any(_matches_printed(v, ORACLE_CONTAINS[name]) for v in _eigenvalues(p, name))


def test_only_down_down_is_stable(p):
    stable = {name: bool(np.all(_eigenvalues(p, name).real < 0)) for name in EQUILIBRIA}
    assert stable == {"up_up": False, "up_down": False, "down_up": False, "down_down": True}


@pytest.mark.parametrize("name", sorted(EQUILIBRIA))
def test_all_equilibria_controllable_and_observable(p, name):
    A, B = analytic.linearize(p, analytic.equilibrium_state(name))
    assert analytic.controllability_rank(A, B) == 5
    assert analytic.observability_rank(A) == 5


def test_rank_tests_can_fail(p):
    A, B = analytic.linearize(p, analytic.equilibrium_state("up_up"))
    assert analytic.controllability_rank(A, np.zeros_like(B)) == 0
    C_theta2_only = np.array([[0.0, 0.0, 0.0, 1.0, 0.0]])
    assert analytic.observability_rank(A, C_theta2_only) == 5  # link 2 sees link 1 through the coupling
    A_decoupled = A.copy()
    A_decoupled[:, 4] = 0.0  # the torque state no longer acts: it cannot be seen in the angles
    assert analytic.observability_rank(A_decoupled) == 4


@pytest.mark.parametrize("name", sorted(EQUILIBRIA))
def test_equilibria_are_rest_points(p, name):
    assert np.abs(analytic.f(analytic.equilibrium_state(name), 0.0, p)).max() < 1e-12


def test_motor_row(p):
    A, B = analytic.linearize(p, np.array([0.3, -0.2, 0.5, 1.0, 2.0]), 0.4)
    assert A[4, 4] == pytest.approx(-1 / p.tau_e, rel=1e-9)
    assert B[4, 0] == pytest.approx(p.km / p.tau_e, rel=1e-9)
    assert np.allclose(A[2:4, :], np.eye(5)[0:2], atol=1e-9)


def test_mass_matrix_symmetric_positive_definite(p):
    for theta2 in np.linspace(-math.pi, math.pi, 13):
        M = analytic.mass_matrix(p, theta2)
        assert M[0, 1] == M[1, 0]
        assert np.all(np.linalg.eigvalsh(M) > 0)


def _energy(p, x):
    M = analytic.mass_matrix(p, x[3])
    w = x[:2]
    return 0.5 * w @ M @ w + p.g1 * math.cos(x[2]) + p.g2 * math.cos(x[2] + x[3])


def test_energy_is_conserved_without_damping(p):
    """Equations (6)-(9) with b1 = b2 = 0 and no torque conserve kinetic + potential energy."""
    undamped = dataclasses.replace(p, b1=0.0, b2=0.0)
    t = np.arange(101) * 0.005
    x = analytic.simulate(undamped, np.array([2.0, -3.0, -2.0, 1.0, 0.0]), t, np.zeros_like(t))
    energy = np.array([_energy(p, row) for row in x])
    assert np.ptp(energy) < 1e-9 * np.abs(energy).max()
    damped = analytic.simulate(p, np.array([2.0, -3.0, -2.0, 1.0, 0.0]), t, np.zeros_like(t))
    assert _energy(p, damped[-1]) < energy[0] - 1e-3  # damping does remove energy: the test can fail
