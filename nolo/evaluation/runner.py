"""Run policies on a dataset's evaluation episodes in the simulator; stream results to JSONL.

The pieces live in their own modules: the episode loop and its measures
(nolo.evaluation.episode), the results store (nolo.evaluation.results), tasks, worker
processes and their caches (nolo.evaluation.scheduling), method specs
(nolo.evaluation.methods). This module gathers their names for the code that imports them
from here.
"""

from nolo.data.dataset import PROTOCOLS
from nolo.evaluation.episode import MAX_STEPS, SUCCESS_MODES, RunConfig, episode_seed, reset_policy, run_episode
from nolo.evaluation.methods import make_policy_check, normalise_methods
from nolo.evaluation.results import append_result, read_results, repair_results, result_key
from nolo.evaluation.scheduling import _state, check_simulator, plan_tasks, run_chunk, run_evaluation, spread_subset

__all__ = [
    "MAX_STEPS", "PROTOCOLS", "SUCCESS_MODES", "RunConfig", "_state", "append_result", "check_simulator", "episode_seed",
    "make_policy_check", "normalise_methods", "plan_tasks", "read_results", "repair_results", "reset_policy",
    "result_key", "run_chunk", "run_episode", "run_evaluation", "spread_subset",
]
