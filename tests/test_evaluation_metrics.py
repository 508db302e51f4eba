"""SR / SPL / TL / NE on hand-made episodes and their aggregation per scene, split and seed."""

import math

import pytest

from nolo.evaluation.metrics import aggregate, episode_metrics, over_seeds, path_length, per_scene, spl


def test_path_length_sums_moves():
    assert path_length([[0, 0, 0], [0.25, 0, 0], [0.25, 0, 1.0], [0.25, 0.25, 1.0]]) == pytest.approx(0.5)
    assert path_length([[1.0, 2.0]]) == 0.0
    with pytest.raises(ValueError, match="path points"):
        path_length([1.0, 2.0])


def test_spl_of_shortest_longer_and_failed_paths():
    assert spl(True, 3.0, 3.0) == 1.0  # the shortest path
    assert spl(True, 3.0, 6.0) == pytest.approx(0.5)  # twice as long
    assert spl(True, 3.0, 2.9) == 1.0  # grid discretisation: a path a bit shorter than l is still 1
    assert spl(False, 3.0, 3.0) == 0.0  # failed episodes score 0 however short
    assert spl(True, 0.0, 0.0) == 1.0
    with pytest.raises(ValueError, match="shortest path length"):
        spl(True, math.inf, 1.0)
    with pytest.raises(ValueError, match="path length"):
        spl(True, 1.0, -1.0)


def test_episode_metrics():
    m = episode_metrics(True, 2.5, 5.0, 37, 0.0)
    assert m.as_dict() == {"sr": 1.0, "spl": 0.5, "tl": 37.0, "ne": 0.0}
    f = episode_metrics(False, 2.5, 1.0, 500, 1.75)
    assert (f.sr, f.spl, f.tl, f.ne) == (0.0, 0.0, 500.0, 1.75)
    with pytest.raises(ValueError, match="steps"):
        episode_metrics(True, 1.0, 1.0, -1, 0.0)
    with pytest.raises(ValueError, match="final geodesic"):
        episode_metrics(True, 1.0, 1.0, 3, math.nan)


def rec(method, seed, split, scene, sr, spl_, tl, ne):
    return {"method": method, "seed": seed, "split": split, "scene_id": scene, "sr": sr, "spl": spl_, "tl": tl, "ne": ne}


def test_split_mean_is_a_mean_of_scene_means():
    records = [
        # scene a: 3 episodes, SR 2/3; scene b: 1 episode, SR 0 -> split SR (2/3 + 0) / 2, not 2/4
        rec("m", 0, "s", "a", 1, 1.0, 10, 0.0), rec("m", 0, "s", "a", 1, 0.5, 20, 0.5), rec("m", 0, "s", "a", 0, 0, 30, 3.0),
        rec("m", 0, "s", "b", 0, 0, 40, 2.0),
    ]
    row = aggregate(records)[("m", 0, "s")]
    assert row["sr"] == pytest.approx((2 / 3 + 0) / 2)
    assert row["spl"] == pytest.approx((0.5 + 0) / 2)
    assert row["tl"] == pytest.approx((20 + 40) / 2)
    assert row["ne"] == pytest.approx((3.5 / 3 + 2.0) / 2)
    assert row["episodes"] == 4 and row["scenes"] == 2
    scenes = per_scene(records)
    assert scenes[("m", 0, "s", "a")]["sr"] == pytest.approx(2 / 3) and scenes[("m", 0, "s", "b")]["episodes"] == 1


def test_mean_and_std_over_seeds():
    records = [rec("m", 0, "s", "a", 1, 0.4, 10, 1.0), rec("m", 1, "s", "a", 0, 0.0, 30, 3.0),
               rec("r", 0, "s", "a", 0, 0.0, 50, 5.0)]
    rows = over_seeds(aggregate(records))
    m = rows[("m", "s")]
    assert m["sr"] == pytest.approx(0.5) and m["sr_std"] == pytest.approx(0.5)
    assert m["tl"] == pytest.approx(20) and m["tl_std"] == pytest.approx(10)
    assert m["seeds"] == 2 and m["episodes"] == 2
    assert rows[("r", "s")]["sr_std"] == 0.0 and rows[("r", "s")]["seeds"] == 1


