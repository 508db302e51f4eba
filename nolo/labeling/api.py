"""Label videos, scenes and whole datasets with pseudo actions (the functions `nolo label` calls)."""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from nolo.actions import ACTION_NAMES
from nolo.data.dataset import Dataset, DatasetError, Labels, SceneRecord, labels_path, read_labels, write_labels
from nolo.data.video import VideoError, iter_video
from nolo.labeling.flow import FlowBackend, available_backends, get_backend
from nolo.labeling.matching import MATCHERS, MatchScorer
from nolo.labeling.rule import DenseScorer, PairDetails, label_pairs, static_flags

LABELER_VERSION = 13  # 2: label files carry the per-pair no-motion flags; 3: slides relabelled, momentum residues not taken for the turn, unsure forwards after a block turned; 4: turns sized per pair and residues relabelled where turns carry momentum, unseen turns in long no-motion runs, slides by the forward share; 5: a hypothesis's exposure gain held near the pair's; 6: slides also by the calibrated lens's rotation misfit; 7: forward a more distant second where that misfit is strong; 8: the milder slide tests only in a video that slides, a pair the codec repeated is unsure after a block; 9: a run the codec froze takes the direction its turns of every size agree on; 10: an unsure forward label whose changed pixels follow a turn is that turn, in a video that does not slide; 11: a second stage fitted on the video's own confident pairs relabels the decision's close calls, in a video that does not slide; 12: the decision weighs each hypothesis's residual on the warp alone beside its residual after the flow, and whether a video slides is measured on the flow's own labels; 13: in a video that slides (turns of one size), an unsure turn whose best size on the warp alone is not the video's and that forward explains about as well is a slide
DEFAULT_BACKEND = "dis"
DEFAULT_WIDTH = 48  # working width for dense flow: turns and steps stay clear, and it is fast
MATCH_WIDTH = 160  # keypoint detectors need more pixels than dense flow
STATIC_WIDTH = 48  # the no-motion test always runs at this width, so it means the same for every backend
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v")


class LabelingError(ValueError):
    """A video that cannot be labelled."""


class UnreadableVideoError(LabelingError):
    pass


class VideoTooShortError(LabelingError):
    pass


class MixedFrameSizeError(LabelingError):
    pass


class CalibrationError(LabelingError):
    """The per-video self-calibration found no turn: the labels would all be MoveForward."""


class CalibrationWarning(UserWarning):
    """Labels written although the self-calibration found no turn (every moving pair is MoveForward)."""


MIN_WIDTH, MAX_WIDTH = 16, 1024  # working widths the decision rule accepts (the video's own width at most)


def check_width(width: int | None) -> None:
    """A working width (None: the backend's default) in MIN_WIDTH..MAX_WIDTH."""
    from nolo.validation import check_int

    check_int("--width", width, MIN_WIDTH, MAX_WIDTH)


def backend_names() -> list[str]:
    """Every name `backend=` accepts."""
    return sorted(set(available_backends()) | {"matching", *MATCHERS})


def _resize_gray(gray: np.ndarray, width: int) -> np.ndarray:
    h, w = gray.shape
    if w == width:
        return np.ascontiguousarray(gray)
    height = max(8, int(round(h * width / w)))
    return cv2.resize(gray, (width, height), interpolation=cv2.INTER_AREA)


def _to_gray(frame: np.ndarray) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.ndim == 2:
        return frame.astype(np.uint8, copy=False)
    if frame.ndim == 3 and frame.shape[2] in (3, 4):
        return cv2.cvtColor(np.ascontiguousarray(frame[..., :3], dtype=np.uint8), cv2.COLOR_RGB2GRAY)
    raise LabelingError(f"frames must be (H, W), (H, W, 3) or (H, W, 4), got shape {frame.shape}")


def _iter_gray_video(path: Path, threads: int = 0) -> Iterable[np.ndarray]:
    """Decode straight to grey (the labeler never needs colour): cheaper than RGB."""
    try:
        yield from iter_video(path, pixel_format="gray", threads=threads)
    except VideoError as exc:
        raise UnreadableVideoError(str(exc)) from None


