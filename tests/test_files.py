"""Atomically written result files get the permissions the umask gives any new file."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest

from identification.dataset import toml_text, write_dataset
from identification.experiments import Experiment
from twin.files import atomic_output, atomic_write
from twin.model import load_spec
from twin.parameters import save_model


@pytest.fixture(params=[0o022, 0o077, 0o002], ids=lambda m: f"umask{m:03o}")
def umask(request):
    previous = os.umask(request.param)
    try:
        yield request.param
    finally:
        os.umask(previous)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_text_and_bytes_get_the_umask_mode(tmp_path, umask):
    text = atomic_write(tmp_path / "a.txt", "x,y\r\n1,2\n")
    raw = atomic_write(tmp_path / "b.bin", b"\x00\x01")
    assert text.read_bytes() == b"x,y\r\n1,2\n"
    assert raw.read_bytes() == b"\x00\x01"
    assert _mode(text) == 0o666 & ~umask
    assert _mode(raw) == 0o666 & ~umask


def test_umask_022_gives_0644_and_077_gives_0600(tmp_path):
    previous = os.umask(0o022)
    try:
        assert _mode(atomic_write(tmp_path / "open.csv", "t\n")) == 0o644
        os.umask(0o077)
        assert _mode(atomic_write(tmp_path / "private.csv", "t\n")) == 0o600
    finally:
        os.umask(previous)


def test_replace_keeps_no_temporary_and_a_failure_leaves_the_old_file(tmp_path):
    target = tmp_path / "sub" / "out.png"
    atomic_write(target, "old")
    with pytest.raises(RuntimeError, match="writer failed"), atomic_output(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("writer failed")
    assert target.read_text() == "old"
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.png"]


def test_project_writers_honour_the_umask(tmp_path, umask):
    """A dataset (CSV + dataset.toml), a TOML file and a fitted MJCF are all 0o666 & ~umask."""

    t = np.arange(5) * 0.005
    exp = Experiment(name="run1", kind="step", split="train", t=t, u=np.zeros((5, 1)), y=np.zeros((5, 2)))
    write_dataset(tmp_path / "data", [exp])
    save_model(load_spec(), tmp_path / "fit.xml")
    atomic_write(tmp_path / "truth.toml", toml_text({"a": {"b": 1.0}}))
    written = sorted(p for p in tmp_path.rglob("*") if p.is_file())
    assert len(written) == 4
    assert {p.name for p in written} == {"run1.csv", "dataset.toml", "fit.xml", "truth.toml"}
    assert [oct(_mode(p)) for p in written] == [oct(0o666 & ~umask)] * 4
