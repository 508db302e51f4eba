"""Pseudo action labeling: backends, the self-calibrated rule, the API, files and errors."""

from __future__ import annotations

import json
import math
import pickle

import cv2
import numpy as np
import pytest

from nolo.actions import Action
from nolo.data.dataset import Dataset, SceneRecord, labels_path, read_labels
from nolo.data.video import write_video
from nolo.fileio import write_json, write_npz
from nolo.labeling import (
    DISBackend,
    FarnebackBackend,
    FlowBackend,
    LabelingError,
    MixedFrameSizeError,
    RAFTBackend,
    UnreadableVideoError,
    VideoTooShortError,
    get_backend,
    label_dataset,
    label_path,
    label_scene,
    label_video,
    label_video_file,
    register_backend,
    static_pairs,
    video_labels_path,
)
from nolo.labeling.rule import DenseScorer
from tests.helpers.camera_motion import (
    F,
    L,
    R,
    SyntheticCamera,
    momentum_walk,
    render_miniworld,
    synthetic_walk,
    texture,
)


@pytest.fixture(scope="module")
def walk85():
    return synthetic_walk(60, size=96, fov_deg=85.0, seed=0)


@pytest.fixture(scope="module")
def rendered():
    frames, blocked = render_miniworld()
    from tests.helpers.camera_motion import RENDERED_ACTIONS

    return frames, np.array(RENDERED_ACTIONS), blocked


# ----------------------------------------------------------------------------- flow backends


def _shifted_pair(dx: int = 3, size: int = 64):
    img = texture(256, seed=5)[:size + 16, :size + 16]
    a = np.ascontiguousarray(img[8:8 + size, 8:8 + size])
    b = np.ascontiguousarray(img[8:8 + size, 8 - dx:8 - dx + size])  # content moves right by dx
    return a, b


@pytest.mark.parametrize("backend", [DISBackend(), DISBackend(preset="fast"), FarnebackBackend()])
def test_dense_backends_measure_a_known_shift(backend):
    a, b = _shifted_pair(3)
    flow = backend.flow(a, b)
    assert flow.shape == (64, 64, 2) and flow.dtype == np.float32
    inner = flow[8:-8, 8:-8]
    assert abs(float(np.median(inner[..., 0])) - 3.0) < 0.5
    assert abs(float(np.median(inner[..., 1]))) < 0.5


def test_backend_registry_and_errors():
    assert isinstance(get_backend("dis"), DISBackend)
    assert isinstance(get_backend("farneback"), FarnebackBackend)
    with pytest.raises(ValueError, match="unknown labeling backend"):
        get_backend("nope")
    with pytest.raises(ValueError, match="preset"):
        DISBackend(preset="slowest")
    with pytest.raises(ValueError, match="grayscale uint8"):
        DISBackend().flow(np.zeros((8, 8, 3), np.uint8), np.zeros((8, 8, 3), np.uint8))


def test_plugin_backend_is_used_by_label_video(walk85):
    calls = []

    class CountingDIS(FlowBackend):
        name = "counting"

        def __init__(self):
            self.inner = DISBackend()

        def flow(self, prev, next):  # noqa: A002
            calls.append(prev.shape)
            return self.inner.flow(prev, next)

    register_backend("counting", CountingDIS)
    frames, actions, _ = walk85
    labels = label_video(frames, "counting")
    assert calls and labels.info["backend"] == "counting" and labels.name == "counting"
    assert np.mean(labels.actions == actions) >= 0.95


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
def test_raft_loads_local_weights_file(tmp_path, suffix):
    import torch
    from torchvision.models.optical_flow import raft_small

    torch.manual_seed(0)
    net = raft_small(weights=None)
    path = tmp_path / f"raft_small{suffix}"
    state = {k: v.contiguous() for k, v in net.state_dict().items()}
    if suffix == ".safetensors":
        from safetensors.torch import save_file

        save_file(state, str(path))
    else:
        torch.save(state, path)
    backend = RAFTBackend("raft_small", weights=path, iterations=1)
    loaded = backend.net.state_dict()
    assert all(torch.equal(loaded[k], state[k]) for k in state)
    a, b = _shifted_pair(2, size=64)
    flow = backend.flow(a, b)
    assert flow.shape == (64, 64, 2) and np.isfinite(flow).all()
    assert backend.describe()["weights"] == path.name


def test_raft_refuses_missing_or_unknown_weights(tmp_path):
    with pytest.raises(ValueError, match="needs weights"):
        RAFTBackend("raft_small")
    with pytest.raises(ValueError, match="unknown raft_small weights"):
        RAFTBackend("raft_small", weights="NOT_A_CHECKPOINT")
    with pytest.raises(FileNotFoundError):
        RAFTBackend("raft_small", weights=tmp_path / "missing.safetensors")
    with pytest.raises(ValueError, match="unknown RAFT model"):
        RAFTBackend("raft_huge", weights="C_T_V2")


def test_torch_weights_are_loaded_without_unpickling_code(tmp_path):
    import torch

    from nolo.labeling.flow import load_state_dict

    class Evil:
        def __reduce__(self):
            return (print, ("pickled code ran",))

    path = tmp_path / "evil.pt"
    torch.save({"x": Evil()}, path)
    with pytest.raises(pickle.UnpicklingError):  # torch refuses the non-tensor global under weights_only
        load_state_dict(path)


# ----------------------------------------------------------------------------- the decision rule


def test_exposure_matching_does_not_line_up_walls_of_different_greys():
    # Plain walls of three greys; the second frame turned right by a quarter of the width and
    # brighter (gain 1.2, offset 8, as a flickering light). With a free per-hypothesis gain, a
    # large wrong shift that lays one plain wall over another wins; the pair's own gain must not.
    rng = np.random.default_rng(0)
    pano = np.full((48, 192), 200.0)
    pano[:, 86:144], pano[:, 144:] = 120.0, 160.0
    pano += cv2.GaussianBlur(rng.normal(0, 3, pano.shape), (0, 0), 1.5)
    a = pano[:, 60:108].astype(np.uint8)
    b = np.clip(pano[:, 72:120] * 1.2 + 8, 0, 255).astype(np.uint8)
    scorer = DenseScorer(DISBackend())
    scorer.exposure = True
    state = scorer.prepare(a, b)
    shifts = np.arange(0.08, 0.8 + 1e-9, 2 / 48)
    e = scorer.errors(state, [("shift", -s) for s in shifts] + [("shift", s) for s in shifts], refine=False)
    k = int(np.nanargmin(e))
    assert k < len(shifts) and abs(shifts[k] - 0.25) < 0.03, (k, shifts[k % len(shifts)])