def load_frames(source, widths: Sequence[int], decode_threads: int = 0, max_width: int | None = None
                ) -> tuple[list[list[np.ndarray]], tuple[int, int], str]:
    """Grey frames of a video file or an array/list of frames, resized to each width in `widths`.
    ``max_width`` (a width the caller asked for) must not exceed the video's own width (checked
    on the first frame, before any memory is spent on upscaled copies).

    Returns (one frame list per width, original (H, W), a name for messages).
    """
    if isinstance(source, (str, os.PathLike)):
        label = str(source)
        frames_iter = _iter_gray_video(Path(source), decode_threads)
    else:
        label = "the given frames"
        frames_iter = (_to_gray(f) for f in source)
    outs: list[list[np.ndarray]] = [[] for _ in widths]
    size = None
    for i, g in enumerate(frames_iter):
        if size is None:
            size = g.shape
            if min(size) == 0:
                raise LabelingError(f"{label}: frames have no pixels ({size[1]}x{size[0]})")
            if max_width is not None and max_width > max(size[1], STATIC_WIDTH):
                raise LabelingError(f"{label}: working width {max_width} px is wider than the video ({size[1]} px); "
                                    f"use {MIN_WIDTH}..{max(size[1], STATIC_WIDTH)}")
        elif g.shape != size:
            raise MixedFrameSizeError(f"{label}: frame {i} is {g.shape[1]}x{g.shape[0]}, the first was {size[1]}x{size[0]}")
        for out, w in zip(outs, widths):
            out.append(_resize_gray(g, w))
    n = len(outs[0]) if outs else 0
    if n < 2:
        raise VideoTooShortError(f"{label}: {n} frame(s); labeling needs at least 2")
    return outs, size, label


def make_scorer(backend: str | FlowBackend | Any = DEFAULT_BACKEND, **options: Any):
    """The pair scorer for a backend name: dense flow backends, or "orb"/"sift"/"matching" keypoints."""
    if isinstance(backend, str) and backend not in backend_names():
        raise LabelingError(f"unknown labeling backend {backend!r}; choose from {', '.join(backend_names())}")
    if isinstance(backend, str) and backend in ("matching", *MATCHERS):
        detector = options.pop("detector", "orb" if backend == "matching" else backend)
        return MatchScorer(detector=detector, **options)
    if hasattr(backend, "prepare") and hasattr(backend, "errors"):
        return backend
    return DenseScorer(get_backend(backend, **options))


def label_video(
    source,
    backend: str | FlowBackend = DEFAULT_BACKEND,
    *,
    name: str | None = None,
    width: int | None = None,
    backend_options: dict[str, Any] | None = None,
    decode_threads: int = 0,
    return_details: bool = False,
    require_calibration: bool = False,
) -> Labels | tuple[Labels, PairDetails]:
    """Pseudo action labels for a video file or a sequence of frames (RGB or grey, one size).

    Nothing but the pixels is used: no ground truth, no camera intrinsics. `width` is the
    working width frames are resized to (default 48 for dense flow, 160 for matching).

    A video in which the self-calibration finds no turn (noise, no motion, a camera that only
    moves forward) labels every moving pair MoveForward: that is never silent, it raises
    `CalibrationError` with ``require_calibration`` (what `nolo label` does), else warns with
    `CalibrationWarning` and sets ``info["calibrated"] = False``.
    """
    check_width(width)
    asked_width = width
    scorer = make_scorer(backend, **dict(backend_options or {}))
    is_match = isinstance(scorer, MatchScorer)
    if width is None:
        width = MATCH_WIDTH if is_match else int(getattr(scorer.backend, "preferred_width", DEFAULT_WIDTH))
    t0 = time.perf_counter()
    widths = [width] if width == STATIC_WIDTH else [width, STATIC_WIDTH]
    outs, (h, w), label = load_frames(source, widths, decode_threads, max_width=asked_width)
    frames, small = outs[0], outs[-1]
    actions, confidence, details = label_pairs(frames, scorer, static_frames=small)
    calibrated = details.calibration.get("turn_shift") is not None
    if not calibrated:
        moving = int((~details.static).sum())
        message = (f"{label}: self-calibration failed, no pair looks like a turn ({moving} of {len(details.static)} "
                   f"pairs show motion, turn votes {details.calibration.get('votes', 0):.2f}): every moving pair "
                   "would be MoveForward (noise, a still camera, or a walk without turns?)")
        if require_calibration:
            raise CalibrationError(message)
        import warnings

        warnings.warn(message, CalibrationWarning, stacklevel=2)
    describe = scorer.describe() if is_match else scorer.backend.describe()
    counts = {ACTION_NAMES[a]: int((actions == a).sum()) for a in range(3)}
    info = {
        "labeler": "nolo.labeling",
        "labeler_version": LABELER_VERSION,
        **describe,
        "working_width": int(width),
        "video_size": [int(w), int(h)],
        "num_frames": len(frames),
        "source": label if isinstance(source, (str, os.PathLike)) else None,
        "calibration": details.calibration,
        "calibrated": calibrated,
        "static_pairs": int(details.static.sum()),
        "counts": counts,
        "mean_confidence": round(float(confidence.mean()), 4),
        "seconds": round(time.perf_counter() - t0, 3),
    }
    labels = Labels(name=name or default_label_name(backend), actions=actions, confidence=confidence, info=info,
                    static=details.static.copy())
    return (labels, details) if return_details else labels


