"""Context-video collection: the paper's rule-based walk, goal images, evaluation episodes.

For each scene:

1. K rollouts of the collector policy (MoveForward until a collision, then turn 1, 2 or 3
   times with p = 0.5 / 0.3 / 0.2, the turn direction flipping every N collisions) are
   simulated without rendering; the rollout that sees the most distinct target objects is
   kept (ranked by a line-of-sight test: in the field of view, within `sight_range`, no
   wall in between). Blocked MoveForward steps stay in the video, as in the authors'
   Habitat data, and are recorded.
2. The kept rollout is rendered: the context video (MP4), and per frame the pose, the
   collision flag and every object's occlusion-aware visible pixels and surface distance
   (this ground truth stands in for the paper's object detector).
3. For every object seen in the video, goal images are rendered from nearby viewpoints
   that are not context frames, where the object is visible within 1 m.
4. Evaluation episodes, fixed by seed, for two start protocols: "random" (a random
   navigable pose with geodesic distance > 2 m, the paper's text) and "trajectory" (a
   context-trajectory pose within +-100 steps of the frame where the goal was seen, the
   authors' code), each `episodes_per_goal` per goal object.

Everything is written into `<scene_id>.partial/` and renamed when complete.
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from nolo.actions import Action
from nolo.data.dataset import FORMAT_VERSION, Dataset, DatasetError, partial_dir
from nolo.fileio import read_json, write_json, write_npz
from nolo.simulator.backends import DEFAULT_BACKEND, Backend, get_backend
from nolo.simulator.protocol import Pose, Scene, Simulator, SimulatorConfig
from nolo.workers import run_in_workers


@dataclass
class CollectConfig:
    """How context videos, goal images and episodes are made."""

    num_frames: int = 900
    """Frames in the context video (30 s at 30 fps); the walk takes num_frames - 1 steps."""
    rollouts: int = 5
    """K: rollouts simulated per scene; the one seeing the most distinct objects is kept."""
    turn_probs: tuple[float, float, float] = (0.5, 0.3, 0.2)
    """Probabilities of turning 1, 2 or 3 times after a collision."""
    flip_every: int = 3
    """N: the turn direction flips every N collisions."""
    sight_range: float = 6.0
    """Metres within which an object in view counts as seen when ranking rollouts."""
    goal_views: int = 3
    """Goal images per seen object (viewpoints that are not context frames)."""
    goal_min_visible_fraction: float = 0.01
    """A goal image must show at least this fraction of object pixels."""
    episodes_per_goal: int = 10
    """Evaluation episodes per (scene, goal object) in each protocol."""
    min_start_distance: float = 2.0
    """Episode starts are more than this geodesic distance (m) from the goal region."""
    trajectory_window: int = 100
    """Trajectory protocol: start within this many steps of the frame where the goal was seen."""
    fps: int = 30
    """Frame rate written into the MP4."""
    crf: int = 20
    """H.264 quality (lower is better); the video is lossy like a phone's."""
    seed: int = 0
    """Base seed; each scene derives its own from it and its id."""

    def __post_init__(self) -> None:
        if self.num_frames < 10:
            raise ValueError(f"num_frames must be >= 10, got {self.num_frames}")
        if self.rollouts < 1:
            raise ValueError(f"rollouts must be >= 1, got {self.rollouts}")
        if abs(sum(self.turn_probs) - 1.0) > 1e-6 or len(self.turn_probs) != 3:
            raise ValueError(f"turn_probs must be three probabilities summing to 1, got {self.turn_probs}")


@dataclass
class SceneStats:
    scene_id: str
    seconds: float
    frames: int
    distinct_objects_seen: int
    goal_images: int
    episodes: dict[str, int] = field(default_factory=dict)
    skipped: bool = False


def scene_seed(scene_id: str, seed: int, *purpose: str) -> np.random.Generator:
    key = "/".join((scene_id, str(seed), *purpose)).encode()
    return np.random.default_rng(int.from_bytes(hashlib.sha256(key).digest()[:8], "little"))


# --------------------------------------------------------------------------- the walk


