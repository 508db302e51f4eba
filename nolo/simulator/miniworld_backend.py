"""The embedded backend: procedural houses rendered by MiniWorld on the CPU (Mesa EGL).

Rendering is headless: pyglet is switched to headless mode before MiniWorld is imported
(PYGLET_HEADLESS alone is not enough once pyglet.gl has been imported elsewhere).

Visibility is measured with real occlusion: after the frame is drawn, every target object
is drawn again with colour and depth writes off inside an OpenGL occlusion query
(GL_SAMPLES_PASSED); the samples that pass the depth test are the object's visible
samples. Divided by the framebuffer's samples per pixel this is its visible pixel count.
"""

from __future__ import annotations

import math
import os
from ctypes import byref
from pathlib import Path

import numpy as np

from nolo.actions import Action
from nolo.simulator.navigation import NavigationGrid, objects_in_sight, surface_distance
from nolo.simulator.protocol import Observation, Pose, SimulatorConfig
from nolo.simulator.scenes import DOOR_HEIGHT, WALL_HEIGHT, SceneSpec, miniworld_asset_dir

os.environ.setdefault("PYGLET_HEADLESS", "1")
os.environ.setdefault("LP_NUM_THREADS", "1")  # one llvmpipe thread per process; parallelism is over scenes

try:
    # Triton (pulled in by torch) bundles its own LLVM; loaded after Mesa's llvmpipe has
    # loaded LLVM, it crashes the process. Loaded first, both work.
    import triton  # noqa: E402, F401
except ImportError:
    pass

import pyglet  # noqa: E402

pyglet.options["headless"] = True
pyglet.options["debug_gl"] = False  # no glGetError after every call: a quarter of the GL time

import miniworld.miniworld as _miniworld_module  # noqa: E402
from miniworld.entity import Box, ImageFrame, MeshEnt  # noqa: E402
from miniworld.math import intersect_circle_segs  # noqa: E402
from miniworld.miniworld import MiniWorldEnv  # noqa: E402
from miniworld.opengl import FrameBuffer, Texture  # noqa: E402
from miniworld.params import DEFAULT_PARAMS  # noqa: E402
from pyglet import gl  # noqa: E402


def _fast_texture_load(cls, tex_path):
    """MiniWorld's Texture.load, minus pyglet's per-pixel regex conversion (about 1 s a file).

    Same texture, same mipmaps and filtering; the pixels are decoded by Pillow instead.
    """
    from PIL import Image

    with Image.open(tex_path) as im:
        rgba = im.convert("RGBA").transpose(Image.Transpose.FLIP_TOP_BOTTOM)
        w, h = rgba.size
        data = rgba.tobytes()
    tex = pyglet.image.ImageData(w, h, "RGBA", data, pitch=w * 4).get_texture()
    gl.glEnable(tex.target)
    gl.glBindTexture(tex.target, tex.id)
    gl.glTexImage2D(gl.GL_TEXTURE_2D, 0, gl.GL_RGB, w, h, 0, gl.GL_RGBA, gl.GL_UNSIGNED_BYTE, data)
    gl.glHint(gl.GL_GENERATE_MIPMAP_HINT, gl.GL_NICEST)
    gl.glGenerateMipmap(gl.GL_TEXTURE_2D)
    gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MAG_FILTER, gl.GL_LINEAR)
    gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MIN_FILTER, gl.GL_LINEAR_MIPMAP_LINEAR)
    gl.glBindTexture(gl.GL_TEXTURE_2D, 0)
    return tex


Texture.load = classmethod(_fast_texture_load)

# MiniWorld compiles a scene's static geometry into display list 1 (at every reset), and the GL
# contexts of all simulators in a process share their display lists: id of the simulator whose
# scene is in it now
_static_list_owner: int | None = None


def _hold_static_list(sim) -> None:
    global _static_list_owner
    _static_list_owner = id(sim)


