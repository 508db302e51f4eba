"""Egocentric videos with known per-step actions from engines that are not nolo's house simulator.

    .venv/bin/python benchmarks/engines/make_engine_videos.py OUT [--steps 350] [--only doom mujoco miniworld] [--seed-offset 50]

Engines (all from PyPI; install with ``.venv/bin/pip install -e .[engines]``):

* MiniWorld stock environments: narrow / wide lenses, short / long steps, 20-45 degree turns.
* ViZDoom (bundled my_way_home maze and freedoom2 MAP01, nothing downloaded): a corridor maze;
  Doom's own physics, forward moves slide along walls; "momentum" videos capture the frame
  before the player has stopped, so part of a move spills into the next step.
* MuJoCo: a grid maze built in code (MJCF), textured walls, rendered offscreen (MUJOCO_GL=egl
  or osmesa); a camera body moved by commanded steps, with momentum (a fraction of the previous
  step's motion carries into the next) and partial turns (random angles).

Every video follows the collector's rule: forward until blocked, then turn 1-3 times (0.5 /
0.3 / 0.2) in a random direction; everything is seeded. Written per video into OUT:
``NAME.mp4`` (H.264, crf 18) and ``NAME.npz`` with ``actions`` (N-1,) commanded primitive
actions (0 forward, 1 left, 2 right), ``motion`` (N-1, 3): the true motion of each pair in the
first frame's camera frame (forward, rightward translation in the engine's units, yaw in degrees,
left positive), ``consistent`` (N-1,) bool: the true motion matches the commanded action
cleanly (see `consistency`), ``blocked`` (N-1,). ``OUT/index.json`` lists the videos.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

os.environ.setdefault("PYGLET_HEADLESS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

FORWARD, LEFT, RIGHT = 0, 1, 2


@dataclass
class Spec:
    """One video: engine, picture size and how the camera moves."""

    name: str
    engine: str  # miniworld | doom | mujoco
    size: int  # frame width in pixels (64 or 224)
    seed: int = 0
    steps: int = 350
    env: str = ""  # MiniWorld env / Doom scenario
    fov: float = 60.0  # vertical field of view (MiniWorld, MuJoCo), degrees
    step: float = 0.25  # forward step (m; Doom: tics of thrust)
    turn: float = 30.0  # turn angle, degrees
    turn_range: tuple[float, float] | None = None  # partial turns: each turn's angle drawn from this range
    momentum: float = 0.0  # fraction of the previous step's motion that spills into this one
    drift: float = 0.0  # lateral drift per step, fraction of the step (random sign)
    substeps: int = 1  # frames per step (2: the motion split over two pairs, a higher frame rate)
    settle: bool = True  # Doom: wait until the player stops before the frame is taken
    extra: dict = field(default_factory=dict)


def specs(steps: int) -> list[Spec]:
    s = steps
    return [
        Spec("miniworld-maze-narrow-224", "miniworld", 224, 1, s, "Maze", fov=45.0, step=0.25, turn=30.0),
        Spec("miniworld-fourrooms-wide-64", "miniworld", 64, 2, s, "FourRooms", fov=100.0, step=0.15, turn=20.0),
        Spec("miniworld-threerooms-long-224", "miniworld", 224, 3, s, "ThreeRooms", fov=70.0, step=0.4, turn=45.0),
        Spec("doom-maze-224", "doom", 224, 1, s, "my_way_home", step=6, turn=30.0),
        Spec("doom-maze-64", "doom", 64, 2, s, "my_way_home", step=6, turn=30.0),
        Spec("doom-maze-momentum-224", "doom", 224, 3, s, "my_way_home", step=6, turn=30.0, settle=False),
        Spec("doom-freedoom2-224", "doom", 224, 4, s, "freedoom2", step=8, turn=45.0),
        Spec("mujoco-maze-64", "mujoco", 64, 1, s, fov=60.0, step=0.25, turn=30.0),
        Spec("mujoco-maze-224", "mujoco", 224, 2, s, fov=75.0, step=0.3, turn=30.0),
        Spec("mujoco-momentum-64", "mujoco", 64, 3, s, fov=60.0, step=0.25, turn=30.0, momentum=0.35),
        Spec("mujoco-partial-224", "mujoco", 224, 4, s, fov=60.0, step=0.25, turn=30.0, turn_range=(15.0, 45.0),
             momentum=0.2),
    ]


# ----------------------------------------------------------------------------------------- rule


class Rule:
    """The collector's rule: forward until blocked, then 1-3 turns in one random direction."""

    def __init__(self, rng: np.random.Generator):
        self.rng, self.pending = rng, []

    def next(self) -> int:
        return self.pending.pop() if self.pending else FORWARD

    def blocked(self) -> None:
        n = int(self.rng.choice([1, 2, 3], p=[0.5, 0.3, 0.2]))
        self.pending = [int(self.rng.choice([LEFT, RIGHT]))] * n


