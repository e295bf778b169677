"""identification.lab: deterministic per seed, truth outside the dataset, clean data at the noise floor."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from identification import lab
from identification.dataset import load_dataset
from identification.experiments import compile_for, predict


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return lab.make_lab_dataset(tmp_path_factory.mktemp("a") / "data", seed=3)


def test_deterministic_and_truth_beside(clean, tmp_path):
    again = lab.make_lab_dataset(tmp_path / "data", seed=3)
    files = sorted(p.name for p in clean.iterdir())
    assert len(files) == len(lab._plan()) + 2  # a CSV per planned run, the closed-loop run, dataset.toml
    assert files == sorted(p.name for p in again.iterdir())
    for name in files:
        assert (clean / name).read_bytes() == (again / name).read_bytes()
    toml_path, xml_path = lab.truth_paths(clean)
    assert toml_path.is_file() and xml_path.is_file()
    assert clean not in toml_path.parents and clean not in xml_path.parents
    assert not any("truth" in p.name for p in clean.iterdir())
    ds = load_dataset(clean)
    assert len(ds.experiments) == 30 and len(ds.of_kind("free_swing")) == 12
    assert ds["closed_loop_01"].controller == {"name": "lqr"}


def test_clean_data_on_its_truth_is_at_the_noise_floor(clean):
    spec = mujoco.MjSpec.from_file(str(lab.truth_paths(clean)[1]))
    ds = load_dataset(clean)
    plan = dict((e.name, init) for e, init in lab._plan())
    chain = lab._sensing(spec.compile(), "theta1")
    # voltage noise over the gain, plus ADC quantization (lsb^2 / 12), in rad
    floor = np.hypot(chain.noise, chain.lsb / np.sqrt(12)) / chain.gamma1
    open_loop = [e for e in ds.experiments if e.kind != "closed_loop"]
    assert sorted(e.name for e in open_loop) == sorted(plan)
    for exp in open_loop:
        y = predict(compile_for(spec, exp), [exp], initial=[plan[exp.name]])[0]
        free = [i for i, n in enumerate(exp.outputs) if n not in exp.fixed]
        rms = np.sqrt(np.mean((exp.y - y)[:, free] ** 2, axis=0))
        assert np.all(rms < 1.2 * floor) and np.all(rms > 0.8 * floor), (exp.name, rms, floor)


def test_effects_reach_the_truth_model(tmp_path):
    out = lab.make_lab_dataset(tmp_path / "d", effects={"dry_friction": 1e-3, "backlash": 0.02}, seed=1)
    from twin.effects import effect_value

    model = mujoco.MjModel.from_xml_path(str(lab.truth_paths(out)[1]))
    assert effect_value(model, "dry_friction", joint="theta2") == 1e-3
    assert effect_value(model, "backlash") == 0.02
