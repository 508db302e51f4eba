"""How much of each house does its context video cover, and do episodes that start off the walk succeed?

    .venv/bin/python benchmarks/probes/walk_coverage.py DATASET [--split test] [--protocol random]
        [--results EVAL_DIR ...]

Per scene of the split: the navigable floor area and the share of it within 1 m of where the
context video's camera went (the simulator's poses of its frames); per episode of the protocol: how far its start and its goal's
success region lie from the walk. With `--results` (folders written by `nolo eval`,
each with a results.jsonl): the success rate by the start's distance from the walk, and how
many of the episodes that start more than 1.5 m from it ever come within 0.5 m of it (from
the episodes' recorded paths), and after how many steps (median); and the success rate of
the episodes whose start and goal region are both on the walk (what a map of the walk
serves end to end) against the others. Nothing here is seen by a
navigator: it says which episodes a map of the walk can help with at all.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

NEAR_METRES = 1.0
"""Floor within this distance of the walk counts as covered by the video."""
FAR_START = 1.5
"""A start farther than this from the walk is off it."""
REACHED = 0.5
"""An episode reaches the walk when its path comes this near."""
BINS = ((0.0, 0.5), (0.5, 1.5), (1.5, 3.0), (3.0, float("inf")))
"""Start-to-walk distance bins (metres) of the success table."""


def walk_distance(grid, positions: np.ndarray) -> np.ndarray:
    """Metres from every cell of ``grid`` (a NavigationGrid) to the nearest cell the walk's
    ``positions`` (N, 2: x, z) stood in (straight-line, through walls)."""
    from scipy import ndimage

    walk = np.zeros(grid.shape, dtype=bool)
    for x, z in np.asarray(positions, dtype=np.float64)[:, :2]:
        r, c = grid.to_cell(float(x), float(z))
        if 0 <= r < grid.shape[0] and 0 <= c < grid.shape[1]:
            walk[r, c] = True
    if not walk.any():
        raise ValueError("the walk's positions are all outside the scene's grid")
    return ndimage.distance_transform_edt(~walk) * grid.cell


def at(field: np.ndarray, grid, x: float, z: float) -> float:
    r, c = grid.to_cell(float(x), float(z))
    r, c = min(max(r, 0), field.shape[0] - 1), min(max(c, 0), field.shape[1] - 1)
    return float(field[r, c])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--split", default="test")
    ap.add_argument("--protocol", default="random")
    ap.add_argument("--results", nargs="*", default=[], help="folders written by `nolo eval` (results.jsonl in each)")
    args = ap.parse_args(argv)
    if not Path(args.dataset).is_dir():
        ap.error(f"dataset {args.dataset} is not a folder")
    runs = {}
    for d in args.results:
        if not (Path(d) / "results.jsonl").is_file():
            ap.error(f"--results {d} has no results.jsonl (a folder written by `nolo eval`)")
        try:
            runs[d] = [json.loads(line) for line in open(Path(d) / "results.jsonl") if line.strip()]
            if not all({"episode_id", "success", "path"} <= set(r) for r in runs[d]):
                raise ValueError("a record lacks episode_id, success or path")
        except (ValueError, TypeError) as e:
            ap.error(f"--results {d}: results.jsonl is damaged ({e})")

    from nolo.data.dataset import Dataset
    from nolo.simulator.navigation import NavigationGrid
    from nolo.simulator.scenes import scene_from_id

    ds = Dataset(args.dataset)
    scenes = ds.scenes(split=args.split)
    if not scenes:
        ap.error(f"{args.dataset} has no scenes in split {args.split!r}")
    episodes, fields = {}, {}
    print(f"{'scene':<16} {'floor m2':>9} {'covered':>8}")
    covered = []
    for sc in scenes:
        grid = NavigationGrid(scene_from_id(sc.scene_id), sc.simulator_config.agent_radius)
        field = walk_distance(grid, np.asarray(sc.poses))
        fields[sc.scene_id] = (grid, field)
        share = float((field[grid.navigable] <= NEAR_METRES).mean())
        covered.append(share)
        print(f"{sc.scene_id:<16} {grid.navigable.sum() * grid.cell ** 2:>9.0f} {share:>8.0%}")
        for ep in sc.episodes(args.protocol):
            region = grid.success_region(ep.object_id)
            episodes[ep.episode_id] = (sc.scene_id, at(field, grid, *ep.start[:2]),
                                       float(field[region].min()) if region.any() else float("inf"))
    starts = np.array([e[1] for e in episodes.values()])
    goals = np.array([e[2] for e in episodes.values()])
    print(f"\nfloor covered (within {NEAR_METRES:g} m of the walk): mean {np.mean(covered):.0%} over {len(scenes)} scenes")
    served = (starts <= FAR_START) & (goals <= NEAR_METRES)
    print(f"{len(episodes)} episodes: start more than {FAR_START:g} m from the walk {np.sum(starts > FAR_START)}, "
          f"more than 3 m {np.sum(starts > 3.0)}; goal region more than {NEAR_METRES:g} m from it {np.sum(goals > NEAR_METRES)}; "
          f"both on the walk (start within {FAR_START:g} m, goal region within {NEAR_METRES:g} m) {served.sum()} ({served.mean():.0%})")

    for d, rows in runs.items():
        rows = [r for r in rows if r["episode_id"] in episodes]
        if not rows:
            print(f"\n{d}: none of its episodes is in {args.split} / {args.protocol}")
            continue
        print(f"\n{d} ({len(rows)} episodes, SR {np.mean([r['success'] for r in rows]):.1%})")
        for lo, hi in BINS:
            sel = [r for r in rows if lo <= episodes[r["episode_id"]][1] < hi]
            sr = f"{np.mean([r['success'] for r in sel]):.1%}" if sel else "-"
            print(f"  start {lo:g}-{hi:g} m from the walk: {len(sel):>3} episodes, SR {sr}")
        on = [r["success"] for r in rows if episodes[r["episode_id"]][1] <= FAR_START and episodes[r["episode_id"]][2] <= NEAR_METRES]
        off = [r["success"] for r in rows if not (episodes[r["episode_id"]][1] <= FAR_START and episodes[r["episode_id"]][2] <= NEAR_METRES)]
        print(f"  start and goal region both on the walk: {len(on)} episodes, SR {np.mean(on) if on else 0:.1%}; "
              f"the others: {len(off)}, SR {np.mean(off) if off else 0:.1%}")
        far, firsts = 0, []
        for r in rows:
            sid, start, _ = episodes[r["episode_id"]]
            if start <= FAR_START:
                continue
            far += 1
            grid, field = fields[sid]
            near = [k for k, (x, z, *_) in enumerate(r["path"]) if at(field, grid, x, z) <= REACHED]
            if near:
                firsts.append(near[0])
        median = f", after a median {np.median(firsts):.0f} steps" if firsts else ""
        print(f"  of the {far} starting off the walk, {len(firsts)} come within {REACHED:g} m of it{median}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