def static_pairs(source) -> np.ndarray:
    """(N-1,) bool: True where two adjacent frames are the same picture (a blocked move), by the
    labeler's own no-motion test, on a video file or frames."""
    outs, _, _ = load_frames(source, [STATIC_WIDTH])
    return static_flags(outs[0])


def default_label_name(backend) -> str:
    """The label file name a backend writes by default: labels/<name>.json."""
    return backend if isinstance(backend, str) else getattr(backend, "name", "custom")


def labels_valid(path: Path, num_frames: int) -> bool:
    """An existing label file that reads back whole and fits the video (so it can be skipped)."""
    if not path.is_file():
        return False
    try:
        labels = read_labels(path)
    except (DatasetError, ValueError, OSError):
        return False
    # files without the per-pair no-motion flags predate labeler version 2: label again
    return (len(labels.actions) == num_frames - 1 and bool(np.isin(labels.actions, (0, 1, 2)).all())
            and labels.static is not None)


def label_scene(
    scene: SceneRecord | str | os.PathLike,
    backend: str | FlowBackend = DEFAULT_BACKEND,
    *,
    name: str | None = None,
    overwrite: bool = False,
    **kwargs: Any,
) -> Labels:
    """Label one scene's context video and write <scene>/labels/<name>.json.

    Reads only the video (never the scene's ground-truth actions). An existing valid label
    file is kept unless `overwrite`.
    """
    scene = scene if isinstance(scene, SceneRecord) else SceneRecord(scene)
    name = name or default_label_name(backend)
    path = labels_path(scene.path, name)
    if not overwrite and labels_valid(path, scene.num_frames):
        return read_labels(path)
    labels = label_video(scene.video_path, backend, name=name, **kwargs)
    if len(labels.actions) != scene.num_frames - 1:
        raise DatasetError(f"{scene.video_path}: decoded {len(labels.actions) + 1} frames, meta.json says {scene.num_frames}")
    labels.info["scene_id"] = scene.scene_id
    write_labels(path, labels)
    return labels


def label_dataset(
    root: str | os.PathLike,
    backend: str | FlowBackend = DEFAULT_BACKEND,
    *,
    name: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    family: str | None = None,
    split: str | None = None,
    **kwargs: Any,
) -> dict[str, Any]:
    """Label every scene of a dataset folder; resumable (scenes with a valid label file are skipped).

    A scene that cannot be labelled (an unopenable or truncated video, a failed calibration) is
    reported on stderr and left out; the others go on. Returns a summary: the label name, the
    scenes labelled / skipped, and ``failed``: {scene id: one-line reason}.
    """
    import sys

    from tqdm import tqdm

    ds = Dataset(root)
    name = name or default_label_name(backend)
    labels_path(ds.root, name)  # the name is checked before any scene is read
    check_width(kwargs.get("width"))
    ids = ds.scene_ids(family=family, split=split)
    done, skipped, failed = [], [], {}
    bar = tqdm(ids, desc=f"labeling ({name})", unit="scene", disable=not progress)
    for sid in bar:
        try:
            scene = ds.scene(sid)
            if not overwrite and labels_valid(scene.labels_path(name), scene.num_frames):
                skipped.append(sid)
                continue
            bar.set_postfix_str(sid)
            label_scene(scene, backend, name=name, overwrite=True, **kwargs)
        except (LabelingError, DatasetError, VideoError) as exc:
            failed[sid] = str(exc)
            tqdm.write(f"error: scene {sid}: {exc}", file=sys.stderr)
            continue
        done.append(sid)
    return {"name": name, "labelled": done, "skipped": skipped, "failed": failed, "scenes": len(ids)}


def video_labels_path(video: str | os.PathLike, name: str | None = None) -> Path:
    """Where a user's video's labels go: beside it, myvideo.mp4 -> myvideo.labels.json for the
    default label set, myvideo.<name>.labels.json for any other, so label sets never overwrite
    each other."""
    video = Path(video)
    if name is None or name == DEFAULT_BACKEND:
        return video.with_name(f"{video.stem}.labels.json")
    labels_path(video.parent, name)  # a plain name
    return video.with_name(f"{video.stem}.{name}.labels.json")


def label_video_file(
    video: str | os.PathLike,
    backend: str | FlowBackend = DEFAULT_BACKEND,
    *,
    out: str | os.PathLike | None = None,
    **kwargs: Any,
) -> Path:
    """Label a user's video file and write readable JSON beside it (or to `out`); returns the path."""
    path = Path(out) if out is not None else video_labels_path(video, kwargs.get("name") or default_label_name(backend))
    labels = label_video(video, backend, **kwargs)
    write_labels(path, labels)
    return path


