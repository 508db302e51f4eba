"""NOLO-H: the context video as a map. Find the goal and the robot in it, plan, follow, stop.

    nav = HierarchicalNavigator("runs/place.safetensors")
    nav.reset("scene/context.mp4", "scene/goals/o05_0.png")   # graph + goal nodes, once per video
    while (action := nav.act(frame)) != Action.STOP:
        frame = robot.step(action)

At reset (once per context video; cached for later goals in the same video):

* the video is labelled from its pixels (or its labels are given), dead-reckoned into
  pseudo-odometry and turned into a graph of where the camera went (nolo.navigation.graph),
  with loop closures where the walk revisits a place;
* every frame is embedded by the place model (nolo.model.place_model);
* the goal image is scored against every node: P(at most `goal_steps` steps from the node's
  view to the goal view). The best nodes are the goal nodes, their score the confidence;
  below `goal_absent` the goal is "not in this video" (`goal_in_video` is False);
* one Dijkstra from the goal nodes gives every node its way to the goal.

Each step (`act`):

* localise: the view is scored against the nodes most like it and those near the current
  estimate; each match (P(at most `localise_steps` apart)) with its predicted relative pose
  implies a pose of the robot on the map. The robot's own moves (exact-size steps and turns;
  a blocked move is seen as an unchanged frame) carry the estimate from step to step, and
  matches pull it back (a belief that survives flicker); when many matches agree on a pose
  far from the estimate for several steps, it jumps there (relocalisation when lost);
* plan: the nearest node's way to the goal, and a waypoint `lookahead` steps ahead on it;
  turn to face the waypoint, walk;
* near the goal: when the place model says the goal view is within `approach_steps`, its
  action head steers to the goal image itself (the local controller);
* STOP when P(the goal view is at most `stop_steps` away) exceeds `stop_threshold`;
* when the robot cannot be placed on the map, or the goal is not in the video, it explores
  as the collector walks (forward until blocked, then turn), looking for the goal and for
  places it knows.
"""

from __future__ import annotations

import math
import os
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from nolo.actions import Action
from nolo.navigation.graph import ContextGraph, GraphConfig
from nolo.navigation.odometry import wrap

CACHE_SIZE = 4


@dataclass
class NavigatorConfig:
    """What the navigator decides with; every threshold is on a place-model probability."""

    graph: GraphConfig = field(default_factory=GraphConfig)
    """How the graph of the context video is built."""
    goal_steps: int = 3
    """A node shows the goal when the goal view is at most this many steps from its view."""
    goal_absent: float = 0.15
    """Below this best goal score the goal is not in the video: explore instead of planning."""
    goal_relative: float = 0.5
    """Goal nodes: every node scoring at least this share of the best score ..."""
    max_goal_nodes: int = 12
    """... at most this many of them."""
    localise_steps: int = 2
    """A node matches the view when it is at most this many steps away ..."""
    localise_threshold: float = 0.5
    """... with at least this probability."""
    localise_support: float = 1.0
    """Summed match probability of agreeing matches needed to place the robot on the map."""
    candidates: int = 24
    """Nodes scored against the view per step: the most similar embeddings (plus those near the estimate)."""
    correction: float = 0.3
    """How far one step's agreeing matches pull the pose estimate (0: dead-reckoning only)."""
    relocalise_after: int = 4
    """Steps of confident matches that contradict the estimate before it jumps to them."""
    lookahead: float = 2.0
    """Steps of path from the nearest node to the waypoint steered for."""
    face_degrees: float = 20.0
    """Turn toward the waypoint when it is more than this far off the heading."""
    approach_steps: int = 5
    """Steer to the goal image with the action head when it is this near ..."""
    approach_threshold: float = 0.5
    """... with at least this probability."""
    stop_steps: int = 1
    """STOP when the goal view is at most this many steps away ..."""
    stop_threshold: float = 0.7
    """... with at least this probability (1.0 or more: never STOP)."""
    goal_visit_steps: int = 6
    """Steps spent at a goal node without recognising the goal before it is given up for the next."""


def _digest(*arrays: np.ndarray) -> str:
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(a.data)
    return h.hexdigest()


