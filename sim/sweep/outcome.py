"""One campaign flight's verdict from its record (pure): success, the final-error goal, the
primary cause of a failure and a one-line reason.

Success of a flight: the summary says `converged` (docs/SCORING.md §5: settled into 5 %
within 60 s, final error <= 5 cm, no failsafe, no ground contact). A flight that never
engaged (no summary) is a failure too. The report also counts the successes that meet the
final-error goal for the nominal flight (docs/SCORING.md §6), which the randomized flights
(gusts up to 0.25 m/s std, dhat(0) d/4..4d, mass +-15 %) are not held to.
"""

from __future__ import annotations

import re

GOAL_FINAL_ERROR_M = 0.02
CONVERGED_FINAL_ERROR_M = 0.05
LATE_SETTLING_S = 30.0  # settled, but after this long: it oscillated first


def is_success(summary: dict | None) -> bool:
    """docs/SCORING.md §5 "converged" (the summary's own verdict, scored by sim/scoring.py)."""
    return bool(summary) and bool(summary.get("converged"))


def meets_final_error_goal(summary: dict | None) -> bool:
    """A success whose final error also meets the 2 cm of docs/SCORING.md §6."""
    if not is_success(summary):
        return False
    error = summary.get("final_position_error_m")
    return error is not None and error <= GOAL_FINAL_ERROR_M


def primary_cause(rec: dict) -> str:
    """The one cause a failed flight is counted under ("ok" for a success), first match of:
    no summary, a failsafe (its kind), ground contact, never settled, settled late, final
    error 2-5 cm, final error above 5 cm."""
    if rec.get("success"):
        return "ok"
    s = rec.get("summary")
    if s is None:
        return "no summary (failed before or at engagement)"
    if s.get("failsafes"):
        reason = s["failsafes"][0].split(": ", 1)[-1]  # "companion at 12.06 s: <reason>"
        # "IBVS failsafe: depth estimate 30.37 m outside ..." -> up to its numbers
        kind = re.split(r"\s[-\d\[(]", reason)[0]
        return re.sub(r"\s(for|at|of)$", "", kind)[:60]
    if s.get("ground_contact"):
        return "ground contact"
    settle = s.get("settling_time_s")
    if settle is None:
        return "never settled into 5 %"
    if settle > LATE_SETTLING_S:
        return f"settled after {LATE_SETTLING_S:g} s"
    err = s.get("final_position_error_m")
    if err is not None and err > CONVERGED_FINAL_ERROR_M:
        return f"final error > {CONVERGED_FINAL_ERROR_M * 100:g} cm"
    return "not converged"  # the scoring's verdict, for a reason not listed above


def why_failed(rec: dict) -> str:
    """One line: what made this flight fail (or its scores when it succeeded)."""
    s = rec.get("summary")
    if s is None:
        return rec.get("failure") or "no summary"
    parts = []
    if s.get("failsafes"):
        parts.append("failsafe: " + "; ".join(s["failsafes"]))
    if s.get("ground_contact"):
        parts.append("ground contact")
    if s.get("settling_time_s") is None:
        parts.append("never settled into 5 %")
    err = s.get("final_position_error_m")
    if err is not None and err > CONVERGED_FINAL_ERROR_M:
        parts.append(f"final error {err * 100:.1f} cm > {CONVERGED_FINAL_ERROR_M * 100:g} cm")
    if rec.get("failure") and not parts:
        parts.append(rec["failure"])
    return ", ".join(parts) if parts else "ok"
