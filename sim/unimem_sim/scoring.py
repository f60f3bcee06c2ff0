"""Per-task scoring, decided in code from the env's tracked events (no human in the loop).

Mirrors the reference scorer (score_rollouts.py) per task:
- UpDown, UpDown3Times: event_completion with exact counts (extras fail).
- OccludedTap: drop_tap_match (first drop side == first tap side).
- UpDownSpatial: object_return_xy, Gaussian on start vs final box XY, sigma 0.05.
- PlateRecall: plate match (first tapped plate == start plate), plus initial_obj_to_event_xy at
  "tapped plate", Gaussian sigma 0.1.
`metric` is the number the paper's table reports for the task: success for most, mean subtask success
for UpDown3Times, the continuous spatial score for UpDownSpatial.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

SIGMA_PLACE = 0.05
SIGMA_PLATE = 0.1
SPATIAL_SUCCESS = 0.8  # spatial score counted as a success for demo checks (d <= 3.3 cm)

EXPECTED_COUNTS = {
    "UpDown": {"grabbed box": 1, "retracted": 1, "placed box": 1},
    "UpDown3Times": {"grabbed box": 3, "retracted": 3, "placed box": 3},
}


@dataclass
class EpisodeScore:
    task: str
    success: bool
    metric: float
    details: dict = field(default_factory=dict)

    def to_dict(self):
        return asdict(self)


def gaussian_xy(a, b, sigma):
    d2 = (a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2
    return math.exp(-d2 / (2 * sigma * sigma)), math.sqrt(d2)


def _counts(events):
    out = {}
    for e in events:
        out[e["event"]] = out.get(e["event"], 0) + 1
    return out


def score_episode(task: str, events: list, layout: dict, final: dict) -> EpisodeScore:
    counts = _counts(events)
    if task in EXPECTED_COUNTS:
        want = EXPECTED_COUNTS[task]
        ok = all(counts.get(k, 0) == v for k, v in want.items()) and not final.get("lifted", False)
        if task == "UpDown3Times":
            metric = min(counts.get("placed box", 0), 3) / 3.0
        else:
            metric = 1.0 if ok else 0.0
        return EpisodeScore(task, ok, metric, {"counts": counts, "expected": want})
    if task == "UpDownSpatial":
        placed = counts.get("placed box", 0) >= 1 and not final.get("lifted", False)
        if not placed:
            return EpisodeScore(task, False, 0.0, {"counts": counts, "reason": "box never placed"})
        s, d = gaussian_xy(final["start_xy"], final["box_xy"], SIGMA_PLACE)
        return EpisodeScore(task, s >= SPATIAL_SUCCESS, s, {"counts": counts, "distance": d})
    if task == "OccludedTap":
        drop = next((e["event"] for e in events if e["event"].startswith("dropped ")), None)
        tap = next((e["event"] for e in events if e["event"].startswith("tapped ")), None)
        drop_side = drop.split()[1] if drop else None
        tap_side = tap.split()[1] if tap else None
        ok = drop_side is not None and drop_side == tap_side
        return EpisodeScore(
            task,
            ok,
            1.0 if ok else 0.0,
            {"drop_side": drop_side, "tap_side": tap_side, "target_side": layout.get("target_side")},
        )
    if task == "PlateRecall":
        tap = next((e for e in events if e["event"] == "tapped plate"), None)
        if tap is None:
            return EpisodeScore(task, False, 0.0, {"reason": "no plate tapped", "counts": counts})
        s, d = gaussian_xy(final["start_xy"], tap["eef_xy"], SIGMA_PLATE)
        ok = tap["plate"] == layout["start_plate"]
        return EpisodeScore(
            task,
            ok,
            1.0 if ok else 0.0,
            {"tapped_plate": tap["plate"], "start_plate": layout["start_plate"], "xy_score": s, "distance": d},
        )
    raise ValueError(f"no scoring for task {task!r}")


def score_env(env) -> EpisodeScore:
    return score_episode(env.TASK, env.progress.events, env.layout, env.progress.final_info())
