"""Progress on stderr for the long commands: a bar on a terminal, short lines in a log, nothing if quiet.

A :class:`Progress` is one task (a fit's iterations, a set of candidate refits, the demo's steps).
Its mode follows the stream it writes to:

- ``bar``: the stream is a terminal (``isatty``): a tqdm bar redrawn in place, with the count,
  the rate and a status (the cost, the best candidate so far); it is cleared when the task ends.
  Notes (:meth:`Progress.note`, :func:`say`) are printed above every bar on the stream, so they
  stay in the scroll-back and bars of nested tasks are not torn.
- ``lines``: anything else (a CI log, a file, a pipe): no escape codes, no carriage returns; the
  notes as plain lines and a status line ("identify stage 1: 12/30  cost 1.2e-03") at most every
  ``every`` seconds, so a log shows that a long task advances without a line per step.
- ``off``: ``quiet``: nothing.

Results and errors are not progress: commands print them whatever the mode.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from typing import TextIO

STATUS_EVERY = 30.0  # s between two status lines in a log


def is_terminal(stream: TextIO) -> bool:
    """True if ``stream`` is an interactive terminal."""
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty and isatty())
    except ValueError:  # a closed stream
        return False


def _columns(stream: TextIO) -> int:
    try:
        return os.get_terminal_size(stream.fileno()).columns
    except (AttributeError, OSError, ValueError):  # no file descriptor (a test's stream) or no terminal
        return 0


def say(message: str, *, quiet: bool = False, stream: TextIO | None = None) -> None:
    """Print a progress note on ``stream`` (default stderr), above any bar on it; nothing if ``quiet``."""
    if quiet:
        return
    stream = stream if stream is not None else sys.stderr
    if is_terminal(stream):
        from tqdm import tqdm

        tqdm.write(message, file=stream)
    else:
        print(message, file=stream, flush=True)


class Progress:
    """One task's progress: ``desc``, ``total`` steps (None: unknown), shown as the stream allows."""

    def __init__(
        self,
        desc: str,
        total: int | None = None,
        *,
        quiet: bool = False,
        stream: TextIO | None = None,
        unit: str = "it",
        every: float = STATUS_EVERY,
    ) -> None:
        self.desc = desc
        self.total = total
        self.count = 0
        self.status = ""
        self._stream = stream if stream is not None else sys.stderr
        self._every = every
        self._last = time.perf_counter()
        self.mode = "off" if quiet else "bar" if is_terminal(self._stream) else "lines"
        self._bar = None
        if self.mode == "bar":
            from tqdm import tqdm

            sized = _columns(self._stream) > 0  # a terminal that reports no size (0 x 0): 80 x 24
            self._bar = tqdm(total=total, desc=desc, unit=unit, file=self._stream, leave=False,
                             dynamic_ncols=sized, ncols=None if sized else 80, nrows=None if sized else 24)  # fmt: skip

    def note(self, message: str) -> None:
        """A line that stays (a stage begins, a candidate's result)."""
        say(message, quiet=self.mode == "off", stream=self._stream)

    def update(self, n: int = 1, status: str = "") -> None:
        """``n`` more steps done; ``status`` (if given) replaces the status shown."""
        self.count += n
        if status:
            self.status = status
        if self._bar is not None:
            if status:
                self._bar.set_postfix_str(status, refresh=False)
            self._bar.update(n)
        elif self.mode == "lines" and time.perf_counter() - self._last >= self._every:
            of = f"/{self.total}" if self.total is not None else ""
            print(f"{self.desc}: {self.count}{of}" + (f"  {self.status}" if self.status else ""),
                  file=self._stream, flush=True)  # fmt: skip
            self._last = time.perf_counter()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Stopwatch:
    """Wall seconds of a long task's named phases (``phases``: name -> seconds, in the order the
    phases first ran; a phase run again adds to its name)."""

    def __init__(self) -> None:
        self.phases: dict[str, float] = {}

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Time the block under ``name`` (also when it raises: Ctrl-C keeps what ran)."""
        t = time.perf_counter()
        try:
            yield
        finally:
            self.phases[name] = self.phases.get(name, 0.0) + time.perf_counter() - t


def summed(phases: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Several tasks' phase seconds summed by name (names in the order first seen)."""
    out: dict[str, float] = {}
    for p in phases:
        for name, s in p.items():
            out[name] = out.get(name, 0.0) + s
    return out
