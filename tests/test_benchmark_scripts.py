"""The analysis scripts in benchmarks/probes/ that README numbers come from: they run on a small
dataset and print the tables they promise, and bad arguments get one-line errors."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests.helpers.tiny_runs import make_tiny_run

BENCH = Path(__file__).parent.parent / "benchmarks" / "probes"
torch.set_num_threads(1)


def run_script(name, *args):
    return subprocess.run([sys.executable, str(BENCH / name), *map(str, args)], capture_output=True, text=True, timeout=300)


def assert_one_line_error(out, message):
    """The script failed with exactly one `error:` line naming what is wrong, and no traceback."""
    errors = [line for line in out.stderr.splitlines() if "error:" in line]
    assert out.returncode != 0 and "Traceback" not in out.stderr
    assert len(errors) == 1 and message in errors[0]


def load_probe(name):
    """A probe script as a module, for its helper functions."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name.removesuffix(".py"), BENCH / name)
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    return probe


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_tiny_run(tmp_path_factory)


def test_label_accuracy_counts_every_pair(tiny):
    root, _ = tiny
    out = run_script("label_accuracy.py", root, "--name", "dis")
    assert out.returncode == 0, out.stderr
    # 2 scenes of 48 frames: 47 pairs each; the labels are the true actions with ~10 % redrawn
    assert "| tiny | 2 | 94 |" in out.stdout
    overall = float(out.stdout.split("Overall: ")[1].split(" %")[0])
    assert 80.0 <= overall < 100.0


def test_policy_accuracy_prints_both_rules_and_the_stop_curve(tiny):
    root, run_dir = tiny
    out = run_script("policy_accuracy.py", run_dir, root, "--split", "train", "--batches", "1", "--batch-size", "4",
                     "--horizon", "6", "--shuffle-goals", "--hide-observed", "2")
    assert out.returncode == 0, out.stderr
    assert "policy head argmax" in out.stdout and "inference rule (A^beta, argmax Q)" in out.stdout
    assert "each sample given another sample's goal" in out.stdout and "(W = 2)" in out.stdout
    # one batch of 4 samples of 6 steps: 24 scored steps in each confusion table
    assert "(24 steps)" in out.stdout
    stop_row = [line for line in out.stdout.splitlines() if line.startswith("| p(stop) |")]
    assert len(stop_row) == 1 and stop_row[0].count("|") == 6 + 2


@pytest.mark.parametrize("args, message", [
    (["--hide-observed", "-1"], "--hide-observed must be >= 0"),
    (["--shuffle-goals", "--batch-size", "1"], "--shuffle-goals needs --batch-size >= 2"),
])
def test_policy_accuracy_rejects_bad_arguments(tiny, args, message):
    root, run_dir = tiny
    out = run_script("policy_accuracy.py", run_dir, root, *args)
    assert out.returncode != 0 and message in out.stderr


def test_goal_information_names_a_split_without_scenes(tiny):
    root, _ = tiny
    out = run_script("goal_information.py", root, "--family", "tiny", "--test-split", "unseen_room")
    assert out.returncode != 0
    assert "no tiny scenes in split 'unseen_room'" in out.stderr
    out = run_script("goal_information.py", root, "--goal-steps", "2-5")
    assert out.returncode != 0 and "goal steps must look like 1-K" in out.stderr


@pytest.fixture(scope="module")
def tiny_place_model(tmp_path_factory):
    """An untrained place model over the tiny runs' random encoder: enough for a t-SNE panel."""
    from nolo.model.place_model import PlaceModel, PlaceModelConfig, save_place_model

    path = tmp_path_factory.mktemp("place") / "place.safetensors"
    cfg = PlaceModelConfig(encoder="random", feature_dim=256, image_size=32, embed_dim=16, hidden=16)
    save_place_model(PlaceModel(cfg), path)
    return path


