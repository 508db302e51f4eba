"""Why did the episodes fail? Did the robot ever see its goal, and how close?

    .venv/bin/python benchmarks/probes/goal_sightings.py DATASET RESULTS.jsonl [--stride 2] [--json out.json]

Re-renders the recorded path of every episode of a `nolo eval` results file (any method) and
asks the simulator, at every `stride`-th pose, whether the goal object was visible (at least
the backend's minimum visible pixels) and how far it was. Each episode falls in one class:

    success              reached the goal
    never seen           failed, and the goal never came into view: the navigator did not get
                         the robot to where the goal can be seen (finding the way, exploring)
    seen only far        failed, the goal seen only more than `--near` metres away
    seen near            failed although the goal was in view within `--near` metres: the last
                         metres (approach, obstacles in front of the object) failed

Prints a Markdown table (episodes per class, share, mean steps to the first sighting) and,
with `--json`, one record per episode.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

CLASSES = ("success", "never seen", "seen only far", "seen near")


def classify(success: bool, visible_distances: np.ndarray, near: float) -> str:
    """The class of one episode from the goal's distance at each sampled pose (inf: not visible)."""
    if success:
        return "success"
    seen = np.isfinite(visible_distances)
    if not seen.any():
        return "never seen"
    return "seen near" if float(visible_distances[seen].min()) <= near else "seen only far"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("results", help="results.jsonl of a `nolo eval` run (with recorded paths)")
    ap.add_argument("--stride", type=int, default=2, help="every this-many-th pose of a path is rendered")
    ap.add_argument("--near", type=float, default=3.0, help="metres: a sighting this close counts as near")
    ap.add_argument("--json", default=None, metavar="FILE", help="one record per episode")
    args = ap.parse_args(argv)
    if not Path(args.results).is_file():
        ap.error(f"results file not found: {args.results}")
    if args.stride < 1 or args.near <= 0:
        ap.error("--stride must be >= 1 and --near > 0")
    if args.json is not None and (Path(args.json).exists() or not Path(args.json).resolve().parent.is_dir()):
        ap.error(f"--json {args.json}: exists already, or its folder does not")
    try:
        rows = [json.loads(line) for line in open(args.results) if line.strip()]
    except json.JSONDecodeError as exc:
        ap.error(f"{args.results} is not a results.jsonl (one JSON record per line): {exc}")
    rows = [r for r in rows if isinstance(r, dict) and r.get("path")]
    if not rows:
        ap.error(f"{args.results} has no episode with a recorded path")

    from nolo.data.dataset import Dataset, DatasetError
    from nolo.simulator.backends import get_backend, make_simulator
    from nolo.simulator.protocol import Pose

    try:
        scenes = {s.scene_id: s for s in Dataset(args.dataset).scenes()}
    except DatasetError as exc:
        ap.error(str(exc))
    missing = sorted({r.get("scene_id") for r in rows} - set(scenes))
    if missing:
        ap.error(f"scenes of {args.results} not in {args.dataset}: {', '.join(map(str, missing[:5]))}")
    sims: dict = {}
    loaded: dict = {}  # backend -> the scene id its simulator holds
    records = []
    for r in sorted(rows, key=lambda r: r["scene_id"]):
        scene = scenes[r["scene_id"]]
        sim = sims.get(scene.backend) or sims.setdefault(scene.backend, make_simulator(scene.backend, scene.simulator_config))
        if loaded.get(scene.backend) != scene.scene_id:
            sim.load_scene(get_backend(scene.backend).scene(scene.scene_id))
            loaded[scene.backend] = scene.scene_id
        oid = int(r["object_id"])
        poses = r["path"][:: args.stride]
        dist = np.full(len(poses), np.inf)
        for i, p in enumerate(poses):
            obs = sim.render_at(Pose(*p))
            if obs.visible_pixels[oid] >= sim.config.min_visible_pixels:
                dist[i] = float(obs.distances[oid])
        seen = np.isfinite(dist)
        records.append({
            "episode_id": r["episode_id"], "method": r.get("method"), "success": bool(r["success"]),
            "class": classify(bool(r["success"]), dist, args.near),
            "first_seen_step": int(np.argmax(seen)) * args.stride if seen.any() else None,
            "closest_seen_m": float(dist[seen].min()) if seen.any() else None,
            "seen_share": float(seen.mean()),
        })
        print(f"{r['episode_id']}: {records[-1]['class']}", file=sys.stderr)
    for sim in sims.values():
        sim.close()

    n = len(records)
    print(f"{n} episodes of {args.results}; goal visible = at least the backend's minimum visible pixels; near = within {args.near:g} m\n")
    print("| episodes | count | share (%) | mean step of the first sighting |")
    print("|---|---|---|---|")
    for c in CLASSES:
        rs = [x for x in records if x["class"] == c]
        first = [x["first_seen_step"] for x in rs if x["first_seen_step"] is not None]
        print(f"| {c} | {len(rs)} | {100 * len(rs) / n:.1f} | {np.mean(first):.0f} |" if first else
              f"| {c} | {len(rs)} | {100 * len(rs) / n:.1f} | - |")
    if args.json is not None:
        tmp = Path(args.json).with_suffix(".tmp")
        tmp.write_text(json.dumps(records, indent=1))
        tmp.replace(args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
