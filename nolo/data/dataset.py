"""The on-disk dataset layout and the loader every later stage reads it through.

Layout (one folder per scene; docs/dataset.md has the field-by-field description)::

    <root>/
      <scene_id>/                 e.g. apartments-t03-l2, buildings-017
        meta.json                 scene, camera, agent, objects, collector statistics
        context.mp4               the context video: N frames, H.264, 30 fps
        trajectory.npz            ground truth per frame / per step (see SceneRecord)
        goals.json                one entry per goal image
        goals/<object>_<k>.png    goal images (not context frames)
        episodes.json             evaluation episodes for both start protocols
        labels/<name>.json        pseudo action labels written by `nolo label`

A scene folder is written under a temporary name and renamed when whole, so any folder
with the final name and a meta.json is complete. Frame t of the video is the observation
before step t; `actions[t]` is the action taken between frames t and t+1.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from nolo.fileio import read_json, read_npz, write_json

FORMAT_VERSION = 1
PROTOCOLS = ("random", "trajectory")
_REQUIRED_FILES = ("meta.json", "context.mp4", "trajectory.npz", "goals.json", "episodes.json")
_PARTIAL_SUFFIX = ".partial"


class DatasetError(ValueError):
    """A dataset or scene folder that is missing, incomplete or damaged."""


@dataclass(frozen=True)
class GoalImage:
    object_id: int
    category: str
    path: Path
    pose: tuple[float, float, float]  # x, z, heading (rad) of the camera that took it
    distance: float  # agent-centre to object-surface distance at that pose, metres
    visible_pixels: int


@dataclass(frozen=True)
class Episode:
    episode_id: str
    protocol: str  # "random" or "trajectory"
    object_id: int
    goal_image: Path
    start: tuple[float, float, float]  # x, z, heading (rad)
    geodesic_distance: float  # metres from start to the goal's success region
    context_step: int | None  # for the trajectory protocol: the frame the start was taken from


@dataclass(frozen=True)
class Labels:
    """Pseudo action labels of one video: one action and one confidence per adjacent pair."""

    name: str
    actions: np.ndarray  # (N-1,) int64, primitive action codes
    confidence: np.ndarray  # (N-1,) float32 in [0, 1]
    info: dict[str, Any]
    # (N-1,) bool: the two frames are the same picture (a blocked MoveForward); None in files
    # written before the labeler recorded it
    static: np.ndarray | None = None


def labels_path(scene_dir: str | os.PathLike, name: str) -> Path:
    """<scene_dir>/labels/<name>.json; a name is a plain identifier, so it stays in that folder."""
    from nolo.validation import check_name

    check_name("label set name", name)
    return Path(scene_dir) / "labels" / f"{name}.json"


def write_labels(path: str | os.PathLike, labels: Labels) -> None:
    """Write a label file (readable JSON), atomically."""
    write_json(
        path,
        {
            "format_version": FORMAT_VERSION,
            "name": labels.name,
            "actions": np.asarray(labels.actions, dtype=np.int64).tolist(),
            "confidence": np.round(np.asarray(labels.confidence, dtype=np.float64), 4).tolist(),
            **({} if labels.static is None else {"static": np.asarray(labels.static, dtype=np.int64).tolist()}),
            "info": labels.info,
        },
    )


def read_labels(path: str | os.PathLike) -> Labels:
    path = Path(path)
    data = read_json(path)
    try:
        actions = np.asarray(data["actions"], dtype=np.int64)
        confidence = np.asarray(data["confidence"], dtype=np.float32)
    except (KeyError, TypeError, ValueError):
        raise DatasetError(f"damaged label file {path}: needs 'actions' and 'confidence' lists") from None
    if actions.shape != confidence.shape:
        raise DatasetError(f"damaged label file {path}: {len(actions)} actions but {len(confidence)} confidences")
    static = None
    if "static" in data:
        try:
            static = np.asarray(data["static"], dtype=np.int64).astype(bool)
        except (TypeError, ValueError):
            raise DatasetError(f"damaged label file {path}: 'static' must be a list of 0/1") from None
        if static.shape != actions.shape:
            raise DatasetError(f"damaged label file {path}: {len(actions)} actions but {len(static)} static flags")
    return Labels(name=data.get("name", path.stem), actions=actions, confidence=confidence, info=data.get("info", {}),
                  static=static)


class SceneRecord:
    """One collected scene, read lazily from its folder."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_dir():
            raise DatasetError(f"scene folder not found: {self.path}")
        missing = [f for f in _REQUIRED_FILES if not (self.path / f).is_file()]
        if missing:
            raise DatasetError(f"scene folder {self.path} is incomplete: missing {', '.join(missing)}")

    def __repr__(self) -> str:
        return f"SceneRecord({self.scene_id!r}, frames={self.num_frames})"

    @cached_property
    def meta(self) -> dict[str, Any]:
        try:
            meta = read_json(self.path / "meta.json")
        except ValueError as exc:
            raise DatasetError(str(exc)) from None
        if meta.get("format_version") != FORMAT_VERSION:
            raise DatasetError(f"{self.path}: unsupported format_version {meta.get('format_version')!r}")
        return meta

    @property
    def scene_id(self) -> str:
        return self.meta["scene_id"]

    @property
    def family(self) -> str:
        return self.meta["family"]

    @property
    def split(self) -> str:
        return self.meta["split"]

    @property
    def num_frames(self) -> int:
        return int(self.meta["num_frames"])

    @property
    def objects(self) -> list[dict[str, Any]]:
        return self.meta["objects"]

    @property
    def video_path(self) -> Path:
        return self.path / "context.mp4"

    def frames(self) -> np.ndarray:
        """The decoded context video, (N, H, W, 3) uint8, as a user's video would be read."""
        from nolo.data.video import VideoError, read_video

        try:
            frames = read_video(self.video_path)
        except VideoError as exc:
            raise DatasetError(str(exc)) from None
        if len(frames) != self.num_frames:
            raise DatasetError(f"{self.video_path}: {len(frames)} frames, meta.json says {self.num_frames}")
        return frames

    @cached_property
    def _trajectory(self) -> dict[str, np.ndarray]:
        try:
            return read_npz(self.path / "trajectory.npz")
        except ValueError as exc:
            raise DatasetError(str(exc)) from None

    @property
    def actions(self) -> np.ndarray:
        """(N-1,) ground-truth primitive action taken between frame t and t+1."""
        return self._trajectory["actions"].astype(np.int64)

    @property
    def collisions(self) -> np.ndarray:
        """(N-1,) True where a MOVE_FORWARD was blocked (the frame did not change)."""
        return self._trajectory["collisions"]

    @property
    def poses(self) -> np.ndarray:
        """(N, 3) agent pose x, z (metres) and heading (radians) at each frame."""
        return self._trajectory["poses"]

    @property
    def visible_pixels(self) -> np.ndarray:
        """(N, M) visible pixel count of each of the M objects in each frame (with occlusion)."""
        return self._trajectory["visible_pixels"]

    @property
    def distances(self) -> np.ndarray:
        """(N, M) agent-centre to object-surface distance (metres) at each frame."""
        return self._trajectory["distances"]

    @property
    def backend(self) -> str:
        """Name of the simulator backend the scene was collected with (nolo.simulator.get_backend)."""
        return self.meta.get("simulator", {}).get("backend", "miniworld")

    @cached_property
    def simulator_config(self):
        """The SimulatorConfig the scene was collected with (from meta.json)."""
        from nolo.simulator.protocol import SimulatorConfig

        recorded = self.meta.get("simulator", {})
        if not recorded:
            return SimulatorConfig(resolution=self.meta["resolution"])
        fields = SimulatorConfig.__dataclass_fields__
        return SimulatorConfig(**{k: v for k, v in recorded.items() if k in fields})

    def visible(self) -> np.ndarray:
        """(N, M) bool: object visible in the frame by the simulator's rule (min_visible_fraction)."""
        return self.visible_pixels >= self.simulator_config.min_visible_pixels

    def success_region(self) -> np.ndarray:
        """(N, M) bool: the frame's pose would succeed for the object (visible and within
        success_distance), the simulator's success predicate."""
        return self.visible() & (self.distances <= self.simulator_config.success_distance)

    def object_column(self, object_id: int) -> int:
        """Column of an object id in the (N, M) per-object arrays (the order of ``objects``)."""
        for i, o in enumerate(self.objects):
            if o["id"] == object_id:
                return i
        raise ValueError(f"scene {self.scene_id} has no object {object_id}")

    @cached_property
    def goals(self) -> list[GoalImage]:
        out = []
        for g in read_json(self.path / "goals.json"):
            out.append(
                GoalImage(
                    object_id=int(g["object_id"]),
                    category=g["category"],
                    path=self.path / g["image"],
                    pose=tuple(g["pose"]),
                    distance=float(g["distance"]),
                    visible_pixels=int(g["visible_pixels"]),
                )
            )
        return out

    def goal_image(self, goal: GoalImage) -> np.ndarray:
        import imageio.v3 as iio

        if not goal.path.is_file():
            raise DatasetError(f"goal image missing: {goal.path}")
        return np.asarray(iio.imread(goal.path))[..., :3]

    def episodes(self, protocol: str = "random") -> list[Episode]:
        if protocol not in PROTOCOLS:
            raise DatasetError(f"unknown episode protocol {protocol!r}; choose from {', '.join(PROTOCOLS)}")
        data = read_json(self.path / "episodes.json")
        return [
            Episode(
                episode_id=e["episode_id"],
                protocol=protocol,
                object_id=int(e["object_id"]),
                goal_image=self.path / e["goal_image"],
                start=tuple(e["start"]),
                geodesic_distance=float(e["geodesic_distance"]),
                context_step=e.get("context_step"),
            )
            for e in data[protocol]
        ]

    def labels_path(self, name: str) -> Path:
        return labels_path(self.path, name)

    def has_labels(self, name: str) -> bool:
        return self.labels_path(name).is_file()

    def labels(self, name: str) -> Labels:
        """Pseudo action labels written by `nolo label`; name "ground_truth" gives the true actions."""
        if name == "ground_truth":
            acts = self.actions
            return Labels("ground_truth", acts, np.ones(len(acts), dtype=np.float32), {},
                          static=np.asarray(self.collisions, dtype=bool))
        path = self.labels_path(name)
        if not path.is_file():
            raise DatasetError(f"scene {self.scene_id} has no labels {name!r} (run `nolo label` first): {path}")
        labels = read_labels(path)
        if len(labels.actions) != self.num_frames - 1:
            raise DatasetError(f"{path}: {len(labels.actions)} labels for {self.num_frames} frames")
        return labels