def test_analysis_figures_writes_both_figures_and_finite_numbers(tiny, tiny_place_model, tmp_path):
    import json
    import math

    root, run_dir = tiny
    out_dir = tmp_path / "figures"
    out = run_script("analysis_figures.py", root, "--run", f"tiny={run_dir}", "--place-model", tiny_place_model,
                     "--split", "train", "--goal-frame", "40", "--similar", "2", "--others", "1", "--out", out_dir)
    assert out.returncode == 0, out.stderr
    assert (out_dir / "gradcam_tiny.png").stat().st_size > 0 and (out_dir / "tsne.png").stat().st_size > 0
    report = json.loads((out_dir / "analysis.json").read_text())
    cam = report["gradcam"]["tiny"]
    assert len(cam["frames"]) == 3 and 0.0 <= cam["mean_abs_diff"] <= 1.0
    assert cam["reencoded_max_rel_diff"] < 1e-3  # the unfolded encoder gives the cached features back
    assert sum(cam["raw_saliency_with_goal"]) > 0  # the gradient reaches the context frames
    assert set(report["tsne"]) == {"tiny", "place:place"}
    for stats in report["tsne"].values():
        assert math.isfinite(stats["tsne_ratio"]) and math.isfinite(stats["embedding_ratio"])
    assert "gradcam tiny:" in out.stdout and "tsne place:place:" in out.stdout


@pytest.mark.parametrize("which, message", [("run", "run folder not found"), ("out", "is a file, not a folder")])
def test_analysis_figures_refuses_a_missing_run_and_a_file_as_out(tiny, tmp_path, which, message):
    root, run_dir = tiny
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    run = tmp_path / "missing" if which == "run" else run_dir
    out = run_script("analysis_figures.py", root, "--run", f"r={run}", "--split", "train", "--goal-frame", "40",
                     "--out", a_file if which == "out" else tmp_path / "out")
    assert_one_line_error(out, message)


def test_localisation_replay_recovers_the_moves_of_a_recorded_path():
    import math

    import numpy as np

    probe = load_probe("localisation_replay.py")
    turn = math.radians(30)
    # forward, left, left, blocked forward (pose unchanged), right across the +-pi seam, forward
    path = [(0, 0, math.pi - turn / 2), (0.25, 0, math.pi - turn / 2), (0.25, 0, math.pi + turn / 2),
            (0.25, 0, math.pi + 1.5 * turn), (0.25, 0, math.pi + 1.5 * turn), (0.25, 0, math.pi + turn / 2),
            (0.3, 0.1, math.pi + turn / 2)]
    path = [(x, z, (h + math.pi) % (2 * math.pi) - math.pi) for x, z, h in path]
    assert probe._actions(np.asarray(path)) == [0, 1, 1, 0, 2, 0]


@pytest.mark.parametrize("content, message", [(None, "results file not found"), ('{"episode_id": "x"}\n', "no episode with a recorded path"),
                                              ("{broken\n", "not a results.jsonl"),
                                              ('{"episode_id": "x", "scene_id": "nowhere", "path": [[0, 0, 0]]}\n', "scene nowhere")])
def test_localisation_replay_refuses_a_missing_or_pathless_results_file(tiny, tiny_place_model, tmp_path, content, message):
    root, _ = tiny
    results = tmp_path / "results.jsonl"
    if content is not None:
        results.write_text(content)
    out = run_script("localisation_replay.py", tiny_place_model, root, results)
    assert_one_line_error(out, message)


@pytest.mark.parametrize("args, message", [(["nowhere"], "dataset folder not found"),
                                           (["{root}", "--poses", "0"], "--poses and --max-scenes must be >= 1"),
                                           (["{root}", "--family", "nothing"], "no nothing scenes of split"),
                                           (["{root}", "--place-model", "{root}/none.safetensors"], "place model not found"),
                                           (["{root}", "--place-model", "{place}"], "has no pixel descriptor")])
def test_view_retrieval_refuses_bad_arguments_in_one_line(tiny, tiny_place_model, tmp_path, args, message):
    from safetensors.torch import load_file, save_file

    root, _ = tiny
    # the tiny place model without its pixel descriptor, as written before there was one
    import json

    from safetensors import safe_open

    with safe_open(str(tiny_place_model), framework="pt") as f:
        meta = dict(f.metadata())
    config = json.loads(meta["config"])
    config["pixel_size"] = 0
    meta["config"] = json.dumps(config)
    place = tmp_path / "no_pixels.safetensors"
    save_file({k: v for k, v in load_file(str(tiny_place_model)).items() if not k.startswith("pixels.")}, str(place), metadata=meta)
    out = run_script("view_retrieval.py", *[a.format(root=root, place=place) for a in args])
    assert_one_line_error(out, message)


@pytest.mark.parametrize("args, message", [(["nowhere"], "dataset folder not found"),
                                           (["{root}", "--top", "0"], "--poses and --top must be >= 1"),
                                           (["{root}", "--family", "nothing"], "no nothing scenes of split")])
