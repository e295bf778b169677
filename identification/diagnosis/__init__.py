"""Model-discrepancy diagnosis: where its independent tasks run (:mod:`.executor`)."""

from identification.diagnosis.executor import DaskExecutor, Executor, LocalExecutor, executor_for

__all__ = ["DaskExecutor", "Executor", "LocalExecutor", "executor_for"]
