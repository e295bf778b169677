"""MuJoCo's warnings collected where a diverging simulation is an expected, handled outcome.

An optimizer's trial point or a size search can give a model whose simulation blows up; MuJoCo then
warns ("Nan, Inf or huge value in QACC at DOF 0. The simulation is unstable. Time = ...") on stderr
and appends the line to ``MUJOCO_LOG.TXT`` in the working directory, once per diverging run. Where
the caller rejects such a point anyway (identification.fitting gives it the penalty residual),
:func:`collected_warnings` takes the messages instead, so the caller can count them and say so once
("12 trial simulations diverged"), and the user's folder gets no log file. Everywhere else (simulate,
compare, control) MuJoCo's own handler stays in place.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import mujoco


@contextmanager
def collected_warnings() -> Iterator[list[str]]:
    """Within the block MuJoCo's warnings (from any thread, e.g. ``mujoco.rollout``'s) are appended
    to the yielded list instead of printed and logged; the previous handler is restored on exit."""
    messages: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)
    try:
        yield messages
    finally:
        mujoco.set_mju_user_warning(previous)
