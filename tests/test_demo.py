"""The main job (`nolo demo`), every stage, on a tiny configuration: two scenes, short videos."""

import json

import pytest

from nolo.demo import DemoConfig, run_demo

pytestmark = pytest.mark.slow


def test_the_demo_runs_every_stage_and_evaluates_every_method_on_the_same_episodes(tmp_path):
    cfg = DemoConfig(resolution=64, num_frames=120, train_scenes=("apartments-t01-l1",), test_scenes=("apartments-t13-l1",),
                     train_steps=2, place_steps=20, episodes_per_scene=2, max_steps=20, workers=1)
    lines = []
    result = run_demo(tmp_path / "demo", cfg, log=lines.append)
    assert (tmp_path / "demo" / "results" / "index.html").is_file() and any("5/5 report" in m for m in lines)
    rows = [json.loads(line) for line in (tmp_path / "demo" / "results" / "results.jsonl").read_text().splitlines()]
    episodes = {m: sorted(r["episode_id"] for r in rows if r["method"] == m) for m in ("NOLO-H", "NOLO", "NOLO-C", "Random")}
    assert len(episodes["NOLO-H"]) == 2 and all(e == episodes["NOLO-H"] for e in episodes.values())
    assert all(0 < r["tl"] <= 20 for r in rows)
    # a second run resumes: every stage finds its output and nothing is trained again
    again = []
    run_demo(tmp_path / "demo", cfg, log=again.append)
    assert result["place_model"].endswith("place.safetensors") and not any("NOLO-H's place model:" in m for m in again)
