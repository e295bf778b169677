"""The decision: which effect is missing, if any, by one likelihood-ratio test.

Given the null refit (the model's own structure, MAP under the priors) and the refits of the
screen's best candidates (each one effect more), the statistic of a refit is

    LR = n_eff ln(S_null / S) + (Z_null - Z),

S the data's chi2 on the train windows, n_eff = n / tau their effective sample count under the
null (identification.diagnosis.noise.correlation_time), Z the priors' sum of squared z-scores:
-2 ln of the likelihood ratio with the residual variance profiled out and the residuals' correlation
counted, plus the priors' share of the posterior ratio. An effect adds one parameter, so under "no
effect missing" LR is chi-square with one degree of freedom. The best refit is accepted when its LR
passes the test at level :data:`ALPHA` and its size is not negligible (:data:`NEGLIGIBLE`). Of two
nested effects (static friction contains dry friction) the general one is kept only if the same
test prefers it to the simpler one. Without an accepted effect, the decision says why, in this
order: parameters the priors rule out (|z| beyond the same level), parameters that were off (the
null refit passes the test against the model under test, one degree of freedom per parameter), a
residual at the noise floor, or an error the library does not explain.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

from identification.diagnosis.noise import Scores
from identification.diagnosis.refit import Refit
from twin.effects import EFFECTS

ALPHA = 0.0027
"""The one significance level of every test: the two-sided 3-sigma level of a normal variable. An
effect is accepted when LR exceeds chi2(1) at 1 - ALPHA (9.0), a parameter is implausible beyond
3 prior standard deviations, a residual is above the noise floor when its excess is beyond that
level of its sampling spread. One level for all keeps the false-effect rate of a search of a dozen
candidates near 3 %."""

NEGLIGIBLE = 0.5
"""An effect refitted below half the low end of its plausible range is negligible: what such a
refit gains comes from the parameters it moved, not from the effect (the range's low end is already
the smallest size that changes the rig's motion visibly, twin.effects.Effect.typical_range)."""


MOVED = 2.0
"""A parameter of a fit without priors that moved more than this factor (either way) from the
model it started from is flagged (:attr:`Decision.moved`). A rig's inertias, gravity torques and
motor constants come from measurements, CAD or a datasheet, good to 10-30 % (the default prior
widths, identification.rig_parameters): a factor 2 lies beyond 3 of those standard deviations, so
a fit that needs it has likely taken up a missing effect: a round that accepts no effect with such
a null decides ``parameters_implausible``."""


class Reason(Enum):
    """Why a diagnosis round ended the way it did."""

    EFFECT_MISSING = "effect_missing"
    AT_NOISE_FLOOR = "at_noise_floor"
    PARAMETERS_OFF = "parameters_off"
    PARAMETERS_IMPLAUSIBLE = "parameters_implausible"
    UNEXPLAINED = "unexplained"


@dataclass(frozen=True)
class Decision:
    """The decision of one round: ``reason``; the accepted effect, its place, size and 95 %
    interval (None/NaN unless an effect is missing); ``statistic`` the LR of the deciding test and
    ``threshold`` its critical value; ``implausible`` the parameters of the null refit beyond the
    prior level (name, z), ``moved`` those without a prior that moved beyond the flagging ratio
    from their start (name, fitted / start); ``mse`` the null refit's test mean squared residual in noise
    variances (the median over its signals) and ``floor_band`` the largest that noise reaches at the test level;
    ``after_mse`` and ``after_band`` the same two of the accepted effect's refit (NaN unless an
    effect is missing): an effect can be the right one and still leave an error above the floor
    (its shape not the library's, or a second effect missing), and the next round looks again."""

    reason: Reason
    statistic: float
    threshold: float
    mse: float
    floor_band: float
    effect: str | None = None
    joint: str | None = None
    size: float = math.nan
    interval: tuple[float, float] = (math.nan, math.nan)
    implausible: tuple[tuple[str, float], ...] = ()
    moved: tuple[tuple[str, float], ...] = ()
    after_mse: float = math.nan
    after_band: float = math.nan

    def __post_init__(self) -> None:
        if not isinstance(self.reason, Reason):
            raise ValueError(f"Decision: reason {self.reason!r} is not a Reason")
        if (self.reason is Reason.EFFECT_MISSING) != (self.effect is not None):
            raise ValueError("Decision: an effect is named exactly when it is missing")

    @property
    def missing(self) -> bool:
        return self.reason is Reason.EFFECT_MISSING

    @property
    def above_floor_after(self) -> bool:
        """Whether the accepted effect's refit leaves the held-out residual above the noise floor."""
        return self.missing and self.after_mse > self.after_band


def decision_dict(d: Decision) -> dict[str, object]:
    """``d`` as JSON-ready values (NaN as None)."""
    def num(x: float) -> float | None:
        return float(x) if math.isfinite(x) else None

    return {"reason": d.reason.value, "effect": d.effect, "joint": d.joint, "size": num(d.size),
            "interval": [num(v) for v in d.interval], "statistic": num(d.statistic), "threshold": num(d.threshold),
            "test_mse_over_noise": num(d.mse), "floor_band": num(d.floor_band), "implausible": dict(d.implausible),
            "moved": dict(d.moved), "after_test_mse_over_noise": num(d.after_mse), "after_floor_band": num(d.after_band),
            "above_floor_after": d.above_floor_after}  # fmt: skip


def lr_statistic(null: Scores, null_prior: float, other: Scores, other_prior: float) -> float:
    """LR of ``other`` against ``null`` (module doc): n_eff ln(S_null / S) + (Z_null - Z)."""
    return null.n_eff * math.log(max(null.chi2, 1e-300) / max(other.chi2, 1e-300)) + (null_prior - other_prior)


def critical(df: int) -> float:
    """chi2 critical value at 1 - ALPHA with ``df`` degrees of freedom."""
    from scipy.stats import chi2

    return float(chi2.ppf(1.0 - ALPHA, df))


def z_limit() -> float:
    """|z| beyond which a parameter is implausible: the two-sided ALPHA quantile (3.0)."""
    from scipy.stats import norm

    return float(norm.ppf(1.0 - ALPHA / 2.0))


def statistic_of(refit: Refit, null: Refit) -> float:
    return lr_statistic(null.train, null.prior_cost, refit.train, refit.prior_cost)


def negligible(refit: Refit) -> bool:
    return refit.added is not None and abs(refit.value) < refit.added.negligible_below(NEGLIGIBLE)


def _simplest(best: Refit, refits: Sequence[Refit]) -> Refit:
    """``best``, or the simpler effect it contains on the same place unless the test prefers
    ``best`` to it (module doc)."""
    simpler = EFFECTS[best.added.effect].generalizes  # type: ignore[union-attr]
    for r in refits:
        same = r.added is not None and (r.added.effect, r.added.joint) == (simpler, best.added.joint)  # type: ignore[union-attr]
        if same and lr_statistic(r.train, r.prior_cost, best.train, best.prior_cost) <= critical(1):
            return _simplest(r, refits)
    return best


def floor_band(test: Scores) -> float:
    """The largest median per-signal mean squared residual (noise variances, Scores.median_mse)
    that is still noise: 1 plus the ALPHA quantile of one signal's sampling spread sqrt(2 / n_eff)
    (n_eff of one signal: the test's effective count over its number of signals)."""
    from scipy.stats import norm

    per_signal = test.n_eff / max(1, len(test.signal_mse))
    return 1.0 + float(norm.ppf(1.0 - ALPHA)) * math.sqrt(2.0 / per_signal)


def implausible_parameters(refit: Refit) -> tuple[tuple[str, float], ...]:
    """(name, z) of the refit's parameters beyond :func:`z_limit` of their priors."""
    return tuple(sorted((n, z) for n, z in refit.prior_z.items() if abs(z) > z_limit()))


def moved_parameters(refit: Refit, ratio: float) -> tuple[tuple[str, float], ...]:
    """(name, fitted / start) of the refit's parameters without a prior that moved more than
    ``ratio`` times (either way) from the model they started from."""
    return tuple(sorted((n, q) for n, q in refit.ratio.items()
                        if n not in refit.prior_z and not 1 / ratio <= q <= ratio))  # fmt: skip


def _tried(null: Refit, refits: Sequence[Refit]) -> list[Refit]:
    """The refits of an effect that is not negligible, highest statistic first (ties by label)."""
    return sorted((r for r in refits if r.added is not None and not negligible(r)),
                  key=lambda r: (-statistic_of(r, null), r.label))  # fmt: skip


def accepted_of(null: Refit, refits: Sequence[Refit]) -> Refit | None:
    """The refit whose effect the decision accepts (module doc), or None: it needs the train
    windows' scores only, so a caller scores just this one (and the null) on the test windows."""
    tried = _tried(null, refits)
    if tried and statistic_of(tried[0], null) > critical(1):
        return _simplest(tried[0], tried)
    return None


def decide(null: Refit, refits: Sequence[Refit], current: Scores, *, current_prior: float = 0.0,
           moved: float | None = MOVED) -> Decision:  # fmt: skip
    """The round's decision (module doc). ``current``: the model under test's test-window scores
    and ``current_prior`` its parameters' sum of squared prior z-scores (the parameters-off test
    compares it with the null refit on the held-out windows); ``moved``: the ratio that flags a
    parameter of a fit without priors (:data:`MOVED`; None: none flagged). ``null`` and the refit
    :func:`accepted_of` names must be scored on the test windows
    (identification.diagnosis.refit.tested); the others need not be."""
    if null.test is None:
        raise ValueError("decide: the null refit has no test-window scores (identification.diagnosis.refit.tested)")
    band = floor_band(null.test)
    flags = implausible_parameters(null)
    common = {"mse": null.test.median_mse, "floor_band": band, "implausible": flags,
              "moved": moved_parameters(null, moved) if moved is not None and not null.prior_z else ()}  # fmt: skip
    best = accepted_of(null, refits)
    if best is not None:
        if best.test is None:
            raise ValueError(f"decide: the accepted refit {best.label} has no test-window scores")
        return Decision(Reason.EFFECT_MISSING, statistic_of(best, null), critical(1), effect=best.added.effect,  # type: ignore[union-attr]
                        joint=best.added.joint, size=best.value, interval=best.interval(),  # type: ignore[union-attr]
                        after_mse=best.test.median_mse, after_band=floor_band(best.test), **common)  # type: ignore[arg-type]
    tried = _tried(null, refits)
    best_lr = statistic_of(tried[0], null) if tried else 0.0
    if flags:
        return Decision(Reason.PARAMETERS_IMPLAUSIBLE, max(abs(z) for _, z in flags), z_limit(), **common)  # type: ignore[arg-type]
    if common["moved"]:
        return Decision(Reason.PARAMETERS_IMPLAUSIBLE, max(max(q, 1 / q) for _, q in common["moved"]), moved,  # type: ignore[arg-type]
                        **common)  # type: ignore[arg-type]
    k = len(null.parameters)
    off = lr_statistic(current, current_prior, null.test, null.prior_cost)
    if off > critical(max(k, 1)):
        return Decision(Reason.PARAMETERS_OFF, off, critical(max(k, 1)), **common)  # type: ignore[arg-type]
    if null.test.median_mse <= band:
        return Decision(Reason.AT_NOISE_FLOOR, null.test.median_mse, band, **common)  # type: ignore[arg-type]
    return Decision(Reason.UNEXPLAINED, best_lr, critical(1), **common)  # type: ignore[arg-type]
