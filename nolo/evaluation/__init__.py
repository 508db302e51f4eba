"""Evaluation: SR / SPL / TL / NE of policies on a dataset's episodes, baselines, reports.

    from nolo.evaluation import evaluate
    evaluate("data/apartments", {"random": {"kind": "random"}, "nolo": {"kind": "nolo", "run_dir": "runs/nolo"}},
             "results/apartments", workers=2)

See docs/evaluation.md.
"""

from nolo.evaluation.api import evaluate, parse_methods, select_scenes
from nolo.evaluation.metrics import aggregate, episode_metrics, over_seeds, path_length, spl
from nolo.evaluation.policies import EpisodePolicy, RandomPolicy, make_policy
from nolo.evaluation.report import write_report
from nolo.evaluation.runner import RunConfig, read_results, run_episode, run_evaluation

__all__ = [
    "EpisodePolicy", "RandomPolicy", "RunConfig", "aggregate", "episode_metrics", "evaluate", "make_policy", "over_seeds", "parse_methods",
    "path_length", "read_results", "run_episode", "run_evaluation", "select_scenes", "spl", "write_report",
]