_SCENE_ID = re.compile(r"^[a-z]+-[a-z0-9-]+$")


class Dataset:
    """A folder of collected scenes."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"dataset folder not found: {self.root}")

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, scenes={len(self.scene_ids())})"

    def scene_ids(self, family: str | None = None, split: str | None = None) -> list[str]:
        """Ids of the complete scenes, optionally filtered by family and split, sorted."""
        ids = []
        for child in sorted(self.root.iterdir()):
            if not child.is_dir() or child.name.endswith(_PARTIAL_SUFFIX) or not _SCENE_ID.match(child.name):
                continue
            if not (child / "meta.json").is_file():
                continue
            if family is not None or split is not None:
                meta = read_json(child / "meta.json")
                if family is not None and meta.get("family") != family:
                    continue
                if split is not None and meta.get("split") != split:
                    continue
            ids.append(child.name)
        return ids

    def scene(self, scene_id: str) -> SceneRecord:
        return SceneRecord(self.root / scene_id)

    def scenes(self, family: str | None = None, split: str | None = None) -> list[SceneRecord]:
        return [self.scene(s) for s in self.scene_ids(family, split)]

    def __len__(self) -> int:
        return len(self.scene_ids())


def partial_dir(root: str | os.PathLike, scene_id: str) -> Path:
    """Where a scene is written before it is complete."""
    return Path(root) / f"{scene_id}{_PARTIAL_SUFFIX}"
