"""MuJoCo twin of the rotational double pendulum: model, parameters, analytic model, simulation."""

from twin.analytic import equilibrium_state, linearize
from twin.errors import ControllerError, DatasetError, LogError, ModelError, ParameterError
from twin.model import DEFAULT_MODEL, EQUILIBRIA, STATE_NAMES, Twin, fix_joints, load_spec
from twin.parameters import (
    IdentifiableParameters,
    PhysicalParameters,
    read_identifiable,
    read_parameters,
    write_parameters,
)
from twin.simulate import Trajectory, simulate

__all__ = [
    "DEFAULT_MODEL",
    "EQUILIBRIA",
    "STATE_NAMES",
    "ControllerError",
    "DatasetError",
    "IdentifiableParameters",
    "LogError",
    "ModelError",
    "ParameterError",
    "PhysicalParameters",
    "Trajectory",
    "Twin",
    "equilibrium_state",
    "fix_joints",
    "linearize",
    "load_spec",
    "read_identifiable",
    "read_parameters",
    "simulate",
    "write_parameters",
]