def _register_texture(name: str) -> str:
    """Make a texture name loadable by MiniWorld's Texture.get (some shipped files lack the _1 suffix)."""
    if name in Texture.tex_paths:
        return name
    tex_dir = miniworld_asset_dir() / "textures"
    for candidate in (tex_dir / f"{name}_1.png", tex_dir / f"{name}.png", tex_dir / "portraits" / f"{name}.png"):
        if candidate.is_file():
            Texture.tex_paths[name] = [str(candidate)]
            return name
    raise ValueError(f"unknown texture {name!r}")


class _StaticBox(Box):
    """A box that never moves: drawn from the static display list instead of every frame."""

    @property
    def is_static(self):
        return True


class _DriverFrameBuffer(FrameBuffer):
    """MiniWorld's FrameBuffer, asking for no more samples per pixel than the driver offers.

    MiniWorldEnv asks for 8 (observations) and 16 (its unused human view); Mesa's llvmpipe
    offers 4, and MiniWorld then prints "Falling back to num_samples=4" in every process that
    builds a simulator. Asking for the driver's maximum builds the same framebuffer, quietly.
    """

    def __init__(self, width, height, num_samples=1):
        max_samples = gl.GLint(0)
        gl.glGetIntegerv(gl.GL_MAX_SAMPLES, byref(max_samples))
        if max_samples.value > 0:
            num_samples = min(num_samples, int(max_samples.value))
        super().__init__(width, height, num_samples)


