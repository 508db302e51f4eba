"""`evaluate`: run methods on a dataset's test episodes and write the results folder."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from nolo.data.dataset import Dataset
from nolo.evaluation.methods import normalise_methods
from nolo.evaluation.methods import parse_methods as parse_methods  # re-exported: nolo.evaluation imports it from here
from nolo.evaluation.report import write_report
from nolo.evaluation.runner import MAX_STEPS, PROTOCOLS, RunConfig, read_results, run_evaluation
from nolo.evaluation.scheduling import pick_episodes
from nolo.fileio import write_json
from nolo.simulator.scenes import TEST_SPLITS as SCENE_TEST_SPLITS

# every family's held-out splits, in order (apartments: unseen_layout, unseen_room; buildings: test)
TEST_SPLITS = tuple(dict.fromkeys(split for splits in SCENE_TEST_SPLITS.values() for split in splits))


def select_scenes(dataset_root, splits=None, scene_ids=None) -> list[str]:
    """Scene ids to evaluate: explicit ids, or every scene of the given splits (default: the
    test splits unseen_layout, unseen_room, test). A split may be "family/split"."""
    ds = Dataset(dataset_root)
    available = ds.scene_ids()
    if scene_ids:
        unknown = [s for s in scene_ids if s not in available]
        if unknown:
            raise ValueError(f"scenes not in {dataset_root}: {', '.join(unknown)}")
        return list(scene_ids)
    wanted = list(splits) if splits else list(TEST_SPLITS)
    out = []
    for s in wanted:
        family, _, split = s.rpartition("/")
        found = ds.scene_ids(family=family or None, split=split)
        if not found and splits:
            raise ValueError(f"no scene of split {s!r} in {dataset_root}")
        out += [x for x in found if x not in out]
    if not out:
        raise ValueError(f"no scene of the splits {', '.join(wanted)} in {dataset_root}: pass splits= or scene_ids=")
    return out


def _warn_policies_that_never_stop(methods: dict[str, Any]) -> None:
    """Under the Habitat rule only a STOP succeeds; a NOLO run left to its own threshold may never stop."""
    import warnings

    from nolo.serving.policy import default_stop_threshold
    from nolo.training.checkpoint import read_config

    for name, specs in methods.items():
        for spec in specs if isinstance(specs, list) else [specs]:
            if isinstance(spec, dict) and spec.get("kind") == "nolo" and spec.get("stop_threshold") is None \
                    and Path(spec.get("run_dir", ""), "config.json").is_file() \
                    and default_stop_threshold(read_config(spec["run_dir"])) >= 1.0:
                warnings.warn(f"method {name!r}: success='stop' needs a STOP, but {spec['run_dir']} was trained on samples "
                              "of one length, so its policy never stops by default; pass stop_threshold (e.g. 0.5)",
                              stacklevel=3)
            elif isinstance(spec, dict) and spec.get("kind") == "hierarchical" and "stop_threshold" not in spec \
                    and "stop_cosine" not in spec:
                warnings.warn(f"method {name!r}: success='stop' needs a STOP, and NOLO-H never stops by default; "
                              "pass stop_threshold=0.7,stop_cosine=0.65", stacklevel=3)


def evaluate(
    dataset_root: str | os.PathLike,
    methods: dict[str, Any],
    out_dir: str | os.PathLike,
    splits: list[str] | None = None,
    scene_ids: list[str] | None = None,
    protocol: str = "both",
    success: str = "visible",
    max_steps: int = MAX_STEPS,
    workers: int = 1,
    max_episodes: int | None = None,
    chunk_size: int | None = None,
    batch: int = 8,
    held_out: bool = False,
    maps: int = 6,
    videos: int = 1,
    show_progress: bool = True,
    sim=None,
) -> dict[str, Any]:
    """Evaluate `methods` and write `<out_dir>/results.jsonl` (resumable) and the report.

    methods: {name: spec or [spec per training seed]}, spec = {"kind": "random" | "nolo" |
    "topological" | "lmm", ...constructor arguments, optional "labels": context label source}.
    Example: {"random": {"kind": "random"}, "nolo": [{"kind": "nolo", "run_dir": "runs/s0"},
    {"kind": "nolo", "run_dir": "runs/s1"}], "topological": {"kind": "topological"}}.
    protocol: "random", "trajectory" or "both". success: "visible" (paper) or "stop".
    Everything is checked before the results folder is made (nolo/validation.py): a name given
    twice names seeds of one method, and a results folder holding another method under one of
    these names is refused; the report shows only the (method, seed) pairs of this call.
    batch: episodes of one scene each worker steps together, networks batched, for policies
        that can (NOLO-H); the results are those of one at a time (1).
    held_out: with max_episodes N, N other episodes per scene and protocol, none of the N that
        are evaluated without it (nolo.evaluation.scheduling.held_out_subset): choose options
        on these and report the others. The report shows only the episodes of this call.
    maps, videos: sample episodes drawn on the floor plan, and shown as a video, per setting.
    Returns {"results": path, "index": path, "episodes": n, "scenes": [...]}.
    """
    from nolo.validation import check_evaluation, check_int, check_output_dir, method_seeds

    check_int("max_steps", max_steps, 1)
    check_int("max_episodes", max_episodes, 1)
    check_int("workers", workers, 1)
    check_int("batch", batch, 1)
    check_int("maps", maps, 0)
    check_int("videos", videos, 0)
    if held_out and max_episodes is None:
        raise ValueError("held_out needs max_episodes N: with every episode evaluated none is held out")
    check_output_dir(out_dir, "results folder")
    methods = normalise_methods(methods)
    if protocol == "both":
        protocols = PROTOCOLS
    elif protocol in PROTOCOLS:
        protocols = (protocol,)
    else:
        raise ValueError(f"unknown protocol {protocol!r}; choose from random, trajectory, both")
    scenes = select_scenes(dataset_root, splits, scene_ids)
    check_evaluation(methods, dataset_root, scenes, Path(out_dir) / "results.jsonl")
    if success == "stop":
        _warn_policies_that_never_stop(methods)
    out_dir = Path(out_dir)
    results = out_dir / "results.jsonl"
    cfg = RunConfig(max_steps=max_steps, success=success, batch=batch)
    created = not out_dir.exists()
    try:
        run_evaluation(dataset_root, methods, results, scenes, protocols, cfg, workers=workers, chunk_size=chunk_size,
                       max_episodes=max_episodes, show_progress=show_progress, sim=sim, held_out=held_out)
    except BaseException:
        # a policy that cannot be built (a bad option value) fails in the workers: leave no empty folder behind
        if created and out_dir.is_dir() and not any(out_dir.iterdir()):
            out_dir.rmdir()
        raise
    # report only what this call asked for: the file may hold other methods / settings too
    runs = method_seeds(methods)
    ds = Dataset(dataset_root)
    episodes = {(sid, p, e.episode_id) for sid in scenes for p in protocols
                for e in pick_episodes(ds.scene(sid).episodes(p), max_episodes, held_out)}
    records = [r for r in read_results(results)
               if (r["method"], int(r["seed"])) in runs and (r["scene_id"], r["protocol"], r["episode_id"]) in episodes
               and r["success_mode"] == success and int(r["max_steps"]) == int(max_steps)]
    index = write_report(records, out_dir, dataset_root=dataset_root, maps=maps, videos=videos)
    # what this report was made from, beside it
    write_json(out_dir / "evaluation.json", {
        "dataset_root": str(dataset_root), "methods": normalise_methods(methods), "scenes": scenes,
        "protocols": list(protocols), "success": success, "max_steps": int(max_steps), "max_episodes": max_episodes,
        "held_out": bool(held_out), "episodes": len(records),
    })
    return {"results": str(results), "index": str(index), "episodes": len(records), "scenes": scenes}