def relative_motion(p0, p1) -> tuple[float, float, float]:
    """(forward, right, yaw left-positive degrees) from pose p0=(x, y, yaw_deg) to p1, in p0's frame
    (x, y a right-handed ground plane, yaw counter-clockwise from +x)."""
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    th = math.radians(p0[2])
    fwd = dx * math.cos(th) + dy * math.sin(th)
    right = dx * math.sin(th) - dy * math.cos(th)
    dyaw = (p1[2] - p0[2] + 180.0) % 360.0 - 180.0
    return fwd, right, dyaw


def consistency(actions: np.ndarray, motion: np.ndarray, commanded_turn: np.ndarray, step: float) -> np.ndarray:
    """Pairs whose true motion is what the action says, and nothing else.

    forward: |yaw| < 3 degrees and a sideways slip under 0.3 of a step (a blocked move, no motion, counts);
    turn: the yaw has the action's sign and at least 0.6 of the commanded angle, and the
    camera translated by under 0.3 of a step. ``step`` is the video's typical forward step (its units).
    """
    fwd, right, yaw = motion.T
    trans = np.hypot(fwd, right)
    ok_f = (actions == FORWARD) & (np.abs(yaw) < 3.0) & (np.abs(right) < 0.3 * step)
    sign = np.where(actions == LEFT, 1.0, -1.0)
    ok_t = (actions != FORWARD) & (sign * yaw >= 0.6 * np.abs(commanded_turn)) & (trans < 0.3 * step)
    return ok_f | ok_t


# ------------------------------------------------------------------------------ kinematic walkers


class Kinematic:
    """Commanded steps with optional momentum, drift, partial turns and sub-steps, for engines whose
    camera pose is set directly (MiniWorld, MuJoCo). Subclasses: pose(), place(fwd, right, yaw) -> moved, render()."""

    def __init__(self, spec: Spec, rng: np.random.Generator):
        self.spec, self.rng = spec, rng
        self.prev = np.zeros(3)  # commanded (forward, right, yaw) of the previous step

    def command(self, action: int) -> tuple[np.ndarray, float]:
        s = self.spec
        if action == FORWARD:
            drift = s.drift * s.step * self.rng.choice([-1.0, 1.0]) if s.drift else 0.0
            m = np.array([s.step, drift, 0.0])
            angle = 0.0
        else:
            angle = float(self.rng.uniform(*s.turn_range)) if s.turn_range else s.turn
            angle = angle if action == LEFT else -angle
            m = np.array([0.0, 0.0, angle])
        applied = (1.0 - s.momentum) * m + s.momentum * self.prev
        self.prev = m
        return applied, angle

    def run(self) -> tuple[list[np.ndarray], list[int], list[np.ndarray], list[float], list[bool]]:
        s = self.spec
        rule = Rule(self.rng)
        frames = [self.render()]
        actions, motion, turns, blocked = [], [], [], []
        while len(actions) < s.steps * s.substeps:
            act = rule.next()
            applied, angle = self.command(act)
            hit = False
            for _ in range(s.substeps):
                p0 = self.pose()
                part = applied / s.substeps
                if part[2]:
                    self.turn(part[2])
                if part[0] or part[1]:
                    hit |= not self.move(part[0], part[1])
                frames.append(self.render())
                actions.append(act)
                motion.append(np.array(relative_motion(p0, self.pose())))
                turns.append(angle / s.substeps)
                blocked.append(False)
            if act == FORWARD and hit:
                blocked[-1] = True
                rule.blocked()
        return frames, actions, motion, turns, blocked


class MiniWorldWalker(Kinematic):
    def __init__(self, spec: Spec, rng: np.random.Generator):
        super().__init__(spec, rng)
        from nolo.labeling.miniworld_walks import make_env

        self.env = make_env(spec.env, size=spec.size, fov_y=spec.fov, pitch=spec.extra.get("pitch", -8.0))
        self.env.reset(seed=spec.seed)

    def pose(self):
        a = self.env.agent
        # MiniWorld's ground plane is (x, z) with dir_vec = (cos d, 0, -sin d): map to (x, -z).
        return float(a.pos[0]), float(-a.pos[2]), math.degrees(a.dir)

    def turn(self, deg):
        self.env.turn_agent(deg)

    def move(self, fwd, right):
        return bool(self.env.move_agent(fwd, right))

    def render(self):
        return self.env.render_obs()

    def close(self):
        self.env.close()


