"""What ``rotpend identify`` writes and prints of a staged identification: the annotated MJCF, the
JSON document and the text report."""

from __future__ import annotations

import math
import re

from identification.fitting import UNITS, FitResult
from identification.stage_fit import finite, interval_of, run_fields
from identification.staged import IdentifyResult
from twin.effects import EFFECTS

_PHYS_UNITS = {"l1": "m", "l2": "m", "m1": "kg", "m2": "kg", "c1": "m", "c2": "m", "I1": "kg m^2",
               "I2": "kg m^2", "b1": "N m s/rad", "b2": "N m s/rad", "km": "N m", "tau_e": "s", "g": "m/s^2"}  # fmt: skip


def annotated_xml(result: IdentifyResult, source: str) -> str:
    """The fitted MJCF with comments (MjSpec.to_xml drops them): values, units, intervals, origin."""
    xml = result.spec.to_xml()
    ph, idp = result.physical, result.identifiable
    head = [f"Identified by rotpend identify from {source}."]
    if result.interrupted:
        head.append(f"INTERRUPTED (Ctrl-C) in {result.interrupted_at}.")
        if result.interrupted_at.startswith("stage"):
            head.append("This is the best model reached so far, not a finished identification: the stages after it "
                        "did not run and its intervals were not computed.")  # fmt: skip
    head += [f"Combinations (95% interval; {result.reference} held at the model's value: the data fix all "
            "nine only up to one common scale):"]  # fmt: skip
    for n, v in idp.as_dict().items():
        ci = interval_of(result.stages, n)
        extra = f"  [{ci[0]:.5g}, {ci[1]:.5g}]" if ci else ("  (reference)" if n == result.reference else "")
        head.append(f"  {n} = {v:.6g} {UNITS[n]}{extra}")
    head.append(f"Split with prior masses m1 = {ph.m1:.4g} kg, m2 = {ph.m2:.4g} kg (not identifiable); "
                f"l2 = {ph.l2:.4g} m does not enter the dynamics.")  # fmt: skip
    block = "<!--\n" + "\n".join("  " + line.replace("--", "- -") for line in head) + "\n-->\n"
    notes = {
        r'<body name="link1"': f"link 1: m1 = {ph.m1:.6g} kg (prior), c1 = {ph.c1:.6g} m, I1 = {ph.I1:.6g} kg m^2, "
        f"identified by rotpend identify from {source}",
        r'<body name="link2"': f"link 2: l1 = {ph.l1:.6g} m, m2 = {ph.m2:.6g} kg (prior), c2 = {ph.c2:.6g} m, "
        f"I2 = {ph.I2:.6g} kg m^2, identified by rotpend identify from {source}",
        r'<joint name="theta1"': f"b1 = {ph.b1:.6g} N m s/rad, identified by rotpend identify from {source}",
        r'<joint name="theta2"': f"b2 = {ph.b2:.6g} N m s/rad, identified by rotpend identify from {source}",
        r'<general name="motor"': f"km = {ph.km:.6g} N m per unit command, tau_e = {ph.tau_e:.6g} s, "
        f"identified by rotpend identify from {source}",
    }
    lines = xml.splitlines(keepends=True)
    out = []
    for line in lines:
        for pattern, text in notes.items():
            if pattern in line:
                indent = re.match(r"\s*", line).group(0)  # type: ignore[union-attr]
                out.append(f"{indent}<!-- {text.replace('--', '- -')} -->\n")
        out.append(line)
        if line.lstrip().startswith("<mujoco"):
            out.append(block)
    return "".join(out)


