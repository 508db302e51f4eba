"""The evaluation runner on a tiny collected dataset: results, success conventions, resume,
parallel workers, and the topological baseline."""

import json
from pathlib import Path

import numpy as np
import pytest

from nolo.actions import Action
from nolo.data.dataset import Dataset, Episode
from nolo.evaluation.metrics import path_length
from nolo.evaluation.runner import RunConfig, read_results, result_key, run_episode, run_evaluation, spread_subset
from nolo.simulator.scenes import scene_from_id

METHODS = {"random": {"kind": "random", "seed": 3}, "topological": {"kind": "topological", "labels": "ground_truth"}}


@pytest.fixture(scope="module")
def tiny_ds(sim, tmp_path_factory):
    from nolo.data.collect import CollectConfig, collect_scene
    from nolo.simulator.scenes import generate_scene

    root = tmp_path_factory.mktemp("evalds")
    collect_scene(sim, generate_scene("apartments", 1, 1), root,
                  CollectConfig(num_frames=120, rollouts=1, goal_views=2, episodes_per_goal=2))
    return root


@pytest.fixture(scope="module")
def first_run(sim, tiny_ds, tmp_path_factory):
    out = tmp_path_factory.mktemp("evalres") / "results.jsonl"
    scene = Dataset(tiny_ds).scene_ids()[0]
    records = run_evaluation(tiny_ds, METHODS, out, [scene], cfg=RunConfig(max_steps=30), max_episodes=2,
                             show_progress=False, sim=sim)
    return out, records


class Scripted:
    """Plays a fixed list of actions, then repeats the last one."""

    def __init__(self, actions):
        self.actions = list(actions)

    def reset(self, context_frames, goal_image, context_actions=None, seed=None):
        self.t = 0

    def act(self, observation):
        a = self.actions[min(self.t, len(self.actions) - 1)]
        self.t += 1
        return a


def test_every_method_runs_every_episode_of_both_protocols(sim, tiny_ds, first_run):
    path, records = first_run
    scene = Dataset(tiny_ds).scenes()[0]
    want = {(m, p, e.episode_id) for m in METHODS for p in ("random", "trajectory") for e in spread_subset(scene.episodes(p), 2)}
    assert {(r["method"], r["protocol"], r["episode_id"]) for r in records} == want
    assert len(records) == len(want) == len(path.read_text().splitlines())
    sim.load_scene(scene_from_id(scene.scene_id))
    for r in records:
        assert r["success_mode"] == "visible" and r["max_steps"] == 30 and r["split"] == "train"
        assert 0 <= r["tl"] <= 30 and (r["success"] or r["stopped"] or r["tl"] == 30)
        assert r["path_length"] == pytest.approx(path_length(r["path"]), abs=1e-2)
        assert len(r["path"]) - 1 <= r["tl"]  # a STOP adds a step but no pose
        x, z, _ = r["path"][-1]
        assert r["ne"] == pytest.approx(sim.nav.geodesic_distance(x, z, r["object_id"]), abs=0.05)
        assert r["spl"] == (0.0 if not r["success"] else pytest.approx(r["geodesic_distance"] / max(r["path_length"], r["geodesic_distance"])))
        assert r["path"][0][:2] == pytest.approx(list(r["start"][:2]), abs=1e-3)


def test_random_policy_is_reproducible_per_episode(sim, tiny_ds, first_run, tmp_path):
    _, records = first_run
    scene = Dataset(tiny_ds).scene_ids()[0]
    again = run_evaluation(tiny_ds, {"random": METHODS["random"]}, tmp_path / "r.jsonl", [scene], protocols=("trajectory",),
                           cfg=RunConfig(max_steps=30), max_episodes=2, show_progress=False, sim=sim)
    before = {r["episode_id"]: r["path"] for r in records if r["method"] == "random" and r["protocol"] == "trajectory"}
    assert {r["episode_id"]: r["path"] for r in again} == before