# MuJoCo maze ------------------------------------------------------------------------------------


def maze_walls(rng: np.random.Generator, n: int = 5, cell: float = 1.2) -> list[tuple[float, float, float, float]]:
    """Wall segments (x0, y0, x1, y1) of a random depth-first maze of n x n cells, with a few loops."""
    right = np.ones((n, n), bool)  # wall on the +x side of cell (i, j)
    up = np.ones((n, n), bool)  # wall on the +y side
    seen = np.zeros((n, n), bool)
    stack = [(0, 0)]
    seen[0, 0] = True
    while stack:
        i, j = stack[-1]
        nb = [(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))
              if 0 <= i + di < n and 0 <= j + dj < n and not seen[i + di, j + dj]]
        if not nb:
            stack.pop()
            continue
        a, b = nb[int(rng.integers(len(nb)))]
        if a != i:
            right[min(a, i), j] = False
        else:
            up[i, min(b, j)] = False
        seen[a, b] = True
        stack.append((a, b))
    for _ in range(n):  # loops: open walls at random, so the walk sees rooms, not only corridors
        i, j = rng.integers(n - 1), rng.integers(n - 1)
        (right if rng.random() < 0.5 else up)[i, j] = False
    walls = [(0, 0, n * cell, 0), (0, 0, 0, n * cell), (n * cell, 0, n * cell, n * cell), (0, n * cell, n * cell, n * cell)]
    for i in range(n):
        for j in range(n):
            if right[i, j] and i < n - 1:
                walls.append(((i + 1) * cell, j * cell, (i + 1) * cell, (j + 1) * cell))
            if up[i, j] and j < n - 1:
                walls.append((i * cell, (j + 1) * cell, (i + 1) * cell, (j + 1) * cell))
    return walls


def maze_mjcf(walls, fovy: float, rng: np.random.Generator, pitch: float = -10.0) -> str:
    mats = []
    kinds = [("checker", "0.55 0.35 0.25", "0.85 0.75 0.55"), ("gradient", "0.2 0.4 0.6", "0.8 0.8 0.9"),
             ("checker", "0.3 0.5 0.3", "0.7 0.8 0.6"), ("gradient", "0.6 0.3 0.3", "0.9 0.7 0.6")]
    for k, (b, c1, c2) in enumerate(kinds):
        mats.append(f'<texture name="t{k}" type="2d" builtin="{b}" rgb1="{c1}" rgb2="{c2}" width="128" height="128" '
                    f'mark="random" random="0.08" markrgb="0.1 0.1 0.1"/>'
                    f'<material name="m{k}" texture="t{k}" texrepeat="{2 + k} 2" texuniform="false"/>')
    geoms = []
    for x0, y0, x1, y1 in walls:
        cx, cy, length = (x0 + x1) / 2, (y0 + y1) / 2, math.hypot(x1 - x0, y1 - y0) / 2 + 0.05
        sx, sy = (length, 0.05) if abs(y1 - y0) < 1e-9 else (0.05, length)
        geoms.append(f'<geom type="box" pos="{cx} {cy} 0.6" size="{sx} {sy} 0.6" material="m{int(rng.integers(4))}"/>')
    # Camera looks along the body's +x; xyaxes give camera x = -y (body), camera y = up, tilted by the pitch.
    p = math.radians(pitch)
    return f"""<mujoco>
  <visual><headlight ambient="0.45 0.45 0.45" diffuse="0.4 0.4 0.4"/><quality shadowsize="0"/></visual>
  <asset>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.35 0.35 0.38" rgb2="0.6 0.6 0.6" width="256" height="256"
             mark="random" random="0.05" markrgb="0.9 0.9 0.9"/>
    <material name="floor" texture="floor" texrepeat="12 12"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.7 0.8 0.9" rgb2="0.2 0.3 0.4" width="64" height="64"/>
    {''.join(mats)}
  </asset>
  <worldbody>
    <light pos="3 3 4" dir="0 0 -1" diffuse="0.5 0.5 0.5"/>
    <geom type="plane" size="20 20 0.1" material="floor"/>
    {''.join(geoms)}
    <body name="agent" mocap="true" pos="0.6 0.6 0.9">
      <camera name="eye" fovy="{fovy}" xyaxes="0 -1 0 {-math.sin(p):.5f} 0 {math.cos(p):.5f}"/>
    </body>
  </worldbody>
</mujoco>"""


