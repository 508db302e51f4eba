import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from nolo.actions import Action
from nolo.data.collect import CollectConfig, collect, collect_scene, collector_rollout
from nolo.data.dataset import Dataset, DatasetError, SceneRecord
from nolo.fileio import write_json
from nolo.simulator.scenes import generate_scene

SMALL = CollectConfig(num_frames=120, rollouts=2, goal_views=3, episodes_per_goal=3)


@pytest.fixture(scope="module")
def collected(sim, tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    stats = collect_scene(sim, generate_scene("apartments", 1, 1), root, SMALL)
    return root, stats


def test_collector_policy_turns_after_collisions(sim):
    sim.load_scene(generate_scene("apartments", 2, 1))
    rng = np.random.default_rng(3)
    cfg = CollectConfig(flip_every=2)
    actions, collisions, poses = collector_rollout(sim, sim.nav.sample_pose(rng), 400, cfg, rng)
    assert len(actions) == 400 and len(poses) == 401 and collisions.sum() >= 4
    turn_dirs = []
    for t in np.nonzero(collisions)[0]:
        assert actions[t] == Action.MOVE_FORWARD
        turns = []
        for a in actions[t + 1 : t + 4]:
            if a == Action.MOVE_FORWARD:
                break
            turns.append(int(a))
        if t + 4 < len(actions):
            assert 1 <= len(turns) <= 3 and len(set(turns)) == 1
            turn_dirs.append(turns[0])
        # a blocked step leaves the pose where it was
        assert np.allclose(poses[t], poses[t + 1])
    # the direction flips every `flip_every` collisions
    assert turn_dirs[0] == turn_dirs[1] != turn_dirs[2] == turn_dirs[3]


def test_scene_folder_has_everything(collected, sim):
    root, stats = collected
    sc = Dataset(root).scene("apartments-t01-l1")
    frames = sc.frames()
    assert frames.shape == (120, 96, 96, 3)
    assert sc.actions.shape == (119,) and sc.collisions.shape == (119,) and sc.poses.shape == (120, 3)
    assert sc.visible_pixels.shape == (120, len(sc.objects)) == sc.distances.shape
    assert set(np.unique(sc.actions)) <= {0, 1, 2}
    assert (sc.actions[sc.collisions] == Action.MOVE_FORWARD).all()
    assert stats.distinct_objects_seen == len(sc.meta["objects_seen"]) > 0


def test_goal_images_are_new_views_within_one_metre(collected):
    root, _ = collected
    sc = Dataset(root).scene("apartments-t01-l1")
    assert sc.goals, "some object must be seen in 120 frames"
    seen = set(sc.meta["objects_seen"])
    for g in sc.goals:
        assert g.object_id in seen
        assert g.distance <= 1.0 and g.visible_pixels >= 0.01 * 96 * 96
        img = sc.goal_image(g)
        assert img.shape == (96, 96, 3)
        # not a context frame: no context pose at the same place and heading
        d = np.hypot(sc.poses[:, 0] - g.pose[0], sc.poses[:, 1] - g.pose[1])
        dh = np.abs((sc.poses[:, 2] - g.pose[2] + np.pi) % (2 * np.pi) - np.pi)
        assert not ((d < 0.15) & (dh < math.radians(10))).any()
    per_object = {}
    for g in sc.goals:
        per_object[g.object_id] = per_object.get(g.object_id, 0) + 1
    assert max(per_object.values()) == 3


def test_episodes_follow_both_protocols(collected):
    root, _ = collected
    sc = Dataset(root).scene("apartments-t01-l1")
    goal_objects = {g.object_id for g in sc.goals}
    rand, traj = sc.episodes("random"), sc.episodes("trajectory")
    assert rand and {e.object_id for e in rand} == goal_objects
    for e in rand + traj:
        assert e.geodesic_distance > 2.0 and e.goal_image.is_file()
    for e in traj:
        best = int(np.argmax(sc.visible_pixels[:, e.object_id]))
        assert abs(e.context_step - best) <= 100
        assert np.allclose(e.start, sc.poses[e.context_step], atol=1e-5)
    with pytest.raises(DatasetError, match="unknown episode protocol"):
        sc.episodes("teleport")


def test_collection_is_deterministic(collected, sim, tmp_path):
    root, _ = collected
    collect_scene(sim, generate_scene("apartments", 1, 1), tmp_path, SMALL)
    a, b = Dataset(root).scene("apartments-t01-l1"), Dataset(tmp_path).scene("apartments-t01-l1")
    assert np.array_equal(a.actions, b.actions) and np.array_equal(a.poses, b.poses)
    assert np.array_equal(a.visible_pixels, b.visible_pixels)
    # rendered frames and ground truth are bit-identical (test_simulator); the H.264 encoder may
    # round a few pixels differently from run to run inside a process that holds a GL context
    assert np.abs(a.frames().astype(int) - b.frames().astype(int)).mean() < 1.0
    assert [g.pose for g in a.goals] == [g.pose for g in b.goals]
    assert all(np.array_equal(a.goal_image(x), b.goal_image(y)) for x, y in zip(a.goals, b.goals))
    assert a.episodes("random") != [] and [e.start for e in a.episodes("random")] == [e.start for e in b.episodes("random")]


def test_complete_scenes_are_skipped_and_partial_ones_redone(collected, sim, tmp_path):
    root, _ = collected
    spec = generate_scene("apartments", 1, 1)
    assert collect_scene(sim, spec, root, SMALL).skipped
    # a leftover of a killed run is neither listed nor trusted
    junk = tmp_path / "apartments-t01-l1.partial"
    junk.mkdir()
    (junk / "context.mp4").write_bytes(b"half")
    assert Dataset(tmp_path).scene_ids() == []
    stats = collect_scene(sim, spec, tmp_path, SMALL)
    assert not stats.skipped and not junk.exists()
    assert Dataset(tmp_path).scene_ids() == ["apartments-t01-l1"]


def test_killed_collection_leaves_no_complete_looking_scene(tmp_path):
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "nolo.cli", "collect", "--out", str(out), "--scene", "apartments-t03-l1",
           "--resolution", "64", "--frames", "400", "--workers", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    partial = out / "apartments-t03-l1.partial"
    deadline = time.time() + 120
    while not (partial / "context.mp4.partial.mp4").exists() and time.time() < deadline:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert partial.exists() and not (out / "apartments-t03-l1").exists()
    assert Dataset(out).scene_ids() == []
    with pytest.raises(DatasetError, match="incomplete"):
        SceneRecord(partial)


def test_parallel_collect_resumes(tmp_path):
    cfg = CollectConfig(num_frames=40, rollouts=1, episodes_per_goal=1)
    from nolo.simulator.protocol import SimulatorConfig

    ids = ["apartments-t04-l1", "buildings-002"]
    stats = collect(ids, tmp_path, SimulatorConfig(resolution=64), cfg, workers=2, show_progress=False)
    assert sorted(s.scene_id for s in stats if not s.skipped) == ids
    again = collect(ids, tmp_path, SimulatorConfig(resolution=64), cfg, workers=2, show_progress=False)
    assert all(s.skipped for s in again)
    with pytest.raises(DatasetError, match="already holds"):
        collect(ids, tmp_path, SimulatorConfig(resolution=96), cfg, workers=1, show_progress=False)


def test_loader_errors_name_the_problem(tmp_path, collected):
    root, _ = collected
    with pytest.raises(DatasetError, match="not found"):
        Dataset(tmp_path / "nope")
    with pytest.raises(DatasetError, match="not found"):
        SceneRecord(tmp_path / "nope")
    import shutil

    broken = tmp_path / "apartments-t01-l1"
    shutil.copytree(root / "apartments-t01-l1", broken)
    (broken / "meta.json").write_text("{ not json")
    with pytest.raises(DatasetError, match="damaged JSON"):
        _ = SceneRecord(broken).meta
    write_json(broken / "meta.json", {"format_version": 99})
    with pytest.raises(DatasetError, match="format_version"):
        _ = SceneRecord(broken).meta
    (broken / "trajectory.npz").unlink()
    with pytest.raises(DatasetError, match="missing trajectory.npz"):
        SceneRecord(broken)
    sc = Dataset(root).scene("apartments-t01-l1")
    with pytest.raises(DatasetError, match="run `nolo label` first"):
        sc.labels("dis")
    assert np.array_equal(sc.labels("ground_truth").actions, sc.actions)