def test_sign_convention_left_turn_moves_content_right():
    # Forward steps in the synthetic room, and every third pair a pure image shift by a fifth
    # of the width: content moving right must read as TURN_LEFT, moving left as TURN_RIGHT.
    cam = SyntheticCamera(96, 85.0, seed=2)
    cam.pos = np.array([-2.0, 0.0])
    frames, actions = [cam.frame()[..., 0]], []
    for k in range(24):
        if k % 3 == 2:
            shift = 19 if k % 2 else -19
            frames.append(np.roll(frames[-1], shift, axis=1))
            actions.append(L if shift > 0 else R)
        else:
            cam.step(F)
            frames.append(cam.frame()[..., 0])
            actions.append(None)  # a step that may also carry the previous roll: not scored
    labels = label_video(np.stack(frames), "dis")
    turns = [t for t, a in enumerate(actions) if a is not None]
    assert [int(labels.actions[t]) for t in turns] == [actions[t] for t in turns]


@pytest.mark.parametrize("fov,backend", [(55.0, "dis"), (85.0, "dis"), (110.0, "dis"), (85.0, "farneback")])
def test_synthetic_walk_any_field_of_view(fov, backend):
    frames, actions, blocked = synthetic_walk(60, size=96, fov_deg=fov, seed=0)
    labels = label_video(frames, backend)
    assert np.mean(labels.actions == actions) >= 0.95
    # Blocked forward moves (identical frames) are MOVE_FORWARD with full confidence.
    assert (labels.actions[blocked] == F).all() and (labels.confidence[blocked] == 1.0).all()
    # The calibrated turn shift follows the (unknown to the labeler) field of view.
    expected = 0.5 / math.tan(math.radians(fov) / 2) * math.tan(math.radians(30))
    assert abs(labels.info["calibration"]["turn_shift"] - expected) < 0.25 * expected


def _striped_walk(seed: int, period: int, fov: float = 90.0, pitch: float = -20.0, steps: int = 60):
    """synthetic_walk's rule, with a camera pitched down and walls of vertical planks (a texture
    that repeats across the image: a pure-shift fit of a turn lands on a neighbouring alias)."""
    rng = np.random.default_rng(seed)
    cam = SyntheticCamera(96, fov, seed, pitch_deg=pitch)
    stripes = 120 + 60 * np.sin(2 * np.pi * np.arange(cam.wall_tex.shape[1]) / period)
    cam.wall_tex = np.clip(0.8 * stripes[None, :] + 0.2 * cam.wall_tex, 0, 255).astype(np.uint8)
    cam.pos = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1)])
    cam.heading = rng.uniform(0, 2 * math.pi)
    frames, actions, pending = [cam.frame()], [], []
    while len(actions) < steps:
        a = pending.pop() if pending else F
        if cam.step(a):
            pending = [int(rng.choice([L, R]))] * int(rng.choice([1, 2, 3]))
        frames.append(cam.frame())
        actions.append(a)
    return np.stack(frames), np.array(actions)


@pytest.mark.parametrize("seed", [1, 2])
def test_turn_model_calibrated_jointly_with_its_centre_shift(seed):
    # A 30 degree turn seen by a 90 degree lens pitched 20 degrees down moves the image centre by
    # 0.266 W and the edges further. The centre shift must be fitted under the chosen lens model:
    # the pure-shift estimate (about 0.29 W here) paired with a narrower lens mislabels turns in
    # front of plank walls (measured on the apartments scenes before the joint fit).
    frames, actions = _striped_walk(seed, period=24)
    labels = label_video(frames, "dis")
    cal = labels.info["calibration"]
    fr, pitch, th = 0.5, math.radians(-20.0), math.radians(30.0)
    expected = fr * math.cos(pitch) * math.sin(th) / (math.sin(pitch) ** 2 + math.cos(pitch) ** 2 * math.cos(th))
    assert cal["turn_model"] == "yaw" and abs(cal["horizontal_fov"] - 90.0) <= 7.5 and cal["pitch"] == -20.0
    assert abs(cal["turn_shift"] - expected) < 0.04 * expected
    assert np.mean(labels.actions == actions) >= 0.95


def test_matching_backend_on_synthetic_walk():
    frames, actions, _ = synthetic_walk(60, size=160, fov_deg=85.0, seed=1)
    labels = label_video(frames, "orb")
    assert labels.info["backend"] == "matching" and labels.info["detector"] == "orb"
    assert np.mean(labels.actions == actions) >= 0.85
    assert labels.info["calibration"]["turn_shift"] is not None
    # SIFT finds few keypoints on this smooth texture: it must still give well-formed labels.
    sift = label_video(frames, "sift")
    assert sift.info["detector"] == "sift" and sift.actions.shape == actions.shape
    assert ((sift.confidence >= 0) & (sift.confidence <= 1)).all()


def test_rendered_miniworld_turns_and_steps(rendered):
    frames, actions, blocked = rendered
    assert blocked.any() and (actions == L).any() and (actions == R).any()
    for backend in ("dis", "farneback"):
        labels = label_video(frames, backend)
        assert np.mean(labels.actions == actions) >= 0.95, backend
        assert (labels.actions[blocked] == F).all()
        assert np.array_equal(labels.static, blocked), backend  # the no-motion flags find exactly the blocked moves
        assert np.array_equal(static_pairs(frames), blocked)
    # Rendered left turns: scene content moves right (the convention the rule relies on).
    scorer = DenseScorer(DISBackend())
    t = int(np.flatnonzero(actions == L)[0])
    import cv2

    g = [cv2.resize(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY), (48, 48), interpolation=cv2.INTER_AREA) for f in frames[t:t + 2]]
    e = scorer.errors(scorer.prepare(g[0], g[1]), [("shift", 0.3), ("shift", -0.3)])
    assert e[0] < e[1]


def test_confidence_range_and_labels_independent_of_image_size(walk85):
    frames, actions, _ = walk85
    import cv2

    big = np.stack([cv2.resize(f, (224, 224), interpolation=cv2.INTER_LINEAR) for f in frames])
    small = label_video(frames)
    large = label_video(big)
    for lab in (small, large):
        assert lab.actions.shape == (len(frames) - 1,) and lab.actions.dtype == np.int64
        assert ((lab.confidence >= 0) & (lab.confidence <= 1)).all()
        assert set(np.unique(lab.actions)) <= {F, L, R}
    assert np.mean(small.actions == large.actions) >= 0.95
    # Wrong labels should carry less confidence than right ones on average.
    right = small.actions == actions
    if (~right).any():
        assert small.confidence[~right].mean() < small.confidence[right].mean()


def test_video_without_turns_is_all_forward():
    frames, actions, _ = synthetic_walk(60, size=96, fov_deg=85.0, seed=4)
    forward_only = frames[: int(np.argmax(actions != F)) + 1]
    labels = label_video(forward_only)
    assert (labels.actions == F).all()


# ----------------------------------------------------------------------------- files, scenes, errors