def test_killed_run_resumes_without_losing_or_repeating(sim, tiny_ds, first_run, tmp_path):
    path, records = first_run
    scene = Dataset(tiny_ds).scene_ids()[0]
    lines = path.read_bytes().split(b"\n")
    killed = tmp_path / "results.jsonl"
    killed.write_bytes(b"\n".join(lines[:3]) + b"\n" + lines[3][:25])  # torn fourth line
    assert len(read_results(killed)) == 3
    resumed = run_evaluation(tiny_ds, METHODS, killed, [scene], cfg=RunConfig(max_steps=30), max_episodes=2,
                             show_progress=False, sim=sim)
    assert killed.read_bytes().startswith(b"\n".join(lines[:3]) + b"\n")  # nothing already written is lost
    keys = [result_key(r) for r in resumed]
    assert len(keys) == len(set(keys)) == len(records)
    assert sorted(keys) == sorted(result_key(r) for r in records)
    # a complete file: nothing is run again
    assert run_evaluation(tiny_ds, METHODS, killed, [scene], cfg=RunConfig(max_steps=30), max_episodes=2,
                          show_progress=False, sim=sim) == resumed
    with pytest.raises(ValueError, match="already holds method 'random' seed 3 with spec"):
        run_evaluation(tiny_ds, {"random": {"kind": "random", "seed": 3, "labels": "dis"}}, killed, [scene],
                       cfg=RunConfig(max_steps=30), max_episodes=2, show_progress=False, sim=sim)


def _goal_episode(scene, goal):
    # start where a goal image was taken: visible within 1 m by construction
    return Episode("at-goal", "random", goal.object_id, goal.path, goal.pose, 0.0, None)


def test_success_conventions(sim, tiny_ds):
    scene = Dataset(tiny_ds).scenes()[0]
    sim.load_scene(scene_from_id(scene.scene_id))
    goal = scene.goals[0]
    ep = _goal_episode(scene, goal)
    frames = scene.frames()
    turn = Scripted([Action.TURN_LEFT])
    vis = run_episode(sim, turn, scene, ep, frames, None, RunConfig(max_steps=12, success="visible"))
    assert vis["success"] and vis["tl"] == 0 and vis["spl"] == 1.0
    stop_needed = run_episode(sim, turn, scene, ep, frames, None, RunConfig(max_steps=12, success="stop"))
    assert not stop_needed["success"] and stop_needed["tl"] == 12 and stop_needed["ne"] == 0.0
    stopped = run_episode(sim, Scripted([Action.STOP]), scene, ep, frames, None, RunConfig(max_steps=12, success="stop"))
    assert stopped["success"] and stopped["stopped"] and stopped["tl"] == 1 and stopped["success_mode"] == "stop"
    # a STOP far from the goal fails in both conventions
    far = scene.episodes("random")[0]
    for mode in ("visible", "stop"):
        r = run_episode(sim, Scripted([Action.STOP]), scene, far, frames, None, RunConfig(max_steps=12, success=mode))
        assert not r["success"] and r["tl"] == 1 and r["ne"] == pytest.approx(far.geodesic_distance, abs=0.05)
    with pytest.raises(ValueError, match="not a primitive action"):
        run_episode(sim, Scripted([7]), scene, far, frames, None, RunConfig(max_steps=5))

    class Minimal:  # the smallest protocol: reset(context, goal) and act(frame)
        def reset(self, context_frames, goal_image):
            self.seen = (context_frames.shape, goal_image.shape)

        def act(self, observation):
            return int(Action.TURN_LEFT)

    m = Minimal()
    r = run_episode(sim, m, scene, far, frames, scene.actions, RunConfig(max_steps=4))
    assert r["tl"] == 4 and r["path_length"] == 0.0 and m.seen[0] == frames.shape and m.seen[1][2] == 3


def test_parallel_workers_match_one_process(sim, tiny_ds, first_run, tmp_path):
    _, records = first_run
    scene = Dataset(tiny_ds).scene_ids()[0]
    par = run_evaluation(tiny_ds, {"random": METHODS["random"]}, tmp_path / "p.jsonl", [scene], protocols=("trajectory",),
                         cfg=RunConfig(max_steps=30), max_episodes=2, workers=2, chunk_size=1, show_progress=False)
    one = {(r["protocol"], r["episode_id"]): r["path"] for r in records if r["method"] == "random" and r["protocol"] == "trajectory"}
    assert {(r["protocol"], r["episode_id"]): r["path"] for r in par} == one
    for line in (tmp_path / "p.jsonl").read_text().splitlines():
        json.loads(line)  # whole lines only


