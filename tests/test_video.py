import numpy as np
import pytest

from nolo.data.video import VideoError, read_video, write_video


def _frames(n=12, size=64):
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, size=(size, size * 2, 3), dtype=np.uint8)
    base = np.repeat(np.repeat(base[::8, ::8], 8, axis=0), 8, axis=1)  # blocky, compresses well
    return [np.ascontiguousarray(base[:, i : i + size]) for i in range(n)]


def test_round_trip_is_close_and_complete(tmp_path):
    frames = _frames()
    path = tmp_path / "v.mp4"
    assert write_video(path, frames, fps=30) == len(frames)
    back = read_video(path)
    assert back.shape == (len(frames), 64, 64, 3)
    assert np.abs(back.astype(int) - np.stack(frames).astype(int)).mean() < 12  # lossy but close
    assert not list(tmp_path.glob("*.partial*"))


def test_errors_are_clear(tmp_path):
    with pytest.raises(VideoError, match="not found"):
        read_video(tmp_path / "missing.mp4")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"this is not a video" * 10)
    with pytest.raises(VideoError, match="junk.mp4"):
        read_video(junk)
    with pytest.raises(VideoError, match="even"):
        write_video(tmp_path / "odd.mp4", [np.zeros((63, 64, 3), np.uint8)])
    with pytest.raises(VideoError, match="expected 64x64"):
        write_video(tmp_path / "mixed.mp4", [np.zeros((64, 64, 3), np.uint8), np.zeros((32, 32, 3), np.uint8)])
    assert not (tmp_path / "mixed.mp4").exists() and not list(tmp_path.glob("*.partial*"))