class _HouseEnv(MiniWorldEnv):
    """MiniWorld environment whose world is built from a SceneSpec."""

    def __init__(self, config: SimulatorConfig):
        self.config = config
        self.spec: SceneSpec | None = None
        params = DEFAULT_PARAMS.no_random()
        params.set("forward_step", config.forward_step)
        params.set("forward_drift", 0.0)
        params.set("turn_step", config.turn_step)
        params.set("cam_height", config.camera_height)
        params.set("cam_pitch", config.camera_pitch)
        params.set("cam_fov_y", config.fov_y)
        params.set("cam_fwd_disp", 0.0)
        params.set("sky_color", [0.0, 0.0, 0.0])
        params.set("light_color", [0.65, 0.65, 0.65])
        params.set("light_ambient", [0.5, 0.5, 0.5])
        _miniworld_module.FrameBuffer = _DriverFrameBuffer  # MiniWorldEnv.__init__ builds two
        try:
            super().__init__(
                obs_width=config.resolution,
                obs_height=config.resolution,
                window_width=8,
                window_height=8,
                params=params,
                domain_rand=False,
                max_episode_steps=10**9,
            )
        finally:
            _miniworld_module.FrameBuffer = FrameBuffer

    def _gen_world(self):
        if self.spec is None:  # MiniWorldEnv.__init__ resets once before any scene is loaded
            self.add_rect_room(0, 2, 0, 2)
            self.place_agent(pos=np.array([1.0, 0.0, 1.0]), dir=0.0)
            return
        spec = self.spec
        cx = (spec.bounds[0] + spec.bounds[1]) / 2
        cz = (spec.bounds[2] + spec.bounds[3]) / 2
        self.params.set("light_pos", [cx, WALL_HEIGHT + 2.0, cz])
        rooms = []
        for r in spec.rooms:
            rooms.append(
                self.add_rect_room(
                    r.min_x,
                    r.max_x,
                    r.min_z,
                    r.max_z,
                    wall_height=WALL_HEIGHT,
                    wall_tex=_register_texture(r.wall_tex),
                    floor_tex=_register_texture(r.floor_tex),
                    ceil_tex=_register_texture(r.ceil_tex),
                )
            )
        # add_rect_room outlines are (E, N, W, S) edges: 0 x=max, 1 z=min, 2 x=min, 3 z=max
        for d in spec.doors:
            for idx in (d.room_a, d.room_b):
                r = spec.rooms[idx]
                if d.axis == "x":
                    edge = 0 if abs(r.max_x - d.at) < 1e-6 else 2
                    rooms[idx].add_portal(edge, min_z=d.lo, max_z=d.hi, max_y=DOOR_HEIGHT)
                else:
                    edge = 1 if abs(r.min_z - d.at) < 1e-6 else 3
                    rooms[idx].add_portal(edge, min_x=d.lo, max_x=d.hi, max_y=DOOR_HEIGHT)
        self.target_entities = []
        for obj in spec.objects:
            if obj.kind == "mesh":
                ent = MeshEnt(mesh_name=obj.asset, height=obj.height, static=True)
            elif obj.kind == "box":
                ent = _StaticBox(color=obj.asset, size=obj.size)
            elif obj.kind == "frame":
                ent = ImageFrame(
                    pos=np.array([obj.x, obj.elevation, obj.z]), dir=obj.dir, tex_name=_register_texture(obj.asset), width=obj.size
                )
            else:
                raise ValueError(f"unknown object kind {obj.kind!r}")
            ent.radius = obj.radius  # the spec's footprint is the collision shape
            self.place_entity(ent, pos=np.array([obj.x, obj.elevation if obj.kind == "frame" else 0.0, obj.z]), dir=obj.dir)
            if obj.is_target:
                self.target_entities.append(ent)
        self.place_agent(pos=np.array([spec.rooms[0].min_x + 1.0, 0.0, spec.rooms[0].min_z + 1.0]), dir=0.0)

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        self.agent.radius = self.config.agent_radius
        # nothing but the agent moves: keep the obstacles as arrays for a vectorised intersect
        others = [e for e in self.entities if e is not self.agent]
        self._obstacles = others
        self._obstacle_xzr = np.array([(e.pos[0], e.pos[2], e.radius) for e in others], dtype=np.float64).reshape(-1, 3)
        return obs, info

    def intersect(self, ent, pos, radius):
        """MiniWorld's intersect (walls, then entities), vectorised over the fixed obstacles."""
        if ent is not self.agent or getattr(self, "_obstacles", None) is None:
            return super().intersect(ent, pos, radius)
        px, pz = float(pos[0]), float(pos[2])
        if intersect_circle_segs(np.array([px, 0.0, pz]), radius, self.wall_segs):
            return True
        o = self._obstacle_xzr
        hit = np.nonzero(np.hypot(o[:, 0] - px, o[:, 1] - pz) < radius + o[:, 2])[0]
        return self._obstacles[hit[0]] if len(hit) else None