def result_dict(result: IdentifyResult) -> dict[str, object]:
    """Everything printed, as JSON-able data."""
    stages = []
    for s in result.stages:
        f = s.fit
        stages.append(
            {
                "title": s.title,
                "experiments": list(s.experiments),
                "values": dict(f.values),
                "start": dict(f.start),
                "stderr": {k: finite(v) for k, v in f.stderr.items()},
                "interval95": {k: [finite(a), finite(b)] for k, (a, b) in f.intervals.items()},
                "strong_correlations": [[a, b, r] for a, b, r in f.strong_correlations()],
                "cost": f.cost,
                "sigma_rad": f.sigma,
                "nfev": f.nfev,
                "iterations": f.njev,
                "steps": f.steps,
                "seconds": s.seconds,
                "interrupted": f.interrupted,
                "at_bound": dict(s.at_bound),
            }
        )
    return {
        "identifiable": result.identifiable.as_dict(),
        "units": UNITS,
        "reference": result.reference,
        "physical": result.physical.as_dict(),
        "not_identifiable": [
            "l2 does not enter the dynamics",
            "(m, c, I) within each link: split with the prior's masses",
            f"one common scale of P1, P2, P3, g1, g2, b1, b2, km: {result.reference} held at the model's value",
        ],
        "stages": stages,
        "skipped": [{"stage": title, "why": why} for title, why in result.skipped],
        "at_bound": result.at_bound(),
        "effects": [
            {
                "effect": n,
                "joint": j,
                "value": v,
                "unit": EFFECTS[n].unit,
                "interval95": [finite(x) for x in (result.effect_interval(n, j) or (math.nan, math.nan))],
            }
            for n, j, v in result.effects
        ],
        **run_fields(result),
    }


def format_result(result: IdentifyResult) -> str:
    lines = [f"{title}: skipped, {why}" for title, why in result.skipped]
    for s in result.stages:
        f = s.fit
        lines.append(f"{s.title}: {len(s.experiments)} runs, {f.njev} iterations, {s.seconds:.1f} s, "
                     f"residual sigma {f.sigma:.3g} rad"
                     + (f", {f.diverged} trial simulations diverged (rejected)" if f.diverged else ""))  # fmt: skip
        for n in f.names:
            lines.append(f"  {n:8s} {f.values[n]:12.6g}   {_interval_text(f, n)}   start {f.start[n]:.6g}"
                         + _bound_mark(s.at_bound.get(n)))  # fmt: skip
        for a, b, r in f.strong_correlations():
            lines.append(f"  strongly correlated: {a} ~ {b}  rho = {r:+.4f}")
    lines.append("Identified combinations:")
    ends = result.at_bound()
    for n, v in result.identifiable.as_dict().items():
        tag = "  (reference, held: one common scale is not identifiable)" if n == result.reference else ""
        tag += _bound_mark(ends.get(n))
        lines.append(f"  {n:6s} = {v:.6g} {UNITS[n]}{tag}")
    if result.effects:
        lines.append("Effects in the model (fitted sizes):")
        for n, j, v in result.effects:
            ci = result.effect_interval(n, j)
            lines.append(f"  {n}@{j} = {v:.6g} {EFFECTS[n].unit}" + (f"   95% [{ci[0]:.6g}, {ci[1]:.6g}]" if ci else ""))
    ph = result.physical
    lines.append("Physical split (prior masses; l2 does not enter): " + ", ".join(
        f"{k}={v:.5g} {_PHYS_UNITS[k]}" for k, v in ph.as_dict().items() if k != "g"))  # fmt: skip
    for t in result.tables:
        lines.append(t.format())
    lines.append(f"identify: {result.seconds:.1f} s, {result.steps} simulated steps"
                 + (f" (interrupted in {result.interrupted_at})" if result.interrupted else ""))  # fmt: skip
    return "\n".join(lines)


def _bound_mark(side: str | None) -> str:
    return f"   [at {side} bound]" if side else ""


def _interval_text(f: FitResult, name: str) -> str:
    lo, hi = f.intervals[name]
    if math.isfinite(lo) and math.isfinite(hi):
        return f"95% [{lo:.6g}, {hi:.6g}]"
    return "95% not computed (fit interrupted)" if f.interrupted else "95% not computed for this stage"