def test_mp4_round_trip_and_user_video_file(tmp_path, walk85):
    frames, actions, _ = walk85
    video = tmp_path / "myvideo.mp4"
    write_video(video, frames)
    labels = label_video(video)
    assert np.mean(labels.actions == actions) >= 0.95
    out = label_video_file(video)
    assert out == video_labels_path(video) == tmp_path / "myvideo.labels.json"
    data = json.loads(out.read_text())  # plain readable JSON
    assert data["actions"] == labels.actions.tolist() and data["info"]["source"] == str(video)
    again = read_labels(out)
    assert (again.actions == labels.actions).all() and np.allclose(again.confidence, labels.confidence, atol=1e-4)
    assert again.static is not None and np.array_equal(again.static, labels.static)
    summary = label_path(video)
    assert summary["kind"] == "video" and summary["pairs"] == len(actions)


def _fake_scene(root, scene_id, frames, actions):
    d = root / scene_id
    d.mkdir(parents=True)
    write_video(d / "context.mp4", frames)
    n = len(frames)
    write_json(d / "meta.json", {"format_version": 1, "scene_id": scene_id, "family": "apartments", "split": "train",
                                 "num_frames": n, "objects": []})
    write_npz(d / "trajectory.npz", actions=np.asarray(actions), collisions=np.zeros(n - 1, bool),
              poses=np.zeros((n, 3)), visible_pixels=np.zeros((n, 0)), distances=np.zeros((n, 0)))
    write_json(d / "goals.json", [])
    write_json(d / "episodes.json", {"random": [], "trajectory": []})
    return d


def test_scene_and_dataset_labeling_never_read_ground_truth(tmp_path, walk85, monkeypatch):
    frames, actions, _ = walk85
    frames, actions = frames[:41], actions[:40]
    for sid in ("apartments-t01-l1", "apartments-t01-l2"):
        _fake_scene(tmp_path, sid, frames, actions)

    def no_ground_truth(self):
        raise AssertionError("the labeler read ground truth")

    monkeypatch.setattr(SceneRecord, "actions", property(no_ground_truth))
    monkeypatch.setattr(SceneRecord, "collisions", property(no_ground_truth))
    monkeypatch.setattr(SceneRecord, "poses", property(no_ground_truth))
    monkeypatch.setattr(SceneRecord, "_trajectory", property(no_ground_truth))

    summary = label_dataset(tmp_path, "dis", progress=False)
    assert summary["labelled"] == ["apartments-t01-l1", "apartments-t01-l2"] and not summary["skipped"]
    scene = Dataset(tmp_path).scene("apartments-t01-l1")
    labels = scene.labels("dis")
    assert np.mean(labels.actions == actions) >= 0.95
    assert labels.info["scene_id"] == "apartments-t01-l1"

    # Resumable: valid files are skipped; a damaged or truncated one is redone.
    assert label_dataset(tmp_path, "dis", progress=False)["skipped"] == ["apartments-t01-l1", "apartments-t01-l2"]
    labels_path(tmp_path / "apartments-t01-l2", "dis").write_text("{ not json")
    data = json.loads(labels_path(tmp_path / "apartments-t01-l1", "dis").read_text())
    data["actions"], data["confidence"] = data["actions"][:-1], data["confidence"][:-1]
    labels_path(tmp_path / "apartments-t01-l1", "dis").write_text(json.dumps(data))
    again = label_dataset(tmp_path, "dis", progress=False)
    assert again["labelled"] == ["apartments-t01-l1", "apartments-t01-l2"]
    assert label_path(tmp_path / "apartments-t01-l1")["kind"] == "scene"
    # A second label set under another name sits beside the first.
    label_scene(scene, "farneback")
    assert scene.has_labels("farneback") and scene.has_labels("dis")
    # A family / split filter keeps a dataset's matching scenes, and says so when none match.
    only = label_path(tmp_path, "dis", family="apartments", split="train", progress=False)
    assert only["kind"] == "dataset" and only["scenes"] == 2
    with pytest.raises(ValueError, match="no scenes of family 'buildings'"):
        label_path(tmp_path, "dis", family="buildings", progress=False)
    with pytest.raises(ValueError, match="not one"):
        label_path(tmp_path / "apartments-t01-l1", family="apartments")


def test_error_messages_name_the_file(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"this is not a video")
    with pytest.raises(UnreadableVideoError, match="broken.mp4"):
        label_video(bad)
    with pytest.raises(UnreadableVideoError, match="missing.mp4"):
        label_video(tmp_path / "missing.mp4")
    one = tmp_path / "one_frame.mp4"
    write_video(one, np.zeros((1, 64, 64, 3), np.uint8))
    with pytest.raises(VideoTooShortError, match="one_frame.mp4"):
        label_video(one)
    with pytest.raises(VideoTooShortError):
        label_video(np.zeros((1, 32, 32, 3), np.uint8))
    with pytest.raises(MixedFrameSizeError, match="frame 1"):
        label_video([np.zeros((32, 32, 3), np.uint8), np.zeros((40, 32, 3), np.uint8)])
    for exc in (UnreadableVideoError, VideoTooShortError, MixedFrameSizeError):
        assert issubclass(exc, LabelingError) and issubclass(exc, ValueError)
    with pytest.raises(UnreadableVideoError, match="no such video file or dataset folder: .*nothing-here"):
        label_path(tmp_path / "nothing-here")
    with pytest.raises(UnreadableVideoError, match="broken.mp4"):
        label_path(bad)


def test_action_codes_match_the_action_space():
    assert (F, L, R) == (Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT)


def _block_walk(after_block: str, n_blocks: int = 8):
    """Per-pair hypothesis errors (F, L, R), no-motion flags and labels of a walk with n_blocks
    blocked moves; after each, the next pair is a clear turn (``after_block="turn"``) or a clear
    forward step (a walker who paused: ``"forward"``), and one last ambiguous pair after a block
    that forward explains a little better than a left turn."""
    import numpy as np

    from nolo.labeling.rule import decide

    rows, static = [], []
    for _ in range(n_blocks):
        rows += [[0.3, 2.0, 2.0], [np.nan, np.nan, np.nan]]
        static += [False, True]
        rows.append([2.0, 0.3, 2.0] if after_block == "turn" else [0.3, 2.0, 2.0])
        static.append(False)
    rows += [[0.3, 2.0, 2.0], [np.nan, np.nan, np.nan], [0.50, 0.52, 2.0]]
    static += [False, True, False]
    errors, static = np.array(rows), np.array(static)
    actions, confidence, tau = decide(errors, static)
    return errors, static, actions, confidence, tau


def test_after_a_block_an_unsure_forward_is_a_turn_where_the_video_turns_after_blocks():
    from nolo.actions import Action
    from nolo.labeling.rule import relabel_after_blocks

    errors, static, actions, confidence, tau = _block_walk("turn")
    assert actions[-1] == Action.MOVE_FORWARD and confidence[-1] < 0.8  # the close call, before
    info = relabel_after_blocks(actions, confidence, errors, static, tau)
    assert info == {"turns_after_blocks": 1.0, "block_turns_relabelled": 1, "repeated_block_turns": 0, "unseen_turns": 0}
    assert actions[-1] == Action.TURN_LEFT and confidence[-1] < 0.8
    assert (actions[0::3] == Action.MOVE_FORWARD).all()  # the forward steps before each block are left alone


