"""A classical baseline: a topological graph of the context video, localise, plan, follow.

Nodes are the context frames. Edges:

* frame t -> t+1, labelled with the context action between them (pseudo labels or ground
  truth), cost 1; a pair whose frames are nearly identical (a blocked MoveForward) is a
  "same place" edge instead, with no action, both ways;
* visual loop closures: frames far apart in time whose downsampled grey images correlate
  above `loop_threshold` are the same place (no action, both ways, cost `loop_cost`).

Frames are compared by a descriptor: ``descriptor="thumbnail"`` (default) is a 24 x 24 grey
thumbnail, zero-mean and unit-norm, so a dot product is a correlation; an encoder name of
nolo.model.encoders (e.g. "efficientnet_lite0", its offline pretrained weights or
``descriptor_weights``) uses its pooled features instead, centred on the context video's mean
feature and unit-norm (raw CNN features of any two frames of a house are alike; centring
keeps what tells places apart).

At reset the goal node is the context frame most like the goal image and a single Dijkstra
on the reversed graph (scipy.sparse.csgraph) gives every node's cost to reach it. Each step
the observation is localised (the most similar frame; the node the last edge led to is kept
while it is almost as similar: hysteresis against flicker), same-place edges are crossed for
free, and the action of the best outgoing action edge is taken. STOP at the goal node when
`stop_at_goal`; a random turn when the last MoveForward was blocked; a random movement when
the goal cannot be reached in the graph.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from nolo.actions import Action

_NO_ACTION = -1


def frame_features(frames: np.ndarray, size: int = 24) -> np.ndarray:
    """(N, size*size) zero-mean unit-norm grey thumbnails: their dot product is a correlation."""
    import cv2

    frames = np.asarray(frames)
    if frames.ndim == 3:
        frames = frames[None]
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be (N, H, W, 3) or (H, W, 3) RGB, got shape {frames.shape}")
    out = np.empty((len(frames), size * size), dtype=np.float32)
    for i, f in enumerate(frames):
        g = cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2GRAY)
        g = cv2.resize(g, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
        g -= g.mean()
        out[i] = g / max(float(np.linalg.norm(g)), 1e-6)
    return out


class FrameDescriptor:
    """Unit-norm frame descriptors for place matching: grey thumbnails, or a frozen encoder's
    features centred on a reference set (``fit``: the context video)."""

    def __init__(self, kind: str = "thumbnail", weights: str | None = None, thumb_size: int = 24, image_size: int = 128):
        from nolo.model.encoders import ENCODERS

        if kind != "thumbnail" and kind not in ENCODERS:
            raise ValueError(f"descriptor must be 'thumbnail' or an encoder ({', '.join(ENCODERS)}), got {kind!r}")
        self.kind, self.weights = kind, weights
        self.thumb_size, self.image_size = int(thumb_size), int(image_size)
        self.encoder = None
        self.mean = None

    def _raw(self, frames: np.ndarray) -> np.ndarray:
        if self.kind == "thumbnail":
            return frame_features(frames, self.thumb_size)
        from nolo.model.encoders import build_goal_encoder, encode_frames, resize_frames

        if self.encoder is None:
            self.encoder = build_goal_encoder(self.kind, self.weights)
        frames = np.asarray(frames)
        if frames.ndim == 3:
            frames = frames[None]
        return encode_frames(self.encoder, resize_frames(frames, self.image_size)).numpy()

    def fit(self, frames: np.ndarray) -> np.ndarray:
        """Descriptors of the reference frames; encoder features also set the centring mean."""
        raw = self._raw(frames)
        if self.kind != "thumbnail":
            self.mean = raw.mean(0)
        return self._finish(raw)

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        return self._finish(self._raw(frames))

    def _finish(self, raw: np.ndarray) -> np.ndarray:
        if self.kind == "thumbnail":
            return raw
        x = raw - self.mean if self.mean is not None else raw
        return (x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-6)).astype(np.float32)


class TopologicalPolicy:
    name = "topological"
    needs_labels = True

    def __init__(self, seed: int = 0, thumb_size: int = 24, loop_threshold: float = 0.92, loop_min_gap: int = 15,
                 loop_cost: float = 0.5, same_threshold: float = 0.995, hysteresis: float = 0.05,
                 stop_at_goal: bool = True, label_backend: str = "dis", descriptor: str = "thumbnail",
                 descriptor_weights: str | None = None, num_threads: int | None = 1):
        if not 0.0 < loop_threshold <= 1.0:
            raise ValueError(f"loop_threshold must be in (0, 1], got {loop_threshold}")
        self.describe = FrameDescriptor(descriptor, descriptor_weights, thumb_size)
        if descriptor != "thumbnail" and num_threads:
            # as NoloPolicy: evaluation workers share the cores; measured 270 ms a step with
            # torch's default 2 threads next to another process, 43 ms with one
            import torch

            torch.set_num_threads(int(num_threads))
        self.seed = int(seed)
        self.thumb_size = int(thumb_size)
        self.loop_threshold, self.loop_min_gap, self.loop_cost = float(loop_threshold), int(loop_min_gap), float(loop_cost)
        self.same_threshold, self.hysteresis = float(same_threshold), float(hysteresis)
        self.stop_at_goal = bool(stop_at_goal)
        self.label_backend = label_backend
        self.rng = np.random.default_rng(self.seed)
        self.features = None
        self._graph_key = None

    # ------------------------------------------------------------------ graph
    def build_graph(self, frames: np.ndarray, actions: np.ndarray) -> None:
        """Nodes, action edges and loop closures of a context video (kept across resets)."""
        feats = self.describe.fit(frames)
        n = len(feats)
        actions = np.asarray(actions, dtype=np.int64)
        if actions.shape != (n - 1,):
            raise ValueError(f"need N-1 = {n - 1} context actions, got shape {actions.shape}")
        sim = feats @ feats.T
        src, dst, cost, act = [], [], [], []
        consecutive = np.einsum("ij,ij->i", feats[:-1], feats[1:])
        for t in range(n - 1):
            if consecutive[t] >= self.same_threshold:
                src += [t, t + 1]
                dst += [t + 1, t]
                cost += [1e-3, 1e-3]
                act += [_NO_ACTION, _NO_ACTION]
            else:
                src.append(t)
                dst.append(t + 1)
                cost.append(1.0)
                act.append(int(actions[t]))
        i, j = np.nonzero(np.triu(sim >= self.loop_threshold, k=self.loop_min_gap))
        src += i.tolist() + j.tolist()
        dst += j.tolist() + i.tolist()
        cost += [self.loop_cost] * (2 * len(i))
        act += [_NO_ACTION] * (2 * len(i))
        self.features = feats
        self.edges_src, self.edges_dst = np.asarray(src), np.asarray(dst)
        self.edges_cost, self.edges_action = np.asarray(cost, dtype=float), np.asarray(act)
        self.loop_closures = int(len(i))
        # a dense (src, dst) -> edge lookup would be N^2: keep per-node out-edge lists
        order = np.argsort(self.edges_src, kind="stable")
        self._out = np.split(order, np.searchsorted(self.edges_src[order], np.arange(1, n)))
        self.n = n

    def reset(self, context_frames, goal_image, context_actions=None, seed: int | None = None) -> None:
        from nolo.fileio import content_digest
        from nolo.serving.policy import load_image, load_video

        frames = load_video(context_frames)
        goal = load_image(goal_image)
        key = content_digest(frames) if context_actions is None else content_digest(frames, np.asarray(context_actions, dtype=np.int64))
        if key != self._graph_key:
            if context_actions is None:
                from nolo.labeling import label_video

                context_actions = label_video(frames, backend=self.label_backend).actions
            self.build_graph(frames, context_actions)
            self._graph_key = key
        g = self.describe(goal)[0]
        self.goal_node = int(np.argmax(self.features @ g))
        # cost-to-goal of every node: one Dijkstra from the goal on the reversed graph
        rev = coo_matrix((self.edges_cost, (self.edges_dst, self.edges_src)), shape=(self.n, self.n)).tocsr()
        self.cost_to_goal = dijkstra(rev, directed=True, indices=self.goal_node)
        self.rng = np.random.default_rng(self.seed if seed is None else [self.seed, int(seed)])
        self.expected = None
        self.last_action = None
        self.last_feature = None
        self.node = None

    # ------------------------------------------------------------------ acting
    def localise(self, feature: np.ndarray) -> int:
        sims = self.features @ feature
        best = int(np.argmax(sims))
        if self.expected is not None and sims[self.expected] >= sims[best] - self.hysteresis:
            return int(self.expected)
        return best

    def _random_turn(self) -> int:
        return int(Action.TURN_LEFT if self.rng.random() < 0.5 else Action.TURN_RIGHT)

    def act(self, observation) -> int:
        if self.features is None or not hasattr(self, "cost_to_goal"):
            raise ValueError("call reset(context_frames, goal_image, context_actions) before act()")
        f = self.describe(np.asarray(observation))[0]
        blocked = (self.last_action == Action.MOVE_FORWARD and self.last_feature is not None
                   and float(f @ self.last_feature) >= self.same_threshold)
        self.last_feature = f
        node = self.localise(f)
        self.node = node
        if blocked:
            self.expected = None
            action = self._random_turn()
        else:
            action = self._plan(node)
        self.last_action = action
        return action

    def _plan(self, node: int) -> int:
        if not np.isfinite(self.cost_to_goal[node]):
            self.expected = None
            return int(self.rng.integers(3))
        for _ in range(self.n):  # cross same-place edges for free, at most once per node
            if node == self.goal_node:
                self.expected = node
                return int(Action.STOP) if self.stop_at_goal else int(Action.MOVE_FORWARD)
            out = self._out[node]
            totals = self.edges_cost[out] + self.cost_to_goal[self.edges_dst[out]]
            e = out[int(np.argmin(totals))]
            nxt = int(self.edges_dst[e])
            if self.edges_action[e] != _NO_ACTION:
                self.expected = nxt
                return int(self.edges_action[e])
            node = nxt
        self.expected = None
        return int(self.rng.integers(3))