class MuJoCoWalker(Kinematic):
    RADIUS = 0.2

    def __init__(self, spec: Spec, rng: np.random.Generator):
        super().__init__(spec, rng)
        import mujoco

        self.mj = mujoco
        self.walls = maze_walls(np.random.default_rng(spec.seed + 100))
        self.model = mujoco.MjModel.from_xml_string(maze_mjcf(self.walls, spec.fov, np.random.default_rng(spec.seed)))
        self.data = mujoco.MjData(self.model)
        h = spec.size
        self.renderer = mujoco.Renderer(self.model, h, h)
        cell = 1.2
        self.x, self.y = cell / 2 + cell * int(rng.integers(5)), cell / 2 + cell * int(rng.integers(5))
        self.yaw = float(rng.choice([0.0, 90.0, 180.0, 270.0]))

    def pose(self):
        return self.x, self.y, self.yaw

    def turn(self, deg):
        self.yaw = (self.yaw + deg) % 360.0

    def _free(self, x, y) -> bool:
        for x0, y0, x1, y1 in self.walls:
            px, py = x1 - x0, y1 - y0
            t = min(max(((x - x0) * px + (y - y0) * py) / (px * px + py * py), 0.0), 1.0)
            if math.hypot(x - (x0 + t * px), y - (y0 + t * py)) < self.RADIUS + 0.05:
                return False
        return True

    def move(self, fwd, right):
        th = math.radians(self.yaw)
        x = self.x + fwd * math.cos(th) + right * math.sin(th)
        y = self.y + fwd * math.sin(th) - right * math.cos(th)
        if not self._free(x, y):
            return False
        self.x, self.y = x, y
        return True

    def render(self):
        th = math.radians(self.yaw)
        self.data.mocap_pos[0] = (self.x, self.y, 0.9)
        self.data.mocap_quat[0] = (math.cos(th / 2), 0.0, 0.0, math.sin(th / 2))
        self.mj.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, camera="eye")
        return self.renderer.render().copy()

    def close(self):
        self.renderer.close()


# ViZDoom ----------------------------------------------------------------------------------------


def doom_rollout(spec: Spec, rng: np.random.Generator, seed: int | None = None):
    """Doom's own physics: thrust for `spec.step` tics; turns by an exact angle (delta button).
    settle: idle until the player has stopped (clean steps); else the frame is taken 2 tics after
    the thrust, and the rest of the glide lands in the next pair (momentum)."""
    import cv2
    import vizdoom as vzd

    g = vzd.DoomGame()
    if spec.env == "freedoom2":
        g.set_doom_game_path(os.path.join(os.path.dirname(vzd.__file__), "freedoom2.wad"))
        g.set_doom_map("MAP01")
        g.add_game_args("-nomonsters")
    else:
        g.load_config(os.path.join(vzd.scenarios_path, f"{spec.env}.cfg"))
    import tempfile

    # ViZDoom writes its settings file into the working directory unless told where
    g.set_doom_config_path(os.path.join(tempfile.gettempdir(), "nolo_vizdoom.ini"))
    g.set_window_visible(False)
    g.set_screen_resolution(vzd.ScreenResolution.RES_320X240)
    g.set_screen_format(vzd.ScreenFormat.RGB24)
    g.set_render_hud(False)
    g.set_render_weapon(False)
    g.set_render_crosshair(False)
    g.set_render_messages(False)
    g.set_episode_timeout(10**7)
    g.set_seed(int(spec.seed if seed is None else seed))
    g.set_mode(vzd.Mode.PLAYER)
    g.set_available_buttons([vzd.Button.MOVE_FORWARD, vzd.Button.TURN_LEFT_RIGHT_DELTA])
    g.set_available_game_variables([vzd.GameVariable.POSITION_X, vzd.GameVariable.POSITION_Y, vzd.GameVariable.ANGLE,
                                    vzd.GameVariable.VELOCITY_X, vzd.GameVariable.VELOCITY_Y])
    g.add_game_args("+movebob 0.25")
    g.init()
    g.new_episode()
    h = int(round(spec.size * 240 / 320 / 2)) * 2

    def grab():
        img = g.get_state().screen_buffer
        return cv2.resize(img, (spec.size, h), interpolation=cv2.INTER_AREA)

    def pose():
        v = g.get_state().game_variables
        return float(v[0]), float(v[1]), float(v[2])

    def speed():
        v = g.get_state().game_variables
        return math.hypot(v[3], v[4])

    rule = Rule(rng)
    frames, actions, motion, turns, blocked = [grab()], [], [], [], []
    try:
        while len(actions) < spec.steps and not g.is_episode_finished():
            act = rule.next()
            p0 = pose()
            if act == FORWARD:
                g.make_action([1, 0], int(spec.step))
            else:
                # ViZDoom's delta turn: positive values turn right (clockwise).
                g.make_action([0, spec.turn if act == RIGHT else -spec.turn], 1)
            if spec.settle:
                for _ in range(40):
                    if g.is_episode_finished() or speed() < 0.05:
                        break
                    g.make_action([0, 0], 1)
            else:
                g.make_action([0, 0], 2)
            if g.is_episode_finished():
                break
            m = relative_motion(p0, pose())
            frames.append(grab())
            actions.append(act)
            motion.append(np.array(m))
            turns.append(spec.turn if act == LEFT else -spec.turn if act == RIGHT else 0.0)
            # Blocked: the thrust moved the player by less than a third of a free step (~ 14 units per tic of thrust).
            hit = act == FORWARD and m[0] < 0.33 * 4.0 * spec.step
            blocked.append(bool(hit))
            if hit:
                rule.blocked()
    finally:
        g.close()
    return frames, actions, motion, turns, blocked


