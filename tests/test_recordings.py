"""Robot recordings: rosbag2 (MCAP and sqlite3, written by rosbags here) and LeRobotDataset v3 in,
the labelled context videos out as a LeRobotDataset v3 read back with pyarrow and PyAV."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from nolo.data.dataset import Dataset
from nolo.data.lerobot import export_lerobot, read_lerobot_frames
from nolo.data.recordings import RecordingError, read_frames, recording_kind, recording_labels_path
from nolo.data.rosbag import image_topics, write_rosbag
from nolo.data.video import read_video, write_video
from tests.helpers.tiny_runs import make_tiny_dataset


def frames_of(seed=0, n=12, h=32, w=48):
    """A smooth moving picture (so JPEG and H.264 keep it close)."""
    yy, xx = np.mgrid[0:h, 0:w]
    out = []
    for t in range(n):
        r = (np.sin(xx / 7 + t / 3 + seed) + 1) * 127
        g = (np.cos(yy / 5 - t / 4) + 1) * 127
        b = ((xx + yy + 3 * t) % 64) * 4
        out.append(np.stack([r, g, b], -1).astype(np.uint8))
    return np.stack(out)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8"])
def test_rosbag_round_trip(tmp_path, storage, encoding):
    fr = frames_of()
    bag = write_rosbag(tmp_path / "bag", fr, storage=storage, encoding=encoding)
    assert recording_kind(bag) == "rosbag2"
    got = read_frames(bag)
    assert got.shape == fr.shape and got.dtype == np.uint8
    if encoding == "mono8":
        import cv2

        grey = np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in fr])
        assert all(np.array_equal(got[..., c], grey) for c in range(3))
    else:
        assert np.array_equal(got, fr)
    one = next(bag.glob("*.mcap" if storage == "mcap" else "*.db3"))
    assert np.array_equal(read_frames(one), got)  # the storage file itself


def test_rosbag_topics_and_compressed_images(tmp_path):
    fr = frames_of()
    bag = write_rosbag(tmp_path / "multi", fr, topic="/front/image_raw", extra_topics=["/down/image_raw"])
    assert set(image_topics(bag)) == {"/front/image_raw", "/down/image_raw"}
    with pytest.raises(RecordingError, match="several image topics.*--topic"):
        read_frames(bag)
    assert read_frames(bag, topic="/down/image_raw").shape == (12, 16, 24, 3)
    with pytest.raises(RecordingError, match="no image topic '/nope'"):
        read_frames(bag, topic="/nope")
    comp = write_rosbag(tmp_path / "comp", fr, compressed=True, storage="sqlite3")
    got = read_frames(comp)
    assert got.shape == fr.shape and np.abs(got.astype(int) - fr).mean() < 6
    lone = tmp_path / "lone.mcap"
    shutil.copy(next((tmp_path / "multi").glob("*.mcap")), lone)
    assert read_frames(lone, topic="/front/image_raw").shape == fr.shape
    assert recording_labels_path(bag, "dis", topic="/down/image_raw").name == "multi.down_image_raw.labels.json"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_tiny_dataset(tmp_path_factory.mktemp("lr") / "data", n_scenes=2, num_frames=30)


def test_export_dataset_reads_back(dataset, tmp_path):
    from typer.testing import CliRunner

    from nolo.cli import app

    out = tmp_path / "lerobot"
    res = CliRunner().invoke(app, ["export-dataset", str(dataset), str(out)])
    assert res.exit_code == 0, res.output
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 2 and info["total_frames"] == 60
    cam = "observation.images.front"
    assert info["features"][cam]["dtype"] == "video" and info["features"][cam]["shape"] == [32, 32, 3]
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert stats["action"]["count"] == [60] and len(stats[cam]["mean"]) == 3
    assert pq.read_table(out / "meta" / "tasks.parquet").to_pylist() == [{"task_index": 0, "task": "walk through the tiny scene"}]
    episodes = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet").to_pylist()
    scenes = Dataset(dataset).scenes()
    for ep, scene in zip(episodes, scenes):
        rows = data[ep["dataset_from_index"]: ep["dataset_to_index"]]
        assert [r["frame_index"] for r in rows] == list(range(30)) and {r["episode_index"] for r in rows} == {ep["episode_index"]}
        acts = [r["action"][0] for r in rows]
        assert acts[:-1] == scene.labels("dis").actions.tolist() and acts[-1] == 3 and rows[-1]["next.done"]
        video = out / info["video_path"].format(video_key=cam, chunk_index=ep[f"videos/{cam}/chunk_index"],
                                                file_index=ep[f"videos/{cam}/file_index"])
        assert np.array_equal(read_video(video), scene.frames())  # decoded with PyAV
        assert np.array_equal(read_frames(out, episode=ep["episode_index"]), scene.frames())
    res = CliRunner().invoke(app, ["export-dataset", str(dataset), str(out)])
    assert res.exit_code == 2 and "not empty" in res.output
    res = CliRunner().invoke(app, ["export-dataset", str(dataset), str(tmp_path / "x"), "--labels", "nope"])
    assert res.exit_code == 2 and "error:" in res.output


def test_lerobot_episodes_sharing_one_video_file(dataset, tmp_path):
    """v3 packs several episodes in one MP4: an episode is its from/to timestamp segment."""
    out = tmp_path / "packed"
    export_lerobot(dataset, out)
    cam = "observation.images.front"
    scenes = Dataset(dataset).scenes()
    both = np.concatenate([s.frames() for s in scenes])
    vdir = out / "videos" / cam / "chunk-000"
    for f in vdir.iterdir():
        f.unlink()
    write_video(vdir / "file-000.mp4", both)
    table = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    for i, row in enumerate(table):
        row[f"videos/{cam}/file_index"] = 0
        row[f"videos/{cam}/from_timestamp"] = 30 * i / 30
        row[f"videos/{cam}/to_timestamp"] = 30 * (i + 1) / 30
    import pyarrow as pa

    pq.write_table(pa.Table.from_pylist(table), out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    want = read_video(vdir / "file-000.mp4")
    assert np.array_equal(read_lerobot_frames(out, camera="front", episode=1), want[30:])
    assert np.array_equal(read_lerobot_frames(out, episode=0), want[:30])
    with pytest.raises(RecordingError, match="no episode 5"):
        read_lerobot_frames(out, episode=5)
    with pytest.raises(RecordingError, match="no camera"):
        read_lerobot_frames(out, camera="wrist")


def test_nolo_label_takes_recordings(tmp_path):
    from typer.testing import CliRunner

    from nolo.cli import app
    from nolo.data.dataset import read_labels
    from tests.helpers.tiny_runs import render_scene

    frames, _, _ = render_scene(3, 40, 64)
    bag = write_rosbag(tmp_path / "walk", frames, storage="mcap")
    res = CliRunner().invoke(app, ["label", str(bag), "--accept-uncalibrated"])
    assert res.exit_code == 0, res.output
    labels = read_labels(tmp_path / "walk.labels.json")
    assert len(labels.actions) == 39
    multi = write_rosbag(tmp_path / "two", frames, extra_topics=["/small"])
    res = CliRunner().invoke(app, ["label", str(multi), "--accept-uncalibrated"])
    assert res.exit_code == 2 and "--topic" in res.output
    res = CliRunner().invoke(app, ["label", str(multi), "--topic", "/camera/image_raw", "--accept-uncalibrated"])
    assert res.exit_code == 0, res.output
    assert len(read_labels(tmp_path / "two.camera_image_raw.labels.json").actions) == 39