def test_a_worker_that_dies_is_started_again_and_the_episodes_come_out_the_same(sim, tiny_ds, first_run, tmp_path):
    """A worker killed mid-run (a native crash) loses only its episode in progress: the workers
    start again for the rest, and every episode's record is the one a single process gives.
    Workers that keep dying end the run with a one-line error that keeps what was finished."""
    _, records = first_run
    scene = Dataset(tiny_ds).scene_ids()[0]

    def crashing(marker: str, crashes: int) -> dict:
        return {"random": {"kind": "import", "factory": "tests.helpers.crashing:CrashingPolicy", "seed": 3,
                           "marker": str(tmp_path / marker), "crashes": crashes}}

    run = {"protocols": ("trajectory",), "cfg": RunConfig(max_steps=30), "max_episodes": 2, "workers": 2,
           "chunk_size": 1, "show_progress": False}
    with pytest.warns(RuntimeWarning, match="an evaluation worker died"):
        par = run_evaluation(tiny_ds, crashing("once", 1), tmp_path / "p.jsonl", [scene], **run)
    assert (tmp_path / "once").read_text() == "1"
    one = {(r["protocol"], r["episode_id"]): r["path"] for r in records if r["method"] == "random" and r["protocol"] == "trajectory"}
    assert {(r["protocol"], r["episode_id"]): r["path"] for r in par} == one
    with pytest.warns(RuntimeWarning), pytest.raises(RuntimeError, match=r"workers died 3 times .* run the same command again to resume"):
        run_evaluation(tiny_ds, crashing("always", 99), tmp_path / "q.jsonl", [scene], **run)


def test_bad_inputs_are_one_line_errors(tiny_ds, tmp_path):
    scene = Dataset(tiny_ds).scene_ids()[0]
    with pytest.raises(ValueError, match="unknown start protocol"):
        run_evaluation(tiny_ds, METHODS, tmp_path / "x.jsonl", [scene], protocols=("teleport",))
    with pytest.raises(ValueError, match="spec needs 'kind'"):
        run_evaluation(tiny_ds, {"m": {"kind": "oracle"}}, tmp_path / "x.jsonl", [scene])
    with pytest.raises(ValueError, match="not a training run folder"):
        run_evaluation(tiny_ds, {"m": {"kind": "nolo", "run_dir": str(tmp_path)}}, tmp_path / "x.jsonl", [scene])
    with pytest.raises(ValueError, match="needs labels 'dis'"):
        run_evaluation(tiny_ds, {"t": {"kind": "topological"}}, tmp_path / "x.jsonl", [scene])
    with pytest.raises(ValueError, match="unknown success mode"):
        RunConfig(success="maybe")
    with pytest.raises(ValueError, match="bad arguments for a 'random' policy"):
        from nolo.evaluation.policies import make_policy

        make_policy({"kind": "random", "temperature": 2})
    damaged = tmp_path / "d.jsonl"
    damaged.write_text('{"a": 1}\nnot json\n{"b": 2}\n')
    with pytest.raises(ValueError, match="damaged line 2"):
        read_results(damaged)
    assert not (tmp_path / "x.jsonl").exists() or (tmp_path / "x.jsonl").read_text() == ""


def test_a_policy_refused_when_it_is_built_leaves_no_results_folder(sim, tiny_ds, tmp_path):
    from nolo.evaluation import evaluate

    out = tmp_path / "res"  # a value only the policy itself checks, when the runner builds it
    with pytest.raises(ValueError, match="descriptor must be"):
        evaluate(tiny_ds, {"t": {"kind": "topological", "labels": "ground_truth", "descriptor": "nope"}}, out,
                 scene_ids=Dataset(tiny_ds).scene_ids()[:1], max_steps=5, max_episodes=1, show_progress=False, sim=sim)
    assert not out.exists()


def test_held_out_episodes_are_others_and_the_report_shows_only_this_call_s(sim, tiny_ds, tmp_path):
    from nolo.evaluation import evaluate

    scene = Dataset(tiny_ds).scene_ids()[0]
    out, args = tmp_path / "res", dict(scene_ids=[scene], protocol="random", max_steps=5, max_episodes=1,
                                       show_progress=False, sim=sim, maps=0, videos=0)
    with pytest.raises(ValueError, match="held_out needs max_episodes"):
        evaluate(tiny_ds, {"r": {"kind": "random"}}, out, **{**args, "max_episodes": None}, held_out=True)
    assert not out.exists()
    reported = {}
    for held_out in (False, True):  # into one results folder
        evaluate(tiny_ds, {"r": {"kind": "random"}}, out, **args, held_out=held_out)
        info = json.loads((out / "evaluation.json").read_text())
        assert info["held_out"] is held_out and info["episodes"] == 1
        reported[held_out] = json.loads((out / "results.json").read_text())
    ids = [r["episode_id"] for r in read_results(out / "results.jsonl")]
    assert len(ids) == 2 and ids[0] != ids[1]
    assert reported[False] != reported[True]