def test_view_alignment_refuses_bad_arguments_in_one_line(tiny, args, message):
    root, _ = tiny
    out = run_script("view_alignment.py", *[a.format(root=root) for a in args])
    assert_one_line_error(out, message)


@pytest.mark.parametrize("args, message", [(["nowhere.safetensors", "{root}"], "place model not found"),
                                           (["{model}", "nowhere"], "dataset folder not found"),
                                           (["{model}", "{root}", "--width", "8"], "--width must be >= 16")])
def test_stop_alignment_refuses_bad_arguments_in_one_line(tiny, tiny_place_model, args, message):
    root, _ = tiny
    out = run_script("stop_alignment.py", *[a.format(root=root, model=tiny_place_model) for a in args])
    assert_one_line_error(out, message)


@pytest.mark.parametrize("args, message", [(["nowhere.safetensors", "{root}"], "place model not found"),
                                           (["{model}", "nowhere"], "dataset folder not found"),
                                           (["{model}", "{root}", "--max-scenes", "0"], "--max-scenes must be >= 1"),
                                           (["{model}", "{root}"], "no apartments scenes of split 'unseen_room'")])
def test_object_size_refuses_bad_arguments_in_one_line(tiny, tiny_place_model, args, message):
    root, _ = tiny
    out = run_script("object_size.py", *[a.format(root=root, model=tiny_place_model) for a in args])
    assert_one_line_error(out, message)


def test_object_size_skips_scenes_without_goals(tiny, tiny_place_model):
    root, _ = tiny
    out = run_script("object_size.py", tiny_place_model, root, "--family", "tiny", "--split", "train")
    assert out.returncode == 0, out.stderr
    assert "no candidate frames" in out.stdout and out.stderr.count("no goal images, skipped") == 2


def test_view_retrieval_poolings_keep_the_layout_only_where_asked():
    probe = load_probe("view_retrieval.py")
    fmap = torch.zeros(1, 3, 4, 4)
    fmap[0, 0, :2, :2] = 4.0  # one channel lit in the top-left quarter only
    mirrored = fmap.flip(-1)  # the same content in the top-right quarter
    for kind in ("mean", "max", "gem3"):  # order-free poolings cannot tell the two apart
        assert torch.allclose(probe.pool(fmap, kind), probe.pool(mirrored, kind))
    grid, grid_m = probe.pool(fmap, "grid2"), probe.pool(mirrored, "grid2")
    assert grid.shape == (1, 12) and not torch.allclose(grid, grid_m)
    assert float(probe.pool(fmap, "mean")[0, 0]) == pytest.approx(1.0)  # 4 on 4 of 16 cells


@pytest.mark.parametrize("args, message", [(["--variant", "x=stop_threshold"], "K=V pairs"),
                                           (["--variant", "x=no_such_option=1"], "unknown navigator option"),
                                           (["--variant", "=correct_drift=false"], "has no name")])
def test_map_error_refuses_bad_variants_in_one_line(tiny, tiny_place_model, args, message):
    root, _ = tiny
    out = run_script("map_error.py", tiny_place_model, root, *args)
    assert_one_line_error(out, message)


def test_map_error_counts_the_joins_of_places_truly_far_apart():
    import numpy as np

    from nolo.navigation.graph import ContextGraph

    probe = load_probe("map_error.py")
    # a walk out and back along a corridor, mapped 0.25 m a step; the truth folds it back on itself
    poses = np.array([[float(k if k < 20 else 39 - k), 0.0, 0.0] for k in range(40)])
    truth = poses[:, :2] * 0.25
    graph = ContextGraph(poses)  # the way back revisits the way out: far edges of true revisits
    right = probe.wrong_joins(graph, truth)
    assert right[0] == right[1] == 0 and right[2] == 0 < right[3]
    graph.add_closures(np.array([[2, 37], [0, 30]]))  # a true revisit (the same spot) and a look-alike (2.25 m)
    wrong = probe.wrong_joins(graph, truth)
    assert list(wrong[:2]) == [1, 2] and wrong[2] == 1 and wrong[3] == right[3] + 1


def test_camera_effects_refuses_a_negative_seed_offset_before_writing(tmp_path):
    script = BENCH.parent / "engines" / "camera_effects.py"
    out = subprocess.run([sys.executable, str(script), str(tmp_path / "out"), "--seed-offset", "-1"],
                         capture_output=True, text=True, timeout=300)
    assert_one_line_error(out, "--seed-offset must be >= 0")
    assert not (tmp_path / "out").exists()


