"""A second simulator backend (tests/helpers/gridworld.py, numpy only) collects and evaluates
end to end through the same code as the MiniWorld one, without importing MiniWorld."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from nolo.actions import Action
from nolo.simulator import Simulator, SimulatorConfig, get_backend, make_simulator
from tests.helpers.gridworld import GridWorldSimulator, grid_scene

ROOT = Path(__file__).resolve().parent.parent


def test_the_grid_world_implements_the_protocol():
    sim = make_simulator("gridworld", SimulatorConfig(resolution=64))
    assert isinstance(sim, GridWorldSimulator) and isinstance(sim, Simulator)
    sim.load_scene(get_backend("gridworld").scene("grid-01"))
    assert sim.spec.scene_id == "grid-01" and sim.nav.navigable.sum() > 50
    obs = sim.reset(sim.nav.sample_pose(np.random.default_rng(0)))
    assert obs.frame.shape == (64, 64, 3) and obs.frame.dtype == np.uint8
    assert obs.visible_pixels.shape == obs.distances.shape == (len(sim.spec.targets),)
    # walking into the outer wall is blocked and reported
    sim.reset(type(obs.pose)(0.6, 0.75, np.pi))
    assert not sim.move(Action.MOVE_FORWARD) and sim.step(Action.MOVE_FORWARD).collision


def test_unknown_backends_and_scene_ids_are_one_line_errors(tmp_path):
    from nolo.data.collect import collect

    with pytest.raises(ValueError, match="unknown simulator backend 'nope'.*gridworld"):
        make_simulator("nope")
    with pytest.raises(ValueError, match="not a grid-world scene id"):
        collect(["apartments-t01-l1"], tmp_path / "ds", backend="gridworld")
    with pytest.raises(ValueError, match="not a grid-world scene id"):
        grid_scene("grid-99")


SCRIPT = textwrap.dedent(
    """
    import json, sys
    import tests.helpers.gridworld  # registers the backend "gridworld"
    from nolo.cli import app
    from nolo.data.collect import CollectConfig, collect
    from nolo.evaluation import evaluate
    from nolo.simulator import SimulatorConfig

    root, out = sys.argv[1], sys.argv[2]
    cfg = CollectConfig(num_frames=60, rollouts=2, goal_views=2, episodes_per_goal=2)
    stats = collect(["grid-01", "grid-02"], root, SimulatorConfig(resolution=64), cfg, workers=2,
                    show_progress=False, backend="gridworld")
    api = evaluate(root, {"random": {"kind": "random"}}, out + "/api", max_steps=40, workers=2, show_progress=False)
    try:  # the command line, in this process (where the backend is registered)
        app(["eval", root, "--out", out + "/cli", "-m", "random=random", "--max-steps", "40", "--workers", "1"])
    except SystemExit as exc:
        assert not exc.code, exc.code
    print(json.dumps({"collected": [s.scene_id for s in stats if not s.skipped], "api": api,
                      "miniworld": sorted(m for m in sys.modules if "miniworld" in m)}))
    """
)


@pytest.fixture(scope="module")
def grid_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("grid")
    root, out = tmp / "data", tmp / "results"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(root), str(out)], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return root, out, json.loads(proc.stdout.strip().splitlines()[-1])


def test_collection_runs_on_the_second_backend(grid_run):
    from nolo.data.dataset import Dataset

    root, _, summary = grid_run
    assert sorted(summary["collected"]) == ["grid-01", "grid-02"]
    ds = Dataset(root)
    assert ds.scene_ids() == ["grid-01", "grid-02"] and ds.scene_ids(split="test") == ["grid-02"]
    for scene in ds.scenes():
        assert scene.backend == "gridworld" and scene.meta["simulator"]["backend"] == "gridworld"
        assert scene.family == "grid" and scene.frames().shape == (60, 64, 64, 3)
        assert scene.goals and scene.episodes("random") and scene.episodes("trajectory")
        # the collector's ground truth follows the grid world's success rule and navigation
        assert {o["category"] for o in scene.objects} <= {"red_ball", "blue_ball", "green_box", "cone", "purple_box"}
        assert all(e.geodesic_distance > 2.0 for e in scene.episodes("random"))


def test_evaluation_runs_on_the_second_backend_through_the_api_and_the_cli(grid_run):
    from nolo.data.dataset import Dataset
    from nolo.evaluation import read_results

    root, out, summary = grid_run
    assert summary["miniworld"] == []  # neither collection nor evaluation imported MiniWorld
    scene = Dataset(root).scene("grid-02")
    sim = GridWorldSimulator(scene.simulator_config)
    sim.load_scene(grid_scene("grid-02"))
    expected = len(scene.episodes("random")) + len(scene.episodes("trajectory"))
    for kind in ("api", "cli"):
        records = read_results(out / kind / "results.jsonl")
        assert len(records) == expected and {r["scene_id"] for r in records} == {"grid-02"}
        assert (out / kind / "index.html").is_file()
        for r in records:
            x, z, _ = r["path"][-1]
            # NE is the grid world's own geodesic (Manhattan steps between cells) to the success region
            assert r["ne"] == pytest.approx(sim.nav.geodesic_distance(x, z, r["object_id"]))
    by_id = {r["episode_id"]: r for r in read_results(out / "api" / "results.jsonl")}
    for r in read_results(out / "cli" / "results.jsonl"):  # two workers and one process agree
        assert by_id[r["episode_id"]]["path"] == r["path"]
