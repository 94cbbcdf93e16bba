"""Grasp trial records and their statistics: the summary JSON and its markdown page."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from grasping.execute import OUTCOMES

TRIAL_OUTCOMES = OUTCOMES + ("no_estimate", "not_found")
NOT_ATTEMPTED = ("unreachable", "no_estimate", "not_found", "no_feasible_grasp")
"""Outcomes where the robot never closed its hand on anything."""


@dataclass
class TrialRecord:
    scene: int
    seed: int
    outcome: str
    success: bool
    pose_error: dict
    """add_m (ADD or ADD-S by the object's symmetries), te_m, re_deg; None values when no estimate."""
    lifted_m: float = 0.0
    time_s: float = 0.0
    """Planning + execution wall time (the grasp rehearsal)."""
    total_s: float = 0.0
    """Scene build + render + estimation + rehearsal."""
    estimate_s: float = 0.0
    grasp_index: int = -1
    n_reachable: int = 0
    n_collision_free: int = 0
    n_distractors: int = 0
    visib_fract: float = 1.0
    """Visible share of the target's silhouette in the camera image (BOP's definition)."""
    redraws: int = 0
    """Scenes drawn before this one and dropped for `CellConfig.min_visib_fract`."""
    message: str = ""
    trace: dict = field(default_factory=dict, repr=False)


def summarize(records: list[TrialRecord], pose_source: str, object_name: str) -> dict:
    """The contract summary: trials, successes, success_rate, time_per_trial_s, per-trial rows."""
    n = len(records)
    succ = sum(r.success for r in records)
    counts = {o: sum(r.outcome == o for r in records) for o in TRIAL_OUTCOMES}
    attempted = [r for r in records if r.outcome not in NOT_ATTEMPTED]
    bins = [(0.0, 0.01), (0.01, 0.02), (0.02, 0.05), (0.05, np.inf)]
    by_err = []
    for lo, hi in bins:
        rows = [r for r in records if r.pose_error.get("add_m") is not None and lo <= r.pose_error["add_m"] < hi]
        by_err.append(
            {
                "add_from_m": lo,
                "add_to_m": None if not np.isfinite(hi) else hi,
                "trials": len(rows),
                "successes": sum(r.success for r in rows),
            }
        )
    med = lambda xs: float(np.median(xs)) if len(xs) else None  # noqa: E731
    return {
        "object": object_name,
        "pose_source": pose_source,
        "trials": n,
        "successes": int(succ),
        "success_rate": float(succ / n) if n else 0.0,
        "time_per_trial_s": med([r.time_s for r in records]),
        "time_per_trial_note": "median wall time of grasp planning + execution (PyBullet DIRECT); "
        "total_per_trial_s adds scene building, rendering and pose estimation",
        "total_per_trial_s": med([r.total_s for r in records]),
        "estimate_s": med([r.estimate_s for r in records]),
        "outcomes": counts,
        "not_found": int(counts["not_found"]),
        "success_rate_of_attempts": float(sum(r.success for r in attempted) / len(attempted)) if attempted else None,
        # unreachable is reported apart from failed grasps: the rate over the other trials
        "success_rate_reachable": float(succ / (n - counts["unreachable"])) if n > counts["unreachable"] else None,
        "median_visib_fract": med([r.visib_fract for r in records]),
        "redrawn_scenes": int(sum(r.redraws > 0 for r in records)),
        "median_add_m": med([r.pose_error["add_m"] for r in records if r.pose_error.get("add_m") is not None]),
        "success_by_pose_error": by_err,
        "per_trial": [{k: v for k, v in asdict(r).items() if k != "trace"} for r in records],
    }


def summary_markdown(s: dict) -> str:
    lines = [
        f"# Grasp trials: {s['object']} ({s['pose_source']} poses)",
        "",
        f"- trials {s['trials']}, successes {s['successes']}, success rate {s['success_rate']:.1%}"
        + (f" ({s['success_rate_reachable']:.1%} of the trials not reported unreachable)"
           if s.get("success_rate_reachable") is not None and s["outcomes"].get("unreachable") else ""),
        "- outcomes: " + ", ".join(f"{k} {v}" for k, v in s["outcomes"].items() if v),
        f"- not found: {s['outcomes'].get('not_found', 0)} (no grasp attempted)",
        f"- time per trial (plan + execute, median) {s['time_per_trial_s'] or 0:.2f} s; "
        f"with scene + estimation {s['total_per_trial_s'] or 0:.2f} s (estimation {s['estimate_s'] or 0:.2f} s)",
        f"- target visible in view (BOP visib_fract, median) {s.get('median_visib_fract') or 0:.2f}; "
        f"scenes drawn again because the camera saw too little of it: {s.get('redrawn_scenes', 0)}",
        "",
        "| ADD(-S) range | trials | successes |",
        "|---|---|---|",
    ]
    for b in s["success_by_pose_error"]:
        hi = f"{b['add_to_m'] * 100:.0f} cm" if b["add_to_m"] is not None else "inf"
        lines.append(f"| {b['add_from_m'] * 100:.0f} cm - {hi} | {b['trials']} | {b['successes']} |")
    lines += [
        "",
        "| scene | outcome | ADD(-S) mm | te mm | re deg | visib | lifted cm | time s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in s["per_trial"]:
        e = r["pose_error"]
        f = lambda v, k=1: "-" if v is None else f"{v * k:.1f}"  # noqa: E731
        lines.append(
            f"| {r['scene']} | {r['outcome']} | {f(e['add_m'], 1000)} | {f(e['te_m'], 1000)} | {f(e['re_deg'])} | "
            f"{r.get('visib_fract', 1.0):.2f} | {r['lifted_m'] * 100:.1f} | {r['time_s']:.2f} |"
        )
    return "\n".join(lines) + "\n"
