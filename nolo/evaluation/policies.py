"""The episode protocol the evaluation runner drives (EpisodePolicy), the random baseline, and
the registry that builds any method from a JSON-able spec (so worker processes can rebuild it).
A trained run is kind "nolo": nolo.serving.policy.NoloPolicy, the same class a robot serves.

    policy.reset(context_frames, goal_image, context_actions=None, seed=None)   # per episode
    action = policy.act(observation_frame)                                    # primitive code

The minimal protocol is reset(context_frames, goal_image): the runner passes the keyword
arguments only to policies whose reset accepts them. `context_actions` are the context video's primitive action labels (pseudo labels, or the
ground truth for an oracle); `seed` makes every random draw of an episode reproducible no
matter which worker runs it.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from nolo.actions import MOVEMENT_ACTIONS


@runtime_checkable
class EpisodePolicy(Protocol):
    """What every evaluated method implements: NoloPolicy, RandomPolicy, the baselines."""

    def reset(self, context_frames, goal_image, context_actions=None, seed: int | None = None) -> None: ...

    def act(self, observation) -> int: ...


class RandomPolicy:
    """The paper's random baseline: MoveForward / TurnLeft / TurnRight uniformly, never STOP."""

    name = "random"
    needs_labels = False

    def __init__(self, seed: int = 0):
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)

    def reset(self, context_frames=None, goal_image=None, context_actions=None, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(self.seed if seed is None else [self.seed, int(seed)])

    def act(self, observation=None) -> int:
        return int(MOVEMENT_ACTIONS[int(self.rng.integers(len(MOVEMENT_ACTIONS)))])


POLICY_KINDS = ("random", "nolo", "hierarchical", "topological", "lmm", "import")


def _import_factory(path: str):
    import importlib

    module, _, attr = str(path).partition(":")
    if not module or not attr:
        raise ValueError(f"factory must be 'package.module:callable', got {path!r}")
    try:
        obj = importlib.import_module(module)
    except ImportError as exc:
        raise ValueError(f"cannot import policy factory module {module!r}: {exc}") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"policy factory {path!r} not found")
        obj = getattr(obj, part)
    return obj


def make_policy(spec: dict[str, Any]):
    """Build a policy from {"kind": ..., **constructor arguments}.

    kinds: random (seed), nolo (NoloPolicy: run_dir, beta, epsilon, stop_threshold, seed,
    label_backend, device, rank_by, unstick, update_every_frame, use_context=false for NOLO-C
    as the paper evaluates it, state_reset_every), topological (see TopologicalPolicy), lmm (see LMMPolicy: endpoint, model, api_key),
    import (factory="package.module:callable" plus its keyword arguments: any policy class or
    function importable in a worker process).
    The key "labels" (which context labels the runner passes) is not a constructor argument.
    """
    if not isinstance(spec, dict) or "kind" not in spec:
        raise ValueError(f"a method spec must be a dict with a 'kind' ({', '.join(POLICY_KINDS)}), got {spec!r}")
    kwargs = {k: v for k, v in spec.items() if k not in ("kind", "labels")}
    kind = spec["kind"]
    try:
        if kind == "random":
            return RandomPolicy(**kwargs)
        if kind == "nolo":
            from nolo.serving.policy import NoloPolicy

            return NoloPolicy(**kwargs)
        if kind == "hierarchical":
            from nolo.navigation import HierarchicalNavigator

            return HierarchicalNavigator(**kwargs)
        if kind == "topological":
            from nolo.evaluation.baselines import TopologicalPolicy

            return TopologicalPolicy(**kwargs)
        if kind == "lmm":
            from nolo.evaluation.lmm import LMMPolicy

            return LMMPolicy(**kwargs)
        if kind == "import":
            factory = _import_factory(kwargs.pop("factory", ""))
            return factory(**kwargs)
    except TypeError as exc:  # an unknown or missing argument: name it in one line
        raise ValueError(f"bad arguments for a {kind!r} policy: {exc}") from None
    raise ValueError(f"unknown policy kind {kind!r}; choose from {', '.join(POLICY_KINDS)}")


def labels_for(spec: dict[str, Any]) -> str | None:
    """Which context labels the runner passes to the method: spec["labels"], else the trained
    run's own label source for nolo, else "dis" pseudo labels; None for policies that need none.
    "pixels" passes none either: the policy labels the video from its pixels itself (as a
    deployed robot would), once per scene and worker."""
    if spec.get("labels") == "pixels":
        return None
    if spec.get("labels"):
        return str(spec["labels"])
    kind = spec.get("kind")
    if kind == "random":
        return None
    if kind == "nolo":
        from nolo.training.checkpoint import read_config

        return read_config(spec["run_dir"]).train.labels
    if kind in ("lmm", "import"):
        return None
    return "dis"