def test_a_walker_who_pauses_keeps_the_forward_steps_after_the_pauses():
    from nolo.actions import Action
    from nolo.labeling.rule import relabel_after_blocks

    errors, static, actions, confidence, tau = _block_walk("forward")
    info = relabel_after_blocks(actions, confidence, errors, static, tau)
    assert info["block_turns_relabelled"] == 0 and info["turns_after_blocks"] == 0.0
    assert actions[-1] == Action.MOVE_FORWARD
    # too few blocks to say what the video does after one: nothing changes either
    errors, static, actions, confidence, tau = _block_walk("turn", n_blocks=3)
    assert relabel_after_blocks(actions, confidence, errors, static, tau)["block_turns_relabelled"] == 0


@pytest.mark.parametrize("seed", [2, 3])
def test_momentum_residues_are_forward_and_turns_get_their_own_size(seed, monkeypatch):
    # Each step carries 35 % of the previous command: a turn spills 10.5 of its 30 degrees into the
    # next (forward) pair, and a turn right after a forward move rotates by 19.5 only. With one turn
    # size per video the residues read as turns and the full turns as forward moves.
    from nolo.labeling import rule

    frames, actions, _ = momentum_walk(150, seed=seed, momentum=0.35)
    labels = label_video(frames, "dis")
    cal = labels.info["calibration"]
    f = 0.5 / math.tan(math.radians(85.0) / 2)
    assert abs(cal["momentum_residue"] - f * math.tan(math.radians(10.5))) < 0.03  # the residue's image shift
    assert cal["residues_relabelled"] > 0 and cal["turn_range"][0] > cal["momentum_residue"]
    assert np.mean(labels.actions == actions) >= 0.97
    # The same walk without momentum detection (the residues never make a share of the runs)
    monkeypatch.setattr(rule, "RESIDUE_RUN_SHARE", 1.01)
    monkeypatch.setattr(rule, "RESIDUE_SHARE", 1.01)
    plain = label_video(frames, "dis")
    assert "momentum_residue" not in plain.info["calibration"]
    assert np.mean(plain.actions == actions) <= 0.93


def test_walks_without_momentum_keep_one_turn_size():
    for frames, actions in (momentum_walk(120, seed=3, momentum=0.0)[:2], synthetic_walk(120, size=96, seed=4)[:2]):
        labels = label_video(frames, "dis")
        cal = labels.info["calibration"]
        assert "momentum_residue" not in cal and "turn_range" not in cal and cal["residues_after_runs"] < 0.3
        assert np.mean(labels.actions == actions) >= 0.97


def _static_walk(block: int, extra: int):
    """Errors, no-motion flags and labels of a walk whose blocked moves span `block` no-motion
    pairs each, then turn left; the last block's run is `extra` pairs longer (a turn in front of a
    plain wall that a codec froze) before the visible right turn that follows it."""
    from nolo.labeling.rule import decide

    rows, static = [], []
    for _ in range(8):
        rows += [[0.3, 2.0, 2.0]] + [[np.nan] * 3] * block + [[2.0, 0.3, 2.0]]
        static += [False] + [True] * block + [False]
    rows += [[0.3, 2.0, 2.0]] + [[np.nan] * 3] * (block + extra) + [[2.0, 2.0, 0.3], [0.3, 2.0, 2.0]]
    static += [False] + [True] * (block + extra) + [False, False]
    errors, static = np.array(rows), np.array(static)
    return (errors, static, *decide(errors, static))


def _slide_and_turn(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """48 px grey views of the synthetic room (85 degree lens): a view, the view after a quarter
    step sideways, and the view after a 30 degree right turn from the same place."""
    def grey(frame):
        return cv2.resize(cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY), (48, 48), interpolation=cv2.INTER_AREA)

    cam = SyntheticCamera(96, 85.0, seed)
    cam.pos, cam.heading = np.array([-2.0, 0.3 * seed - 0.5]), 0.5
    a, side = grey(cam.frame()), 0.25 * np.array([math.sin(0.5), math.cos(0.5)])
    cam.pos = cam.pos + side
    slide = grey(cam.frame())
    cam.pos, cam.heading = cam.pos - side, 0.5 - math.radians(30)
    return a, slide, grey(cam.frame())


def test_the_calibrated_lens_tells_a_slide_from_a_turn():
    # A sideways step in front of the synthetic room's walls and a 30 degree turn, both scored as
    # the turn of the room's own lens: the lens rotated by its best angle fits the turn's image
    # motion and cannot fit the slide's.
    from nolo.labeling.rule import displacement, lens_rotation_residual

    fr, pitch = 0.5 / math.tan(math.radians(42.5)), math.radians(-8.0)
    t = math.radians(30)  # the image centre's shift for a 30 degree turn of this pitched lens
    c = fr * math.cos(pitch) * math.sin(t) / (math.sin(pitch) ** 2 + math.cos(pitch) ** 2 * math.cos(t))
    hyps = [("yaw", (c, fr, pitch)), ("yaw", (-c, fr, pitch))]
    for seed in range(3):
        a, slide, turn = _slide_and_turn(seed)
        fits = []
        for b in (slide, turn):
            scorer = DenseScorer(DISBackend())
            state = scorer.prepare(a, b)
            hyp = hyps[int(np.nanargmin(scorer.errors(state, hyps)))]
            scorer.errors(state, [hyp])
            flow, ok, _ = scorer.last_flows[0]
            fits.append(lens_rotation_residual(displacement(*hyp, flow, 48, 48), ok, hyp, 48, 48))
        assert fits[0] > 4 * fits[1], fits


def test_no_motion_beyond_a_block_is_the_turn_that_follows_it():
    from nolo.labeling.rule import relabel_after_blocks

    errors, static, actions, confidence, tau = _static_walk(block=1, extra=2)
    info = relabel_after_blocks(actions, confidence, errors, static, tau)
    assert info["unseen_turns"] == 2
    last = np.flatnonzero(static)[-3:]  # the block, then the two frozen turns
    assert actions[last[0]] == Action.MOVE_FORWARD and (actions[last[1:]] == Action.TURN_RIGHT).all()
    assert (confidence[last[1:]] == 0.5).all()
    # Two frames per step: every block spans two no-motion pairs, and they stay forward moves.
    errors, static, actions, confidence, tau = _static_walk(block=2, extra=0)
    assert relabel_after_blocks(actions, confidence, errors, static, tau)["unseen_turns"] == 0
    assert (actions[static] == Action.MOVE_FORWARD).all()