def test_goal_sightings_classes_a_failure_by_how_close_the_goal_was_seen():
    import numpy as np

    probe = load_probe("goal_sightings.py")
    inf = np.inf
    assert probe.classify(True, np.array([inf, inf]), 3.0) == "success"
    assert probe.classify(False, np.array([inf, inf]), 3.0) == "never seen"
    assert probe.classify(False, np.array([inf, 5.2, 4.1]), 3.0) == "seen only far"
    assert probe.classify(False, np.array([6.0, 2.5, inf]), 3.0) == "seen near"


@pytest.mark.parametrize("content, message", [(None, "results file not found"), ('{"episode_id": "x"}\n', "no episode with a recorded path"),
                                              ('{"episode_id": "x", "scene_id": "nowhere", "path": [[0, 0, 0]]}\n', "not in")])
def test_goal_sightings_refuses_bad_results_in_one_line(tiny, tmp_path, content, message):
    root, _ = tiny
    results = tmp_path / "results.jsonl"
    if content is not None:
        results.write_text(content)
    out = run_script("goal_sightings.py", root, results)
    assert_one_line_error(out, message)


def test_goal_sightings_names_a_missing_dataset_in_one_line(tmp_path):
    results = tmp_path / "results.jsonl"
    results.write_text('{"episode_id": "x", "scene_id": "a", "path": [[0, 0, 0]]}\n')
    out = run_script("goal_sightings.py", tmp_path / "nowhere", results)
    assert_one_line_error(out, "dataset folder not found")


def test_oracle_localisation_carries_the_true_pose_into_the_map_frame():
    import math

    import numpy as np

    probe = load_probe("oracle_localisation.py")
    # one node, truly at (2, 3) facing +x (heading 0); in the map at (10, 0) facing +y
    node_truth = np.array([[2.0, 3.0, 0.0]])
    node_map = np.array([[10.0, 0.0, math.pi / 2]])
    at_node = probe.map_pose((2.0, 3.0, 0.0), node_truth, node_map, 0.25, near_only=False)
    assert np.allclose(at_node, (10.0, 0.0, math.pi / 2))
    # 0.5 m ahead of the node (+x) is 2 steps along the node's map heading; 0.25 m to its left
    # (world -z) one step to the map's left of it
    ahead_left = probe.map_pose((2.5, 2.75, 0.3), node_truth, node_map, 0.25, near_only=False)
    assert np.allclose(ahead_left, (10.0 - 1.0, 2.0, math.pi / 2 + 0.3))
    assert probe.map_pose((4.0, 3.0, 0.0), node_truth, node_map, 0.25, near_only=True) is None  # 2 m away
    assert probe.map_pose((2.0, 3.0, 1.0), node_truth, node_map, 0.25, near_only=True) is None  # 57 degrees off


def test_oracle_localisation_holds_its_node_while_it_stays_nearly_nearest():
    import math

    import numpy as np

    probe = load_probe("oracle_localisation.py")
    # two passes of the walk 0.1 m and half a radian apart, and a node 3 m away
    node_truth = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.5], [3.0, 0.0, 0.0]])
    between = (0.05, 0.0, 0.3)
    assert probe.nearest_node(between, node_truth) == 1  # nearer by heading
    assert probe.nearest_node(between, node_truth, previous=0) == 0  # held: within HOLD_METRES
    assert probe.nearest_node((3.0, 0.0, 0.0), node_truth, previous=0) == 2  # moved on
    # a pass the other way 0.1 m away: the robot turns round on the spot, and keeps its node
    opposite = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, math.pi]])
    assert probe.nearest_node((0.05, 0.0, 3.0), opposite) == 1
    assert probe.nearest_node((0.05, 0.0, 3.0), opposite, previous=0) == 0  # only positions decide
    node_map = np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 0.5], [12.0, 0.0, 0.0]])
    held = probe.map_pose(between, node_truth, node_map, 0.25, near_only=False, node=0)
    assert np.allclose(held, (0.2, 0.0, 0.3))  # through node 0, not the drifted pass at (5, 5)


def test_oracle_localisation_refuses_a_missing_place_model_in_one_line(tmp_path):
    out = run_script("oracle_localisation.py", tmp_path / "none.safetensors", tmp_path)
    assert_one_line_error(out, "place model not found")


def test_oracle_localisation_trace_needs_a_json_file_in_one_line(tmp_path):
    model = tmp_path / "place.safetensors"
    model.write_bytes(b"")  # only its existence is checked before --trace
    out = run_script("oracle_localisation.py", model, tmp_path, "--trace")
    assert_one_line_error(out, "--trace needs --json FILE")