class MiniWorldSimulator:
    """The embedded house simulator (implements nolo.simulator.Simulator)."""

    def __init__(self, config: SimulatorConfig | None = None):
        self.config = config or SimulatorConfig()
        self._env = _HouseEnv(self.config)
        self.spec: SceneSpec | None = None
        self.nav: NavigationGrid | None = None
        self._queries = (gl.GLuint * 64)()
        gl.glGenQueries(64, self._queries)
        self._samples_per_pixel: int | None = None
        self._target_lists: list[int] = []
        self._last_collision = False
        _hold_static_list(self)  # MiniWorldEnv.__init__ compiled its placeholder room into list 1

    # --- scene
    def load_scene(self, spec: SceneSpec) -> None:
        if len([o for o in spec.objects if o.is_target]) > 64:
            raise ValueError("at most 64 target objects per scene")
        self.spec = spec
        self._env.spec = spec
        self._env._obstacles = None
        self._env.reset()
        # one display list per target, replayed inside its occlusion query (no Python per vertex)
        self._env.shadow_window.switch_to()
        if self._target_lists:
            gl.glDeleteLists(self._target_lists[0], len(self._target_lists))
        targets = self._env.target_entities
        base = gl.glGenLists(max(1, len(targets)))
        self._target_lists = [base + i for i in range(len(targets))]
        for list_id, ent in zip(self._target_lists, targets):
            gl.glNewList(list_id, gl.GL_COMPILE)
            ent.render()
            gl.glEndList()
        _hold_static_list(self)  # the reset above compiled this scene into list 1
        self.nav = NavigationGrid(spec, self.config.agent_radius, self.config.success_distance)
        # (x, z, half extent) of each target, for the view-cone cull
        self._target_xz = np.array(
            [(o.x, o.z, o.size / 2 if o.kind == "frame" else o.radius) for o in spec.targets], dtype=np.float64
        ).reshape(-1, 3)

    @property
    def targets(self):
        return self.spec.targets

    # --- pose and motion
    @property
    def pose(self) -> Pose:
        a = self._env.agent
        return Pose(float(a.pos[0]), float(a.pos[2]), float(a.dir))

    def set_pose(self, pose: Pose) -> None:
        self._env.agent.pos = np.array([pose.x, 0.0, pose.z], dtype=np.float64)
        self._env.agent.dir = float(pose.heading)

    def reset(self, pose: Pose | None = None, rng: np.random.Generator | None = None) -> Observation:
        self._require_scene()
        if pose is None:
            pose = self.nav.sample_pose(rng if rng is not None else np.random.default_rng())
        self.set_pose(pose)
        self._last_collision = False
        return self.observe()

    def move(self, action: int) -> bool:
        """Apply an action without rendering. Returns False when a MoveForward was blocked."""
        action = Action(int(action))
        env = self._env
        if action == Action.MOVE_FORWARD:
            moved = env.move_agent(self.config.forward_step, 0.0)
        elif action == Action.TURN_LEFT:
            moved = env.turn_agent(self.config.turn_step)
        elif action == Action.TURN_RIGHT:
            moved = env.turn_agent(-self.config.turn_step)
        else:  # STOP has no effect on the world; the episode logic handles it
            moved = True
        # keep headings in (-pi, pi] so poses compare cleanly
        env.agent.dir = math.atan2(math.sin(env.agent.dir), math.cos(env.agent.dir))
        self._last_collision = not moved
        return moved

    def step(self, action: int) -> Observation:
        self._require_scene()
        self.move(action)
        return self.observe()

    # --- observation
    def observe(self) -> Observation:
        self._require_scene()
        frame, visible = self._render_with_visibility()
        pose = self.pose
        distances = np.array([float(surface_distance(o, pose.x, pose.z)) for o in self.spec.targets])
        return Observation(frame, pose, self._last_collision, visible, distances)

    def render_at(self, pose: Pose) -> Observation:
        saved, collision = self.pose, self._last_collision
        self.set_pose(pose)
        self._last_collision = False
        try:
            return self.observe()
        finally:
            self.set_pose(saved)
            self._last_collision = collision

    def is_success(self, obs: Observation, object_id: int) -> bool:
        """The paper's success predicate: the object is visible and within success_distance."""
        return bool(
            obs.visible_pixels[object_id] >= self.config.min_visible_pixels
            and obs.distances[object_id] <= self.config.success_distance
        )

    def objects_in_sight(self, poses: np.ndarray, sight_range: float) -> set[int]:
        """Targets some pose sees by line of sight: in the field of view, within range, no wall between."""
        self._require_scene()
        return objects_in_sight(self.spec, self.nav.walls, poses, self.config.fov_y, sight_range)

    def render_top_view(self, size: int = 512) -> np.ndarray:
        """MiniWorld's own orthographic top view (the floor plan renderer in topdown.py draws on it)."""
        fb = FrameBuffer(size, size, 1)
        self._claim_static_list()
        return self._env.render_top_view(fb, render_agent=False)

    def close(self) -> None:
        try:
            self._env.close()
        except Exception:  # closing a headless context twice is harmless
            pass

    # --- internals
    def _require_scene(self):
        if self.spec is None:
            raise RuntimeError("no scene loaded: call load_scene(spec) first")

    def _claim_static_list(self) -> None:
        """Compile this scene into display list 1 again when another simulator of the process
        has put its own scene there since (the frame would show that scene's rooms otherwise)."""
        if _static_list_owner != id(self):
            self._env.shadow_window.switch_to()
            self._env._render_static()
            _hold_static_list(self)

    def _maybe_in_view(self) -> np.ndarray:
        """Targets that may be inside the horizontal field of view; the others cannot be visible.

        A conservative cull: an object is skipped only when its whole footprint (or painting
        width) plus a margin lies outside the view cone, so no visible pixel is ever lost.
        """
        t = self._target_xz
        pose = self.pose
        dx, dz = t[:, 0] - pose.x, t[:, 1] - pose.z
        dist = np.hypot(dx, dz)
        off = np.abs((np.arctan2(-dz, dx) - pose.heading + np.pi) % (2 * np.pi) - np.pi)
        # frames are square, so the horizontal FOV equals the vertical one
        half_fov = math.radians(self.config.fov_y) / 2
        spread = np.arctan2(t[:, 2] + 0.3, np.maximum(dist, 1e-6))
        return np.nonzero((off <= half_fov + spread) | (dist < t[:, 2] + 0.6))[0]

    def _render_with_visibility(self) -> tuple[np.ndarray, np.ndarray]:
        env = self._env
        fb = env.obs_fb
        self._claim_static_list()
        env.shadow_window.switch_to()
        fb.bind()
        if self._samples_per_pixel is None:
            n = gl.GLint(0)
            gl.glGetIntegerv(gl.GL_SAMPLES, byref(n))
            self._samples_per_pixel = max(1, int(n.value))
        gl.glClearColor(*env.sky_color, 1.0)
        gl.glClearDepth(1.0)
        gl.glClear(gl.GL_COLOR_BUFFER_BIT | gl.GL_DEPTH_BUFFER_BIT)
        gl.glMatrixMode(gl.GL_PROJECTION)
        gl.glLoadIdentity()
        gl.gluPerspective(env.agent.cam_fov_y, fb.width / float(fb.height), 0.04, 100.0)
        gl.glMatrixMode(gl.GL_MODELVIEW)
        gl.glLoadIdentity()
        eye = env.agent.cam_pos
        gl.gluLookAt(*eye, *(eye + env.agent.cam_dir), 0, 1.0, 0.0)
        gl.glCallList(1)
        for ent in env.entities:
            if not ent.is_static and ent is not env.agent:
                ent.render()

        # occlusion queries: redraw each target against the finished depth buffer
        targets = env.target_entities
        in_view = self._maybe_in_view()
        gl.glColorMask(gl.GL_FALSE, gl.GL_FALSE, gl.GL_FALSE, gl.GL_FALSE)
        gl.glDepthMask(gl.GL_FALSE)
        gl.glDepthFunc(gl.GL_LEQUAL)
        for i in in_view:
            gl.glBeginQuery(gl.GL_SAMPLES_PASSED, self._queries[i])
            gl.glCallList(self._target_lists[i])
            gl.glEndQuery(gl.GL_SAMPLES_PASSED)
        gl.glDepthFunc(gl.GL_LESS)
        gl.glDepthMask(gl.GL_TRUE)
        gl.glColorMask(gl.GL_TRUE, gl.GL_TRUE, gl.GL_TRUE, gl.GL_TRUE)
        visible = np.zeros(len(targets), dtype=np.int32)
        result = gl.GLuint(0)
        for i in in_view:
            gl.glGetQueryObjectuiv(self._queries[i], gl.GL_QUERY_RESULT, byref(result))
            visible[i] = result.value
        visible = (visible + self._samples_per_pixel // 2) // self._samples_per_pixel
        frame = fb.resolve()
        return frame.copy(), visible


def asset_dir() -> Path:
    return miniworld_asset_dir()