def test_records_missing_a_metric_are_refused():
    with pytest.raises(ValueError, match="lacks spl"):
        aggregate([{"method": "m", "seed": 0, "split": "s", "scene_id": "a", "sr": 1, "tl": 3, "ne": 0, "episode_id": "e1"}])


def test_parse_methods_for_the_command_line(tmp_path):
    from nolo.evaluation import parse_methods

    got = parse_methods(["random=random", "nolo=nolo:run_dir=runs/s0,epsilon=0.9", "nolo=nolo:run_dir=runs/s1,labels=pixels",
                         "topo=topological:stop_at_goal=false,loop_threshold=0.95"])
    assert got == {
        "random": [{"kind": "random"}],
        "nolo": [{"kind": "nolo", "run_dir": "runs/s0", "epsilon": 0.9}, {"kind": "nolo", "run_dir": "runs/s1", "labels": "pixels"}],
        "topo": [{"kind": "topological", "stop_at_goal": False, "loop_threshold": 0.95}],
    }
    f = tmp_path / "methods.json"
    f.write_text('{"gpt": {"kind": "lmm", "model": "gpt-4o"}, "r": [{"kind": "random", "seed": 0}, {"kind": "random", "seed": 1}]}')
    assert parse_methods([str(f)]) == {"gpt": [{"kind": "lmm", "model": "gpt-4o"}], "r": [{"kind": "random", "seed": 0}, {"kind": "random", "seed": 1}]}
    for bad, msg in ((["nolo"], "expected NAME=KIND"), (["n=nolo:run_dir"], "expected key=value"), ([], "no method"),
                     ([str(tmp_path / "none.json")], "not found")):
        with pytest.raises(ValueError, match=msg):
            parse_methods(bad)


def test_policies_from_specs_including_imported_factories():
    from nolo.evaluation.policies import RandomPolicy, labels_for, make_policy

    p = make_policy({"kind": "import", "factory": "nolo.evaluation.policies:RandomPolicy", "seed": 4})
    assert isinstance(p, RandomPolicy) and p.seed == 4 and labels_for({"kind": "import", "factory": "x:y"}) is None
    p.reset(seed=1)
    a = [p.act() for _ in range(50)]
    p.reset(seed=1)
    assert [p.act() for _ in range(50)] == a and set(a) == {0, 1, 2}  # seeded, uniform over movements, no STOP
    for spec, msg in (({"kind": "import", "factory": "nolo.nothing_here:X"}, "cannot import"),
                      ({"kind": "import", "factory": "nolo.evaluation.policies:Nope"}, "not found"),
                      ({"kind": "import", "factory": "RandomPolicy"}, "package.module:callable"),
                      ({"kind": "teleport"}, "unknown policy kind"), ("random", "must be a dict")):
        with pytest.raises(ValueError, match=msg):
            make_policy(spec)
    assert labels_for({"kind": "topological"}) == "dis" and labels_for({"kind": "topological", "labels": "pixels"}) is None


def test_max_episodes_spreads_over_goal_objects():
    from nolo.evaluation.runner import spread_subset

    episodes = [f"o{o}-r{k}" for o in range(9) for k in range(10)]  # ordered by goal object
    picked = spread_subset(episodes, 9)
    assert len(picked) == 9 and len({e.split("-")[0] for e in picked}) == 9
    assert spread_subset(episodes, None) == episodes and spread_subset(episodes[:3], 5) == episodes[:3]


def test_held_out_episodes_are_as_many_others_spread_over_the_goal_objects():
    from nolo.evaluation.scheduling import held_out_subset, pick_episodes, spread_subset

    episodes = [f"o{o}-r{k}" for o in range(9) for k in range(10)]  # ordered by goal object
    for n in (1, 3, 9, 45):
        held = held_out_subset(episodes, n)
        assert len(held) == n and not set(held) & set(spread_subset(episodes, n))
        assert held == sorted(held, key=episodes.index)
    assert len({e.split("-")[0] for e in held_out_subset(episodes, 9)}) == 9
    assert held_out_subset(episodes[:4], 3) == [episodes[1]]  # only one is left
    assert held_out_subset(episodes, 90) == []
    assert pick_episodes(episodes, 3) == spread_subset(episodes, 3)
    with pytest.raises(ValueError, match="held_out needs max_episodes"):
        pick_episodes(episodes, None, held_out=True)
