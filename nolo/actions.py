"""The action space shared by every stage: primitive actions and semantic actions.

Primitive actions are what the simulator (or a robot) executes. Their integer codes are
fixed and used in every file the project writes:

    0 MOVE_FORWARD   1 TURN_LEFT   2 TURN_RIGHT   3 STOP

Semantic actions (paper appendix "Semantic Actions") are what the policy predicts: a
movement action together with how many times it repeats, capped at 3. For the j-th
remaining step of a run of identical movement actions (j = run length still to go,
including the current step) the class is

    class = action * 3 + min(j, 3) - 1          (9 classes, 0..8)

and class k executes primitive action k // 3 for k % 3 + 1 steps. STOP is not a
semantic class: the termination head decides it.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class Action(IntEnum):
    MOVE_FORWARD = 0
    TURN_LEFT = 1
    TURN_RIGHT = 2
    STOP = 3


MOVEMENT_ACTIONS = (Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT)
MAX_REPEAT = 3
NUM_SEMANTIC_ACTIONS = len(MOVEMENT_ACTIONS) * MAX_REPEAT

ACTION_NAMES = {a.value: a.name for a in Action}


def to_semantic(actions: np.ndarray) -> np.ndarray:
    """Map a sequence of primitive movement actions to semantic classes.

    `actions` is a 1-D integer array of MOVE_FORWARD / TURN_LEFT / TURN_RIGHT codes.
    Each element gets the class of (its action, identical actions remaining in its run).
    """
    actions = np.asarray(actions)
    if actions.ndim != 1:
        raise ValueError(f"actions must be 1-D, got shape {actions.shape}")
    if actions.size and (actions.min() < 0 or actions.max() > Action.TURN_RIGHT):
        raise ValueError("semantic actions are defined for MOVE_FORWARD/TURN_LEFT/TURN_RIGHT only")
    remaining = np.ones(len(actions), dtype=np.int64)
    for t in range(len(actions) - 2, -1, -1):
        if actions[t] == actions[t + 1]:
            remaining[t] = remaining[t + 1] + 1
    return actions.astype(np.int64) * MAX_REPEAT + np.minimum(remaining, MAX_REPEAT) - 1


def from_semantic(semantic_class: int) -> tuple[Action, int]:
    """Return (primitive action, repeat count) that semantic class `k` executes."""
    k = int(semantic_class)
    if not 0 <= k < NUM_SEMANTIC_ACTIONS:
        raise ValueError(f"semantic class must be in 0..{NUM_SEMANTIC_ACTIONS - 1}, got {k}")
    return Action(k // MAX_REPEAT), k % MAX_REPEAT + 1


def expand_semantic(classes: np.ndarray) -> np.ndarray:
    """Execute semantic classes one after another: the primitive action sequence they yield."""
    out: list[int] = []
    for k in np.asarray(classes).tolist():
        action, repeat = from_semantic(k)
        out.extend([int(action)] * repeat)
    return np.asarray(out, dtype=np.int64)


def decode_semantic(per_step_classes: np.ndarray) -> np.ndarray:
    """Invert `to_semantic`: read per-step classes the way a policy executes them.

    At step t the class says (action, r); the action is executed r times and reading
    resumes at step t + r. `decode_semantic(to_semantic(a))` equals `a`.
    """
    classes = np.asarray(per_step_classes)
    out: list[int] = []
    t = 0
    while t < len(classes):
        action, repeat = from_semantic(classes[t])
        repeat = min(repeat, len(classes) - t)
        out.extend([int(action)] * repeat)
        t += repeat
    return np.asarray(out, dtype=np.int64)