# ------------------------------------------------------------------------------------------ main


def render(spec: Spec):
    rng = np.random.default_rng(spec.seed)
    if spec.engine == "doom":
        # my_way_home ends when the player finds the armour: take the first seed whose walk lasts
        # the whole video (deterministic: the same seeds are tried in the same order).
        best = None
        for k in range(8):
            got = doom_rollout(spec, np.random.default_rng(spec.seed + 1000 * k), seed=spec.seed + 1000 * k)
            if best is None or len(got[1]) > len(best[1]):
                best = got
            if len(got[1]) >= spec.steps:
                break
        return best
    walker = {"miniworld": MiniWorldWalker, "mujoco": MuJoCoWalker}[spec.engine](spec, rng)
    try:
        return walker.run()
    finally:
        walker.close()


def make_video(spec: Spec, out: Path) -> dict:
    from nolo.data.video import write_video

    t0 = time.perf_counter()
    frames, actions, motion, turns, blocked = render(spec)
    actions = np.asarray(actions, np.int64)
    motion = np.asarray(motion, np.float64).reshape(-1, 3)
    turns = np.asarray(turns, np.float64)
    blocked = np.asarray(blocked, bool)
    free = (actions == FORWARD) & ~blocked & (motion[:, 0] > 0)
    step = float(np.median(motion[free, 0])) if free.any() else spec.step / spec.substeps
    consistent = consistency(actions, motion, turns, step)
    write_video(out / f"{spec.name}.mp4", frames, crf=18)
    np.savez(out / f"{spec.name}.npz", actions=actions, motion=motion, consistent=consistent, blocked=blocked,
             commanded_turn=turns)
    meta = {k: v for k, v in spec.__dict__.items() if k != "extra"}
    meta.update(pairs=int(len(actions)), typical_step=round(step, 4), consistent=round(float(consistent.mean()), 4),
                counts=[int((actions == a).sum()) for a in range(3)], seconds=round(time.perf_counter() - t0, 1),
                frame_size=list(frames[0].shape[:2][::-1]))
    return meta


def write_index(out: Path, metas: list[dict]) -> None:
    index = out / "index.json"
    old = json.loads(index.read_text()) if index.is_file() else {}
    old.update({m["name"]: m for m in metas})
    index.write_text(json.dumps(old, indent=1))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out")
    ap.add_argument("--steps", type=int, default=350, help="steps per video")
    ap.add_argument("--only", nargs="*", default=None, help="engines or video names to make")
    ap.add_argument("--seed-offset", type=int, default=0,
                    help="added to every video's seed: the same cameras and motions on other walks (a held-out set)")
    args = ap.parse_args(argv)
    if args.steps < 2 or args.seed_offset < 0:
        ap.error(f"--steps must be >= 2 and --seed-offset >= 0, got {args.steps} and {args.seed_offset}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    metas = []
    for spec in specs(args.steps):
        spec = replace(spec, seed=spec.seed + args.seed_offset)
        if args.only and spec.engine not in args.only and spec.name not in args.only:
            continue
        meta = make_video(spec, out)
        metas.append(meta)
        write_index(out, [meta])
        print(f"{spec.name}: {meta['pairs']} pairs, F/L/R {meta['counts']}, motion-consistent {100 * meta['consistent']:.1f} %,"
              f" {meta['seconds']} s", flush=True)
    print(f"{sum(m['pairs'] for m in metas)} pairs in {len(metas)} videos -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
