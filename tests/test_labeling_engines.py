"""The labeler on videos nolo did not render: one short video per engine family, made here.

Optional engines (vizdoom, mujoco: ``pip install -e .[engines]``) are skipped when missing.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

ENGINES = Path(__file__).resolve().parents[1] / "benchmarks" / "engines"
sys.path.insert(0, str(ENGINES))

from make_engine_videos import FORWARD, LEFT, RIGHT, Spec, consistency, render  # noqa: E402


def _needs(module: str) -> None:
    """Skip without an optional engine; found without importing it (an engine's import may set up GL)."""
    import importlib.util

    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not installed (pip install -e .[engines])")


def _make_isolated(spec: Spec, out: Path) -> dict:
    """make_video in a child process: ViZDoom's and MuJoCo's GL contexts must not share a process
    with the test session's house simulator (in one process they crash it or change its renders)."""
    import dataclasses
    import json
    import subprocess

    code = ("import json, sys; from pathlib import Path; sys.path.insert(0, sys.argv[3]); "
            "from make_engine_videos import Spec, make_video; "
            "print(json.dumps(make_video(Spec(**json.loads(sys.argv[1])), Path(sys.argv[2]))))")
    run = subprocess.run([sys.executable, "-c", code, json.dumps(dataclasses.asdict(spec)), str(out), str(ENGINES)],
                         capture_output=True, text=True, timeout=600)
    if run.returncode != 0:
        raise RuntimeError(run.stderr[-3000:])
    return json.loads(run.stdout.strip().splitlines()[-1])


def _rendered(spec: Spec, out: Path):
    """(frames decoded from the video, the npz record) of a video made in a child process."""
    from nolo.data.video import read_video

    _make_isolated(spec, out)
    return list(read_video(out / f"{spec.name}.mp4")), np.load(out / f"{spec.name}.npz")


def _label(frames):
    from nolo.labeling import label_video

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return label_video(np.stack(frames))


def _accuracy(labels, actions, mask=None):
    right = labels.actions == np.asarray(actions)
    return float(right[mask].mean() if mask is not None else right.mean())


def test_miniworld_stock_env_wide_lens():
    pytest.importorskip("miniworld")
    spec = Spec("t-mw", "miniworld", 64, 2, 80, "FourRooms", fov=100.0, step=0.15, turn=20.0)
    frames, actions, motion, turns, blocked = render(spec)
    assert len(frames) == len(actions) + 1 == 81
    motion = np.asarray(motion)
    acts = np.asarray(actions)
    # the recorded true motion says what the commanded action did
    assert np.allclose(np.abs(motion[acts != FORWARD, 2]), 20.0, atol=1e-3)
    assert np.all(np.abs(motion[acts == FORWARD, 2]) < 1e-6)
    assert _accuracy(_label(frames), acts) >= 0.9


def test_mujoco_maze_with_momentum(tmp_path):
    _needs("mujoco")
    spec = Spec("t-mj", "mujoco", 64, 3, 60, fov=60.0, step=0.25, turn=30.0, momentum=0.35)
    try:
        meta = _make_isolated(spec, tmp_path)
    except Exception as exc:  # noqa: BLE001 - no headless OpenGL here
        pytest.skip(f"MuJoCo cannot render offscreen here: {exc}")
    z = np.load(tmp_path / "t-mj.npz")
    assert meta["pairs"] == 60 and z["motion"].shape == (60, 3)
    # momentum: a turn right after a forward move rotates by only 0.65 of its angle (and carries on
    # forward unless a wall is in the way, then it is not motion-consistent)
    after = np.flatnonzero((z["actions"][1:] != FORWARD) & (z["actions"][:-1] == FORWARD)) + 1
    assert len(after) and np.allclose(np.abs(z["motion"][after, 2]), 19.5)
    moved = z["motion"][after, 0] > 0.05
    assert moved.any() and not z["consistent"][after][moved].any()
    assert meta["engine"] == "mujoco" and (tmp_path / "t-mj.mp4").is_file()


def test_doom_corridor(tmp_path):
    _needs("vizdoom")
    spec = Spec("t-doom", "doom", 64, 1, 50, "my_way_home", step=6, turn=30.0)
    frames, z = _rendered(spec, tmp_path)
    acts, motion = z["actions"], z["motion"]
    assert len(frames) == len(acts) + 1 and len(acts) >= 40
    assert set(np.unique(acts)) <= {FORWARD, LEFT, RIGHT}
    # Doom's turns are exact; its forward moves translate without rotating (and may slide along walls)
    assert np.allclose(motion[acts == LEFT, 2], 30.0, atol=0.5) and np.allclose(motion[acts == RIGHT, 2], -30.0, atol=0.5)
    assert np.all(np.abs(motion[acts == FORWARD, 2]) < 0.5)
    labels = _label(frames)
    assert labels.info["calibrated"]
    turns_right = labels.actions[acts != FORWARD] == acts[acts != FORWARD]
    assert turns_right.mean() >= 0.9  # turns are found; forward moves along walls are the known weak spot


def test_consistency_marks_mixed_motion():
    acts = np.array([FORWARD, FORWARD, LEFT, LEFT, RIGHT])
    motion = np.array([[0.25, 0, 0], [0.2, 0, 8.0], [0, 0, 30], [0.15, 0, 20], [0, 0, -12]])
    cons = consistency(acts, motion, np.array([0, 0, 30, 30, -30.0]), 0.25)
    assert cons.tolist() == [True, False, True, False, False]


def test_flicker_does_not_break_labels():
    pytest.importorskip("miniworld")
    from camera_effects import flicker

    spec = Spec("t-fl", "miniworld", 64, 7, 60, "ThreeRooms", fov=60.0)
    frames, actions, *_ = render(spec)
    flick = flicker(frames, actions, np.random.default_rng(0))
    assert _accuracy(_label(flick), actions) >= 0.9


def test_still_video_calibration_fails_clearly(tmp_path):
    from nolo.data.video import write_video
    from nolo.labeling import CalibrationError, CalibrationWarning, label_path, label_video

    rng = np.random.default_rng(0)
    still = np.repeat(rng.integers(0, 255, (1, 48, 64, 3), dtype=np.uint8), 20, axis=0)
    with pytest.raises(CalibrationError, match="self-calibration failed"):
        label_video(still, require_calibration=True)
    with pytest.warns(CalibrationWarning):
        labels = label_video(still)
    assert labels.info["calibrated"] is False and (labels.actions == FORWARD).all()
    video = tmp_path / "still.mp4"
    write_video(video, still)
    with pytest.raises(CalibrationError, match="still.mp4.*self-calibration failed"):
        label_path(video, progress=False)
    assert not (tmp_path / "still.labels.json").exists()


def test_label_file_keeps_confidence_and_calibration(tmp_path):
    pytest.importorskip("miniworld")
    from nolo.data.dataset import read_labels
    from nolo.data.video import write_video
    from nolo.labeling import label_video_file

    spec = Spec("t-lf", "miniworld", 64, 2, 80, "FourRooms", fov=100.0, step=0.15, turn=20.0)
    frames, *_ = render(spec)
    write_video(tmp_path / "walk.mp4", frames)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        path = label_video_file(tmp_path / "walk.mp4")
    labels = read_labels(path)
    assert len(labels.confidence) == 80 and np.all((labels.confidence >= 0) & (labels.confidence <= 1))
    cal = labels.info["calibration"]
    assert cal["turn_shift"] > 0 and "temperature" in cal


def test_parallax_fit_tells_rotation_from_translation():
    from nolo.labeling.rule import hypothesis_map, parallax_fit

    h, w = 36, 48
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    # a turn: the exact yaw of a pitched pinhole camera, the same for every depth
    mx, my = hypothesis_map("yaw", (0.3, 0.8, -0.17), gx, gy, w, h)
    rot = parallax_fit(np.dstack([mx - gx, my - gy]))
    assert rot["rot"] < 0.3 and abs(rot["shift"] - 0.3 * w) < 1.0
    # a step forward past things at random depths: radial from the focus of expansion, magnitude
    # by depth; and a slide sideways past a near wall on the left and far ones on the right
    rng = np.random.default_rng(0)
    s = rng.uniform(0.02, 0.3, (h, w)).astype(np.float32)
    fwd = np.dstack([(gx - 20) * s, (gy - 15) * s])
    slide = np.dstack([np.where(gx < 20, 12.0, 2.0) * rng.uniform(0.8, 1.2, (h, w)), np.zeros((h, w))])
    for d in (fwd, slide):
        r = parallax_fit(d.astype(np.float32))
        assert r["trans"] < 0.05 and r["rot"] > 0.5, r


def test_mujoco_momentum_calibrates_the_full_turn(tmp_path):
    """Momentum spills 35 % of a 30 degree turn into the next (forward) pair: the calibration must
    take the turn's rotation mode, not the more frequent 10.5 degree residue."""
    _needs("mujoco")
    from nolo.labeling import label_video

    spec = Spec("t-mjm", "mujoco", 64, 3, 120, fov=60.0, step=0.25, turn=30.0, momentum=0.35)
    try:
        _make_isolated(spec, tmp_path)
    except Exception as exc:  # noqa: BLE001 - no headless OpenGL here
        pytest.skip(f"MuJoCo cannot render offscreen here: {exc}")
    z = np.load(tmp_path / "t-mjm.npz")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        labels = label_video(tmp_path / "t-mjm.mp4")
    cal = labels.info["calibration"]
    # 30 degrees at a 60 degree lens moves the image centre by ~0.45 W; the residue by ~0.16 W
    assert cal["turn_shift"] > 0.35 and cal["rotation_mode"] > 0.35
    assert _accuracy(labels, z["actions"]) >= 0.65


def test_doom_slides_along_walls_are_labelled_forward(tmp_path):
    """Doom's collision response slides a forward move along the wall: the image moves sideways
    like a turn, but with parallax. The slide test must relabel such pairs MoveForward and leave
    the turns."""
    _needs("vizdoom")
    import nolo.labeling.rule as rule

    spec = Spec("t-doom-slide", "doom", 64, 2, 200, "my_way_home", step=6, turn=30.0)
    frames, z = _rendered(spec, tmp_path)
    acts = z["actions"]
    labels = _label(frames)
    saved = rule.SLIDE_ROTATION, rule.SLIDE_SHARE, rule.SLIDE_LENS_RATIO
    try:
        # the same labeler without the slide tests
        rule.SLIDE_ROTATION = rule.SLIDE_SHARE = rule.SLIDE_LENS_RATIO = float("inf")
        plain = _label(frames)
    finally:
        rule.SLIDE_ROTATION, rule.SLIDE_SHARE, rule.SLIDE_LENS_RATIO = saved
    cal = labels.info["calibration"]
    assert cal["slides_relabelled"] > 0 and plain.info["calibration"]["slides_relabelled"] == 0
    fwd = acts == FORWARD
    assert _accuracy(labels, acts, fwd) > _accuracy(plain, acts, fwd) + 0.05
    assert _accuracy(labels, acts, ~fwd) >= _accuracy(plain, acts, ~fwd) - 0.02  # the turns stay turns
    relabelled = (labels.actions != plain.actions)
    assert np.all(labels.confidence[relabelled] < 1.0)  # a close call says so


def test_doom_momentum_calibrates_the_turn_not_its_residue(tmp_path):
    """Frames taken before the player stops leave part of each turn in the next pair: a
    rotation mode well below the top one is that residue, and must not become the turn."""
    _needs("vizdoom")
    spec = Spec("t-doom-mom", "doom", 224, 53, 350, "my_way_home", step=6, turn=30.0, settle=False)
    frames, z = _rendered(spec, tmp_path)
    actions = z["actions"]
    labels = _label(frames)
    cal = labels.info["calibration"]
    # a 30 degree turn at Doom's 90 degree lens moves the image centre by ~0.29 W (the residue: ~0.16 W)
    assert cal["turn_shift"] > 0.24, cal
    assert _accuracy(labels, actions) >= 0.85
