"""Domain errors. Each subclasses a builtin and says which file, field or value is wrong."""

from __future__ import annotations


class ModelError(ValueError):
    """An MJCF file that is missing, does not compile, or lacks a required element."""


class ParameterError(ValueError):
    """A physical parameter with an impossible value (name and value in the message)."""


class DatasetError(ValueError):
    """A dataset file or field that cannot be used; the message names the file and line."""

    def __init__(self, message: str, *, path: object = None, line: int | None = None) -> None:
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f":{line}"
            where += ": "
        super().__init__(where + message)
        self.path = path
        self.line = line


class LogError(ValueError):
    """An MCAP log that is truncated, corrupt, or lacks required channels."""


class ControllerError(RuntimeError):
    """A controller that raised or returned a non-finite command during a run."""


class SimulationError(RuntimeError):
    """A simulation that diverged: MuJoCo met a non-finite or huge position, velocity or acceleration
    and reset the state (or left it non-finite); the message names the model and the time."""