def test_a_run_the_codec_froze_takes_the_direction_its_turns_of_every_size_agree_on():
    # A run of no-motion pairs two longer than a block: two turns the codec froze, their motion
    # partly delivered in the pair after the run. Its single turn fits left a little better (a
    # plain wall), but two and three turns fit right much better: the run and the pair after it
    # are right turns, unsure. A video whose runs are all one block long is never touched.
    from nolo.labeling.rule import relabel_after_blocks, run_turn_directions

    class Scorer:  # residuals of the pair after the run by turn size (the calibrated 0.25 x m)
        fits = {0.5: 4.3, -0.5: 1.4, 0.75: 4.0, -0.75: 1.5}
        asked: list = []

        def errors(self, state, hyps):
            self.asked += [p for _, p in hyps]
            return np.array([self.fits[round(p, 4)] for _, p in hyps])

    errors, static, actions, confidence, tau = _static_walk(block=1, extra=0)
    info = relabel_after_blocks(actions, confidence, errors, static, tau)
    states = [None if s else object() for s in static]
    before = actions.copy()
    calib = {"turn_shift": 0.25, "unseen_turns": info["unseen_turns"]}
    assert run_turn_directions(Scorer(), states, actions, confidence, errors, static, calib) == 0
    assert (actions == before).all() and Scorer.asked == []

    errors, static, actions, confidence, tau = _static_walk(block=1, extra=2)
    q = len(static) - 2
    errors[q] = [2.0, 1.6, 3.1]
    actions[q], confidence[q] = Action.TURN_LEFT, 0.8
    info = relabel_after_blocks(actions, confidence, errors, static, tau)
    assert info["unseen_turns"] == 2 and (actions[q - 2:q + 1] == Action.TURN_LEFT).all()
    states = [None if s else object() for s in static]
    before = actions.copy()
    calib = {"turn_shift": 0.25, "unseen_turns": info["unseen_turns"]}
    assert run_turn_directions(Scorer(), states, actions, confidence, errors, static, calib) == 1
    assert (actions[q - 2:q + 1] == Action.TURN_RIGHT).all() and (confidence[q - 2:q + 1] == 0.5).all()
    assert actions[q - 3] == Action.MOVE_FORWARD  # the block itself stays a blocked forward move
    assert (actions[:q - 3] == before[:q - 3]).all() and sorted(Scorer.asked) == [-0.75, -0.5, 0.5, 0.75]


def test_an_unsure_forward_label_whose_changed_pixels_follow_a_turn_is_that_turn(monkeypatch):
    # Three forward labels: two unsure (a turn in front of a plain wall: the pixels that hardly
    # changed favour forward), one sure. The turn explains most of the changed, textured pixels of
    # the first, few of the second's. Only the first becomes its better turn, still unsure; in a
    # video that slides (where a low share is a slide's mark) none does.
    import nolo.labeling.rule as rule

    shares = {0: 0.1, 1: 0.8, 2: 0.1}
    monkeypatch.setattr(rule, "forward_share", lambda scorer, state, flow, zoom: shares[state])
    errors = np.array([[1.0, 1.02, 1.1], [1.0, 1.1, 1.02], [0.2, 2.0, 2.0]])
    tau = 0.2
    states, flows = [0, 1, 2], {t: ([None, None], [None, None]) for t in range(3)}
    zoom = np.ones(3)

    def run(slide_share):
        actions = np.full(3, int(Action.MOVE_FORWARD))
        confidence = rule.hypothesis_weights(errors, tau).max(axis=1).astype(np.float32)
        assert (confidence[:2] < rule.TURN_SHARE_SURE).all() and confidence[2] > 0.9
        n = rule.turns_by_share(None, states, actions, confidence, errors, tau, flows, zoom,
                                {"slide_share": slide_share})
        return n, actions, confidence

    n, actions, confidence = run(0.02)
    assert n == 1 and actions[0] == Action.TURN_LEFT
    assert confidence[0] == pytest.approx(min(rule.hypothesis_weights(errors[0], tau)[1], 0.5)) and confidence[0] <= 0.5
    assert (actions[1:] == Action.MOVE_FORWARD).all()
    n, actions, _ = run(rule.SLIDE_VIDEO_SHARE)
    assert n == 0 and (actions == Action.MOVE_FORWARD).all()


def test_forward_share_tells_a_slide_along_a_wall_from_a_turn():
    # A sideways step leaves the far end of the room where it was, so the forward hypothesis
    # explains most of the view better than a turn; after a real turn it explains little.
    from nolo.labeling.rule import forward_share

    c = 0.5 / math.tan(math.radians(42.5)) * math.tan(math.radians(30))  # a 30 degree turn at 85 degrees
    for seed in range(3):
        a, slide, turn = _slide_and_turn(seed)
        shares = []
        for b in (slide, turn):
            scorer = DenseScorer(DISBackend())
            state = scorer.prepare(a, b)
            e = scorer.errors(state, [("shift", c), ("shift", -c)])
            scorer.errors(state, [("shift", c if e[0] <= e[1] else -c)])
            shares.append(forward_share(scorer, state, scorer.last_flows[0], 1.0))
        assert shares[0] > 0.7 and shares[1] < 0.45, shares
    # Pixels the second frame repeats exactly (a codec's skipped blocks) are no evidence of a
    # slide: a repeated frame, which the forward move explains everywhere, has a share of 0.
    scorer = DenseScorer(DISBackend())
    state = scorer.prepare(a, a.copy())
    scorer.errors(state, [("shift", c)])
    assert scorer.last_flows[0] is not None
    assert forward_share(scorer, state, scorer.last_flows[0], 1.0) == 0.0


def _turns_with_misfit(misfits: list[float], seed: int = 0):
    """Inputs of `relabel_slides` for a video of turn-labelled pairs (left turns by a pure shift of
    0.3 W at 48 px) whose flow left after the turn is noise of the given sizes (pixels): the
    rotation misfit of each pair grows with it. Forward is a close second everywhere."""
    rng = np.random.default_rng(seed)
    n = len(misfits)
    hyps = [("shift", 0.3), ("shift", -0.3)]
    turn_flows = {}
    for t, s in enumerate(misfits):
        f = rng.normal(0.0, s, (48, 48, 2)).astype(np.float32)
        turn_flows[t] = (hyps, [(f, np.ones((48, 48), bool), np.zeros((48, 48), np.float32)), None])
    errors = np.tile([1.2, 1.0, 3.0], (n, 1))
    actions = np.full(n, int(Action.TURN_LEFT), dtype=np.int64)
    return actions, np.full(n, 0.6, np.float32), errors, turn_flows