def test_topological_policy_follows_the_context(tiny_ds):
    from nolo.evaluation.baselines import TopologicalPolicy, frame_features

    scene = Dataset(tiny_ds).scenes()[0]
    frames, actions = scene.frames(), scene.actions
    feats = frame_features(frames)
    # a step whose two frames differ (not a blocked move) and whose goal frame is unique
    t = next(t for t in range(20, 100) if feats[t] @ feats[t + 1] < 0.99 and np.sort(feats @ feats[t + 1])[-2] < 0.99)
    pol = TopologicalPolicy(loop_min_gap=len(frames))  # no loop closures: the graph is the trajectory
    pol.reset(frames, frames[t + 1], actions)
    assert pol.goal_node == t + 1 and pol.loop_closures == 0
    assert pol.act(frames[t]) == actions[t]  # one edge from the goal: take its action
    pol.reset(frames, frames[t + 1], actions)
    assert pol.act(frames[t + 1]) == Action.STOP
    assert np.isfinite(pol.cost_to_goal[: t + 1]).all()
    assert not np.isfinite(pol.cost_to_goal[t + 2 :]).all()  # without loop closures later frames cannot go back
    loops = TopologicalPolicy(loop_threshold=0.9)
    loops.reset(frames, frames[-1], actions)
    assert loops.loop_closures > 0 and np.isfinite(loops.cost_to_goal[0])
    with pytest.raises(ValueError, match="N-1"):
        TopologicalPolicy().reset(frames, frames[0], actions[:-3])


def test_topological_policy_with_encoder_descriptors(tiny_ds):
    from nolo.evaluation.baselines import FrameDescriptor, TopologicalPolicy

    scene = Dataset(tiny_ds).scenes()[0]
    frames, actions = scene.frames(), scene.actions
    describe = FrameDescriptor("random", image_size=32)
    feats = describe.fit(frames)
    assert feats.shape[0] == len(frames) and np.allclose(np.linalg.norm(feats, axis=1), 1, atol=1e-4)
    assert np.allclose(describe.mean, describe._raw(frames).mean(0))  # centred on the context
    t = next(t for t in range(20, 100) if feats[t] @ feats[t + 1] < 0.99 and np.sort(feats @ feats[t + 1])[-2] < 0.99)
    pol = TopologicalPolicy(loop_min_gap=len(frames), descriptor="random")
    pol.reset(frames, frames[t + 1], actions)
    assert pol.goal_node == t + 1  # the goal image is its own frame of the video
    assert pol.act(frames[t]) == actions[t]
    with pytest.raises(ValueError, match="descriptor must be"):
        TopologicalPolicy(descriptor="sift")


def test_success_region_follows_the_recorded_simulator_rule(tiny_ds):
    scene = Dataset(tiny_ds).scenes()[0]
    cfg = scene.simulator_config
    assert cfg.resolution == scene.meta["resolution"] and cfg.success_distance == 1.0
    region = scene.success_region()
    assert region.shape == scene.distances.shape and region.any()
    assert np.array_equal(region, (scene.visible_pixels >= cfg.min_visible_pixels) & (scene.distances <= 1.0))
    goal = scene.goals[0]
    assert scene.objects[scene.object_column(goal.object_id)]["id"] == goal.object_id
    with pytest.raises(ValueError, match="has no object 999"):
        scene.object_column(999)


def test_goal_localisation_script_scores_matches_against_the_ground_truth(tiny_ds):
    import subprocess
    import sys

    script = Path(__file__).parent.parent / "benchmarks" / "probes" / "goal_localisation.py"
    run = lambda *a: subprocess.run([sys.executable, str(script), str(tiny_ds), "--split", "train", *a],  # noqa: E731
                                    capture_output=True, text=True, timeout=300)
    out = run("--descriptor", "thumbnail", "random")
    assert out.returncode == 0, out.stderr
    ceiling = float(out.stdout.split("in some context frame: ")[1].split(" %")[0])
    rows = [line.split("|")[1:-1] for line in out.stdout.splitlines() if line.startswith("| thumbnail") or line.startswith("| random")]
    assert len(rows) == 2
    for row in rows:
        region, in_view, near = map(float, row[1:])
        # a matched frame in the success region is a context frame in it, and shows the object
        assert 0 <= region <= min(ceiling, in_view) and 0 <= near <= 100
    bad = run("--descriptor", "sift")
    assert bad.returncode != 0 and "descriptor must be" in bad.stderr
    bad = run("--image-size", "0")
    assert bad.returncode != 0 and "--image-size must be >= 16" in bad.stderr