def _existing_video_labels(path: Path, name: str) -> Labels | None:
    """The labels already at ``path`` when they are a whole, current file of set ``name`` (kept
    unless overwrite); None when there is no file. Another set's file there is refused."""
    if not path.exists():
        return None
    try:
        labels = read_labels(path)
    except (DatasetError, ValueError, OSError):
        return None  # a damaged file is redone
    if labels.name != name:
        raise LabelingError(f"{path} holds label set {labels.name!r}, not {name!r}: pass --overwrite to replace it")
    if labels.static is None or labels.info.get("num_frames") != len(labels.actions) + 1:
        return None
    return labels


def _check_dataset_writable(root: Path) -> None:
    from nolo.validation import check_output_dir

    for sid in Dataset(root).scene_ids()[:1]:
        check_output_dir(root / sid / "labels", "labels folder")


def label_path(
    path: str | os.PathLike,
    backend: str | FlowBackend = DEFAULT_BACKEND,
    *,
    overwrite: bool = False,
    progress: bool = True,
    family: str | None = None,
    split: str | None = None,
    require_calibration: bool = True,
    recording: dict[str, Any] | None = None,
    **kwargs: Any,
) -> dict[str, Any]:
    """What `nolo label PATH --backend B` does: a dataset folder, one scene folder, a video file, or
    a recording (a rosbag2 or a LeRobotDataset v3; ``recording``: its topic / camera / episode,
    see nolo/data/recordings.py), whose labels go beside it like a video file's.
    ``family`` / ``split`` keep a dataset's scenes of that family / split only. A video whose
    self-calibration fails is not labelled (`CalibrationError`; in a dataset: that scene fails)
    unless ``require_calibration=False``.

    Everything is checked before any video is read: the path, the label set name, the width, the
    backend and its options, the place the labels go. A video file's labels go beside it (see
    `video_labels_path`) and, like a scene's, are kept unless ``overwrite``.

    Returns a summary dict: {"kind": "dataset"|"scene"|"video", ...}; a dataset's has ``failed``.
    """
    from nolo.validation import check_output_file

    path = Path(path)
    if not path.exists():
        raise UnreadableVideoError(f"no such video file or dataset folder: {path}")
    is_scene = path.is_dir() and (path / "meta.json").is_file()
    is_dataset = path.is_dir() and not is_scene
    if (family or split) and not is_dataset:
        raise ValueError(f"--family and --split select scenes of a dataset folder; {path} is not one")
    name = kwargs.pop("name", None) or default_label_name(backend)
    labels_path(path, name)  # a plain name
    check_width(kwargs.get("width"))
    make_scorer(backend, **dict(kwargs.get("backend_options") or {}))  # an unknown backend or bad weights: now
    kwargs["require_calibration"] = require_calibration
    from nolo.data.recordings import read_frames, recording_kind, recording_labels_path

    is_recording = recording_kind(path) != "video" or bool(recording)  # a rosbag2 or a LeRobotDataset
    if path.is_file() or is_recording:
        out = recording_labels_path(path, name, **(recording or {})) if is_recording else video_labels_path(path, name)
        check_output_file(out, "labels file")
        labels = None if overwrite else _existing_video_labels(out, name)
        skipped = labels is not None
        if labels is None:
            source = read_frames(path, **(recording or {})) if is_recording else path
            label_video_file(source, backend, out=out, name=name, **kwargs)
            labels = read_labels(out)
        return {"kind": "video", "labels_path": str(out), "pairs": len(labels.actions), "counts": labels.info.get("counts"),
                "skipped": skipped}
    if is_scene:
        from nolo.validation import check_output_dir

        check_output_dir(path / "labels", "labels folder")
        labels = label_scene(path, backend, name=name, overwrite=overwrite, **kwargs)
        return {"kind": "scene", "labels_path": str(labels_path(path, labels.name)), "counts": labels.info.get("counts")}
    if is_dataset:
        ds = Dataset(path)
        if not ds.scene_ids():
            videos = sorted(p.name for p in path.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES)
            if videos:
                raise LabelingError(f"{path} holds {len(videos)} video file(s) but no scene folders: label each video "
                                    f"file by name, e.g. nolo label {path / videos[0]}")
            raise LabelingError(f"{path} holds no scene folders (with a meta.json) and no video files: nothing to label")
        if (family or split) and not ds.scene_ids(family=family, split=split):
            wanted = " ".join(f"{k} {v!r}" for k, v in (("family", family), ("split", split)) if v)
            raise ValueError(f"no scenes of {wanted} in {path}")
        _check_dataset_writable(path)
        summary = label_dataset(path, backend, name=name, overwrite=overwrite, progress=progress, family=family,
                                split=split, **kwargs)
        return {"kind": "dataset", **summary}
    raise UnreadableVideoError(f"not a video file, scene folder or dataset folder: {path}")
