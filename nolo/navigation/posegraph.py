"""Take the drift out of a video's pseudo-odometry with its loop closures.

A wrong pseudo label (a turn read as MoveForward, or the other way) turns every later pose by
a turn: measured on the apartments unseen-room videos (97.4-100 % of labels right), the
dead-reckoned poses end up to 18 m from the truth. Where the walk comes back to a place it
saw before (a loop closure: two frames far apart in time that the place model calls the same
place), the two poses must agree, and a few label errors explain the disagreement.

Two steps, each a robust fit:

1. Headings. Each walk edge k gets a correction c_k (radians; most are zero). A loop
   closure (i, j) says the heading change from i to j, plus the corrections between them,
   is a whole number of turns of 2 pi, to within a turn. The corrections are the smallest in
   L1 (sparse, as label errors are) that meet every closure up to a slack, the slacks
   costing more than corrections (a wrong closure is given up rather than bending the walk):
   one linear programme (scipy.optimize.linprog, HiGHS).
2. Positions. With the corrected headings, each walk edge moves the camera by its labelled
   step; closures ask the two ends to meet. A sparse linear least-squares fit with Huber
   reweighting (a closure that does not fit counts less) gives every node's position.

A closure whose two ends the fit still leaves far apart is most likely a look-alike place,
not a revisit (`reject_closures`): it is dropped and the walk fitted again without it, so
that it neither bends the map nor joins two far places in the graph.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linprog
from scipy.sparse import coo_matrix, hstack, identity, vstack
from scipy.sparse.linalg import lsqr


def correct_headings(headings: np.ndarray, closures: np.ndarray, turn: float, slack_cost: float = 0.3,
                     tolerance: float = 1.05, lattice: bool = False) -> np.ndarray:
    """Corrected (unwrapped) headings of the nodes of a walk, given loop closures (L, 2): each
    closure's heading change must be a whole number of turns of 2 pi to within ``tolerance``
    turns (1.05: the same place may be one turn apart; a single wrong turn label between
    the two ends is then within tolerance, and only errors of two turns or more are seen, and
    corrected only to the edge of the tolerance). ``lattice``: round every edge's correction
    to whole turns (what a wrong label is), best with ``tolerance=0``."""
    h = np.asarray(headings, float)
    n = len(h)
    closures = np.asarray(closures, dtype=np.int64).reshape(-1, 2)
    if len(closures) == 0 or n < 3:
        return h.copy()
    i, j = np.minimum(closures[:, 0], closures[:, 1]), np.maximum(closures[:, 0], closures[:, 1])
    diff = h[j] - h[i]
    target = 2 * math.pi * np.round(diff / (2 * math.pi)) - diff  # what corrections between i and j must add up to
    m, L = n - 1, len(closures)
    # variables: c+ (m), c- (m), s+ (L), s- (L); minimise sum c / turn + slack_cost * sum s / turn
    rows = np.repeat(np.arange(L), j - i)
    cols = np.concatenate([np.arange(a, b) for a, b in zip(i, j)])
    A = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(L, m)).tocsr()
    eye = identity(L, format="csr")
    # sum_{k in [i, j)} (c+ - c-) + s+ - s- within one turn of target
    G = hstack([A, -A, eye, -eye]).tocsr()
    A_ub = vstack([G, -G]).tocsr()
    tol = tolerance * turn
    b_ub = np.concatenate([target + tol, -(target - tol)])
    cost = np.concatenate([np.ones(2 * m), np.full(2 * L, slack_cost)]) / turn
    res = linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=(0, None), method="highs")
    if res.status != 0:
        return h.copy()
    c = res.x[:m] - res.x[m:2 * m]
    if lattice:
        c = np.rint(c / turn) * turn
    return h + np.concatenate([[0.0], np.cumsum(c)])


def correct_positions(steps: np.ndarray, headings: np.ndarray, closures: np.ndarray, closure_weight: float = 0.3,
                      huber: float = 1.0, iterations: int = 3) -> np.ndarray:
    """Node positions (N, 2) from each walk edge's forward distance ``steps`` (N-1,) along the
    edge's start heading, and loop closures asking their ends to meet (robustly)."""
    h = np.asarray(headings, float)
    n = len(h)
    d = np.asarray(steps, float)[:, None] * np.stack([np.cos(h[:-1]), np.sin(h[:-1])], 1)  # (N-1, 2)
    closures = np.asarray(closures, dtype=np.int64).reshape(-1, 2)
    pos = np.concatenate([np.zeros((1, 2)), np.cumsum(d, 0)])
    if len(closures) == 0:
        return pos
    L = len(closures)
    # rows: walk edges (N-1), closures (L), and node 0 pinned at the origin (1)
    r = np.concatenate([np.arange(n - 1), np.arange(n - 1), n - 1 + np.arange(L), n - 1 + np.arange(L), [n - 1 + L]])
    c = np.concatenate([np.arange(1, n), np.arange(n - 1), closures[:, 1], closures[:, 0], [0]])
    v = np.concatenate([np.ones(n - 1), -np.ones(n - 1), np.ones(L), -np.ones(L), [1.0]])
    w = np.ones(L)
    for _ in range(iterations):
        W = np.concatenate([np.ones(n - 1), np.full(L, closure_weight) * w, [1.0]])
        A = coo_matrix((v * W[r], (r, c)), shape=(n + L, n)).tocsr()
        for axis in range(2):
            b = np.concatenate([d[:, axis], np.zeros(L), [0.0]]) * W
            pos[:, axis] = lsqr(A, b, x0=pos[:, axis], atol=1e-8, btol=1e-8)[0]
        gap = np.hypot(*(pos[closures[:, 1]] - pos[closures[:, 0]]).T)
        w = np.where(gap <= huber, 1.0, huber / np.maximum(gap, 1e-9))
    return pos


def correct_poses(poses: np.ndarray, steps: np.ndarray, closures: np.ndarray, turn: float,
                  tolerance: float = 1.05, lattice: bool = False) -> np.ndarray:
    """Dead-reckoned node poses (N, 3) made consistent with loop closures (L, 2); ``steps``
    (N-1,) is each walk edge's forward distance."""
    h = correct_headings(poses[:, 2], closures, turn, tolerance=tolerance, lattice=lattice)
    xy = correct_positions(steps, h, closures)
    return np.concatenate([xy, h[:, None]], 1)


def reject_closures(poses: np.ndarray, steps: np.ndarray, closures: np.ndarray, turn: float, max_gap: float,
                    rounds: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """`correct_poses` that gives up the closures it cannot make meet: after each fit, a closure
    whose ends are more than ``max_gap`` steps apart is left out of the next fit (and one that
    meets again comes back), for at most ``rounds`` refits; ``max_gap`` 0: every closure is kept
    (`correct_poses` alone). Returns the poses and a mask of the closures kept. Measured on the
    buildings test videos (place model of the apartments): after the first fit, 361 closures
    are more than 2 steps apart, and 325 of them join places truly more than 1 m apart (71 % of
    all such look-alikes); the other 36 are 2 % of the true revisits."""
    closures = np.asarray(closures, dtype=np.int64).reshape(-1, 2)
    keep = np.ones(len(closures), dtype=bool)
    fitted = correct_poses(poses, steps, closures, turn)
    if max_gap <= 0:
        return fitted, keep
    for _ in range(rounds):
        gap = np.hypot(*(fitted[closures[:, 1], :2] - fitted[closures[:, 0], :2]).T)
        new = gap <= max_gap
        if np.array_equal(new, keep):
            break
        keep = new
        fitted = correct_poses(poses, steps, closures[keep], turn)
    return fitted, keep
