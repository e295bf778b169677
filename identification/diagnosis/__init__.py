"""The diagnosis engine: which physics a model of the rig lacks, scored on short re-initialized windows."""

from identification.diagnosis.windows import WINDOW_SECONDS, shooting_windows

__all__ = ["WINDOW_SECONDS", "shooting_windows"]
