"""Frames of known camera motion for the labeling tests: synthetic (any field of view) and rendered."""

from __future__ import annotations

import math

import cv2
import numpy as np

from nolo.actions import Action

F, L, R = int(Action.MOVE_FORWARD), int(Action.TURN_LEFT), int(Action.TURN_RIGHT)



def texture(size: int = 1024, seed: int = 0) -> np.ndarray:
    """Smooth random texture with structure at several scales (grey uint8)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size), np.float32)
    for scale in (4, 16, 64):
        n = size // scale
        layer = rng.random((n, n), dtype=np.float32)
        img += cv2.resize(layer, (size, size), interpolation=cv2.INTER_CUBIC) * scale
    img -= img.min()
    return (255 * img / img.max()).astype(np.uint8)


class SyntheticCamera:
    """A pinhole camera (any field of view) in a 6 m x 6 m textured room, ray cast exactly.

    Turns rotate the camera by exactly 30 degrees about the vertical axis (left = counter-clockwise
    seen from above); forward moves it 0.25 m along its heading unless a wall is closer than 0.5 m,
    in which case it stays put (a blocked move: the frame does not change).
    """

    HALF, HEIGHT, CAM_H = 3.0, 2.5, 1.0
    PX_PER_M = 64.0

    def __init__(self, size: int = 96, fov_deg: float = 85.0, seed: int = 0, pitch_deg: float = -8.0):
        self.size = size
        self.f = size / 2 / math.tan(math.radians(fov_deg) / 2)
        self.pitch = math.radians(pitch_deg)
        # One isotropic texture strip around the 24 m perimeter, 64 px per metre.
        self.wall_tex = cv2.resize(texture(1024, seed), (int(8 * self.HALF * self.PX_PER_M), int(self.HEIGHT * self.PX_PER_M)))
        self.floor_tex = cv2.resize(texture(1024, seed + 1), (int(2 * self.HALF * self.PX_PER_M),) * 2)
        self.pos = np.array([0.0, 0.0])  # x, z
        self.heading = 0.0

    def frame(self) -> np.ndarray:
        s, c = self.size, (self.size - 1) / 2
        u, v = np.meshgrid(np.arange(s, dtype=np.float64), np.arange(s, dtype=np.float64))
        cx, cy = (u - c) / self.f, -(v - c) / self.f
        # Pitch the camera down: rotate (up, forward) components.
        cp, sp = math.cos(self.pitch), math.sin(self.pitch)
        fwd, up = cp - sp * cy, sp + cp * cy
        ch, sh = math.cos(self.heading), math.sin(self.heading)
        dx = fwd * ch + cx * sh
        dz = -fwd * sh + cx * ch
        px, pz = self.pos
        big = 1e9
        tx = np.where(dx > 1e-9, (self.HALF - px) / np.maximum(dx, 1e-9), np.where(dx < -1e-9, (-self.HALF - px) / np.minimum(dx, -1e-9), big))
        tz = np.where(dz > 1e-9, (self.HALF - pz) / np.maximum(dz, 1e-9), np.where(dz < -1e-9, (-self.HALF - pz) / np.minimum(dz, -1e-9), big))
        t = np.minimum(tx, tz)
        hx, hz, hy = px + t * dx, pz + t * dz, self.CAM_H + t * up
        # Position along the perimeter (metres), one texture strip around the room.
        H, k = self.HALF, self.PX_PER_M
        per = np.where(tx < tz, np.where(dx > 0, 2 * H + (hz + H), 6 * H + (H - hz)), np.where(dz > 0, 4 * H + (H - hx), hx + H))
        wall = cv2.remap(self.wall_tex, (per * k).astype(np.float32), ((self.HEIGHT - hy) * k).astype(np.float32),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        tf = np.where(up < -1e-9, -self.CAM_H / np.minimum(up, -1e-9), np.where(up > 1e-9, (self.HEIGHT - self.CAM_H) / np.maximum(up, 1e-9), big))
        fx, fz = px + tf * dx, pz + tf * dz
        floor = cv2.remap(self.floor_tex, ((fx + H) * k).astype(np.float32), ((fz + H) * k).astype(np.float32),
                          cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        img = np.where((hy >= 0) & (hy <= self.HEIGHT), wall, floor // 2 + np.where(up > 0, 100, 0).astype(np.uint8))
        return np.repeat(img.astype(np.uint8)[..., None], 3, axis=2)

    def step(self, action: int) -> bool:
        """Apply an action; returns True if it was a blocked forward move."""
        if action == F:
            new = self.pos + 0.25 * np.array([math.cos(self.heading), -math.sin(self.heading)])
            if np.abs(new).max() > self.HALF - 0.5:
                return True
            self.pos = new
            return False
        self.heading += math.radians(30) * (1 if action == L else -1)
        return False


def synthetic_walk(steps: int = 40, size: int = 96, fov_deg: float = 85.0, seed: int = 0):
    """The collector's rule in the synthetic room: forward until blocked, then 1-3 turns.

    Returns (frames (N, H, W, 3) uint8, actions (N-1,), blocked (N-1,)).
    """
    return momentum_walk(steps, size, fov_deg, seed, momentum=0.0)


# Rendered: forward into a wall (the last forwards are blocked), then turns both ways.
RENDERED_ACTIONS = [F] * 6 + [L, L, F, F, R, R, R, F, F, L, F, R, F, F, L, L, F, R, F, F]


def render_miniworld(actions=RENDERED_ACTIONS, size: int = 96):
    """Render a MiniWorld walk with exact 0.25 m steps and 30 degree turns.

    Returns (frames (N, H, W, 3), blocked (N-1,) bool).
    """
    import os

    os.environ.setdefault("PYGLET_HEADLESS", "1")
    from nolo.labeling.miniworld_walks import make_env

    env = make_env("OneRoom", size=size, fov_y=85.0, pitch=-8.0)
    try:
        env.reset(seed=3)
        # Start facing a wall a few steps away so some forward moves are blocked.
        env.agent.pos = np.array([env.size - 2.0, 0.0, env.size / 2])
        env.agent.dir = 0.0
        frames = [env.render_obs()]
        blocked = []
        sim = {F: env.actions.move_forward, L: env.actions.turn_left, R: env.actions.turn_right}
        for a in actions:
            before = env.agent.pos.copy()
            obs, *_ = env.step(sim[a])
            frames.append(obs)
            blocked.append(a == F and bool(np.allclose(before, env.agent.pos)))
    finally:
        env.close()
    return np.stack(frames), np.array(blocked)


def momentum_walk(steps: int = 120, size: int = 96, fov_deg: float = 85.0, seed: int = 0, momentum: float = 0.35):
    """synthetic_walk's rule with momentum: each step moves by (1 - momentum) of its own command
    and `momentum` of the previous one, so a turn spills 10.5 of its 30 degrees into the next
    (forward) pair and a turn right after a forward move rotates by 19.5 only. The true actions
    are the commands. Returns (frames, actions, blocked) like synthetic_walk."""
    rng = np.random.default_rng(seed)
    cam = SyntheticCamera(size, fov_deg, seed)
    cam.pos = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1)])
    cam.heading = rng.uniform(0, 2 * math.pi)
    frames, actions, blocked, pending = [cam.frame()], [], [], []
    prev = np.zeros(2)  # the last command: (metres forward, radians to the left)
    while len(actions) < steps:
        a = pending.pop() if pending else F
        cmd = np.array([0.25, 0.0]) if a == F else np.array([0.0, math.radians(30) * (1 if a == L else -1)])
        move = (1 - momentum) * cmd + momentum * prev
        cam.heading += move[1]
        new = cam.pos + move[0] * np.array([math.cos(cam.heading), -math.sin(cam.heading)])
        b = bool(a == F and np.abs(new).max() > cam.HALF - 0.5)
        if np.abs(new).max() <= cam.HALF - 0.5:
            cam.pos = new
        prev = cmd
        frames.append(cam.frame())
        actions.append(a)
        blocked.append(b)
        if b:
            pending = [int(rng.choice([L, R]))] * int(rng.choice([1, 2, 3]))
    return np.stack(frames), np.array(actions), np.array(blocked)
