"""Plain-language text of the diagnosis's values, for the CLI and the report (never parsed back)."""

from __future__ import annotations

from identification.diagnosis.select import Decision, Reason
from twin.effects import EFFECTS


def describe(d: Decision) -> str:
    """One sentence for a decision, with its numbers."""
    test = f"LR {d.statistic:.1f}, critical {d.threshold:.1f}"
    if d.reason is Reason.EFFECT_MISSING:
        card = EFFECTS[d.effect]  # type: ignore[index]
        lo, hi = d.interval
        left = (f" With it the held-out residual is still above the noise floor (median test MSE per signal "
                f"{d.after_mse:.3g} noise variances, noise reaches {d.after_band:.3g}): its shape may not be the library's, or another effect "
                "is missing." if d.above_floor_after else "")  # fmt: skip
        return (f"Missing effect: {card.title} on {d.joint}, size {d.size:.4g} {card.unit} "
                f"(95% {lo:.4g} to {hi:.4g}; {test}).{left}")  # fmt: skip
    if d.reason is Reason.PARAMETERS_IMPLAUSIBLE:
        names = ", ".join([f"{n} at {z:+.1f} sd" for n, z in d.implausible]
                          + [f"{n} at {q:.3g}x its start" for n, q in d.moved])  # fmt: skip
        return (f"Parameters implausible: the data need {names}, and no library effect explains the error "
                "under the priors.")  # fmt: skip
    if d.reason is Reason.PARAMETERS_OFF:
        return (f"No missing effect: the parameters were off; refitting them explains the error "
                f"({test} for every parameter together).")  # fmt: skip
    if d.reason is Reason.AT_NOISE_FLOOR:
        return (f"No missing effect: the residual is at the noise floor (median test MSE per signal {d.mse:.3g} "
                f"noise variances, noise reaches {d.floor_band:.3g}).")  # fmt: skip
    return (f"No missing effect found in the library: the best candidate does not pass the test ({test}); "
            f"median test MSE per signal {d.mse:.3g} noise variances, above the noise floor ({d.floor_band:.3g}). Look at the residual "
            "tests for a term outside the library.")  # fmt: skip


def implausible_note(d: Decision) -> str:
    """A note on parameters beyond their priors when an effect was still found ('' if none)."""
    if not d.implausible or d.reason is Reason.PARAMETERS_IMPLAUSIBLE:
        return ""
    return "Without the effect the data pull " + ", ".join(f"{n} to {z:+.1f} sd" for n, z in d.implausible) + " from the priors."


def shape_note(fits) -> str:
    """A note on the accepted effect's shape step (identification.diagnosis.shape_step.ShapeFit
    values; '' when none ran)."""
    from twin.shapes import shape_of

    parts = []
    for f in fits:
        shape = shape_of(*f.label.split("@")[0].split("."))
        if not f.kept:
            parts.append(f"its shape {f.label} stays the library's (LR {f.statistic:.1f})")
            continue
        bound = ", on the least that timestep can simulate" if f.on_bound else ""
        parts.append(f"its shape {f.label} fitted at {f.value:.4g} {shape.unit} (LR {f.statistic:.1f}; "
                     f"timestep {f.timestep * 1e3:.4g} ms{bound})")  # fmt: skip
    return ("The effect's " + "; ".join(parts).removeprefix("its ") + ".") if parts else ""