@pytest.mark.parametrize("mild", [2, 10])
def test_milder_slide_tests_hold_only_in_a_video_that_slides(mild, monkeypatch):
    # 40 turns: most leave 0.2 px of misfit, `mild` of them 1.5x as much (past the forward-share
    # test's 1.2x, under the plain test's 2x) with a high forward share, two of them 4x (the
    # plain test). In a video where few turns pass a test (2 + 2 of 40) the mild ones are turns
    # the milder test gets wrong (a camera off the turning axis, a codec's blocks): only the plain
    # test's two become forward. In a video that slides (2 + 10 of 40) the mild ones are slides too.
    import nolo.labeling.rule as rule

    misfits = [0.8] * 2 + [0.3] * mild + [0.2] * (38 - mild)
    actions, confidence, errors, turn_flows = _turns_with_misfit(misfits)
    monkeypatch.setattr(rule, "forward_share", lambda scorer, state, flow, zoom: 0.5)
    info = rule.relabel_slides(actions, confidence, errors, 0.5, turn_flows, 48, 48, scorer=None,
                               states=[None] * len(misfits), best_zoom=np.ones(len(misfits)))
    assert info["slide_share"] == pytest.approx((2 + mild) / 40)
    assert (actions[:2] == Action.MOVE_FORWARD).all() and (actions[2 + mild:] == Action.TURN_LEFT).all()
    sliding = mild == 10
    assert sliding == ((2 + mild) / 40 >= rule.SLIDE_VIDEO_SHARE)
    assert (actions[2:2 + mild] == (Action.MOVE_FORWARD if sliding else Action.TURN_LEFT)).all()
    assert info["slides_relabelled"] == 2 + (mild if sliding else 0)


def test_after_a_block_a_pair_the_codec_repeated_is_a_turn_however_sure_its_forward_label():
    # 6 blocks followed by a turn, 2 by a pair the codec left almost unchanged (a turn in front of a
    # plain wall, 90 % of its pixels repeated), which forward explains best by far. Counted as
    # evidence, those two hold the share of turns after blocks at 0.75, under BLOCK_TURN_SHARE,
    # and nothing changes; left out, the video turns after blocks and they are its turns, unsure.
    from nolo.labeling.rule import BLOCK_TURN_SHARE, decide, relabel_after_blocks

    rows, static = [], []
    for k in range(8):
        rows += [[0.3, 2.0, 2.0], [np.nan, np.nan, np.nan], [2.0, 2.0, 0.3] if k < 6 else [0.3, 1.0, 1.2]]
        static += [False, True, False]
    errors, static = np.array(rows), np.array(static)
    frozen = np.array([2 + 3 * k for k in (6, 7)])
    repeated = np.full(len(static), 0.05)
    repeated[frozen] = 0.9
    actions, confidence, tau = decide(errors, static)
    assert (actions[frozen] == Action.MOVE_FORWARD).all() and (confidence[frozen] > 0.8).all()
    before = actions.copy(), confidence.copy()
    info = relabel_after_blocks(actions, confidence, errors, static, tau)
    assert info["turns_after_blocks"] == 0.75 < BLOCK_TURN_SHARE and info["block_turns_relabelled"] == 0
    assert (actions == before[0]).all()
    info = relabel_after_blocks(actions, confidence, errors, static, tau, repeated)
    assert info["turns_after_blocks"] == 1.0 and info["repeated_block_turns"] == 2
    assert (actions[frozen] == Action.TURN_LEFT).all() and (confidence[frozen] < 0.6).all()
    assert (actions[0::3] == Action.MOVE_FORWARD).all()  # the forward steps before each block stay


@pytest.mark.parametrize("width", [48, 37])
def test_batched_coarse_scoring_equals_one_hypothesis_at_a_time(walk85, width):
    # The flow-free search scores all hypotheses of a pair with one remap of their stacked maps;
    # it must give the one-at-a-time numbers bit for bit (with and without exposure matching,
    # hypotheses under MIN_OVERLAP nan), on pure shifts, zooms and the yaw model.
    frames = [cv2.resize(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY), (width, width), interpolation=cv2.INTER_AREA)
              for f in walk85[0][:25]]
    # a brighter second frame for some pairs: the exposure gain must take effect
    frames = [np.clip(f * (1.25 if t % 4 == 1 else 1.0), 0, 255).astype(np.uint8) for t, f in enumerate(frames)]
    grid = np.arange(0.08, 0.8 + 1e-9, 2 / width)
    hyp_sets = [
        [("shift", s) for s in grid] + [("shift", -s) for s in grid] + [("shift", 0.9)],  # 0.9: under MIN_OVERLAP
        [("zoom", z) for z in (1.0, 1.3, 1.7)],
        [("yaw", (c * sign, fr, pitch)) for c in (0.1, 0.25, 0.45) for sign in (1, -1) for fr in (0.45, 1.2)
         for pitch in (0.0, -0.35)],
        [("shift", 0.2)],
        [],
    ]
    batched, single = DenseScorer(DISBackend()), DenseScorer(DISBackend())
    single.batch_coarse = False
    scaled = 0
    for exposure in (False, True):
        batched.exposure = single.exposure = exposure
        for t in range(len(frames) - 1):
            state = batched.prepare(frames[t], frames[t + 1])
            for hyps in hyp_sets:
                e = batched.errors(state, hyps, refine=False)
                ref = single.errors(state, hyps, refine=False)
                assert e.shape == ref.shape == (len(hyps),)
                np.testing.assert_array_equal(e, ref)
                assert batched.last_flows == [None] * len(hyps)
            scaled += exposure and abs(state[4] - 1.0) > 0.1
        assert np.isnan(batched.errors(state, hyp_sets[0], refine=False)[-1])
    assert scaled > 0


