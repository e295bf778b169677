"""Model-discrepancy diagnosis: which physical effect is missing from a model, and adding it.

Modules, one concept each: :mod:`.noise` (the noise floor and costs in its units),
:mod:`.windows` (multiple-shooting windows), :mod:`.candidate` (effects at places of a rig),
:mod:`.refit` (MAP refits under priors), :mod:`.screen` (the score test), :mod:`.select` (the
likelihood-ratio decision), :mod:`.search` (one round), :mod:`.improve` (rounds until nothing is
missing), :mod:`.executor` (where the independent tasks run) and :mod:`.text` (words for values).

The entry points are functions of the modules they are named after, and are not re-exported here
so that the modules stay importable by name: :func:`identification.diagnosis.search.search` (one
round), :func:`identification.diagnosis.improve.improve` (rounds),
:func:`identification.diagnosis.refit.refit` and :func:`identification.diagnosis.screen.screen`.
"""

from identification.diagnosis.candidate import Candidate, candidates_for
from identification.diagnosis.executor import DaskExecutor, Executor, LocalExecutor, executor_for
from identification.diagnosis.improve import Improvement, Round
from identification.diagnosis.noise import Scores, noise_floor, score
from identification.diagnosis.refit import Data, Refit
from identification.diagnosis.screen import Screen
from identification.diagnosis.search import Search
from identification.diagnosis.select import ALPHA, NEGLIGIBLE, Decision, Reason, decide
from identification.diagnosis.text import describe
from identification.diagnosis.windows import WINDOW_SECONDS, shooting_windows

__all__ = [
    "ALPHA",
    "NEGLIGIBLE",
    "WINDOW_SECONDS",
    "Candidate",
    "DaskExecutor",
    "Data",
    "Decision",
    "Executor",
    "Improvement",
    "LocalExecutor",
    "Reason",
    "Refit",
    "Round",
    "Scores",
    "Screen",
    "Search",
    "candidates_for",
    "decide",
    "describe",
    "executor_for",
    "noise_floor",
    "score",
    "shooting_windows",
]