def test_heading_cues_score_the_heading_each_cue_ranks_first():
    probe = load_probe("heading_cues.py")
    cues = {c: 0.0 for c in probe.CUES}
    rows = []
    for start, to_walk, gains in (("near", 0.5, (0.0, 0.2)), ("far", 3.0, (2.0, 0.0))):
        for k, g in enumerate(gains):  # every cue ranks heading 1 first
            rows.append({"start": start, "heading": k, "to_walk": to_walk, "gain": g, **{c: float(k) for c in cues}})
    res = probe.cue_gains(rows, off_walk=1.5)
    assert res["all"]["starts"] == 2 and res["off_walk"]["starts"] == 1
    assert res["all"]["best"] == 1.1 and res["all"]["random"] == 0.55 and res["all"]["top5"] == 0.1
    assert res["off_walk"]["cos"] == 0.0 and res["off_walk"]["best"] == 2.0


def test_heading_cues_refuse_a_missing_place_model_in_one_line(tmp_path):
    out = run_script("heading_cues.py", tmp_path / "none.safetensors", tmp_path)
    assert_one_line_error(out, "place model not found")


@pytest.mark.parametrize("args, message", [(["nowhere", "--head", "descriptor"], "dataset folder not found"),
                                           (["{root}", "--head", "descriptor", "--steps", "0"], "--steps and --max-scenes must be >= 1"),
                                           (["{root}", "--head", "descriptor"], "need at least 2 apartments train scenes"),
                                           (["{root}", "--head", "cnn", "--map-cache", "{root}/tiny-train-00/meta.json"], "--map-cache must be a folder"),
                                           (["{root}", "--head", "descriptor", "--family", "tiny", "--split", "test"],
                                            "no tiny scenes of split 'test'")])
def test_learned_place_refuses_bad_arguments_in_one_line(tiny, args, message):
    root, _ = tiny
    out = run_script("learned_place.py", *[a.format(root=root) for a in args])
    assert_one_line_error(out, message)