def collector_rollout(sim, start: Pose, num_steps: int, cfg: CollectConfig, rng: np.random.Generator):
    """The paper's rule-based policy, simulated without rendering.

    Returns (actions (T,), collisions (T,), poses (T+1, 3)).
    """
    sim.set_pose(start)
    actions, collisions, poses = [], [], [tuple(start)]
    first_dir = Action.TURN_LEFT if rng.random() < 0.5 else Action.TURN_RIGHT
    other_dir = Action.TURN_RIGHT if first_dir == Action.TURN_LEFT else Action.TURN_LEFT
    turn_dir, pending_turns, n_collisions = first_dir, 0, 0
    while len(actions) < num_steps:
        action = turn_dir if pending_turns > 0 else Action.MOVE_FORWARD
        pending_turns = max(pending_turns - 1, 0)
        moved = sim.move(action)
        blocked = action == Action.MOVE_FORWARD and not moved
        actions.append(int(action))
        collisions.append(blocked)
        poses.append(tuple(sim.pose))
        if blocked:
            # the first N collisions turn one way, the next N the other, and so on
            turn_dir = first_dir if (n_collisions // cfg.flip_every) % 2 == 0 else other_dir
            n_collisions += 1
            pending_turns = 1 + int(rng.choice(3, p=cfg.turn_probs))
    return np.array(actions, dtype=np.int8), np.array(collisions, dtype=bool), np.array(poses, dtype=np.float32)


# --------------------------------------------------------------------------- goal images


def _not_a_context_view(pose: Pose, context: np.ndarray) -> bool:
    near = np.hypot(context[:, 0] - pose.x, context[:, 1] - pose.z) < 0.15
    if not near.any():
        return True
    dh = np.abs((context[near, 2] - pose.heading + np.pi) % (2 * np.pi) - np.pi)
    return bool((dh > math.radians(10)).all())


def render_goal_images(sim, object_id: int, context_poses: np.ndarray, cfg: CollectConfig, rng) -> list[tuple[Pose, object]]:
    """Up to cfg.goal_views (pose, observation) pairs showing the object within 1 m."""
    nav = sim.nav
    region = np.argwhere(nav.success_region(object_id))
    if len(region) == 0:
        return []
    obj = sim.spec.targets[object_id]
    min_pixels = cfg.goal_min_visible_fraction * sim.config.resolution**2
    found: list[tuple[Pose, object]] = []
    order = rng.permutation(len(region))[: 30 * cfg.goal_views]
    for idx in order:
        x, z = nav.to_world(*region[idx])
        # look at the object, with some jitter so the views differ
        heading = math.atan2(-(obj.z - z), obj.x - x) + float(rng.uniform(-0.25, 0.25))
        pose = Pose(x, z, math.atan2(math.sin(heading), math.cos(heading)))
        if not _not_a_context_view(pose, context_poses):
            continue
        if any(math.hypot(p.x - x, p.z - z) < 0.3 for p, _ in found):
            continue
        obs = sim.render_at(pose)
        if obs.visible_pixels[object_id] >= min_pixels and obs.distances[object_id] <= sim.config.success_distance:
            found.append((pose, obs))
            if len(found) == cfg.goal_views:
                break
    return found


# --------------------------------------------------------------------------- episodes


def make_episodes(sim, goals: dict[int, list[str]], visible: np.ndarray, context_poses: np.ndarray, cfg: CollectConfig, rng):
    """Evaluation episodes for both protocols; `goals` maps object id -> goal image files."""
    nav = sim.nav
    out = {"random": [], "trajectory": []}
    navigable = np.argwhere(nav.navigable)
    for object_id, images in sorted(goals.items()):
        field_ = nav.distance_field(object_id)
        # protocol (a): random navigable start, geodesic distance > min_start_distance
        far = navigable[field_[navigable[:, 0], navigable[:, 1]] > cfg.min_start_distance]
        far = far[np.isfinite(field_[far[:, 0], far[:, 1]])]
        if len(far):
            picks = rng.choice(len(far), size=min(cfg.episodes_per_goal, len(far)), replace=False)
            for k, p in enumerate(picks):
                x, z = nav.to_world(*far[p])
                heading = float(rng.integers(12)) * math.pi / 6
                out["random"].append(
                    {
                        "episode_id": f"{sim.spec.scene_id}-o{object_id:02d}-r{k}",
                        "object_id": object_id,
                        "goal_image": images[k % len(images)],
                        "start": [x, z, heading],
                        "geodesic_distance": float(field_[tuple(far[p])]),
                    }
                )
        # protocol (b): a context pose within +-window steps of the frame where the goal was seen best
        seen_at = int(np.argmax(visible[:, object_id]))
        lo, hi = max(0, seen_at - cfg.trajectory_window), min(len(context_poses) - 1, seen_at + cfg.trajectory_window)
        dist = {t: nav.geodesic_distance(float(context_poses[t, 0]), float(context_poses[t, 1]), object_id) for t in range(lo, hi + 1)}
        steps = [t for t, d in dist.items() if cfg.min_start_distance < d < math.inf]
        if steps:
            picks = rng.choice(len(steps), size=min(cfg.episodes_per_goal, len(steps)), replace=False)
            for k, p in enumerate(sorted(picks)):
                t = steps[p]
                x, z, heading = (float(v) for v in context_poses[t])
                out["trajectory"].append(
                    {
                        "episode_id": f"{sim.spec.scene_id}-o{object_id:02d}-t{k}",
                        "object_id": object_id,
                        "goal_image": images[k % len(images)],
                        "start": [x, z, heading],
                        "geodesic_distance": dist[t],
                        "context_step": int(t),
                        "goal_seen_step": seen_at,
                    }
                )
    return out


# --------------------------------------------------------------------------- one scene


def collect_scene(sim: Simulator, spec: Scene, out_root: str | os.PathLike, cfg: CollectConfig, progress=None,
                  backend: str = DEFAULT_BACKEND) -> SceneStats:
    """Collect one scene into out_root/<scene_id>/ (atomically). `sim` is a simulator of `backend`
    (the name meta.json records), with a scene loaded or not."""
    import cv2

    from nolo.data.video import write_video

    t0 = time.time()
    out_root = Path(out_root)
    final = out_root / spec.scene_id
    if (final / "meta.json").is_file():
        return SceneStats(spec.scene_id, 0.0, 0, 0, 0, skipped=True)
    work = partial_dir(out_root, spec.scene_id)
    if work.exists():
        shutil.rmtree(work)  # leftovers of an interrupted run
    work.mkdir(parents=True)

    sim.load_scene(spec)
    steps = cfg.num_frames - 1

    # 1. K rollouts without rendering; keep the most object-diverse one
    best = None
    rollout_scores = []
    for k in range(cfg.rollouts):
        rng = scene_seed(spec.scene_id, cfg.seed, "rollout", str(k))
        start = sim.nav.sample_pose(rng)
        actions, collisions, poses = collector_rollout(sim, start, steps, cfg, rng)
        score = len(sim.objects_in_sight(poses, cfg.sight_range))
        rollout_scores.append(score)
        if best is None or score > best[0]:
            best = (score, k, start, actions, collisions, poses)
    _, best_k, start, actions, collisions, poses = best

    # 2. render the kept rollout
    n_targets = len(spec.targets)
    visible = np.zeros((cfg.num_frames, n_targets), dtype=np.int32)
    distances = np.zeros((cfg.num_frames, n_targets), dtype=np.float32)
    true_poses = np.zeros((cfg.num_frames, 3), dtype=np.float32)

    def frames():
        obs = sim.reset(start)  # the exact float64 start: the replay repeats the rollout bit for bit
        for t in range(cfg.num_frames):
            if t > 0:
                obs = sim.step(int(actions[t - 1]))
                if obs.collision != bool(collisions[t - 1]):
                    raise RuntimeError(f"{spec.scene_id}: replay diverged from the rollout at step {t}")
            visible[t], distances[t], true_poses[t] = obs.visible_pixels, obs.distances, obs.pose
            if progress is not None and t % 100 == 0:
                progress(t)
            yield obs.frame

    write_video(work / "context.mp4", frames(), fps=cfg.fps, crf=cfg.crf)
    heading_error = np.abs((true_poses[:, 2] - poses[:, 2] + np.pi) % (2 * np.pi) - np.pi)
    if not (np.allclose(true_poses[:, :2], poses[:, :2], atol=1e-4) and (heading_error < 1e-4).all()):
        raise RuntimeError(f"{spec.scene_id}: rendered poses differ from the simulated rollout")
    write_npz(
        work / "trajectory.npz",
        actions=actions,
        collisions=collisions,
        poses=true_poses,
        visible_pixels=visible,
        distances=distances,
    )

    # 3. goal images for every object seen in the video
    min_px = sim.config.min_visible_pixels
    seen = [i for i in range(n_targets) if (visible[:, i] >= min_px).any()]
    goal_rng = scene_seed(spec.scene_id, cfg.seed, "goals")
    goal_entries, goal_files = [], {}
    (work / "goals").mkdir()
    for i in seen:
        for k, (pose, obs) in enumerate(render_goal_images(sim, i, true_poses, cfg, goal_rng)):
            name = f"goals/o{i:02d}_{k}.png"
            # OpenCV's PNG writer at a light compression level: ~10x faster than the default
            cv2.imwrite(str(work / name), cv2.cvtColor(obs.frame, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 3])
            goal_entries.append(
                {
                    "object_id": i,
                    "category": spec.targets[i].category,
                    "image": name,
                    "pose": list(pose),
                    "distance": float(obs.distances[i]),
                    "visible_pixels": int(obs.visible_pixels[i]),
                }
            )
            goal_files.setdefault(i, []).append(name)
    write_json(work / "goals.json", goal_entries)

    # 4. evaluation episodes
    episodes = make_episodes(sim, goal_files, visible, true_poses, cfg, scene_seed(spec.scene_id, cfg.seed, "episodes"))
    write_json(work / "episodes.json", episodes)

    meta = {
        "format_version": FORMAT_VERSION,
        "scene_id": spec.scene_id,
        "family": spec.family,
        "topology": spec.topology,
        "layout": spec.layout,
        "split": spec.split,
        "num_frames": cfg.num_frames,
        "fps": cfg.fps,
        "resolution": sim.config.resolution,
        "simulator": {"backend": backend, **asdict(sim.config)},
        "collector": {
            **asdict(cfg),
            "kept_rollout": best_k,
            "rollout_objects_in_sight": rollout_scores,
            "collisions": int(collisions.sum()),
        },
        "objects": [
            {"id": o.id, "category": o.category, "kind": o.kind, "asset": o.asset, "x": o.x, "z": o.z, "dir": o.dir,
             "radius": o.radius, "height": o.height, "size": o.size}
            for o in spec.targets
        ],
        "objects_seen": seen,
        "scene": spec.to_dict(),
    }
    write_json(work / "meta.json", meta)
    os.replace(work, final)  # the scene appears whole or not at all
    return SceneStats(
        spec.scene_id,
        time.time() - t0,
        cfg.num_frames,
        len(seen),
        len(goal_entries),
        {k: len(v) for k, v in episodes.items()},
    )


# --------------------------------------------------------------------------- many scenes

_worker: dict = {}


def _worker_init(sim_config: dict, backend: Backend) -> None:
    backend = get_backend(backend)
    _worker.clear()
    _worker["backend"], _worker["sim"] = backend, backend.create(SimulatorConfig(**sim_config))


def _worker_collect(scene_id: str, out_root: str, cfg: dict) -> SceneStats:
    cfg = dict(cfg)
    cfg["turn_probs"] = tuple(cfg["turn_probs"])
    backend = _worker["backend"]
    return collect_scene(_worker["sim"], backend.scene(scene_id), out_root, CollectConfig(**cfg), backend=backend.name)


def _check_compatible(out_root: Path, sim_config: SimulatorConfig, cfg: CollectConfig) -> None:
    """Refuse to mix scenes of different resolutions or video lengths in one dataset folder."""
    if not out_root.is_dir():
        return
    for sid in Dataset(out_root).scene_ids():
        meta = read_json(out_root / sid / "meta.json")
        if meta.get("resolution") != sim_config.resolution or meta.get("num_frames") != cfg.num_frames:
            raise DatasetError(
                f"{out_root} already holds {sid} at {meta.get('resolution')} px / {meta.get('num_frames')} frames; "
                f"asked for {sim_config.resolution} px / {cfg.num_frames} frames: use another output folder"
            )
        return


def collect(
    scene_ids: list[str],
    out_root: str | os.PathLike,
    sim_config: SimulatorConfig | None = None,
    cfg: CollectConfig | None = None,
    workers: int = 1,
    show_progress: bool = True,
    backend: str | Backend = DEFAULT_BACKEND,
) -> list[SceneStats]:
    """Collect scenes in parallel worker processes; complete scenes are skipped (resumable).

    `backend` names the simulator backend (nolo.simulator.register_backend) whose scenes the
    ids are; meta.json records it, and evaluation builds the same backend from it.
    """
    from tqdm import tqdm

    backend = get_backend(backend)
    for sid in scene_ids:
        backend.scene(sid)  # an unknown id fails here, before any worker starts
    sim_config = sim_config or SimulatorConfig()
    cfg = cfg or CollectConfig()
    out_root = Path(out_root)
    _check_compatible(out_root, sim_config, cfg)
    out_root.mkdir(parents=True, exist_ok=True)
    todo = [s for s in scene_ids if not (out_root / s / "meta.json").is_file()]
    stats = [SceneStats(s, 0.0, 0, 0, 0, skipped=True) for s in scene_ids if s not in todo]
    bar = tqdm(total=len(scene_ids), initial=len(stats), desc="collect", unit="scene", disable=not show_progress)
    try:
        if workers <= 1:
            _worker_init(asdict(sim_config), backend)
            for sid in todo:
                stats.append(_worker_collect(sid, str(out_root), asdict(cfg)))
                bar.update(1)
        else:

            def done(st: SceneStats) -> None:
                stats.append(st)
                bar.update(1)

            run_in_workers(_worker_collect, [(sid, str(out_root), asdict(cfg)) for sid in todo], workers,
                           initializer=_worker_init, initargs=(asdict(sim_config), backend), on_result=done)
    finally:
        bar.close()
    return stats