def test_stop_detection_script_scores_a_view_head(tiny_ds, tmp_path):
    import subprocess
    import sys

    from nolo.training import train
    from tests.helpers.tiny_runs import TINY_OVERRIDES

    extra = " train.labels=ground_truth train.steps=2 train.family=apartments"
    train("cpu", tiny_ds, tmp_path / "view", TINY_OVERRIDES + extra + " model.termination_from=view")
    train("cpu", tiny_ds, tmp_path / "state", TINY_OVERRIDES + extra)
    script = Path(__file__).parent.parent / "benchmarks" / "probes" / "stop_detection.py"
    run = lambda name: subprocess.run([sys.executable, str(script), str(tmp_path / name), str(tiny_ds), "--split", "train"],  # noqa: E731
                                      capture_output=True, text=True, timeout=300)
    out = run("view")
    assert out.returncode == 0, out.stderr
    assert "termination head" in out.stdout and "centred cosine" in out.stdout
    assert out.stdout.count("| 0.5 |") == 2  # a threshold row in each table
    bad = run("state")
    assert bad.returncode != 0 and "model.termination_from=state" in bad.stderr


def test_a_simulator_with_other_settings_is_refused(tiny_ds, tmp_path):
    from types import SimpleNamespace

    from nolo.simulator.protocol import SimulatorConfig

    scene = Dataset(tiny_ds).scene_ids()[0]
    other = SimpleNamespace(config=SimulatorConfig(resolution=96, forward_step=0.5))
    with pytest.raises(ValueError, match="forward_step: scene 0.25, simulator 0.5"):
        run_evaluation(tiny_ds, {"random": {"kind": "random"}}, tmp_path / "x.jsonl", [scene], max_episodes=1,
                       show_progress=False, sim=other)


def test_pixels_labels_let_the_policy_label_the_video(sim, tiny_ds, tmp_path):
    from nolo.evaluation import runner

    scene = Dataset(tiny_ds).scene_ids()[0]
    recs = run_evaluation(tiny_ds, {"topo-px": {"kind": "topological", "labels": "pixels"}}, tmp_path / "x.jsonl", [scene],
                          protocols=("random",), cfg=RunConfig(max_steps=5), max_episodes=1, show_progress=False, sim=sim)
    assert len(recs) == 1 and recs[0]["labels"] is None and 1 <= recs[0]["tl"] <= 5
    (policy,) = [p for (name, _), p in runner._state["policies"].items() if name == "topo-px"]
    assert policy.features is not None and len(policy.edges_action) >= 1  # a graph built from pseudo labels


def test_a_killed_process_resumes_where_it_stopped(sim, tiny_ds, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    scene = Dataset(tiny_ds).scene_ids()[0]
    out = tmp_path / "killed.jsonl"
    script = (
        "from nolo.evaluation.runner import RunConfig, run_evaluation\n"
        f"run_evaluation({str(tiny_ds)!r}, {{'random': {{'kind': 'random', 'seed': 9}}}}, {str(out)!r}, [{scene!r}],"
        " cfg=RunConfig(max_steps=60), show_progress=False)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script])
    try:
        deadline = time.time() + 120
        while time.time() < deadline and (not out.exists() or len(out.read_bytes().splitlines()) < 2):
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    partial = read_results(out)
    total = sum(len(Dataset(tiny_ds).scene(scene).episodes(p)) for p in ("random", "trajectory"))
    assert 2 <= len(partial) < total  # killed in the middle
    resumed = run_evaluation(tiny_ds, {"random": {"kind": "random", "seed": 9}}, out, [scene], cfg=RunConfig(max_steps=60),
                             show_progress=False, sim=sim)
    keys = [result_key(r) for r in resumed]
    assert len(keys) == len(set(keys)) == total
    assert [result_key(r) for r in resumed[: len(partial)]] == [result_key(r) for r in partial]