def _refined_reference(scorer, state, kind, p):
    """errors(state, [(kind, p)]) (refine=True) and its last_flows entry, written out plainly."""
    from nolo.labeling.rule import CENTRE_TOLERANCE, MIN_OVERLAP, TEXTURE_FLOOR, TEXTURE_WEIGHT, match_exposure

    a, b, af, tex, gain = state
    h, w = a.shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    mx, my, valid, overlap, valid8 = scorer._maps(kind, p, h, w)
    if overlap < MIN_OVERLAP:
        return np.nan, None
    bw = cv2.remap(b, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if scorer.exposure:
        bw = match_exposure(a, bw, valid8, around=gain)
    f = scorer.backend.flow(a, bw)
    fx, fy = gx + f[..., 0], gy + f[..., 1]
    back = cv2.remap(bw, fx, fy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    ok = valid & (fx >= 0) & (fx <= w - 1) & (fy >= 0) & (fy <= h - 1)
    ok &= cv2.remap(valid8, fx, fy, cv2.INTER_NEAREST).astype(bool)
    if np.count_nonzero(ok) < MIN_OVERLAP * ok.size:
        return np.nan, None
    full = np.abs(back.astype(np.float32) - af)
    ta = tex[ok].mean()
    e = full[ok].mean() / (ta + TEXTURE_FLOOR)
    bf = bw.astype(np.float32)
    tb = ((np.abs(cv2.Sobel(bf, cv2.CV_32F, 1, 0, ksize=3)) + np.abs(cv2.Sobel(bf, cv2.CV_32F, 0, 1, ksize=3))) * 0.125)[ok].mean()
    e += TEXTURE_WEIGHT * abs(tb - ta) / (ta + tb + 2 * TEXTURE_FLOOR)
    m = float(np.median(f[:, int(round(w * 0.375)):int(round(w * 0.625)), 0])) / w
    return float(e * (1.0 + (m / CENTRE_TOLERANCE) ** 2)), (f, ok, full)


def test_refined_scoring_equals_its_plain_formula(walk85):
    # The flow path's shortcuts (one two-channel map, cv2.inRange, cv2.spatialGradient for the
    # texture, np.mean without its overhead) must leave every number as the plain formula has it.
    frames = [cv2.resize(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY), (48, 48), interpolation=cv2.INTER_AREA)
              for f in walk85[0][:16]]
    frames = [np.clip(f * (1.25 if t % 4 == 1 else 1.0), 0, 255).astype(np.uint8) for t, f in enumerate(frames)]
    hyps = [("zoom", 1.0), ("zoom", 1.7), ("shift", 0.2), ("shift", -0.45), ("shift", 0.9), ("yaw", (0.2, 0.7, -0.3))]
    scorer = DenseScorer(DISBackend())
    for exposure in (False, True):
        scorer.exposure = exposure
        for t in range(len(frames) - 1):
            state = scorer.prepare(frames[t], frames[t + 1])
            a = frames[t].astype(np.float32)
            tex = (np.abs(cv2.Sobel(a, cv2.CV_32F, 1, 0, ksize=3)) + np.abs(cv2.Sobel(a, cv2.CV_32F, 0, 1, ksize=3))) * 0.125
            np.testing.assert_array_equal(state[3], tex)
            e = scorer.errors(state, hyps)
            for i, (kind, p) in enumerate(hyps):
                ref, flows = _refined_reference(scorer, state, kind, p)
                np.testing.assert_array_equal(e[i], ref)
                got = scorer.last_flows[i]
                assert (got is None) == (flows is None)
                if flows is not None:
                    assert got[1].dtype == bool
                    for x, y in zip(got, flows, strict=True):
                        np.testing.assert_array_equal(x, y)


def test_yaw_maps_at_once_equal_one_at_a_time():
    from nolo.labeling.rule import hypothesis_map, yaw_maps

    for h, w in ((48, 48), (27, 37)):
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        params = [(c * sign, 0.5 / math.tan(math.radians(fov) / 2), math.radians(pitch))
                  for c in (0.03, 0.2, 0.55, 0.9) for sign in (1.0, -1.0) for fov in (35, 80, 110) for pitch in (0, -30)]
        params.append((0.2, 0.6))  # no pitch
        mx, my = yaw_maps(params, gx, gy, w, h)
        assert mx.shape == my.shape == (len(params), h, w) and mx.dtype == np.float32
        assert np.isnan(mx).any()  # some turns reach behind the camera
        for k, p in enumerate(params):
            rx, ry = hypothesis_map("yaw", p, gx, gy, w, h)
            np.testing.assert_array_equal(mx[k], rx)
            np.testing.assert_array_equal(my[k], ry)


def test_the_second_stage_learns_a_video_s_own_pattern_and_relabels_its_close_calls():
    # A collector's walk: forward runs, a blocked move (no motion), then turns of one sign. The
    # confident pairs teach the per-video classifier that a pair after a block, before a left turn,
    # is a left turn; the close call there (forward by a hair) becomes that turn and stays marked
    # unsure. Close calls inside forward runs stay forward, a label the patterns set against the
    # residuals is left alone, and a video that slides, or whose turns carry momentum, is not touched.
    import nolo.labeling.rule as rule

    F, L, R = (int(Action.MOVE_FORWARD), int(Action.TURN_LEFT), int(Action.TURN_RIGHT))
    rows, static, true = [], [], []
    sure = {F: [0.2, 1.0, 1.0], L: [1.0, 0.2, 1.0], R: [1.0, 1.0, 0.2]}
    close = [0.50, 0.52, 1.0]  # forward by a hair over a left turn
    for block in range(30):
        turn = L if block % 2 == 0 else R
        for _ in range(6):
            rows.append(sure[F]), static.append(False), true.append(F)
        rows.append([np.nan] * 3), static.append(True), true.append(F)
        first = close if block in (4, 10, 16) else sure[turn]
        rows += [first, sure[turn]]
        static += [False, False]
        true += [turn, turn]
    rows[2] = close  # inside a forward run: a true forward move
    errors, static = np.array(rows), np.array(static)
    tau = 0.1

    def run(slide_share=0.0, patterned=None, momentum=None):
        actions, confidence, _ = rule.decide(errors, static)
        if patterned is not None:
            actions[patterned] = R  # as if a pattern had relabelled it
        before = confidence.copy()
        out = rule.self_train(actions, confidence, errors, static, tau, np.zeros(len(static)), np.ones(len(static)),
                              {"slide_share": slide_share, "momentum_residue": momentum})
        return actions, confidence, before, out

    actions, confidence, before, out = run()
    fixed = [block * 9 + 7 for block in (4, 10, 16)]
    assert (before[fixed] < rule.SELF_UNSURE).all() and before[2] < rule.SELF_UNSURE
    assert (actions[fixed] == L).all() and actions[2] == F
    assert (confidence == before).all()  # the close calls stay marked unsure
    assert out["self_training_relabelled"] == 3 and out["self_training_candidates"] == 4
    assert out["self_training_pairs"] == int((before >= rule.SELF_SURE).sum() - static.sum())
    actions, _, _, out = run(patterned=fixed[0])
    assert actions[fixed[0]] == R and out["self_training_relabelled"] == 2
    actions, _, _, out = run(slide_share=rule.SLIDE_VIDEO_SHARE)
    assert out["self_training_relabelled"] == 0 and (actions[fixed] == F).all()
    actions, _, _, out = run(momentum=0.1)  # turns that carry momentum: its close calls are residues
    assert out["self_training_relabelled"] == 0 and (actions[fixed] == F).all()


def test_the_label_file_records_what_the_second_stage_did(monkeypatch):
    # Every calibrated video records the stage's counts. This clean walk has no close call, so the
    # stage is made to look at every pair under 0.99; switched off (no probability reaches the
    # bound) the labels differ from its labels in exactly the pairs it says it relabelled, and
    # a relabelled pair keeps its confidence.
    import nolo.labeling.rule as rule

    frames, actions = synthetic_walk(120, size=96, seed=4)[:2]
    cal = label_video(frames, "dis").info["calibration"]
    assert cal["self_training_candidates"] == 0 and cal["self_training_relabelled"] == 0
    monkeypatch.setattr(rule, "SELF_UNSURE", 0.99)
    labels = label_video(frames, "dis")
    cal = labels.info["calibration"]
    assert cal["self_training_pairs"] > 50 and cal["self_training_candidates"] > 0
    monkeypatch.setattr(rule, "SELF_PROB", 2.0)
    off = label_video(frames, "dis")
    assert off.info["calibration"]["self_training_relabelled"] == 0
    assert int((off.actions != labels.actions).sum()) == cal["self_training_relabelled"]
    np.testing.assert_array_equal(off.confidence, labels.confidence)


def test_the_decision_weighs_the_warp_alone_beside_the_flow(monkeypatch):
    # Three pairs. After the flow, the first fits left a little better than right (the flow
    # patched left up and spoiled right, as on a codec's blocks); on the warp alone right fits far
    # better: it is a right turn. The second is a left turn both ways, the third forward both
    # ways. Without the warp alone (weight 0) the first stays left.
    import nolo.labeling.rule as rule

    class Scorer:  # flow residuals with refine, warp-alone residuals without
        flow = {0: [2.0, 1.0, 1.1], 1: [2.0, 1.0, 1.8], 2: [1.0, 2.0, 2.0]}
        warp = {0: [2.0, 2.0, 1.0], 1: [2.2, 1.0, 2.0], 2: [1.0, 2.0, 2.2]}

        def errors(self, state, hyps, refine=True):
            assert not refine and len(hyps) == len(rule.FORWARD_ZOOMS) + 2
            fwd, left, right = self.warp[state]
            return np.array([fwd + 0.5, fwd, fwd + 1.0, left, right])

    states, static = [0, 1, 2], np.zeros(3, bool)
    flow = np.array([Scorer.flow[t] for t in states])
    warp = rule.warp_alone(Scorer(), states, {}, [("shift", 0.2), ("shift", -0.2)], states)
    assert warp == pytest.approx(np.array([Scorer.warp[t] for t in states]))
    evidence, weight = rule.with_warp_alone(flow, warp, static)
    assert weight == pytest.approx(rule.FLOW_FREE_WEIGHT)  # both medians of the best are 1.0
    actions, _, _ = rule.decide(evidence, static)
    assert actions.tolist() == [Action.TURN_RIGHT, Action.TURN_LEFT, Action.MOVE_FORWARD]
    assert rule.decide(flow, static)[0].tolist() == [Action.TURN_LEFT, Action.TURN_LEFT, Action.MOVE_FORWARD]
    monkeypatch.setattr(rule, "FLOW_FREE_WEIGHT", 0.0)
    evidence, weight = rule.with_warp_alone(flow, warp, static)
    assert weight == 0.0 and rule.decide(evidence, static)[0][0] == Action.TURN_LEFT


def test_a_label_file_records_the_weight_of_the_warp_alone(walk85):
    labels = label_video(walk85[0])
    cal = labels.info["calibration"]
    assert cal["warp_weight"] > 0
    assert (labels.actions == walk85[1]).mean() >= 0.95


def test_whether_a_video_slides_is_measured_on_the_flow_s_own_labels(monkeypatch):
    # 40 turn-labelled pairs after the flow, of which 2 + 10 pass a slide test: the video slides.
    # The decision (flow and warp alone) labels 8 of the mild ones forward already, which alone
    # would leave 2 + 2 of 32 and switch the milder tests off; measured on the flow's own labels
    # the video still slides, and the two mild turns left become forward.
    import nolo.labeling.rule as rule

    misfits = [0.8] * 2 + [0.3] * 10 + [0.2] * 28
    flow_actions, confidence, errors, turn_flows = _turns_with_misfit(misfits)
    monkeypatch.setattr(rule, "forward_share", lambda scorer, state, flow, zoom: 0.5)

    def run(share_from):
        actions = flow_actions.copy()
        actions[4:12] = Action.MOVE_FORWARD
        info = rule.relabel_slides(actions, confidence.copy(), errors, 0.5, turn_flows, 48, 48, scorer=None,
                                   states=[None] * len(misfits), best_zoom=np.ones(len(misfits)),
                                   share_from=share_from)
        return info, actions

    info, actions = run(None)
    assert info["slide_share"] == pytest.approx(4 / 32) and (actions[2:4] == Action.TURN_LEFT).all()
    info, actions = run((flow_actions, errors))
    assert info["slide_share"] == pytest.approx(12 / 40) and (actions[:12] == Action.MOVE_FORWARD).all()
    assert (actions[12:] == Action.TURN_LEFT).all()


@pytest.mark.parametrize("case", ["slides", "no_slides", "sizes_vary"])
def test_in_a_video_that_slides_a_turn_of_the_wrong_size_that_forward_explains_is_a_slide(case, monkeypatch):
    # 40 unsure left turns of a video whose calibrated turn moves the centre by 0.3 W; 2 + 10 of
    # them pass the rotation-misfit tests, so the video slides (2 + 2 of 40: it does not). Of the
    # clean ones, pair 12 lines up best (on the warp alone) at 1.6x the turn and forward explains
    # it about as well: a slide along a wall. Pair 13 lines up at 1.6x too, but forward is 3x
    # worse: a turn taken while gliding. Pair 14 lines up at the video's turn. Only pair 12 becomes
    # forward, and only in a video that slides and whose turns are of one size.
    import nolo.labeling.rule as rule

    mild = 2 if case == "no_slides" else 10
    misfits = [0.8] * 2 + [0.3] * mild + [0.2] * (38 - mild)
    actions, confidence, errors, turn_flows = _turns_with_misfit(misfits)
    monkeypatch.setattr(rule, "forward_share", lambda scorer, state, flow, zoom: 0.5)
    size = {t: 0.3 for t in range(len(misfits))}
    forward = {t: 5.0 for t in range(len(misfits))}
    size[12], forward[12] = 0.48, 1.2
    size[13], forward[13] = 0.48, 3.0
    forward[14] = 1.2

    class Scorer:  # warp-alone residuals: turns best at the pair's size (residual 1), forward as set
        def errors(self, state, hyps, refine=True):
            assert not refine
            return np.array([forward[state] if kind == "zoom" else 1.0 + abs(abs(p) - size[state]) * 10 for kind, p in hyps])

    calib = {"turn_shift": 0.3, "turn_model": "shift"}
    if case == "sizes_vary":
        calib["turn_range"] = [0.2, 0.8]
    info = rule.relabel_slides(actions, confidence, errors, 0.5, turn_flows, 48, 48, scorer=Scorer(),
                               states=list(range(len(misfits))), best_zoom=np.ones(len(misfits)), calib=calib)
    if case == "slides":
        assert info["slides_by_size"] == 1 and actions[12] == Action.MOVE_FORWARD
    else:
        assert info.get("slides_by_size", 0) == 0 and actions[12] == Action.TURN_LEFT
    assert (actions[13:] == Action.TURN_LEFT).all()
