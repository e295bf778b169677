"""MuJoCo twin of the rotational double pendulum: model, parameters, analytic model, simulation.

The public names below are imported on first use (PEP 562), so that ``rotpend --help`` and other
light imports of ``twin`` do not pay for mujoco and scipy.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "equilibrium_state": "twin.analytic",
    "linearize": "twin.analytic",
    "ControllerError": "twin.errors",
    "DatasetError": "twin.errors",
    "InputError": "twin.errors",
    "LogError": "twin.errors",
    "ModelError": "twin.errors",
    "OptionError": "twin.errors",
    "ParameterError": "twin.errors",
    "DEFAULT_MODEL": "twin.model",
    "EQUILIBRIA": "twin.model",
    "STATE_NAMES": "twin.model",
    "Twin": "twin.model",
    "fix_joints": "twin.model",
    "load_spec": "twin.model",
    "IdentifiableParameters": "twin.parameters",
    "PhysicalParameters": "twin.parameters",
    "read_identifiable": "twin.parameters",
    "read_parameters": "twin.parameters",
    "write_parameters": "twin.parameters",
    "Trajectory": "twin.simulate",
    "simulate": "twin.simulate",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> object:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'twin' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