@pytest.fixture(scope="module")
def two_small_houses(sim, tmp_path_factory):
    """Two short apartments walks (training scenes), collected and labelled as a user would."""
    from nolo.data.collect import CollectConfig, collect_scene
    from nolo.simulator.scenes import generate_scene

    root = tmp_path_factory.mktemp("houses")
    for layout in (1, 2):
        collect_scene(sim, generate_scene("apartments", 1, layout), root, CollectConfig(num_frames=120, rollouts=2, goal_views=2))
    out = subprocess.run([sys.executable, "-m", "nolo.cli", "label", str(root)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return root


@pytest.mark.parametrize("head, table", [("descriptor", "| learned descriptor |"), ("cnn", "| CNN trained on the videos |"),
                                         ("relative-pose", "| off the walk |")])
def test_learned_place_trains_and_scores_both_heads(two_small_houses, tmp_path, head, table):
    out = run_script("learned_place.py", two_small_houses, "--head", head, "--split", "train", "--poses", "3",
                     "--steps", "2", "--map-cache", tmp_path / "maps")
    assert out.returncode == 0, out.stderr
    assert table in out.stdout and "6 random views of 2 apartments train scenes" in out.stdout
    assert len(list((tmp_path / "maps").glob("*.safetensors"))) == 2  # the feature maps are kept, one file a video


@pytest.mark.parametrize("args, message", [(["{model}", "nowhere"], "dataset folder not found"),
                                           (["{model}", "{root}", "--max-scenes", "0"], "--max-scenes must be >= 1"),
                                           (["{model}", "{root}", "--split", "nothing"], "no scenes of split 'nothing'"),
                                           (["{nohead}", "{root}"], "has no free-space head")])
def test_free_space_probe_refuses_bad_arguments_in_one_line(tiny, tiny_place_model, tmp_path, args, message):
    from nolo.model.place_model import PlaceModel, PlaceModelConfig, save_place_model

    root, _ = tiny
    nohead = tmp_path / "nohead.safetensors"
    save_place_model(PlaceModel(PlaceModelConfig(encoder="random", feature_dim=256, image_size=32, embed_dim=16, hidden=16,
                                                 free_space=False)), nohead)
    out = run_script("free_space.py", *[a.format(root=root, model=tiny_place_model, nohead=nohead) for a in args])
    assert_one_line_error(out, message)


def test_free_space_probe_prints_its_table(tiny, tiny_place_model):
    root, _ = tiny
    out = run_script("free_space.py", tiny_place_model, root, "--split", "train")
    assert out.returncode == 0, out.stderr
    assert "| truth \\ predicted | refused | 1-2 | 3-5 | 6+ |" in out.stdout and "ROC AUC refused" in out.stdout


def test_walk_coverage_measures_the_floor_near_the_walk():
    import numpy as np

    from nolo.simulator.navigation import NavigationGrid
    from tests.helpers.floor_plans import make_spec, room

    probe = load_probe("walk_coverage.py")
    grid = NavigationGrid(make_spec([room(0, 6, 0, 3)]))
    walk = np.array([[x, 1.5] for x in np.linspace(0.5, 2.5, 9)])  # along the middle of the room's left half
    field = probe.walk_distance(grid, walk)
    assert probe.at(field, grid, 1.5, 1.5) < 0.06  # on the walk
    assert abs(probe.at(field, grid, 1.5, 0.5) - 1.0) < 0.06  # 1 m to its side
    assert abs(probe.at(field, grid, 5.5, 1.5) - 3.0) < 0.06  # 3 m beyond its end
    share = (field[grid.navigable] <= probe.NEAR_METRES).mean()
    assert 0.3 < share < 0.6  # the left half and a metre beyond the walk's end, of a 6 m room
    with pytest.raises(ValueError, match="outside"):
        probe.walk_distance(grid, np.array([[50.0, 50.0]]))


def test_walk_coverage_refuses_a_results_folder_without_results(tiny, tmp_path):
    root, _ = tiny
    out = run_script("walk_coverage.py", root, "--results", tmp_path)
    assert_one_line_error(out, "has no results.jsonl")
    (tmp_path / "results.jsonl").write_text('{"episode_id": "x", "success": tru\n')
    assert_one_line_error(run_script("walk_coverage.py", root, "--results", tmp_path), "results.jsonl is damaged")


def _stop_dump(path, episodes):
    import json

    with open(path, "w") as f:
        for name, steps in episodes.items():
            for k, (inside, p_stop, goal_cos, *detect) in enumerate(steps):
                step = {"episode": name, "step": k, "mode": "navigate", "inside": inside, "p_stop": p_stop,
                        "p_near": p_stop, "goal_cos": goal_cos}
                f.write(json.dumps(step | ({"goal_detect": detect[0]} if detect else {})) + "\n")


def test_stop_rules_scores_each_rule_at_its_first_firing(tmp_path):
    probe = load_probe("stop_rules.py")
    dump = tmp_path / "nostop.jsonl"
    _stop_dump(dump, {
        # a look-alike on the way (high P(stop), low cosine), then the goal
        "a": [(False, 0.1, 0.1), (False, 0.9, 0.3), (True, 0.8, 0.7), (True, 0.95, 0.8)],
        # the goal reached, P(stop) never sure there
        "b": [(False, 0.2, 0.2), (True, 0.5, 0.7)],
        "c": [(False, 0.1, 0.1), (False, 0.2, 0.2)],  # never near the goal
    })
    episodes = probe.read_episodes(dump)
    assert probe.score(episodes, lambda s: probe.signal(s, "p_stop") >= 0.85) == (0, 1)  # the look-alike first
    both = lambda s: (probe.signal(s, "p_stop") >= 0.75) & (probe.signal(s, "goal_cos") >= 0.6)  # noqa: E731
    assert probe.score(episodes, both) == (1, 0)
    assert probe.score(episodes, lambda s: probe.signal(s, "goal_cos") >= 0.6) == (2, 0)
    out = run_script("stop_rules.py", dump, "--max-false", "0")
    assert out.returncode == 0, out.stderr
    assert "2 enter the success region" in out.stdout
    assert "| goal_cos >= 0.6 | 66.7% (2) | 0.0% (0) | 1.00 |" in out.stdout
    assert "whose p_stop stays below 0.7 there: 1 of 2" in out.stdout


def test_stop_rules_scores_the_goal_detector_on_views_in_a_row(tmp_path):
    probe = load_probe("stop_rules.py")
    dump = tmp_path / "detect.jsonl"
    _stop_dump(dump, {
        # one sure view of a look-alike passing by, then the goal, sure on two views in a row
        "a": [(False, 0.1, 0.1, 0.95), (False, 0.1, 0.1, 0.2), (True, 0.2, 0.5, 0.95), (True, 0.2, 0.5, 0.96)],
        "b": [(False, 0.1, 0.1, 0.1), (True, 0.3, 0.6, 0.6)],
    })
    episodes = probe.read_episodes(dump)
    assert probe.score(episodes, lambda s: probe.signal(s, "goal_detect") >= 0.9) == (0, 1)
    assert probe.score(episodes, lambda s: probe.in_a_row(probe.signal(s, "goal_detect") >= 0.9, 2)) == (1, 0)
    out = run_script("stop_rules.py", dump, "--max-false", "0", "--top", "1000")
    assert out.returncode == 0, out.stderr
    assert "| goal_detect >= 0.9 on 2 views in a row | 50.0% (1) | 0.0% (0) | 0.50 |" in out.stdout
    assert "whose goal_detect stays below 0.9 there: 1 of 2" in out.stdout


def test_stop_rules_scores_the_goal_object_head_with_its_cosine_gate(tmp_path):
    import json

    probe = load_probe("stop_rules.py")
    dump = tmp_path / "object.jsonl"
    # (inside, object_region, goal_cos): a look-alike the head is sure of once, at a low cosine;
    # then the goal, sure on two views in a row
    episodes = {"a": [(False, 0.9, 0.1), (False, 0.2, 0.2), (True, 0.8, 0.5), (True, 0.9, 0.6)],
                "b": [(False, 0.1, 0.1), (True, 0.6, 0.6)]}
    with open(dump, "w") as f:
        for name, steps in episodes.items():
            for k, (inside, region, cos) in enumerate(steps):
                f.write(json.dumps({"episode": name, "step": k, "mode": "navigate", "inside": inside, "p_stop": 0.1,
                                    "p_near": 0.1, "goal_cos": cos, "object_region": region}) + "\n")
    read = probe.read_episodes(dump)
    rules = dict(probe.rules(object_head=True))
    assert probe.score(read, rules["object_region >= 0.8"]) == (0, 1)  # the look-alike first
    assert probe.score(read, rules["object_region >= 0.8 and goal_cos >= 0.3"]) == (1, 0)
    assert probe.score(read, rules["object_region >= 0.75 on 2 views in a row"]) == (1, 0)
    out = run_script("stop_rules.py", dump, "--max-false", "0", "--top", "1000")
    assert out.returncode == 0, out.stderr
    assert "| object_region >= 0.5 and goal_cos >= 0.3 | 100.0% (2) | 0.0% (0) | 1.00 |" in out.stdout
    assert "whose object_region stays below 0.7 there: 1 of 2" in out.stdout


def test_stop_rules_refuses_a_dump_made_with_stop_on(tmp_path):
    import json

    dump = tmp_path / "withstop.jsonl"
    dump.write_text(json.dumps({"episode": "a", "step": 0, "mode": "stop", "inside": True, "p_stop": 0.9,
                                "p_near": 0.9, "goal_cos": 0.9}) + "\n")
    assert_one_line_error(run_script("stop_rules.py", dump), "make the dump with STOP off")
    dump.write_text("[1, 2]\n")
    assert_one_line_error(run_script("stop_rules.py", dump), "not a step record")


def test_goal_detectors_scores_each_rule_at_its_first_firing_and_pools_windows():
    import numpy as np

    probe = load_probe("goal_detectors.py")
    # a look-alike passing by (sure on one view), then the goal, sure on two views in a row
    a = (np.array([0.95, 0.2, 0.95, 0.96]), np.array([False, False, True, True]))
    b = (np.array([0.1, 0.6, 0.99]), np.array([False, True, True]))
    signals, insides = [a[0], b[0]], [a[1], b[1]]
    assert probe.first_fire(a[0], 0.9, 1) == 0 and probe.first_fire(a[0], 0.9, 2) == 3
    assert probe.score_rule(signals, insides, 0.9, 1) == (1, 1)
    assert probe.score_rule(signals, insides, 0.9, 2) == (1, 0)
    # a gate that allows the look-alike's step no STOP
    assert probe.score_rule(signals, insides, 0.9, 1, [a[1], b[1]]) == (2, 0)
    best = probe.best_rules(signals, insides)
    assert best[0] == (1, 0, 0.7, 2) and best[2] == (1, 1, 0.7, 1)
    maps = torch.arange(2 * 3 * 4 * 4, dtype=torch.float32).reshape(2, 3, 4, 4)
    whole, windows = probe.window_features(maps)
    assert whole.shape == (2, 3) and windows.shape == (2, 4, 3)
    assert torch.equal(windows[:, 0], maps[:, :, :3, :3].mean((2, 3)))
    assert torch.equal(windows[:, 3], maps[:, :, 1:, 1:].mean((2, 3)))


def test_goal_detectors_refuses_a_run_folder_that_was_never_recorded(tiny, tiny_place_model, tmp_path):
    root, _ = tiny
    out = run_script("goal_detectors.py", "score", tiny_place_model, root, tmp_path / "none")
    assert_one_line_error(out, "run folder not found")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / ".ep.123.npz").write_bytes(b"")  # a recording cut off while being written
    out = run_script("goal_detectors.py", "score", tiny_place_model, root, tmp_path / "empty")
    assert_one_line_error(out, "holds no recorded episodes")
    (tmp_path / "empty" / "a.npz").write_bytes(b"not a recording")
    out = run_script("goal_detectors.py", "score", tiny_place_model, root, tmp_path / "empty")
    assert_one_line_error(out, "not an episode recorded by `goal_detectors.py record`")
    (tmp_path / "file").write_text("x")
    out = run_script("goal_detectors.py", "record", tiny_place_model, root, tmp_path / "file")
    assert_one_line_error(out, "is a file, not a run folder")
    assert (tmp_path / "file").read_text() == "x"


def test_goal_object_cuts_the_middle_object_out_and_pastes_it_onto_other_views():
    import numpy as np

    probe = load_probe("goal_object.py")
    rng = np.random.default_rng(0)
    goal = rng.integers(90, 160, (96, 96, 3)).astype(np.uint8)  # a grey, noisy room
    goal[40:80, 35:60] = (220, 20, 20)  # a red box in the middle, standing low
    mask = probe.object_mask(goal)
    box = np.zeros((96, 96), bool)
    box[40:80, 35:60] = True
    assert mask[box].mean() > 0.9 and mask[~box].mean() < 0.05
    backgrounds = np.full((3, 64, 64, 3), 30, np.uint8)  # another size than the goal image
    views = probe.pasted_views(goal, mask, backgrounds, 8, seed=1)
    assert views.shape == (8, 96, 96, 3)
    assert np.array_equal(views, probe.pasted_views(goal, mask, backgrounds, 8, seed=1))
    red = (views[..., 0] > 150) & (views[..., 1] < 80)
    for view, r in zip(views, red, strict=True):
        assert 0.02 < r.mean() < 0.3  # the box, somewhere, scaled; the rest is the background
        assert (view[~r] <= 60).mean() > 0.95
    assert len(probe.pasted_views(goal, np.zeros((96, 96), np.float32), backgrounds, 4)) == 0
    # the descriptor averages the cells the mask covers: here the one cell of a 2 x 2 map
    fmap = torch.arange(2 * 2 * 2, dtype=torch.float32).reshape(2, 2, 2)
    corner = np.zeros((8, 8), np.float32)
    corner[:4, 4:] = 1
    d = probe.object_descriptor(fmap, corner, torch.zeros(2))
    assert torch.allclose(d, torch.nn.functional.normalize(fmap[:, 0, 1], dim=0))


def test_goal_object_refuses_a_missing_run_folder(tiny, tiny_place_model, tmp_path):
    root, _ = tiny
    out = run_script("goal_object.py", "stop", tiny_place_model, root)
    assert_one_line_error(out, "`stop` needs RUN_DIR")
    out = run_script("goal_object.py", "stop", tiny_place_model, root, tmp_path / "none")
    assert_one_line_error(out, "run folder not found")
    (tmp_path / "empty").mkdir()
    out = run_script("goal_object.py", "stop", tiny_place_model, root, tmp_path / "empty")
    assert_one_line_error(out, "holds no recorded episodes")
    out = run_script("goal_object.py", "localise", tmp_path / "none.safetensors", root)
    assert_one_line_error(out, "place model not found")


def test_oracle_localisation_counts_escapes_that_follow_one_within_the_window():
    probe = load_probe("oracle_localisation.py")
    modes = ["navigate"] * 3 + ["escape"] * 4 + ["navigate"] * 5 + ["escape"] * 2 + ["navigate"] * 30 + ["escape"]
    assert probe.count_escapes(modes, window=24) == (3, 1)  # 6 steps after the first: chained; 31 after: not
    assert probe.count_escapes(modes, window=5) == (3, 0)
    assert probe.count_escapes(["navigate"] * 10, window=24) == (0, 0)
