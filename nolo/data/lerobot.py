"""LeRobotDataset v3 in and out, with pyarrow and PyAV only (the `lerobot` package is not needed).

    frames = read_lerobot_frames("ds/", camera="observation.images.front", episode=3)
    export_lerobot("data/apartments", "ds/", labels="dis")     # what `nolo export-dataset` does

The layout written (LeRobotDataset v3.0)::

    ds/meta/info.json                          codebase_version v3.0, fps, features, paths
    ds/meta/stats.json                         min / max / mean / std / count per feature
    ds/meta/tasks.parquet                      task_index, task (the pandas index, as lerobot reads it)
    ds/meta/episodes/chunk-000/file-000.parquet  one row per episode: length, tasks, data and video
                                               file indices, from / to timestamps, per-episode stats
    ds/data/chunk-000/file-000.parquet         one row per frame: action (the pseudo action taken
                                               from this frame to the next; STOP on the last frame),
                                               action_confidence, next.done, timestamp, frame_index,
                                               episode_index, index, task_index
    ds/videos/observation.images.front/chunk-000/file-EEE.mp4   the scene's context video (H.264)

One scene of the nolo dataset is one episode; its MP4 is copied as it was collected (no
re-encoding), one file per episode.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from nolo.data.recordings import RecordingError

CODEBASE_VERSION = "v3.0"
CAMERA = "observation.images.front"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
CHUNK_SIZE = 1000


# --------------------------------------------------------------------------- reading


def _read_info(root: Path) -> dict:
    path = root / "meta" / "info.json"
    try:
        info = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise RecordingError(f"{root}: not a LeRobotDataset (meta/info.json: {exc})") from None
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise RecordingError(f"{root}: LeRobotDataset {version or 'of unknown version'}; only v3 is read "
                             "(convert with lerobot's convert_dataset_v21_to_v30)")
    return info


def cameras(root: str | os.PathLike) -> list[str]:
    """The camera (video or image) features of a LeRobotDataset."""
    info = _read_info(Path(root))
    return [k for k, f in info.get("features", {}).items() if f.get("dtype") in ("video", "image")]


def _episodes(root: Path):
    import pyarrow.parquet as pq

    files = sorted((root / "meta" / "episodes").glob("chunk-*/*.parquet"))
    if not files:
        raise RecordingError(f"{root}: no meta/episodes/*/*.parquet")
    import pyarrow as pa

    return pa.concat_tables([pq.read_table(f) for f in files], promote_options="default")


def read_lerobot_frames(root: str | os.PathLike, camera: str | None = None, episode: int | None = None) -> np.ndarray:
    """(N, H, W, 3) RGB uint8 frames of one camera of one episode (default: the only camera,
    episode 0) of a LeRobotDataset v3 folder."""
    root = Path(root)
    info = _read_info(root)
    cams = cameras(root)
    if camera is None:
        if len(cams) != 1:
            raise RecordingError(f"{root} has {len(cams)} cameras; pick one with --camera: {', '.join(cams) or 'none'}")
        camera = cams[0]
    elif camera not in cams:
        short = [c for c in cams if c.rsplit(".", 1)[-1] == camera]
        if len(short) != 1:
            raise RecordingError(f"{root}: no camera {camera!r} (cameras: {', '.join(cams) or 'none'})")
        camera = short[0]
    episode = 0 if episode is None else int(episode)
    table = _episodes(root).to_pylist()
    rows = [r for r in table if int(r["episode_index"]) == episode]
    if not rows:
        raise RecordingError(f"{root}: no episode {episode} (episodes 0..{len(table) - 1})")
    row = rows[0]
    if info["features"][camera]["dtype"] == "image":
        return _image_frames(root, info, row, camera)
    path = root / info.get("video_path", VIDEO_PATH).format(
        video_key=camera, chunk_index=int(row[f"videos/{camera}/chunk_index"]),
        file_index=int(row[f"videos/{camera}/file_index"]))
    start, end = float(row[f"videos/{camera}/from_timestamp"]), float(row[f"videos/{camera}/to_timestamp"])
    fps = float(info.get("fps", 30))
    frames = _decode_segment(path, start, end, 0.5 / fps)
    length = int(row.get("length") or len(frames))
    if len(frames) < length:
        raise RecordingError(f"{path}: {len(frames)} frames between {start:.3f} s and {end:.3f} s, episode {episode} has {length}")
    return np.stack(frames[:length])


def _decode_segment(path: Path, start: float, end: float, tol: float) -> list[np.ndarray]:
    import av

    if not path.is_file():
        raise RecordingError(f"video file not found: {path}")
    out = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            if start > 1.0:
                container.seek(int(max(0.0, start - 1.0) / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                t = float(frame.pts * stream.time_base) if frame.pts is not None else frame.time
                if t < start - tol:
                    continue
                if t >= end - tol:
                    break
                out.append(frame.to_ndarray(format="rgb24"))
    except av.error.FFmpegError as exc:
        raise RecordingError(f"cannot decode {path}: {exc}") from None
    return out


def _image_frames(root: Path, info: dict, row: dict, camera: str) -> np.ndarray:
    import cv2
    import pyarrow.parquet as pq

    path = root / info.get("data_path", DATA_PATH).format(chunk_index=int(row["data/chunk_index"]),
                                                           file_index=int(row["data/file_index"]))
    t = pq.read_table(path, columns=["episode_index", "frame_index", camera]).to_pylist()
    t = sorted((r for r in t if int(r["episode_index"]) == int(row["episode_index"])), key=lambda r: r["frame_index"])
    frames = []
    for r in t:
        img = r[camera]
        data = img.get("bytes") if isinstance(img, dict) else img
        if not data:
            raise RecordingError(f"{path}: image {camera} of frame {r['frame_index']} has no bytes")
        arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        frames.append(cv2.cvtColor(arr, cv2.COLOR_BGR2RGB))
    return np.stack(frames)


# --------------------------------------------------------------------------- writing


def _stats(values: np.ndarray) -> dict[str, list]:
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 1:
        v = v[:, None]
    return {"min": v.min(0).tolist(), "max": v.max(0).tolist(), "mean": v.mean(0).tolist(),
            "std": v.std(0).tolist(), "count": [int(len(v))]}


def _image_stats(frames: np.ndarray, every: int = 10) -> dict[str, list]:
    """Per-channel stats in [0, 1], shaped (3, 1, 1) as lerobot keeps them, on every Nth frame."""
    x = frames[::every].astype(np.float64) / 255.0
    per = {"min": x.min((0, 1, 2)), "max": x.max((0, 1, 2)), "mean": x.mean((0, 1, 2)), "std": x.std((0, 1, 2))}
    out = {k: [[[float(c)]] for c in v] for k, v in per.items()}
    out["count"] = [int(len(x))]
    return out


def _merge_stats(parts: list[dict[str, list]]) -> dict[str, list]:
    counts = np.array([p["count"][0] for p in parts], np.float64)
    w = counts / counts.sum()
    mean = sum(np.asarray(p["mean"]) * wi for p, wi in zip(parts, w))
    var = sum((np.asarray(p["std"]) ** 2 + (np.asarray(p["mean"]) - mean) ** 2) * wi for p, wi in zip(parts, w))
    return {"min": np.min([p["min"] for p in parts], 0).tolist(), "max": np.max([p["max"] for p in parts], 0).tolist(),
            "mean": mean.tolist(), "std": np.sqrt(var).tolist(), "count": [int(counts.sum())]}


def _tasks_table(tasks: list[str]):
    """tasks.parquet with the task string as the pandas index (what lerobot's loader expects)."""
    import pyarrow as pa

    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    pandas_meta = {"index_columns": ["task"], "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                                                                  "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
                   "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
                               {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}],
                   "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def export_lerobot(data: str | os.PathLike, out: str | os.PathLike, labels: str = "dis", family: str | None = None,
                   split: str | None = None, camera: str = CAMERA, overwrite: bool = False,
                   progress=None) -> dict[str, Any]:
    """Write a nolo dataset's context videos with their pseudo actions as a LeRobotDataset v3."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from nolo.actions import ACTION_NAMES, Action
    from nolo.data.dataset import Dataset
    from nolo.data.video import VideoError, read_video

    data, out = Path(data), Path(out)
    scenes = Dataset(data).scenes(family=family, split=split)
    if not scenes:
        raise ValueError(f"no scenes in {data}" + (f" of family {family!r}" if family else "") + (f" split {split!r}" if split else ""))
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise ValueError(f"{out} exists and is not empty (pass overwrite)")
        shutil.rmtree(out)
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    fps = None
    size = None
    columns: dict[str, list] = {k: [] for k in ("action", "action_confidence", "next.done", "timestamp", "frame_index",
                                               "episode_index", "index", "task_index")}
    episodes, tasks, img_stats = [], [], []
    total = 0
    for e, scene in enumerate(scenes):
        lab = scene.labels(labels)
        try:
            frames = read_video(scene.video_path)
        except VideoError as exc:
            raise ValueError(str(exc)) from None
        n = len(frames)
        if len(lab.actions) != n - 1:
            raise ValueError(f"{scene.scene_id}: {len(lab.actions)} labels for {n} frames")
        if size is None:
            size = frames.shape[1:3]
        elif frames.shape[1:3] != size:
            raise ValueError(f"{scene.scene_id}: frames of {frames.shape[2]}x{frames.shape[1]}, the others are "
                             f"{size[1]}x{size[0]}; export one resolution at a time (--family)")
        scene_fps = 30
        fps = fps or scene_fps
        task = f"walk through the {scene.family} scene"
        if task not in tasks:
            tasks.append(task)
        t_idx = tasks.index(task)
        acts = np.append(np.asarray(lab.actions, np.int64), int(Action.STOP))
        conf = np.append(np.asarray(lab.confidence, np.float32), 1.0)
        columns["action"] += [[int(a)] for a in acts]
        columns["action_confidence"] += [[float(c)] for c in conf]
        columns["next.done"] += [i == n - 1 for i in range(n)]
        columns["timestamp"] += [i / fps for i in range(n)]
        columns["frame_index"] += list(range(n))
        columns["episode_index"] += [e] * n
        columns["index"] += list(range(total, total + n))
        columns["task_index"] += [t_idx] * n
        video = tmp / VIDEO_PATH.format(video_key=camera, chunk_index=e // CHUNK_SIZE, file_index=e % CHUNK_SIZE)
        video.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(scene.video_path, video)
        ist = _image_stats(frames)
        img_stats.append(ist)
        ep_stats = {"action": _stats(acts), "action_confidence": _stats(conf), camera: ist,
                    "frame_index": _stats(np.arange(n)), "timestamp": _stats(np.arange(n) / fps)}
        row = {"episode_index": e, "tasks": [task], "length": n, "data/chunk_index": 0, "data/file_index": 0,
               "dataset_from_index": total, "dataset_to_index": total + n,
               f"videos/{camera}/chunk_index": e // CHUNK_SIZE, f"videos/{camera}/file_index": e % CHUNK_SIZE,
               f"videos/{camera}/from_timestamp": 0.0, f"videos/{camera}/to_timestamp": n / fps,
               "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, "nolo/scene_id": scene.scene_id,
               "nolo/labels": lab.name}
        for feat, st in ep_stats.items():
            for k, v in st.items():
                row[f"stats/{feat}/{k}"] = v
        episodes.append(row)
        total += n
        if progress:
            progress(scene.scene_id)
    (tmp / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
    table = pa.table({
        "action": pa.array(columns["action"], pa.list_(pa.int64(), 1)),
        "action_confidence": pa.array(columns["action_confidence"], pa.list_(pa.float32(), 1)),
        "next.done": pa.array(columns["next.done"], pa.bool_()),
        "timestamp": pa.array(columns["timestamp"], pa.float32()),
        "frame_index": pa.array(columns["frame_index"], pa.int64()),
        "episode_index": pa.array(columns["episode_index"], pa.int64()),
        "index": pa.array(columns["index"], pa.int64()),
        "task_index": pa.array(columns["task_index"], pa.int64()),
    })
    pq.write_table(table, tmp / DATA_PATH.format(chunk_index=0, file_index=0))
    (tmp / EPISODES_PATH).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episodes), tmp / EPISODES_PATH)
    pq.write_table(_tasks_table(tasks), tmp / "meta" / "tasks.parquet")
    acts_all = np.concatenate([np.asarray(a) for a in columns["action"]])
    stats = {"action": _stats(acts_all), "action_confidence": _stats(np.concatenate(columns["action_confidence"])),
             camera: _merge_stats(img_stats), "frame_index": _stats(np.asarray(columns["frame_index"])),
             "timestamp": _stats(np.asarray(columns["timestamp"])), "episode_index": _stats(np.asarray(columns["episode_index"])),
             "index": _stats(np.asarray(columns["index"])), "task_index": _stats(np.asarray(columns["task_index"]))}
    h, w = int(size[0]), int(size[1])
    scalar = {"shape": [1], "names": None}
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": "nolo_camera", "total_episodes": len(episodes),
        "total_frames": total, "total_tasks": len(tasks), "chunks_size": CHUNK_SIZE, "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
        "data_path": DATA_PATH, "video_path": VIDEO_PATH,
        "features": {
            camera: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                     "info": {"video.height": h, "video.width": w, "video.codec": "h264", "video.pix_fmt": "yuv420p",
                              "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}},
            "action": {"dtype": "int64", "shape": [1],
                       "names": {"action": [f"{k}={v}" for k, v in ACTION_NAMES.items()]}},
            "action_confidence": {"dtype": "float32", **scalar},
            "next.done": {"dtype": "bool", **scalar},
            "timestamp": {"dtype": "float32", **scalar}, "frame_index": {"dtype": "int64", **scalar},
            "episode_index": {"dtype": "int64", **scalar}, "index": {"dtype": "int64", **scalar},
            "task_index": {"dtype": "int64", **scalar},
        },
        "nolo": {"source": str(data), "labels": labels, "action_codes": ACTION_NAMES},
    }
    (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))
    if out.exists():
        out.rmdir()
    os.replace(tmp, out)
    return {"episodes": len(episodes), "frames": total, "out": str(out), "camera": camera}