def _circular_mean(angles: np.ndarray, weights: np.ndarray) -> float:
    return float(math.atan2(float((np.sin(angles) * weights).sum()), float((np.cos(angles) * weights).sum())))


class HierarchicalNavigator:
    """NOLO-H; see the module docstring. ``reset`` / ``act`` as every nolo navigator."""

    name = "hierarchical"
    needs_labels = True

    def __init__(self, place_model: str | os.PathLike, config: NavigatorConfig | dict | None = None, seed: int = 0,
                 label_backend: str = "dis", num_threads: int | None = 1, feature_cache: str | os.PathLike | None = None,
                 **overrides):
        """``place_model``: a file written by `nolo train-place`. ``feature_cache``: a folder where
        the encoder features of context videos are kept by content hash, so evaluation workers
        and later runs encode each video once. Other keyword arguments set NavigatorConfig
        fields (``stop_threshold=1.0``, ``graph.link_radius=1.0``)."""
        from nolo.model.encoders import build_goal_encoder
        from nolo.model.place_model import load_place_model

        if isinstance(config, dict):
            config = NavigatorConfig(**config)
        cfg = config or NavigatorConfig()
        for k, v in overrides.items():  # flat keys from a method spec: stop_threshold=1.0, ...
            if k.startswith("graph."):
                setattr(cfg.graph, k.removeprefix("graph."), v)
            elif hasattr(cfg, k) and k != "graph":
                setattr(cfg, k, type(getattr(cfg, k))(v))
            else:
                raise ValueError(f"unknown navigator option {k!r}")
        self.cfg = cfg
        if num_threads:
            torch.set_num_threads(int(num_threads))
        self.model = load_place_model(place_model)
        self.mcfg = self.model.cfg
        self.encoder = build_goal_encoder(self.mcfg.encoder, self.mcfg.encoder_weights)
        self.turn = math.radians(self.mcfg.turn_degrees)
        self.feature_cache = None if feature_cache is None else Path(feature_cache)
        self.seed = int(seed)
        self.label_backend = label_backend
        self.rng = np.random.default_rng(self.seed)
        self._maps: OrderedDict[str, dict] = OrderedDict()
        self.map = None

    # ------------------------------------------------------------------ features
    @torch.no_grad()
    def _features(self, frames: np.ndarray) -> torch.Tensor:
        from nolo.model.encoders import encode_frames, resize_frames

        frames = np.asarray(frames)
        if frames.ndim == 3:
            frames = frames[None]
        return encode_frames(self.encoder, resize_frames(frames, self.mcfg.image_size))

    def _video_features(self, frames: np.ndarray, digest: str) -> torch.Tensor:
        """Encoder features of every frame of a video, through the feature cache when there is one."""
        if self.feature_cache is None:
            return self._features(frames)
        from safetensors.torch import load_file, save_file

        m = self.mcfg
        from nolo.model.encoders import weights_fingerprint

        path = self.feature_cache / f"{digest}__{m.encoder}-{weights_fingerprint(m.encoder_weights)}__{m.image_size}px.safetensors"
        if path.is_file():
            try:
                feats = load_file(str(path))["features"]
                if len(feats) == len(frames):
                    return feats.float()
            except Exception:  # noqa: BLE001 - a damaged cache file is recomputed
                pass
        feats = self._features(frames)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
        save_file({"features": feats.contiguous()}, str(tmp))
        os.replace(tmp, path)
        return feats

    @torch.no_grad()
    def _embed(self, features: torch.Tensor) -> torch.Tensor:
        return self.model.embed(features, self.map["mean"])

    # ------------------------------------------------------------------ reset
    def prepare(self, context_frames, context_actions=None, context_static=None) -> dict:
        """Build (or fetch from the cache) the map of a context video: graph and node embeddings."""
        from nolo.serving.policy import load_video

        frames = load_video(context_frames)
        key = _digest(frames) if context_actions is None else _digest(frames, np.asarray(context_actions, np.int64))
        if key in self._maps:
            self._maps.move_to_end(key)
            self.map = self._maps[key]
            return self.map
        if context_actions is None:
            from nolo.labeling import label_video

            labels = label_video(frames, backend=self.label_backend)
            context_actions, context_static = labels.actions, labels.static
        if context_static is None:
            from nolo.labeling import static_pairs

            context_static = static_pairs(frames)
        actions = np.asarray(context_actions, dtype=np.int64)
        if actions.shape != (len(frames) - 1,):
            raise ValueError(f"need N-1 = {len(frames) - 1} context actions, got shape {actions.shape}")
        graph = ContextGraph.from_labels(actions, context_static, self.mcfg.turn_degrees, self.cfg.graph)
        feats = self._video_features(frames, _digest(frames))[torch.from_numpy(graph.frames)]
        mean = feats.mean(0)
        with torch.no_grad():
            emb = self.model.embed(feats, mean)
        m = {"graph": graph, "mean": mean, "emb": emb, "emb_unit": torch.nn.functional.normalize(emb, dim=-1)}
        self.map = m

        def same_fn(i, j):
            with torch.no_grad():
                return torch.sigmoid(self.model.pair(emb[i], emb[j]).same_logit).numpy()

        graph.add_visual_closures(emb, same_fn)
        self._maps[key] = m
        while len(self._maps) > CACHE_SIZE:
            self._maps.popitem(last=False)
        return m

    @torch.no_grad()
    def _goal_embedding(self, goal_image) -> torch.Tensor:
        from nolo.serving.policy import load_image

        return self._embed(self._features(load_image(goal_image)))[0]

    @torch.no_grad()
    def locate_goal(self, goal_image) -> tuple[np.ndarray, np.ndarray]:
        """Goal nodes and their scores (best first): P(goal view within goal_steps of the node)."""
        e_goal = self._goal_embedding(goal_image)
        score = self.model.pair(self.map["emb"], e_goal).within(self.cfg.goal_steps).numpy()
        self.goal_embedding = e_goal
        order = np.argsort(-score)
        best = float(score[order[0]])
        keep = order[(score[order] >= self.cfg.goal_relative * best)][: self.cfg.max_goal_nodes]
        self.goal_scores = score
        return keep, score[keep]

    def reset(self, context_frames, goal_image, context_actions=None, seed: int | None = None,
              context_static=None) -> None:
        """Prepare the map of ``context_frames`` (a video path or (N, H, W, 3) frames; None: no
        video, the navigator only explores and approaches what it sees) and locate the goal."""
        if context_frames is None:
            self.map = {"graph": None, "mean": self.model.global_mean, "emb": None}
            self.goal_embedding = self._goal_embedding(goal_image)
            self.goal_nodes, self.goal_confidence, self.goal_scores = np.zeros(0, np.int64), np.zeros(1), np.zeros(0)
        else:
            self.prepare(context_frames, context_actions, context_static)
            self.goal_nodes, self.goal_confidence = self.locate_goal(goal_image)
        self.goal_in_video = bool(self.goal_confidence[0] >= self.cfg.goal_absent)
        self.rng = np.random.default_rng(self.seed if seed is None else [self.seed, int(seed)])
        self.given_up: set[int] = set()
        self._replan()
        self.pose = None  # (x, y, heading) on the map, or None: not localised
        self.last_action = None
        self.last_small = None
        self.contradictions = 0
        self.at_goal_steps = 0
        self.explore_turns = 0
        self.explore_dir = int(Action.TURN_LEFT)
        self.look_around = 0
        self.trace: list[dict] = []  # per step: pose estimate, node, waypoint, mode (for pictures and probes)

    def _replan(self) -> None:
        if self.map["graph"] is None:
            self.active_goals, self.cost, self.pred = np.zeros(0, np.int64), None, None
            return
        goals = [int(g) for g in self.goal_nodes if int(g) not in self.given_up]
        self.active_goals = np.asarray(goals, dtype=np.int64)
        if len(goals) == 0:
            self.cost, self.pred = None, None
            return
        conf = self.goal_scores[self.active_goals]
        # a less likely goal node counts as farther: -log of its score relative to the best, in steps
        start = 4.0 * np.log(conf.max() / np.maximum(conf, 1e-6))
        self.cost, self.pred = self.map["graph"].plan(self.active_goals, start)

    # ------------------------------------------------------------------ acting
    def _blocked(self, frame: np.ndarray) -> bool:
        import cv2

        from nolo.labeling.rule import STATIC_MAD

        g = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY)
        small = cv2.resize(g, (48, max(8, round(g.shape[0] * 48 / g.shape[1]))), interpolation=cv2.INTER_AREA)
        blocked = (self.last_action == Action.MOVE_FORWARD and self.last_small is not None
                   and float(cv2.absdiff(small, self.last_small).mean()) < STATIC_MAD)
        self.last_small = small
        return blocked

    def _move_estimate(self, blocked: bool) -> None:
        if self.pose is None or self.last_action is None:
            return
        x, y, h = self.pose
        if self.last_action == Action.MOVE_FORWARD and not blocked:
            x, y = x + math.cos(h), y + math.sin(h)
        elif self.last_action == Action.TURN_LEFT:
            h += self.turn
        elif self.last_action == Action.TURN_RIGHT:
            h -= self.turn
        self.pose = (x, y, float(wrap(h)))

    @torch.no_grad()
    def _localise(self, e_obs: torch.Tensor) -> dict:
        g = self.map["graph"]
        sims = self.map["emb_unit"] @ torch.nn.functional.normalize(e_obs, dim=-1)
        cand = set(sims.topk(min(self.cfg.candidates, g.n)).indices.tolist())
        if self.pose is not None:
            near = g.tree.query_ball_point(self.pose[:2], 3.0)
            cand.update(near[: 2 * self.cfg.candidates])
        cand = np.fromiter(cand, dtype=np.int64)
        out = self.model.pair(e_obs, self.map["emb"][torch.from_numpy(cand)])
        match = out.within(self.cfg.localise_steps).numpy()
        ok = match >= self.cfg.localise_threshold
        if not ok.any():
            return {"n": 0}
        nodes, w = cand[ok], match[ok]
        fwd, left, c, s = out.pose[torch.from_numpy(ok)].numpy().T
        dh = np.arctan2(s, c)
        node_pose = g.poses[nodes]
        h = wrap(node_pose[:, 2] - dh)
        x = node_pose[:, 0] - (np.cos(h) * fwd - np.sin(h) * left)
        y = node_pose[:, 1] - (np.sin(h) * fwd + np.cos(h) * left)
        implied = np.stack([x, y, h], 1)
        # the pose most matches agree on (within 1.5 steps and a turn and a half)
        close = ((np.hypot(x[:, None] - x[None], y[:, None] - y[None]) <= 1.5)
                 & (np.abs(wrap(h[:, None] - h[None])) <= 1.5 * self.turn))
        support = close.astype(float) @ w
        k = int(np.argmax(support))
        members = close[k]
        consensus = (float(np.average(x[members], weights=w[members])), float(np.average(y[members], weights=w[members])),
                     _circular_mean(h[members], w[members]))
        return {"n": int(ok.sum()), "implied": implied, "weights": w, "consensus": consensus,
                "support": float(support[k]), "best_node": int(nodes[np.argmax(w)])}

    def _update_pose(self, loc: dict) -> None:
        cfg = self.cfg
        if loc["n"] == 0:
            return
        if self.pose is None:
            if loc["support"] >= cfg.localise_support:
                self.pose = loc["consensus"]
            return
        x, y, h = self.pose
        imp, w = loc["implied"], loc["weights"]
        agree = (np.hypot(imp[:, 0] - x, imp[:, 1] - y) <= 2.0) & (np.abs(wrap(imp[:, 2] - h)) <= 1.5 * self.turn)
        if agree.any():
            self.contradictions = 0
            a = cfg.correction
            mx, my = np.average(imp[agree, 0], weights=w[agree]), np.average(imp[agree, 1], weights=w[agree])
            mh = _circular_mean(imp[agree, 2], w[agree])
            self.pose = (x + a * (mx - x), y + a * (my - y), float(wrap(h + a * wrap(mh - h))))
        elif loc["support"] >= cfg.localise_support:
            self.contradictions += 1
            if self.contradictions >= cfg.relocalise_after:
                self.pose = loc["consensus"]
                self.contradictions = 0

    def _steer(self, target_xy) -> int:
        x, y, h = self.pose
        bearing = float(wrap(math.atan2(target_xy[1] - y, target_xy[0] - x) - h))
        if abs(bearing) > math.radians(self.cfg.face_degrees):
            return int(Action.TURN_LEFT if bearing > 0 else Action.TURN_RIGHT)
        return int(Action.MOVE_FORWARD)

    def _explore(self, blocked: bool) -> int:
        """The collector's walk: forward until blocked, then 1-3 turns one way."""
        if self.explore_turns > 0:
            self.explore_turns -= 1
            return self.explore_dir
        if blocked:
            self.explore_turns = int(self.rng.choice([1, 2, 3], p=[0.5, 0.3, 0.2])) - 1
            if self.rng.random() < 0.3:
                self.explore_dir = int(Action.TURN_RIGHT if self.explore_dir == Action.TURN_LEFT else Action.TURN_LEFT)
            return self.explore_dir
        return int(Action.MOVE_FORWARD)

    @torch.no_grad()
    def act(self, observation) -> int:
        if self.map is None or not hasattr(self, "goal_nodes"):
            raise ValueError("call reset(context_frames, goal_image) before act()")
        frame = np.asarray(observation)
        blocked = self._blocked(frame)
        self._move_estimate(blocked)
        e_obs = self._embed(self._features(frame))[0]
        to_goal = self.model.pair(e_obs, self.goal_embedding)
        step = {"blocked": blocked}
        action, mode = self._decide(e_obs, to_goal, blocked, step)
        step.update(mode=mode, action=int(action), pose=None if self.pose is None else tuple(self.pose))
        self.trace.append(step)
        self.last_action = int(action)
        return int(action)

    def executed(self, action: int) -> None:
        """Say which action was really executed after the last act() (a replay, or a robot that
        overrode the choice): the dead-reckoning follows it."""
        self.last_action = int(action)

    def _decide(self, e_obs, to_goal, blocked: bool, step: dict) -> tuple[int, str]:
        cfg = self.cfg
        p_stop = float(to_goal.within(cfg.stop_steps))
        step["p_stop"] = round(p_stop, 3)
        if p_stop >= cfg.stop_threshold:
            return int(Action.STOP), "stop"
        if self.map["graph"] is not None:
            loc = self._localise(e_obs)
            self._update_pose(loc)
            step["node"] = loc.get("best_node")
        if float(to_goal.within(cfg.approach_steps)) >= cfg.approach_threshold:
            if blocked:
                return self._random_turn(), "approach"
            return int(to_goal.action_logits.argmax()), "approach"
        if blocked:
            return self._random_turn(), "unstick"
        if self.pose is None or not self.goal_in_video or self.cost is None:
            if self.pose is None and self.map["graph"] is not None and self.look_around < 12:  # turn on the spot first: views to localise from
                self.look_around += 1
                return int(Action.TURN_LEFT), "localise"
            return self._explore(blocked), "explore"
        g = self.map["graph"]
        node, dist = g.nearest(self.pose[:2])
        node = int(node)
        step["map_node"] = node
        if not np.isfinite(self.cost[node]):
            return self._explore(blocked), "explore"
        if self.pred[node] < 0 or node in set(self.active_goals.tolist()) and dist <= 1.0:
            # at a goal node: face its view; give it up if the goal does not show
            goal_h = g.poses[node, 2]
            self.at_goal_steps += 1
            if self.at_goal_steps > cfg.goal_visit_steps:
                near = g.tree.query_ball_point(g.poses[node, :2], 2.0)
                self.given_up.update(int(n) for n in near if n in set(self.active_goals.tolist()))
                self.given_up.add(node)
                self.at_goal_steps = 0
                self._replan()
                return self._explore(blocked), "give_up"
            dh = float(wrap(goal_h - self.pose[2]))
            if abs(dh) > self.turn / 2:
                return int(Action.TURN_LEFT if dh > 0 else Action.TURN_RIGHT), "face_goal"
            if dist > 0.5:
                return self._steer(g.poses[node, :2]), "goal_node"
            return int(to_goal.action_logits.argmax()), "goal_node"
        self.at_goal_steps = 0
        wp = g.waypoint(node, self.pred, cfg.lookahead)
        step["waypoint"] = int(wp)
        return self._steer(g.poses[wp, :2]), "navigate"

    def _random_turn(self) -> int:
        return int(Action.TURN_LEFT if self.rng.random() < 0.5 else Action.TURN_RIGHT)
