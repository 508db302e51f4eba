"""Navigation metrics: SR, SPL, TL, NE per episode, aggregated per scene, split and seed.

    SR   success (0 / 1)
    SPL  S * l / max(p, l): l = geodesic shortest-path length from the start to the goal's
         success region, p = the agent's path length (sum of its moves, metres)
    TL   trajectory length: primitive actions executed (steps, STOP included)
    NE   navigation error: geodesic distance (m) from the final position to the success region

A split's value is the mean over its scenes of each scene's mean over episodes (the paper
averages "in all testing scenes"); with several training seeds of one method, each seed is
aggregated alone and the table gives the mean and the standard deviation over seeds.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

METRICS = ("sr", "spl", "tl", "ne")
PERCENT = ("sr", "spl")  # shown as percentages in tables


def path_length(points) -> float:
    """Sum of the distances between consecutive (x, z[, heading]) points, metres."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f"path points must be (N, 2) or (N, 3), got shape {pts.shape}")
    if len(pts) < 2:
        return 0.0
    return float(np.hypot(*np.diff(pts[:, :2], axis=0).T).sum())


def spl(success: bool, shortest: float, taken: float) -> float:
    """Success weighted by (normalised inverse) path length, S * l / max(p, l)."""
    if not math.isfinite(shortest) or shortest < 0:
        raise ValueError(f"shortest path length must be finite and >= 0, got {shortest}")
    if taken < 0:
        raise ValueError(f"path length must be >= 0, got {taken}")
    if not success:
        return 0.0
    if shortest == 0.0:  # started inside the success region: any successful path is optimal
        return 1.0
    return float(shortest / max(taken, shortest))


@dataclass(frozen=True)
class EpisodeMetrics:
    sr: float
    spl: float
    tl: float
    ne: float

    def as_dict(self) -> dict[str, float]:
        return {"sr": self.sr, "spl": self.spl, "tl": self.tl, "ne": self.ne}


def episode_metrics(success: bool, shortest: float, path: float, steps: int, final_distance: float) -> EpisodeMetrics:
    """The four numbers of one episode. `path` is the agent's path length in metres."""
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if final_distance < 0 or math.isnan(final_distance):
        raise ValueError(f"final geodesic distance must be >= 0, got {final_distance}")
    return EpisodeMetrics(float(bool(success)), spl(success, shortest, path), float(steps), float(final_distance))


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else math.nan


def aggregate(records: Iterable[dict], by: tuple[str, ...] = ("method", "seed", "split")) -> dict[tuple, dict]:
    """Mean metrics per group of `by` keys: per scene first, then over the group's scenes.

    Each record needs the `by` keys, "scene_id" and the metric keys (sr, spl, tl, ne).
    Returns {group key tuple: {"sr", "spl", "tl", "ne", "episodes", "scenes"}}.
    """
    per_scene: dict[tuple, dict[str, dict[str, list[float]]]] = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    for r in records:
        missing = [k for k in (*by, "scene_id", *METRICS) if k not in r]
        if missing:
            raise ValueError(f"episode record {r.get('episode_id', '?')} lacks {', '.join(missing)}")
        group = tuple(r[k] for k in by)
        for m in METRICS:
            per_scene[group][r["scene_id"]][m].append(float(r[m]))
    out = {}
    for group, scenes in per_scene.items():
        row = {m: _mean([_mean(s[m]) for s in scenes.values()]) for m in METRICS}
        row["episodes"] = sum(len(s["sr"]) for s in scenes.values())
        row["scenes"] = len(scenes)
        out[group] = row
    return out


def per_scene(records: Iterable[dict], by: tuple[str, ...] = ("method", "seed", "split")) -> dict[tuple, dict]:
    """Mean metrics per (by..., scene_id)."""
    return aggregate(records, by=(*by, "scene_id"))


def over_seeds(per_seed: dict[tuple, dict], seed_position: int = 1) -> dict[tuple, dict]:
    """Mean and standard deviation over seeds of aggregated rows.

    `per_seed` is aggregate()'s output; the key element at `seed_position` is the seed. The
    result is keyed by the remaining elements: {metric: mean, metric + "_std": std (ddof 0,
    0 for one seed), "seeds": n, "episodes": total}.
    """
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for key, row in per_seed.items():
        groups[key[:seed_position] + key[seed_position + 1 :]].append(row)
    out = {}
    for key, rows in groups.items():
        row: dict[str, float] = {}
        for m in METRICS:
            vals = [r[m] for r in rows]
            row[m] = float(np.mean(vals))
            row[m + "_std"] = float(np.std(vals))
        row["seeds"] = len(rows)
        row["episodes"] = sum(r["episodes"] for r in rows)
        out[key] = row
    return out
