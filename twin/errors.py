"""Domain errors. Each subclasses a builtin and says which file, field or value is wrong.

All of them are :class:`InputError` s: bad input the command line reports in one line with exit
code 2. Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import numbers


class InputError(Exception):
    """Base of the errors that mean the user's input (a file, an option, a parameter) is unusable."""


class OptionError(InputError, ValueError):
    """A command-line option with an impossible value or an inconsistent combination of options."""


class ModelError(InputError, ValueError):
    """An MJCF file that is missing, does not compile, or lacks a required element."""


class ParameterError(InputError, ValueError):
    """A physical parameter with an impossible value (name and value in the message)."""


class DatasetError(InputError, ValueError):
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


class LogError(InputError, ValueError):
    """An MCAP log that is truncated, corrupt, or lacks required channels."""


class ControllerError(InputError, RuntimeError):
    """A controller that raised or returned a non-finite command during a run."""


class SimulationError(InputError, RuntimeError):
    """A simulation that diverged: MuJoCo met a non-finite or huge position, velocity or acceleration
    and reset the state (or left it non-finite); the message names the model and the time."""


def one_line(message: object) -> str:
    """A multi-line message (MuJoCo's, say) on one line, every part kept.

    Lines are joined with "; ", or with a space after a line that ends in a colon, so
    "XML parse error 8:\nError=... Line number=1" keeps its line number.
    """
    lines = [line.strip() for line in str(message).strip().splitlines() if line.strip()]
    out = ""
    for line in lines:
        if out:
            out += " " if out.endswith(":") else "; "
        out += line
    return out


def show(value: object) -> str:
    """``value`` as an error message shows it: numbers plain (0.245, never np.float64(0.245)),
    arrays and tuples as lists of plain numbers, anything else as its repr."""
    if isinstance(value, (bool, str)) or value is None:
        return repr(value)
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        return repr(float(value))
    tolist = getattr(value, "tolist", None)
    items = tolist() if callable(tolist) else value
    if isinstance(items, (list, tuple)):
        inner = ", ".join(show(v) for v in items)
        return f"({inner})" if isinstance(items, tuple) else f"[{inner}]"
    return repr(items)
