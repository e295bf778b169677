"""Tests of identification/arx.py: least-squares MIMO ARX, its poles and simulation, ``rotpend arx``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from identification.arx import (
    ArxOrders,
    arx_poles,
    estimate_arx,
    predict_one_step,
    select_orders,
    simulate_arx,
)
from identification.dataset import write_dataset
from identification.experiments import Experiment
from identification.lab import make_lab_dataset
from identification.metrics import fit_percent
from twin.cli import main

H = 0.005
# A known stable 2-output, 1-input ARX(2, 2, 1): A(q) y = B(q) u + e (MATLAB convention).
A_TRUE = np.array(
    [
        [[-1.50, 0.20], [0.10, -1.30]],  # A_1
        [[0.60, -0.05], [-0.02, 0.45]],  # A_2
    ]
)
B_TRUE = np.array([[[0.8], [-0.5]], [[0.3], [0.2]]])  # B_1, B_2 (nk = 1)
ORDERS = ArxOrders(2, 2, 1)


def _generate(A: np.ndarray, B: np.ndarray, nk: int, u: np.ndarray, e: np.ndarray) -> np.ndarray:
    """y from the ARX difference equation, zero initial conditions (independent of arx.py)."""
    n, ny = e.shape
    y = np.zeros((n, ny))
    for t in range(n):
        acc = e[t].copy()
        for i in range(len(A)):
            if t - 1 - i >= 0:
                acc -= A[i] @ y[t - 1 - i]
        for j in range(len(B)):
            if t - nk - j >= 0:
                acc += B[j] @ u[t - nk - j]
        y[t] = acc
    return y


def _data(n: int, noise: float, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((n, 1))
    e = noise * rng.standard_normal((n, 2))
    return u, _generate(A_TRUE, B_TRUE, 1, u, e)


def test_true_system_is_stable_and_poles_are_roots_of_det_A():
    model = estimate_arx(*_data(500, 0.0), orders=ORDERS, h=H)
    # det A(z) z^-2 ... : det(z^2 I + A1 z + A2), a quartic, by polynomial arithmetic
    a = [[np.array([1.0 if i == j else 0.0, A_TRUE[0][i, j], A_TRUE[1][i, j]]) for j in range(2)] for i in range(2)]
    det = np.polysub(np.polymul(a[0][0], a[1][1]), np.polymul(a[0][1], a[1][0]))
    roots = np.sort_complex(np.roots(det))
    assert np.allclose(np.sort_complex(arx_poles(model)), roots, atol=1e-9)
    assert np.max(np.abs(roots)) < 1.0


def test_noise_free_data_recover_the_coefficients_exactly():
    u, y = _data(600, 0.0)
    model = estimate_arx(u, y, orders=ORDERS, h=H)
    # exact data, a full-rank regressor (white input, cond ~ 10): only rounding remains
    assert np.max(np.abs(model.A - A_TRUE)) < 1e-10
    assert np.max(np.abs(model.B - B_TRUE)) < 1e-10
    assert np.max(np.abs(model.noise)) < 1e-20
    n0 = ORDERS.start
    sim = simulate_arx(model, u, y[:n0])
    assert sim.diverged_at is None
    assert np.max(np.abs(sim.y - y)) < 1e-9
    pred = predict_one_step(model, u, y)
    assert np.all(np.isnan(pred[:n0]))
    for k in range(2):
        assert fit_percent(y[n0:, k], pred[n0:, k]) == pytest.approx(100.0, abs=1e-8)


def test_noisy_data_recover_the_coefficients_within_their_standard_error():
    sigma = 0.05
    u, y = _data(4000, sigma, seed=2)
    model = estimate_arx(u, y, orders=ORDERS, h=H)
    # Equation error e white with variance sigma^2 per output: the LS estimate of each output's
    # coefficients is unbiased with covariance sigma^2 (Phi^T Phi)^-1 (same Phi for both outputs).
    n0 = ORDERS.start
    phi = np.hstack([y[n0 - 1 : -1], y[n0 - 2 : -2], u[n0 - 1 : -1], u[n0 - 2 : -2]])
    sd = sigma * np.sqrt(np.diag(np.linalg.inv(phi.T @ phi)))
    theta_hat = np.vstack([-model.A[0].T, -model.A[1].T, model.B[0].T, model.B[1].T])
    theta_true = np.vstack([-A_TRUE[0].T, -A_TRUE[1].T, B_TRUE[0].T, B_TRUE[1].T])
    z = np.abs(theta_hat - theta_true) / sd[:, None]
    assert np.max(z) < 4.5  # 12 coefficients: P(any |z| > 4.5) ~ 1e-4
    assert np.max(z) > 0.0  # the noise does move the estimate
    # residual covariance: diagonal ~ sigma^2 (relative sd sqrt(2/N) ~ 2%), off-diagonal ~ 0
    assert np.diag(model.noise) == pytest.approx(sigma**2, rel=5 * np.sqrt(2 / len(u)))
    assert abs(model.noise[0, 1]) < 5 * sigma**2 / np.sqrt(len(u))


def test_aic_prefers_the_true_order_to_underfitted_ones():
    u, y = _data(3000, 0.05, seed=3)
    best, table = select_orders(u, y, h=H)
    scores = {o.as_tuple(): v for o, v in table}
    assert len(table) == 32
    assert best.na >= 2 and best.nb >= 2 and best.nk == 1
    for under in [(1, 2, 1), (2, 1, 1), (2, 2, 2), (1, 1, 1)]:
        assert scores[(2, 2, 1)] < scores[under]


def test_unstable_model_is_flagged_and_its_simulation_stopped():
    A = np.array([[[-2.0, 0.0], [0.0, -1.2]], [[0.99, 0.0], [0.0, 0.35]]])  # z = 1.1, 0.9; 0.7, 0.5
    rng = np.random.default_rng(4)
    u = rng.standard_normal((400, 1))
    y = _generate(A, B_TRUE, 1, u, np.zeros((400, 2)))
    model = estimate_arx(u, y, orders=ORDERS, h=H)
    assert np.max(np.abs(arx_poles(model))) == pytest.approx(1.1, abs=1e-8)
    sim = simulate_arx(model, u, y[:2], bound=1e3)
    assert sim.diverged_at is not None
    # the pole at 1.1 grows y from O(1) past the bound 1e3 in about ln(1e3) / ln(1.1) = 72 of the 400 samples
    assert sim.diverged_at < len(u) // 2
    assert np.all(np.isnan(sim.y[sim.diverged_at :]))


@pytest.mark.parametrize(
    ("na", "nb", "nk", "what"), [(-1, 2, 1, "na"), (2, 0, 1, "nb"), (2, 2, -1, "nk"), (2.5, 2, 1, "na")]
)
def test_orders_refuse_bad_values(na, nb, nk, what):
    with pytest.raises(ValueError, match=what):
        ArxOrders(na, nb, nk)


def test_too_short_data_are_refused():
    u, y = _data(8, 0.0)
    with pytest.raises(ValueError, match="cannot determine"):
        estimate_arx(u, y, orders=ArxOrders(2, 2, 1), h=H)  # 6 equations, 6 coefficients


# -- the command on a virtual-lab dataset -------------------------------------------------------


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> str:
    return str(make_lab_dataset(tmp_path_factory.mktemp("arx") / "lab", seed=0))


def test_arx_command_prints_fit_percent_for_both_outputs(lab, tmp_path, capsys):
    png = tmp_path / "arx.png"
    assert main(["arx", lab, "--json", "--plot", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert png.stat().st_size > 10_000
    assert out["orders"] == {"na": 2, "nb": 2, "nk": 1}
    for section in (out["full_record"], out["validation"]):
        for key in ("arx_one_step_prediction", "arx_simulation", "white_box_simulation"):
            assert set(section[key]) == {"theta1", "theta2"}
        for name in ("theta1", "theta2"):
            # The record wanders ~10 mrad rms under sensor noise of ~1.5 mrad (1 mV / 0.78 V/rad plus
            # 12-bit steps): a one-step predictor's error is of the order of that noise, so its fit% is
            # far above 50 % (and below 100 %, the noise being unpredictable).
            assert 50.0 < section["arx_one_step_prediction"][name] < 100.0
            assert section["white_box_simulation"][name] < 100.0
    stab = out["stability"]
    assert stab["stable"] == (stab["max_abs_pole"] < 1.0)
    assert len(stab["poles_z"]) == 4
    # the white box at up-up has the seed's +10.6 rad/s pole (NOTES oracle, nominal twin)
    assert max(p[0] for p in out["white_box_linearized_poles_rad_s"]) == pytest.approx(10.63, abs=0.05)
    assert out["seed_reference_fit_percent"] == {"theta1": 57.02, "theta2": 67.66}

    assert main(["arx", lab]) == 0
    text = capsys.readouterr().out
    for label in ("ARX one-step-ahead prediction", "ARX simulation", "white box", "seed §4"):
        line = next(ln for ln in text.splitlines() if label in ln)
        assert len(line.split()) >= 2
    assert "theta1" in text and "theta2" in text
    assert "STABLE" in text  # the verdict is printed either way (STABLE / UNSTABLE)


def test_arx_command_unknown_experiment_is_a_one_line_error(lab, capsys):
    assert main(["arx", lab, "--experiment", "swing_01"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "swing_01" in err[0] and "closed_loop_01" in err[0]


def test_dataset_without_closed_loop_record_is_a_one_line_error(tmp_path, capsys):
    t = np.arange(200) * H
    swing = Experiment(
        name="swing_01", kind="free_swing", t=t, u=np.zeros((200, 1)),
        y=np.column_stack([np.full(200, -np.pi), 0.5 * np.cos(10 * t)]), fixed={"theta1": -np.pi},
    )  # fmt: skip
    folder = write_dataset(tmp_path / "open_only", [swing])
    assert main(["arx", str(folder)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "open_only" in err[0] and "closed-loop" in err[0]


@pytest.mark.parametrize(("orders", "what"), [(["-1", "2", "1"], "na"), (["2", "0", "1"], "nb")])
def test_bad_orders_are_a_one_line_error(tmp_path, capsys, orders, what):
    assert main(["arx", str(tmp_path), "--orders", *orders]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "--orders" in err[0] and what in err[0]
