"""Where the demo's simulation goes: its mujoco.rollout steps by the call path that asked for them.

    python scripts/profile_demo.py [--out DIR] [--top N]

Runs ``rotpend demo`` on the built-in defaults in this process with one worker (so every refit's
rollouts are counted here; about twice the demo's wall time on 2 cores) and prints the steps per
call path, the path shortened to the diagnosis's and the identification's own steps (improve,
search, refit, started_states, states_fitted, ...), and the share in the finite-difference
Jacobians of fits with parameters (an x0 fit's Jacobians and trials share its per-run batches,
identification.per_run). The steps are counted, not timed: the table does not depend on the machine's speed.
"""

from __future__ import annotations

import argparse
import collections
import tempfile
import traceback

from twin.reproducible import pin_kernels

pin_kernels()  # before numpy loads: the kernels the rotpend command runs on (twin.reproducible)

from identification import objective  # noqa: E402

LANDMARKS = (
    "run_demo", "improve", "identify", "search", "_screens", "screen", "joint_refit", "backward", "simplified",
    "tested", "started_states", "staged_refit", "searched", "own_start", "_staged_result", "profiled",
    "without_added", "held_out_of", "estimated_initial", "fitted_states", "states_fitted", "_at_profile",
)  # fmt: skip


def counted(steps: collections.Counter, jacobian: collections.Counter):
    """Simulator._rollout that adds its steps to ``steps`` by call path (and to ``jacobian``)."""
    rollout = objective.Simulator._rollout

    def _rollout(self, models, datas, states0, controls, nstep):
        names = [f.name for f in traceback.extract_stack(limit=80) if "/identification/" in f.filename]
        path = " > ".join(n for n in names if n in LANDMARKS)
        steps[path] += len(models) * nstep
        jacobian["jac" in names] += len(models) * nstep
        return rollout(self, models, datas, states0, controls, nstep)

    return _rollout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="the demo's output folder (default: a temporary one)")
    ap.add_argument("--top", type=int, default=25, help="call paths to print (default 25)")
    args = ap.parse_args()
    from identification.demo import run_demo

    steps: collections.Counter = collections.Counter()
    jacobian: collections.Counter = collections.Counter()
    objective.Simulator._rollout = counted(steps, jacobian)
    with tempfile.TemporaryDirectory() as tmp:
        run_demo(args.out or tmp, workers=1, quiet=True)
    total = sum(steps.values())
    print(f"rotpend demo: {total / 1e6:.1f} M mujoco.rollout steps, {100 * jacobian[True] / total:.0f} % in "
          "the finite-difference Jacobians of fits with parameters")  # fmt: skip
    for path, n in steps.most_common(args.top):
        print(f"{n / 1e6:8.2f} M {100 * n / total:5.1f} %  {path}")


if __name__ == "__main__":
    main()
