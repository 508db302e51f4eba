"""`nolo benchmark` end to end on two tiny collected scenes: labels, seeds, resume, tables."""

import json
from pathlib import Path

import pytest

from nolo.benchmark import METHODS, BenchmarkConfig, method_specs, run_benchmark, run_dir, slug
from tests.helpers.tiny_runs import TINY_OVERRIDES


@pytest.fixture(scope="module")
def two_scenes(sim, tmp_path_factory):
    from nolo.data.collect import CollectConfig, collect_scene
    from nolo.simulator.scenes import generate_scene

    root = tmp_path_factory.mktemp("benchds")
    cfg = CollectConfig(num_frames=120, rollouts=1, goal_views=2, episodes_per_goal=2)
    collect_scene(sim, generate_scene("apartments", 1, 1), root, cfg)  # train split
    collect_scene(sim, generate_scene("apartments", 1, 5), root, cfg)  # unseen layout
    return root


def test_slug():
    assert slug("NOLO (oracle labels)") == "nolo-oracle-labels" and slug("NOLO(M)") == "nolo-m"


def test_nolo_c_is_nolos_runs_without_the_video_and_the_retrained_one_says_so(tmp_path):
    assert METHODS[:3] == ("NOLO", "NOLO-C", "NOLO-C (retrained)") and BenchmarkConfig().methods == METHODS
    cfg = BenchmarkConfig(methods=("NOLO-C",), seeds=(0, 1), ablation_seeds=(0,))
    cfg.validate()
    assert cfg.trained_methods() == ["NOLO"] and cfg.seeds_of("NOLO-C") == (0, 1)  # nothing of its own to train
    specs = method_specs(tmp_path, cfg, "apartments", "NOLO-C")
    assert [s["run_dir"] for s in specs] == [str(run_dir(tmp_path, "apartments", "NOLO", s)) for s in (0, 1)]
    assert all(s["use_context"] is False for s in specs)
    retrained = method_specs(tmp_path, cfg, "apartments", "NOLO-C (retrained)")
    assert [s["run_dir"] for s in retrained] == [str(tmp_path / "runs" / "apartments" / "nolo-c" / "s0")]  # its old folder
    assert "use_context" not in retrained[0]


def test_nolo_h_is_one_place_model_per_seed(tmp_path):
    from nolo.benchmark import NAVIGATORS, place_model_path

    assert "NOLO-H" in NAVIGATORS and "NOLO-H" in METHODS
    cfg = BenchmarkConfig(methods=("NOLO-H",), seeds=(0, 2))
    cfg.validate()
    specs = method_specs(tmp_path, cfg, "apartments", "NOLO-H")
    assert [s["kind"] for s in specs] == ["hierarchical", "hierarchical"]
    assert [s["place_model"] for s in specs] == [str(place_model_path(tmp_path, 0)), str(place_model_path(tmp_path, 2))]
    assert [s["seed"] for s in specs] == [0, 2]
    assert cfg.trained_methods() == []  # no VN-Bert run is trained for it


def test_unknown_names_are_refused():
    with pytest.raises(ValueError, match="unknown method"):
        BenchmarkConfig(methods=("NOLO-X",)).validate()
    with pytest.raises(ValueError, match="unknown family"):
        BenchmarkConfig(families=("castles",)).validate()
    with pytest.raises(ValueError, match="unknown test split"):
        BenchmarkConfig(splits=("unseen_room",)).validate()  # needs the family: apartments/unseen_room
    with pytest.raises(ValueError, match="expected key=value"):
        BenchmarkConfig(policy_args="stop_threshold").validate()
    with pytest.raises(ValueError, match="cannot set run_dir"):
        BenchmarkConfig(policy_args="run_dir=elsewhere").validate()
    with pytest.raises(ValueError, match="unknown policy_args stop_treshold"):
        BenchmarkConfig(policy_args="stop_treshold=1.0").validate()
    assert BenchmarkConfig(policy_args="stop_threshold=1.0, beta=0.3").policy_kwargs() == {"stop_threshold": 1.0, "beta": 0.3}


def test_benchmark_trains_every_seed_evaluates_and_resumes(sim, two_scenes, tmp_path):
    cfg = BenchmarkConfig(
        families=("apartments",), methods=("NOLO", "NOLO-C", "NOLO(M)"), baselines=("Random",), seeds=(0, 1), ablation_seeds=(0,),
        train_overrides=TINY_OVERRIDES + " train.steps=2 train.checkpoint_every=2",
        splits=("apartments/unseen_layout",), protocol="random", max_steps=8, max_episodes=1, cross_domain=False,
        workers=1, train_jobs=2, policy_args="stop_threshold=1.0",
    )
    out = tmp_path / "bench"
    logs = []
    result = run_benchmark(two_scenes, out, cfg, log=logs.append, sim=sim)
    for method, seeds in (("NOLO", (0, 1)), ("NOLO(M)", (0,))):
        for seed in seeds:
            assert (run_dir(out, "apartments", method, seed) / "checkpoint" / "model.safetensors").is_file()
    assert not run_dir(out, "apartments", "NOLO(M)", 1).exists()
    assert (two_scenes / "apartments-t01-l1" / "labels" / "matching.json").is_file()  # NOLO(M)'s labels were made
    text = Path(result["markdown"]).read_text()
    assert "NOLO(M)" in text and "Random" in text and "comparison" in text and "stop_threshold=1.0" in text
    records = [json.loads(line) for line in (out / "results" / "apartments" / "results.jsonl").read_text().splitlines()]
    assert {r["spec"].get("stop_threshold") for r in records if r["method"] != "Random"} == {1.0}
    assert {r.get("stop_threshold") for r in records if r["method"] != "Random"} == {1.0}  # the threshold in force
    assert {r["spec"]["run_dir"] for r in records if r["method"] == "NOLO-C"} == {
        str(run_dir(out, "apartments", "NOLO", s)) for s in (0, 1)}  # NOLO's runs, without the video
    assert all(r["spec"]["use_context"] is False for r in records if r["method"] == "NOLO-C")
    # NOLO x 2 seeds + NOLO-C x 2 seeds + NOLO(M) x 1 seed + random, 1 episode each
    assert result["results"]["apartments"]["episodes"] == 6
    assert any("3 runs, 2 at a time" in m for m in logs)
    # a second call trains and runs nothing again
    before = (out / "results" / "apartments" / "results.jsonl").read_text()
    run_benchmark(two_scenes, out, cfg, log=logs.append, sim=sim)
    assert (out / "results" / "apartments" / "results.jsonl").read_text() == before
