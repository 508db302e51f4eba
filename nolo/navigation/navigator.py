"""NOLO-H: the context video as a map. Find the goal and the robot in it, plan, follow, stop.

    nav = HierarchicalNavigator("runs/place.safetensors")
    nav.reset("scene/context.mp4", "scene/goals/o05_0.png")   # graph + goal nodes, once per video
    while (action := nav.act(frame)) != Action.STOP:
        frame = robot.step(action)

At reset (once per context video; cached for later goals in the same video):

* the video is labelled from its pixels (or its labels are given) and dead-reckoned into
  pseudo-odometry (nolo.navigation.odometry);
* every frame is embedded by the place model (nolo.model.place_model), and loop closures are
  found where the walk passes a place again the way it did before (`_visual_closures`);
* the odometry is made to agree with the loop closures (nolo.navigation.posegraph: a wrong
  label turns every later pose) and becomes a graph of where the camera went
  (nolo.navigation.graph);
* the goal image is scored against every node: P(at most `goal_steps` steps from the node's
  view to the goal view). The best nodes are the goal nodes, their score the confidence;
  below `goal_absent` the goal is "not in this video" (`goal_in_video` is False);
* one Dijkstra from the goal nodes gives every node its way to the goal.

Each step (`act`):

* localise: particles on the map (nolo.navigation.localisation) move with the robot's own
  actions and are weighted by how well the view matches the nodes near them; once they agree,
  the robot's own moves carry the pose estimate, and it jumps back to the particles only when
  they confidently disagree for several steps, or when the robot keeps bumping into walls
  the map says are not there (relocalisation when lost);
* plan: the way to the goal from the node nearby with the least distance plus way to go, and
  a waypoint `lookahead` steps ahead on it; the robot steers for it around every place where
  its own moves were refused (nolo.navigation.obstacles: off the walk the map knows no walls,
  and the nearest node often stands behind one);
* near the goal: when the place model says the goal view is within `approach_steps`, its
  action head steers to the goal image itself (the local controller);
* at a goal node that does not show the goal, face the node's view, then give the node up and
  plan to the next one; when every goal node is given up, the next best nodes become the goal;
* STOP when P(the goal view is at most `stop_steps` away) exceeds `stop_threshold`, or a few
  steps straight on after the view came to look like the goal image (`stop_cosine`);
* when its own moves have not taken it `stall_distance` steps in `stall_window` steps, it is
  stuck (a corner, a waypoint behind a wall, an approach to something that only looks like
  the goal): it drops its pose estimate and walks as the collector does for a while;
* before it is placed on the map it turns on the spot (views to localise from); when it cannot
  be placed, or the goal is not in the video, it explores as the collector walks (forward
  until blocked, then turn), looking for the goal and for places it knows.
"""

from __future__ import annotations

import copy
import math
import os
import warnings
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from nolo.actions import Action
from nolo.fileio import content_digest
from nolo.model.place_model import PairOutput
from nolo.navigation.graph import ContextGraph, GraphConfig
from nolo.navigation.localisation import LocaliserConfig, ParticleLocaliser, check_localiser
from nolo.navigation.obstacles import ObstacleMemory
from nolo.navigation.odometry import wrap

EXPLORERS = ("collector", "frontier", "wall")
VIEW_MATCHES = ("place", "features", "blend", "pixels", "pixels-place", "pixels-features")
GOAL_MATCHES = ("place", "features", "blend", "pixels", "pixels-features")
CACHE_SIZE = 4
ENCODER_BATCH = 8
"""act_together encodes at most this many views at once: up to 8 PyTorch's encoder features are
the same to the bit as one view at a time (ONNX Runtime's at any batch size; measured,
benchmarks/speed/bench_batching.py)."""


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
    goal_match: str = "features"
    """How nodes are ranked for the goal: "place" (the place model's P(goal view within
    `goal_steps`)), "features" (cosine of the frozen features centred on the video's mean,
    the topological baseline's match), "blend" (their product), "pixels" (the pixel
    descriptor's similarity, as `view_match`) or "pixels-features" (that times "features"). "Goal not in this video"
    is the place model's call in every mode. "features" finds the goal's success region for
    39.8 % of the unseen-room goals against 28.5 % for "place" (docs/results.md)."""
    goal_advance: int = 2
    """Walk the goal ranking this many nodes forward along the context walk: every node's score
    goes to the node this many forward steps later on the same straight run (fewer where the
    run ends at a turn or a blocked move), and a node no score reaches keeps the lowest score.
    The context frame that looks most like the goal image usually shows the object from
    farther than the goal image was taken (within 1 m, facing it), and the collector walks
    straight on toward what it sees; 0: off. With "features" at 2 (the default), the best node is in the
    success region for 46.8 % of the unseen-layout goals (38.7 % at 0) and 50.3 % of the
    unseen-room goals (39.8 %), the object in view a little less often (61.1 / 69.9 % against
    62.7 / 72.2 %; docs/results.md). Any `goal_match`; "goal not in this video" is unchanged."""
    goal_colour: float = 1.5
    """Weight of a distinctive-colour term added to the feature cosine ("features", "blend"):
    the share of the goal image's hue-saturation bins (`colour_histograms`, each covering at
    least 1 % of it) that a node's frame shows too, each bin weighted by the log of how much
    more of the goal image than of the average frame it covers (colours common in the video
    count nothing). 0: off. At 1.5 (chosen on the unseen layouts) with `goal_advance` 2 and
    "features": success region 50.7 % of the unseen-layout goals and 55.6 % of the unseen-room
    goals, the object in view 69.5 / 70.3 % (docs/results.md); with both (the defaults) NOLO-H
    reaches 22 / 25 / 23 of the apartments' 45 random-start goals against 21 / 25 / 19 without
    (3 seeds). It relies on the plain-coloured objects of these houses: 0 for videos whose
    objects share the colours of their surroundings."""
    goal_temperature: float = 0.05
    """Cosine gap to the best node that divides a node's feature score by e ("features", "blend")."""
    view_match: str = "blend"
    """How a view is matched to the nodes for localisation, as `goal_match`: "place" (P(at most
    `localiser.match_steps` steps apart)), "features" (exp of the centred-feature cosine gap
    to the best node over `goal_temperature`) or "blend" (their product; localised at the
    right node on 32.2 % of closed-loop steps against 21.3 % for "place"); or by the place
    model's pixel descriptor (`PixelDescriptor`): "pixels" (exp of the descriptor-similarity
    gap to the best node over `pixel_temperature`), "pixels-place" (that times "place", the
    candidates chosen by the descriptor) or "pixels-features" (that times "features"); these need
    a place model trained with `--pixel-steps`. "pixels" at `pixel_temperature` 0.02 matches the
    right node alone on 35.3 % of replayed closed-loop steps against 29.7 % for "blend", and
    places the robot right on 34.2 against 31.2 %, yet reaches 44 of 90 apartments goals against
    48 (2 seeds; docs/results.md)."""
    pixel_temperature: float = 0.05
    """Descriptor-similarity gap to the best node that divides a node's pixel match by e
    (the "pixels..." modes of `view_match` and `goal_match`)."""
    view_candidates: int = 64
    """The place model scores a view only against the K nodes most like it by centred-feature
    cosine; the others match 0 ("place", "blend"; 0: every node). Against every node (671 in
    a 900-frame video) it was 40 % of a step; at K = 64 the apartments' random starts reach
    as many goals (21 / 25 / 19 of 45 against 19 / 26 / 20, 3 seeds) and the replayed views
    are localised as well (22.2 against 21.9 % metrically right)."""
    localiser: LocaliserConfig = field(default_factory=LocaliserConfig)
    """How the robot is placed on the map (nolo.navigation.localisation)."""
    correct_drift: bool = True
    """Make the video's odometry agree with its visual loop closures (nolo.navigation.posegraph)."""
    closure_max_gap: float = 0.0
    """With `correct_drift`: a visual loop closure whose two ends the drift correction leaves more
    than this many steps apart is taken for a look-alike, not a revisit: it is dropped, the walk
    fitted again without it, and it joins nothing in the graph (`posegraph.reject_closures`).
    0 (the default): keep every closure. At 2 on the buildings test maps (place-s0): wrong
    closures (frames truly more than 1 m apart) 459 of 1995 -> 48 of 1550, the maps' mean node
    error 2.89 -> 1.17 m, and with the pose from the truth 8 against 4 of 20 random starts
    reached; but with NOLO-H's own localisation the buildings' random starts are level (22
    against 23 of 3 x 60) and the apartments' fall (83 against 91 of 3 x 45; docs/results.md)."""
    closure_stride: int = 2
    """Visual loop closures are looked for from every this-many-th node."""
    closure_sequence: float = 0.8
    """Mean same-place probability of the walk around a visual loop closure needed to keep it."""
    closure_candidates: int = 32
    """Each closure query is scored against the K nodes whose embeddings are most like its own
    (cosine); 0: against every node. At K = 32, 8-10x faster than every node (2.1-3.4 s ->
    0.2-0.4 s on a 900-frame video) and the same closures on 59 of the 75 apartments videos,
    every evaluation video among them (unseen rooms and layouts); 1-5 of 38-133 differ on 16
    training videos."""
    blocked_relocalise: int = 3
    """Blocked moves while following the map before the pose estimate is dropped and found again."""
    plan_around: bool = True
    """Steer for the map's waypoints along a grid path around every place where the robot's own
    moves were refused (nolo.navigation.obstacles), instead of straight at them and a random
    turn at each bump: off the walk the nearest node often stands behind a wall."""
    relocalise_after: int = 3
    """Steps of confident particles far from the estimate before it jumps to them."""
    relocalise_distance: float = 3.0
    """'Far', steps."""
    follow_radius: float = 3.0
    """The way to the goal is followed from the node, within this many steps beyond the
    nearest, with the least distance plus way to go (0: from the nearest node)."""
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
    stop_threshold: float = 1.0
    """... with at least this probability (1.0 or more, the default: never). STOP is off by
    default because under the paper's success rule a STOP can only end an episode early (at
    0.7 it ended 4-9 % of the episodes outside the region, measured); for the Habitat rule
    (`--success stop`) use stop_threshold=0.7 with stop_cosine=0.65."""
    stop_cosine: float = 2.0
    """Arrival: when the view's centred-feature cosine to the goal image reaches this (above
    1, the default: never), the goal is in front but usually still a little too far (the views that
    match best lie 1-1.4 m from the object, the goal images within 1 m): ..."""
    goal_detector: int = 0
    """Fit a detector of the goal's view for this episode at reset (0: off, the default): a
    logistic regression on the centred frozen features, the goal image and this many random
    crops, shifts, flips and exposures of it against the context video's frames (less the 3 %
    most like the goal image, which may show it from near). It discounts what the goal image
    shares with the rest of this house. Its probability for each view is traced as
    `goal_detect`, and STOPs at `stop_detect`. Over the steps of 45 unseen-room episodes it
    tells views inside the goal's success region from the others with ROC AUC 0.87 (the
    centred cosine to the goal image: 0.86), and its STOP rule is the surer one: under the
    Habitat rule 17.8 % of the random starts with 5.9 % false STOPs, against 11.9 % and 3.0 %
    for `stop_threshold` 0.8 (3 seeds; docs/results.md). Costs about 0.4 s a reset."""
    stop_detect: float = 2.0
    """STOP when the goal detector's probability reaches this on `stop_detect_steps` views in a
    row (above 1, the default: never; needs `goal_detector`)."""
    stop_detect_steps: int = 3
    """Views in a row the goal detector must be sure of before STOP (one sure view is often a
    look-alike passing by)."""
    object_head: str = ""
    """A goal-object head (`nolo train-object`, nolo.model.goal_object; empty: none). Its
    P(view inside the goal's success region) is traced as `object_region`, and STOPs at `stop_object`."""
    stop_object: float = 2.0
    """With `object_head`: arrive (`object_arrive_steps` more steps straight on, then STOP) when
    its P(in the success region) reaches this and the view's centred cosine to the goal image
    reaches `stop_object_cos`, on `stop_object_views` views in a row (above 1, the default: never).
    For the Habitat rule (`--success stop`) 0.7 with stop_object_cos=0.3, stop_object_views=2
    and a head trained on rendered views too (`nolo train-object`'s default): 43.7 % of the
    README's random starts with 4.4 % false STOPs, 48.1 % of the held-out ones with 7.4 %
    (3 seeds; docs/results.md)."""
    stop_object_cos: float = -1.0
    """The cosine gate of `stop_object` (-1: none)."""
    stop_object_views: int = 1
    """Views in a row that must pass `stop_object` (and its cosine gate) before it fires."""
    object_arrive_steps: int = 0
    """Steps straight on after `stop_object` fires, before the STOP: the head is sure from 1-2 m,
    the success region ends at 1 m."""
    arrive_steps: int = 3
    """... it walks this many more steps straight on (a blocked move ends them early: the
    object, or what stands in front of it), then STOPs."""
    goal_visit_steps: int = 20
    """Steps spent at a goal node without recognising the goal before it is given up for the next
    (the action head steers toward the goal image meanwhile). At 20 against 6 (the default
    before): 91 against 88 of 3 x 45 random starts, 61 / 59 of 3 x 36 unseen-layout starts,
    113 / 111 of 3 x 45 trajectory starts, 50 / 49 of 3 x 45 under the Habitat rule, and 23 / 24
    of 3 x 60 buildings starts: each by less than the seed spread (at 12: 90 and 60;
    docs/results.md)."""
    stall_window: int = 24
    """Progress check: over this many steps the robot's own moves must take it ..."""
    stall_distance: float = 2.0
    """... at least this many steps from where it was, or it is stuck (turning in a corner, an
    approach to a look-alike, a waypoint behind a wall): it drops its pose estimate and ..."""
    escape_steps: int = 16
    """... walks as the collector does for this many steps, approach off, before it plans again."""
    free_space: bool = True
    """Walk as the collector does (exploring, escaping) by the place model's free-space head
    (`nolo train-place --free-steps`, on by default): after a refused move, turn until the view
    has room ahead (`free_open`) instead of 1-3 turns at random, and turn before a forward move
    the head says would be refused (`free_refused`). A place model without the head (written
    before it existed, or trained with `--free-steps 0`) walks as the collector does, with a
    warning. Measured: a third of the collisions, and as many goals or more (docs/results.md)."""
    explore: str = "collector"
    """How the robot walks where the map cannot guide it (not placed on it, the goal not in the
    video) and when it escapes a stall: "collector" (forward until blocked, then turn, as the
    context video was made; by the free-space head with `free_space`), "frontier" (to the
    nearest place the free-space head saw room at and the robot has not been; needs the head,
    else the collector's walk) or "wall" (the right-hand rule), both in
    nolo.experimental.exploration. On the buildings' random starts neither reaches more goals:
    "frontier" finds the walk no more often and no sooner, and reaches 17 of 3 x 60 against
    23; "wall" 4 against 7 of 60 (seed 0; docs/results.md)."""
    free_open: float = 0.5
    """P(at least 3 steps free ahead) at which a turning robot goes forward again."""
    free_refused: float = 0.8
    """P(the next forward move is refused) at which the robot turns instead of trying it."""
    free_unstick: bool = True
    """After a blocked move off the map (`free_space`), turn one way until the view has room
    ahead (`free_open`, at most half a turn), then step, instead of one random turn and a step
    (which bumped into the same wall again and again). Measured: collisions 19.8 -> 12.3 per
    episode, 80 -> 86 of the apartments' 3 x 45 random starts (docs/results.md)."""
    face_once: bool = True
    """At a goal node, turn to face its view once; then the action head steers for the rest of
    the visit (`goal_visit_steps`) without being turned back to the node's heading (the two
    undid each other's turns until the node was given up). Measured level alone: 86 -> 88 of
    3 x 45 random starts with `free_unstick` (docs/results.md)."""


COLOUR_BINS = (12, 4)  # hue x saturation bins of `colour_histograms`
COLOUR_PRESENT = 0.01  # a goal image's colour counts when its bin covers at least this share of it


def _small_grey(frame: np.ndarray) -> np.ndarray:
    """A view as the labeler and the blocked-move check compare it: grey, 48 px wide."""
    import cv2

    g = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY)
    return cv2.resize(g, (48, max(8, round(g.shape[0] * 48 / g.shape[1]))), interpolation=cv2.INTER_AREA)


def goal_views(goal: np.ndarray, count: int, seed: int = 0) -> np.ndarray:
    """``count`` views of a goal image as the robot might see its object from near the goal
    image's pose: random crops of 55-100 % of the side (nearer), shifted, flipped, brighter or
    darker, resized back to the image's size (N, H, W, 3) uint8. Deterministic from ``seed``."""
    import cv2

    rng = np.random.default_rng(seed)
    h, w = goal.shape[:2]
    out = np.empty((count, h, w, 3), np.uint8)
    for k in range(count):
        s = rng.uniform(0.55, 1.0)
        ch, cw = max(8, int(h * s)), max(8, int(w * s))
        y, x = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
        view = cv2.resize(np.ascontiguousarray(goal[y:y + ch, x:x + cw]), (w, h), interpolation=cv2.INTER_AREA)
        if rng.random() < 0.5:
            view = view[:, ::-1]
        out[k] = np.clip(view.astype(np.float32) * rng.uniform(0.8, 1.2), 0, 255).astype(np.uint8)
    return out


def fit_goal_detector(positives: np.ndarray, negatives: np.ndarray) -> tuple[np.ndarray, float]:
    """(weights, bias) of a logistic regression telling ``positives`` (the goal's views, centred
    unit features) from ``negatives`` (the video's other frames), classes weighted equally."""
    from sklearn.linear_model import LogisticRegression

    x = np.concatenate([positives, negatives])
    y = np.r_[np.ones(len(positives)), np.zeros(len(negatives))]
    clf = LogisticRegression(C=1.0, class_weight="balanced", max_iter=500).fit(x, y)
    return clf.coef_[0].astype(np.float32), float(clf.intercept_[0])


def colour_histograms(images: np.ndarray, side: int = 48) -> np.ndarray:
    """(N, H, W, 3) uint8 RGB -> (N, 12 * 4) share of each image's pixels per hue x saturation
    bin, at ``side`` x ``side`` pixels; grey, white and dark pixels (saturation or value below
    40 of 255) are in no bin."""
    import cv2

    nh, ns = COLOUR_BINS
    out = np.zeros((len(images), nh * ns), dtype=np.float32)
    for i, image in enumerate(images):
        small = cv2.resize(np.ascontiguousarray(image), (side, side), interpolation=cv2.INTER_AREA)
        hsv = cv2.cvtColor(small, cv2.COLOR_RGB2HSV).astype(np.int64)
        keep = (hsv[..., 1] >= 40) & (hsv[..., 2] >= 40)
        b = (hsv[..., 0] * nh // 180) * ns + np.minimum(hsv[..., 1] * ns // 256, ns - 1)
        out[i] = np.bincount(b[keep], minlength=nh * ns)[: nh * ns] / float(side * side)
    return out


def colour_match(node_hist: np.ndarray, goal_hist: np.ndarray) -> np.ndarray:
    """Per node, 0..1: how much of the goal image's distinctive colours its frame shows. A bin
    covering at least COLOUR_PRESENT of the goal image weighs log(its share of the goal image /
    its mean share of the frames), at least 0; the score is the weighted overlap
    min(frame share, goal share) over the weighted goal shares (0 when no colour counts)."""
    mean = node_hist.mean(0) + 1e-4
    w = np.where(goal_hist >= COLOUR_PRESENT, np.log(np.maximum(goal_hist / mean, 1.0)), 0.0)
    total = float((goal_hist * w).sum())
    if total <= 0:
        return np.zeros(len(node_hist))
    return (np.minimum(node_hist, goal_hist[None]) * w).sum(1) / total


def advance_scores(score: np.ndarray, forward: np.ndarray, steps: int) -> np.ndarray:
    """Node scores moved ``steps`` nodes forward along the walk (NavigatorConfig.goal_advance):
    node i's score goes to the node reached from i by at most ``steps`` moves straight on
    (``forward[k]``: the move from node k to node k + 1 went straight on); where several
    arrive, the best; a node none reaches gets the lowest score."""
    score = np.asarray(score, dtype=np.float64)
    forward = np.asarray(forward, dtype=bool)
    to = np.arange(len(score))
    for _ in range(int(steps)):
        to = np.where(forward[to], np.minimum(to + 1, len(score) - 1), to)
    out = np.full(len(score), score.min())
    np.maximum.at(out, to, score)
    return out


def _option_value(key: str, default, value):
    """An option given as text (a probe's --set, a config file) in the type of its default:
    "false" is False for a switch, not the truth of a non-empty string."""
    if isinstance(default, bool) and isinstance(value, str):
        if value.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"navigator option {key!r} is true or false, got {value!r}")
        return value.lower() in ("true", "1")
    return type(default)(value)


class HierarchicalNavigator:
    """NOLO-H; see the module docstring. ``reset`` / ``act`` as every nolo navigator."""

    name = "hierarchical"
    needs_labels = True

    def __init__(self, place_model: str | os.PathLike, config: NavigatorConfig | dict | None = None, seed: int = 0,
                 label_backend: str = "dis", num_threads: int | None = 1, feature_cache: str | os.PathLike | None = None,
                 local_policy: str | os.PathLike | None = None, runtime: str = "onnx", **overrides):
        """``place_model``: a file written by `nolo train-place`. ``feature_cache``: a folder where
        the encoder features of context videos are kept by content hash, so evaluation workers
        and later runs encode each video once. ``local_policy``: a trained NOLO run (or bundle)
        that steers instead of the place model's action head near the goal, and instead of the
        collector's walk where the map cannot help (not placed on it, goal not in the video);
        it sees every frame, as it was trained to. ``runtime``: what runs the networks at every
        step (the frame encoder on the views met, the place model on them), "onnx" (ONNX
        Runtime: 2-3x faster on the CPU at a few views a step; nolo.model.runtime) or "torch";
        context videos and goal images are encoded with PyTorch either way (the feature cache
        holds its features). Other keyword arguments set NavigatorConfig fields
        (``stop_threshold=1.0``, ``graph.link_radius=1.0``)."""
        from nolo.model.encoders import build_goal_encoder
        from nolo.model.place_model import load_place_model
        from nolo.model.runtime import PlaceSteps, onnx_runtime_encoder

        if isinstance(config, dict):
            config = NavigatorConfig(**config)
        cfg = config or NavigatorConfig()
        if runtime not in ("onnx", "torch"):
            raise ValueError(f"runtime must be 'onnx' or 'torch', got {runtime!r}")
        for k, v in overrides.items():  # flat keys from a method spec: stop_threshold=1.0, ...
            section, _, name = k.partition(".")
            if name and section in ("graph", "localiser") and hasattr(getattr(cfg, section), name):
                target, field_name = getattr(cfg, section), name
            elif hasattr(cfg, k) and k not in ("graph", "localiser"):
                target, field_name = cfg, k
            else:
                raise ValueError(f"unknown navigator option {k!r}")
            setattr(target, field_name, _option_value(k, getattr(target, field_name), v))
        if cfg.goal_match not in GOAL_MATCHES:
            raise ValueError(f"goal_match must be one of {', '.join(GOAL_MATCHES)}, got {cfg.goal_match!r}")
        if cfg.view_match not in VIEW_MATCHES:
            raise ValueError(f"view_match must be one of {', '.join(VIEW_MATCHES)}, got {cfg.view_match!r}")
        if cfg.pixel_temperature <= 0:
            raise ValueError(f"pixel_temperature must be > 0, got {cfg.pixel_temperature}")
        if cfg.stall_window < 2 or cfg.escape_steps < 0 or cfg.goal_temperature <= 0 or cfg.arrive_steps < 0:
            raise ValueError(f"need stall_window >= 2, escape_steps >= 0, goal_temperature > 0 and arrive_steps >= 0, "
                             f"got {cfg.stall_window}, {cfg.escape_steps}, {cfg.goal_temperature}, {cfg.arrive_steps}")
        if cfg.stop_object_views < 1:
            raise ValueError(f"stop_object_views must be >= 1, got {cfg.stop_object_views}")
        if cfg.object_arrive_steps < 0:
            raise ValueError(f"object_arrive_steps must be >= 0, got {cfg.object_arrive_steps}")
        check_localiser(cfg.localiser)
        if cfg.view_candidates < 0:
            raise ValueError(f"view_candidates must be >= 0 (0: every node), got {cfg.view_candidates}")
        if cfg.goal_advance < 0 or cfg.goal_colour < 0:
            raise ValueError(f"need goal_advance >= 0 and goal_colour >= 0, got {cfg.goal_advance}, {cfg.goal_colour}")
        if cfg.goal_detector < 0 or cfg.stop_detect_steps < 1:
            raise ValueError(f"need goal_detector >= 0 (0: off) and stop_detect_steps >= 1, "
                             f"got {cfg.goal_detector}, {cfg.stop_detect_steps}")
        if cfg.stop_detect <= 1 and cfg.goal_detector == 0:
            raise ValueError(f"stop_detect={cfg.stop_detect} needs the goal detector: set goal_detector (e.g. 32)")
        if cfg.closure_candidates < 0:
            raise ValueError(f"closure_candidates must be >= 0 (0: every node), got {cfg.closure_candidates}")
        if cfg.explore not in EXPLORERS:
            raise ValueError(f"explore must be one of {', '.join(EXPLORERS)}, got {cfg.explore!r}")
        if not cfg.closure_max_gap >= 0:
            raise ValueError(f"closure_max_gap must be >= 0 steps (0: keep every closure), got {cfg.closure_max_gap}")
        self.cfg = cfg
        if num_threads:
            torch.set_num_threads(int(num_threads))
        self.model = load_place_model(place_model)
        self.mcfg = self.model.cfg
        self.object_head = None
        if cfg.object_head:
            from nolo.model.goal_object import load_goal_object_head

            self.object_head = load_goal_object_head(cfg.object_head)
            head, place = (self.object_head.encoder, self.object_head.image_size), (self.mcfg.encoder, self.mcfg.image_size)
            if head != place:
                raise ValueError(f"object_head {cfg.object_head} reads {head[0]} features at {head[1]} px, "
                                 f"the place model's are {place[0]} at {place[1]} px")
        elif cfg.stop_object <= 1:
            raise ValueError(f"stop_object={cfg.stop_object} needs an object_head")
        self.uses_pixels = cfg.view_match.startswith("pixels") or cfg.goal_match.startswith("pixels")
        if self.uses_pixels and self.model.pixels is None:
            which = "view_match" if cfg.view_match.startswith("pixels") else "goal_match"
            raise ValueError(f"{which}={getattr(cfg, which)} needs a place model with a pixel descriptor; "
                             f"{place_model} has none (train it with `nolo train-place --pixel-steps 800`)")
        self.uses_free_space = cfg.free_space and self.model.free_net is not None
        if cfg.free_space and self.model.free_net is None:
            warnings.warn(f"{place_model} has no free-space head: the navigator explores as the collector walks "
                          f"(train the place model again with `nolo train-place` for one, or set free_space=false)", stacklevel=2)
        self.encoder = build_goal_encoder(self.mcfg.encoder, self.mcfg.encoder_weights)
        threads = int(num_threads or torch.get_num_threads())
        self.view_encoder = self.encoder if runtime == "torch" else onnx_runtime_encoder(self.encoder, self.mcfg.image_size, threads)
        self.place_steps = PlaceSteps(self.model, runtime, threads)
        self.turn = math.radians(self.mcfg.turn_degrees)
        self.turns_per_circle = max(1, round(2 * math.pi / self.turn))
        if feature_cache is not None:
            from nolo.validation import check_output_dir

            check_output_dir(feature_cache, "feature_cache")
        self.feature_cache = None if feature_cache is None else Path(feature_cache)
        self.seed = int(seed)
        self.label_backend = label_backend
        self.rng = np.random.default_rng(self.seed)
        self._maps: OrderedDict[str, dict] = OrderedDict()
        self._last_video: tuple[np.ndarray, str] | None = None  # (read-only frames, their digest)
        self.local = None
        if local_policy is not None:
            from nolo.serving.policy import NoloPolicy

            self.local = NoloPolicy(local_policy, stop_threshold=1.0, seed=self.seed, num_threads=num_threads)
        self.map = None

    # ------------------------------------------------------------------ features
    @torch.no_grad()
    def _features(self, frames: np.ndarray, views: bool = False) -> torch.Tensor:
        """Encoder features of frames; ``views``: views met while navigating (`view_encoder`)."""
        from nolo.model.encoders import encode_frames, resize_frames

        frames = np.asarray(frames)
        if frames.ndim == 3:
            frames = frames[None]
        return encode_frames(self.view_encoder if views else self.encoder, resize_frames(frames, self.mcfg.image_size))

    def _video_features(self, frames: np.ndarray, digest: str, index: np.ndarray) -> torch.Tensor:
        """Encoder features of the frames ``index`` of a video (the graph's nodes: the frames
        a blocked move repeated are left out, and not encoded), through the feature cache when
        there is one."""
        if self.feature_cache is None:
            return self._features(frames[index])
        from safetensors.torch import load_file, save_file

        from nolo.model.encoders import FeatureCache

        m = self.mcfg
        which = digest if len(index) == len(frames) else f"{digest}-{content_digest(np.asarray(index, np.int64))}"
        path = FeatureCache(self.feature_cache).path(which, m.encoder, m.image_size, m.encoder_weights)  # its file naming
        if path.is_file():
            try:
                feats = load_file(str(path))["features"]
                if len(feats) == len(index):
                    return feats.float()
            except Exception:  # noqa: BLE001 - a damaged cache file is recomputed
                pass
        feats = self._features(frames[index])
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
        frames_key = self._video_digest(frames)  # the map cache and the feature cache both key on it
        key = frames_key if context_actions is None else frames_key + content_digest(np.asarray(context_actions, np.int64))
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
        walk = ContextGraph.from_labels(actions, context_static, self.mcfg.turn_degrees, self.cfg.graph)
        feats = self._video_features(frames, frames_key, walk.frames)
        mean = feats.mean(0)
        with torch.no_grad():
            emb = self.model.embed(feats, mean)
            pair_b = self.model.pair_terms(emb)  # the nodes' share of every view match (pair_rows)
        closures = self._visual_closures(emb)
        poses = walk.poses
        if self.cfg.correct_drift and len(closures):
            from nolo.navigation.posegraph import reject_closures

            steps = np.hypot(*np.diff(walk.poses[:, :2], axis=0).T)
            poses, kept = reject_closures(walk.poses, steps, closures, self.turn, self.cfg.closure_max_gap)
            closures = closures[kept]
        graph = ContextGraph(poses, walk.frames, self.cfg.graph)
        graph.add_closures(closures)
        forward = np.zeros(len(walk.frames), dtype=bool)  # the move from each node to the next went straight on
        forward[:-1] = actions[walk.frames[1:] - 1] == int(Action.MOVE_FORWARD)
        m = {"graph": graph, "mean": mean, "emb": emb, "pair_b": pair_b, "closures": closures, "odometry": walk.poses,
             "unit": torch.nn.functional.normalize(feats - mean, dim=1), "forward": forward}
        if self.cfg.goal_colour > 0:
            m["colour"] = colour_histograms(frames[walk.frames])
        if self.uses_pixels:
            from nolo.model.place_model import pixel_frames

            small = pixel_frames(frames[walk.frames], self.mcfg.pixel_size)
            m["pixel_mean"] = small.float().mean(0)
            m["pixel"] = self.model.describe(small, m["pixel_mean"])
        self.map = m
        self._maps[key] = m
        while len(self._maps) > CACHE_SIZE:
            self._maps.popitem(last=False)
        return m

    def _video_digest(self, frames: np.ndarray) -> str:
        """`content_digest` of the video. The same read-only array given again (an evaluator's
        video, episode after episode: 0.1 s a time for 900 frames) is not hashed again; it owns
        its bytes and cannot be written, so they are the ones hashed. The navigator keeps a
        reference to that one array until another video comes."""
        last = self._last_video
        if last is not None and last[0] is frames and not frames.flags.writeable:
            return last[1]
        key = content_digest(frames)
        fixed = not frames.flags.writeable and frames.flags.owndata
        self._last_video = (frames, key) if fixed else None
        return key

    @torch.no_grad()
    def _visual_closures(self, emb: torch.Tensor) -> np.ndarray:
        """Loop closures the place model sees: for every `closure_stride`-th node q, the node j
        farther than `graph.loop_min_gap` frames away that it is most surely the same place as
        (at least `graph.visual_threshold`), kept when the walk agrees around it: the nodes
        next to q and to j along their walks (q+k, j+k for k = -2..2) must be the same place
        too on average (`closure_sequence`), as they are when a walk passes a place again
        the same way. Single-view matches alone join look-alike places."""
        g = self.cfg.graph
        n = len(emb)
        out = []
        ks = np.array([-2, -1, 1, 2])
        queries = np.arange(2, n - 2, max(1, self.cfg.closure_stride))
        k = self.cfg.closure_candidates
        unit = torch.nn.functional.normalize(emb, dim=1) if k > 0 else None
        for chunk in np.array_split(queries, max(1, len(queries) // 32)):  # 32 x n pairs at a time
            if k > 0:  # score only each query's k most similar nodes (cosine) outside its own stretch
                cos = (unit[torch.from_numpy(chunk)] @ unit.T).numpy()
                cand = np.empty((len(chunk), min(k, n)), dtype=np.int64)
                for r, q in enumerate(chunk):
                    cos[r, max(0, q - g.loop_min_gap): q + g.loop_min_gap + 1] = -np.inf
                    cos[r, :2] = cos[r, n - 2:] = -np.inf
                    cand[r] = np.argpartition(-cos[r], cand.shape[1] - 1)[: cand.shape[1]]
                e_cand = emb[torch.from_numpy(cand)]  # (queries, k, d)
                logits = self.model.pair(emb[torch.from_numpy(chunk)][:, None], e_cand).same_logit
                same = np.zeros((len(chunk), n), dtype=np.float32)
                np.put_along_axis(same, cand, torch.sigmoid(logits).numpy(), axis=1)  # the band is zeroed below
            else:
                same = torch.sigmoid(self.model.same_logits(emb[torch.from_numpy(chunk)], emb)).numpy()
            for q, p in zip(chunk, same, strict=True):
                p[max(0, q - g.loop_min_gap): q + g.loop_min_gap + 1] = 0.0
                p[:2] = p[n - 2:] = 0.0
                j = int(np.argmax(p))
                if p[j] < g.visual_threshold:
                    continue
                around = torch.sigmoid(self.model.pair(emb[torch.from_numpy(q + ks)], emb[torch.from_numpy(j + ks)]).same_logit)
                if float(around.mean()) >= self.cfg.closure_sequence:
                    out.append((int(q), j))
        return np.asarray(out, dtype=np.int64).reshape(-1, 2)

    @torch.no_grad()
    def _goal_embedding(self, goal_image) -> torch.Tensor:
        from nolo.serving.policy import load_image

        self.goal_rgb = load_image(goal_image)
        self.goal_features = self._features(self.goal_rgb)
        self.goal_unit = self._centred_unit(self.goal_features[0])
        e_goal = self._embed(self.goal_features)[0]
        self.goal_terms = self.model.pair_terms(e_goal[None])  # the goal's share of every step's pair_rows
        return e_goal

    @torch.no_grad()
    def locate_goal(self, goal_image) -> tuple[np.ndarray, np.ndarray]:
        """Goal nodes (best first) and the place model's P(goal view within goal_steps of the
        node) at each; ``goal_scores`` keeps every node's ranking score (`goal_match`)."""
        e_goal = self._goal_embedding(goal_image)
        place = self.model.pair(self.map["emb"], e_goal).within(self.cfg.goal_steps).numpy()
        self.goal_embedding = e_goal
        score = place
        mode = self.cfg.goal_match
        if mode != "place":
            bonus = None
            if self.cfg.goal_colour > 0 and "colour" in self.map:
                bonus = self.cfg.goal_colour * colour_match(self.map["colour"], colour_histograms(self.goal_rgb[None])[0])
            if mode.startswith("pixels"):
                sim = self._pixel_similarity(self.goal_rgb)
                if bonus is not None:  # the colour term in units of the feature cosine's temperature
                    sim = sim + bonus * self.cfg.pixel_temperature / self.cfg.goal_temperature
                pixel = np.exp((sim - sim.max()) / self.cfg.pixel_temperature)
                score = pixel if mode == "pixels" else pixel * self._feature_match(self.goal_unit, bonus=bonus)
            else:
                near_best = self._feature_match(self.goal_unit, bonus=bonus)
                score = near_best if mode == "features" else place * near_best
        if self.cfg.goal_advance > 0:
            score = advance_scores(score, self.map["forward"], self.cfg.goal_advance)
        order = np.argsort(-score)
        best = float(score[order[0]])
        keep = order[(score[order] >= self.cfg.goal_relative * best)][: self.cfg.max_goal_nodes]
        self.goal_scores = score
        self.goal_present = float(place.max())
        self.detector = None
        if self.cfg.goal_detector > 0:
            unit = self.map["unit"].numpy()
            cos = unit @ self.goal_unit.numpy()
            far = cos < np.quantile(cos, 0.97)  # the frames most like the goal image may show it near
            views = np.concatenate([self.goal_rgb[None], goal_views(self.goal_rgb, self.cfg.goal_detector)])
            pos = torch.nn.functional.normalize(self._features(views) - self.map["mean"], dim=1).numpy()
            self.detector = fit_goal_detector(pos, unit[far])
        return keep, place[keep]

    def reset(self, context_frames, goal_image, context_actions=None, seed: int | None = None,
              context_static=None) -> None:
        from nolo.serving.policy import load_image

        """Prepare the map of ``context_frames`` (a video path or (N, H, W, 3) frames; None: no
        video, the navigator only explores and approaches what it sees) and locate the goal."""
        if context_frames is None:
            self.map = {"graph": None, "mean": self.model.global_mean, "emb": None}
            self.goal_embedding = self._goal_embedding(goal_image)
            self.goal_nodes, self.goal_confidence, self.goal_scores = np.zeros(0, np.int64), np.zeros(1), np.zeros(0)
            self.goal_present = 0.0
            self.detector = None
        else:
            self.prepare(context_frames, context_actions, context_static)
            self.goal_nodes, self.goal_confidence = self.locate_goal(goal_image)
        self.goal_in_video = bool(self.goal_present >= self.cfg.goal_absent)
        self.rng = np.random.default_rng(self.seed if seed is None else [self.seed, int(seed)])
        self.given_up: set[int] = set()
        if self.local is not None:  # without a video it runs as the paper's NOLO-C: no context
            self.local.use_context = context_frames is not None
            goal = load_image(goal_image)
            self.local.reset(context_frames if context_frames is not None else np.stack([goal, goal]), goal,
                             context_actions=context_actions, seed=seed)
        self._replan()
        self.pose = None  # (x, y, heading) on the map, or None: not localised
        self.margin = 0.0
        self.match_max = 0.0  # the view's best match with any node this step (0 without a map)
        self.localiser = None
        if self.map["graph"] is not None:
            if "localiser" not in self.map:  # its look-up tables are built once per map
                self.map["localiser"] = ParticleLocaliser(self.map["graph"].poses, self.turn, self.cfg.localiser)
            # its own particles over the shared tables: navigators made by spawn() share the map
            self.localiser = copy.copy(self.map["localiser"])
            self.localiser.rng = self.rng
            self.localiser.reset()
        self.last_action = None
        self.detect_run = 0  # views in a row the goal detector was sure of (`stop_detect`)
        self.object_run = 0  # views in a row that passed `stop_object`
        self.last_small = None
        self.last_frame, self.last_features = None, None
        self.disagree = 0
        self.detour = 0
        self.unstick_turns, self.unstick_dir = 0, int(Action.TURN_LEFT)
        self.faced_node = -1  # the goal node whose view the robot last turned to face
        self.blocked_on_map = 0
        self.last_mode = None
        self.at_goal_steps = 0
        self.explore_turns = 0
        self.explore_dir = int(Action.TURN_LEFT)
        self.free = None  # this view's free-space probabilities (FREE_BINS), with cfg.free_space
        self.trust_forward = False  # a full turn found no open view: try forward whatever the head says
        self.look_around = 0
        self.own_xy = (0.0, 0.0)  # the robot's own odometry, map-free: what the progress check reads
        self.own_heading = 0.0
        self.obstacles = ObstacleMemory()
        self.obstacles.visit(*self.own_xy)
        self.explorer = self.wall = None  # `explore` "frontier" / "wall" (nolo.experimental.exploration)
        if self.cfg.explore != "collector":
            from nolo.experimental.exploration import FrontierExplorer, WallFollower

            self.explorer, self.wall = FrontierExplorer(self.obstacles), WallFollower(self.cfg.free_refused)
        self.recent: deque[tuple[float, float]] = deque(maxlen=self.cfg.stall_window)
        self.escape = 0
        self.arriving = -1  # steps left before STOP once the goal view matched; -1: not arriving
        self.trace: list[dict] = []  # per step: pose estimate, node, waypoint, mode (for pictures and probes)

    def _replan(self) -> None:
        if self.map["graph"] is None:
            self.active_goals, self.cost, self.pred = np.zeros(0, np.int64), None, None
            self.active_goal_set = set()
            return
        goals = [int(g) for g in self.goal_nodes if int(g) not in self.given_up]
        if not goals and self.given_up and len(self.goal_scores):
            # every goal node was visited and did not show the goal: the next best nodes,
            # ranked as before among those not given up, instead of exploring for the rest
            order = [int(n) for n in np.argsort(-self.goal_scores) if int(n) not in self.given_up]
            if order:
                best = float(self.goal_scores[order[0]])
                goals = [n for n in order if self.goal_scores[n] >= self.cfg.goal_relative * best][: self.cfg.max_goal_nodes]
                self.goal_nodes = np.asarray(goals, dtype=np.int64)
        self.active_goals = np.asarray(goals, dtype=np.int64)
        self.active_goal_set = set(goals)
        if len(goals) == 0:
            self.cost, self.pred = None, None
            return
        conf = self.goal_scores[self.active_goals]
        # a less likely goal node counts as farther: -log of its score relative to the best, in
        # steps, at most -log(1e-6) (never negative: the next best nodes' scores can all be tiny)
        top = float(conf.max())
        start = 4.0 * np.log(top / np.maximum(conf, 1e-6 * top)) if top > 0 else np.zeros(len(conf))
        self.cost, self.pred = self.map["graph"].plan(self.active_goals, start)

    # ------------------------------------------------------------------ acting
    def _blocked(self, frame: np.ndarray) -> bool:
        import cv2

        from nolo.labeling.rule import STATIC_MAD

        small = _small_grey(frame)
        blocked = (self.last_action == Action.MOVE_FORWARD and self.last_small is not None
                   and float(cv2.absdiff(small, self.last_small).mean()) < STATIC_MAD)
        self.last_small = small
        return blocked

    def _dead_reckon(self, action: int, blocked: bool) -> None:
        """Carry the robot's own map-free odometry (the progress check's) and the pose estimate
        by its own move (exact steps and turns)."""
        if action == Action.MOVE_FORWARD and blocked:
            self.obstacles.refused(*self.own_xy, self.own_heading)
        elif action == Action.MOVE_FORWARD:
            self.own_xy = (self.own_xy[0] + math.cos(self.own_heading), self.own_xy[1] + math.sin(self.own_heading))
            self.obstacles.visit(*self.own_xy)
        elif action in (Action.TURN_LEFT, Action.TURN_RIGHT):
            self.own_heading += self.turn if action == Action.TURN_LEFT else -self.turn
        if self.pose is None:
            return
        x, y, h = self.pose
        if action == Action.MOVE_FORWARD and not blocked:
            x, y = x + math.cos(h), y + math.sin(h)
        elif action == Action.TURN_LEFT:
            h += self.turn
        elif action == Action.TURN_RIGHT:
            h -= self.turn
        self.pose = (x, y, h)

    def _track(self, best: tuple[float, float, float], margin: float) -> None:
        """Place the robot when the particles agree; once placed, the own moves carry the
        estimate, and it jumps to the particles' pose only when they confidently disagree for
        `relocalise_after` steps in a row (relocalisation)."""
        self.margin = margin
        confident = self.cfg.localiser.confident
        if self.pose is None:
            if margin >= confident:
                self.pose = best
            return
        far = math.hypot(best[0] - self.pose[0], best[1] - self.pose[1]) > self.cfg.relocalise_distance
        self.disagree = self.disagree + 1 if (far and margin >= 2 * confident) else 0
        if self.disagree >= self.cfg.relocalise_after:
            self.pose, self.disagree = best, 0

    def _steer(self, target_xy) -> int:
        x, y, h = self.pose
        if self.cfg.plan_around:  # in the robot's own frame, where its bumps are kept
            dh = self.own_heading - h
            dx, dy = target_xy[0] - x, target_xy[1] - y
            ox, oy = self.own_xy
            target = (ox + dx * math.cos(dh) - dy * math.sin(dh), oy + dx * math.sin(dh) + dy * math.cos(dh))
            return self.obstacles.steer(self.own_xy, self.own_heading, target, math.radians(self.cfg.face_degrees))
        bearing = float(wrap(math.atan2(target_xy[1] - y, target_xy[0] - x) - h))
        if abs(bearing) > math.radians(self.cfg.face_degrees):
            return int(Action.TURN_LEFT if bearing > 0 else Action.TURN_RIGHT)
        return int(Action.MOVE_FORWARD)

    def _explore(self, blocked: bool, collector: bool = False) -> int:
        """The local policy's action, or (always when ``collector``) the collector's walk:
        forward until blocked, then 1-3 turns one way."""
        if self.local_action is not None and not collector:
            return self.local_action
        if self.cfg.explore == "wall":
            return self.wall.act(self.last_action, blocked, self.free)
        if self.free is not None and self.cfg.explore == "frontier":
            action = self.explorer.act(self.own_xy, self.own_heading, math.radians(self.cfg.face_degrees))
            if action is not None:
                return action
        if self.free is not None:
            return self._explore_free(blocked)
        if self.explore_turns > 0:
            self.explore_turns -= 1
            return self.explore_dir
        if blocked:
            self.explore_turns = int(self.rng.choice([1, 2, 3], p=[0.5, 0.3, 0.2])) - 1
            if self.rng.random() < 0.3:
                self.explore_dir = int(Action.TURN_RIGHT if self.explore_dir == Action.TURN_LEFT else Action.TURN_LEFT)
            return self.explore_dir
        return int(Action.MOVE_FORWARD)

    def _explore_free(self, blocked: bool) -> int:
        """The collector's walk by the free-space head: forward while the view has room, and
        after a refused move (or before one the head foresees) turn one way until it has."""
        cfg = self.cfg
        if self.explore_turns > 0:
            if self._room_ahead():
                self.explore_turns = 0
                return int(Action.MOVE_FORWARD)
            self.explore_turns -= 1
            if self.explore_turns == 0:  # a whole turn and nothing open: forward, whatever the head says
                self.trust_forward = True
            return self.explore_dir
        if blocked or (float(self.free[0]) >= cfg.free_refused and not self.trust_forward):
            self.trust_forward = False
            self.explore_turns = self.turns_per_circle - 1
            if self.rng.random() < 0.3:
                self.explore_dir = int(Action.TURN_RIGHT if self.explore_dir == Action.TURN_LEFT else Action.TURN_LEFT)
            return self.explore_dir
        return int(Action.MOVE_FORWARD)

    def _room_ahead(self) -> bool:
        """The free-space head's call that a turning robot may go forward: P(at least 3 steps
        free) >= `free_open` (where the explore and unstick turns stop)."""
        return float(self.free[2:].sum()) >= self.cfg.free_open

    def spawn(self) -> HierarchicalNavigator:
        """Another navigator for one more episode at a time (`act_together`): it shares this
        one's place model, encoder and prepared maps, and keeps its own episode state."""
        if self.local is not None:
            raise ValueError("a navigator with a local_policy steps one episode at a time (no spawn)")
        other = copy.copy(self)
        other.map = None
        other.__dict__.pop("goal_nodes", None)  # act() before reset() is an error in the copy too
        return other

    @classmethod
    @torch.no_grad()
    def act_together(cls, navigators: list[HierarchicalNavigator], observations) -> list[int]:
        """`act` for several navigators at once, one episode each (made by `spawn`): the frame
        encoder runs once on all their views, in batches of at most `ENCODER_BATCH`, where its
        features are the same to the bit as one view at a time, so every navigator acts as it
        would alone. A view equal to the navigator's last (a blocked move) is not encoded again."""
        frames = [np.asarray(o) for o in observations]
        if len(frames) != len(navigators):
            raise ValueError(f"act_together needs one observation per navigator, got {len(frames)} for {len(navigators)}")
        for nav in navigators:
            if nav.map is None or not hasattr(nav, "goal_nodes"):
                raise ValueError("call reset(context_frames, goal_image) before act()")
            if nav.encoder is not navigators[0].encoder:
                raise ValueError("act_together needs navigators that share one encoder (made by spawn())")
        feats: list[torch.Tensor | None] = [None] * len(frames)
        todo = []
        for i, (nav, frame) in enumerate(zip(navigators, frames, strict=True)):
            if nav.last_frame is not None and np.array_equal(frame, nav.last_frame):
                feats[i] = nav.last_features
            else:
                todo.append(i)
        for chunk in range(0, len(todo), ENCODER_BATCH):
            idx = todo[chunk: chunk + ENCODER_BATCH]
            batch = navigators[0]._features(np.stack([frames[i] for i in idx]), views=True)
            for row, i in enumerate(idx):
                feats[i] = batch[row: row + 1]
        return [nav._act_on(frame, f) for nav, frame, f in zip(navigators, frames, feats, strict=True)]

    def act(self, observation) -> int:
        return self.act_together([self], [observation])[0]

    @torch.no_grad()
    def _act_on(self, frame: np.ndarray, feats: torch.Tensor) -> int:
        """One step from the view and its encoder features (1, feature_dim)."""
        blocked = self._blocked(frame)
        self.last_frame, self.last_features = frame.copy(), feats
        e_obs, free = self.place_steps.views(feats, self.map["mean"])
        e_obs = e_obs[0]
        if self.last_action is not None:
            if self.localiser is not None:
                self.localiser.move(self.last_action, blocked)
            self._dead_reckon(self.last_action, blocked)
        self.recent.append(self.own_xy)
        unit = self._centred_unit(feats[0])
        if self.localiser is not None:
            match = self._view_match(unit, e_obs)
            self.localiser.observe(match)
            self.match_max = float(match.max())
            self._track(*self.localiser.estimate())
            self.last_match = match  # per node, this step's view match (probes read it)
        if self.uses_free_space:
            self.free = free[0].softmax(-1).numpy()
            if self.cfg.explore == "frontier":
                self.explorer.see(self.own_xy, self.own_heading, self.free)
        to_goal = self.place_steps.pair_rows(e_obs, self.goal_embedding[None], self.goal_terms)
        to_goal = PairOutput(to_goal.steps_logits[0], to_goal.same_logit[0], to_goal.action_logits[0])
        self.local_action = None if self.local is None else int(self.local.act(frame))
        goal_cos = float(unit @ self.goal_unit)
        step = {"blocked": blocked, "margin": round(float(self.margin), 2), "goal_cos": round(goal_cos, 4),
                "view_match": round(self.match_max, 4)}
        if self.object_head is not None:
            logit = self.object_head(unit[None], self.goal_unit[None])[0, 1]
            step["object_region"] = round(float(torch.sigmoid(logit)), 4)
            sure = step["object_region"] >= self.cfg.stop_object and goal_cos >= self.cfg.stop_object_cos
            self.object_run = self.object_run + 1 if sure else 0
        if self.detector is not None:
            w, b = self.detector
            step["goal_detect"] = round(float(1 / (1 + np.exp(-(float(unit.numpy() @ w) + b)))), 4)
            self.detect_run = self.detect_run + 1 if step["goal_detect"] >= self.cfg.stop_detect else 0
        action, mode = self._decide(to_goal, blocked, step, goal_cos)
        self.last_mode = mode
        step.update(mode=mode, action=int(action), pose=None if self.pose is None else tuple(self.pose))
        self.trace.append(step)
        self.last_action = int(action)
        return int(action)

    def _centred_unit(self, feats: torch.Tensor) -> torch.Tensor:
        """A frozen feature centred on the video's mean, at unit length (what every cosine here compares)."""
        return torch.nn.functional.normalize(feats - self.map["mean"], dim=0)

    def _feature_match(self, unit: torch.Tensor, cos: np.ndarray | None = None, bonus: np.ndarray | None = None) -> np.ndarray:
        """Per node: exp(-(best cosine - its cosine) / goal_temperature) for a `_centred_unit`
        feature (or its cosines with the nodes, ``cos``), plus ``bonus`` per node when given;
        1 at the most similar node."""
        if cos is None:
            cos = (self.map["unit"] @ unit).numpy()
        if bonus is not None:
            cos = cos + bonus
        return np.exp((cos - cos.max()) / self.cfg.goal_temperature)

    def _pixel_similarity(self, image: np.ndarray) -> np.ndarray:
        """Per node: the dot product of the place model's pixel descriptors of ``image`` and of the node's frame."""
        from nolo.model.place_model import pixel_frames

        d = self.model.describe(pixel_frames(image, self.mcfg.pixel_size), self.map["pixel_mean"])[0]
        return (self.map["pixel"] @ d).numpy()

    @torch.no_grad()
    def _view_match(self, unit: torch.Tensor, e_obs: torch.Tensor) -> np.ndarray:
        """Per node: how well the view (its `_centred_unit` feature and embedding) matches it
        (`view_match`), for the particles."""
        mode = self.cfg.view_match
        cos = (self.map["unit"] @ unit).numpy()
        if mode == "features":
            return self._feature_match(unit, cos)
        k, emb = self.cfg.view_candidates, self.map["emb"]
        if mode.startswith("pixels"):
            sim = self._pixel_similarity(self.last_frame)
            pixel = np.exp((sim - sim.max()) / self.cfg.pixel_temperature)
            if mode == "pixels":
                match = pixel
            elif mode == "pixels-features":
                match = pixel * self._feature_match(unit, cos)
            else:  # "pixels-place": the place model scores the nodes the descriptor finds most alike
                match = np.zeros(len(sim), dtype=np.float64)
                cand = np.argpartition(-sim, k - 1)[:k] if 0 < k < len(sim) else np.arange(len(sim))
                match[cand] = pixel[cand] * self.model.pair(e_obs, emb[torch.from_numpy(cand)]).within(
                    self.cfg.localiser.match_steps).numpy()
            return match
        within = self.cfg.localiser.match_steps
        if 0 < k < len(cos):
            cand = np.argpartition(-cos, k - 1)[:k]
            place = np.zeros(len(cos), dtype=np.float32)
            rows = torch.from_numpy(cand)
            place[cand] = self.place_steps.pair_rows(e_obs, emb[rows], self.map["pair_b"][rows]).within(within).numpy()
        else:
            place = self.place_steps.pair_rows(e_obs, emb, self.map["pair_b"]).within(within).numpy()
        return place if mode == "place" else place * self._feature_match(unit, cos)

    def executed(self, action: int) -> None:
        """Say which action was really executed after the last act() (a replay, or a robot that
        overrode the choice): the dead-reckoning follows it."""
        self.last_action = int(action)

    def _decide(self, to_goal, blocked: bool, step: dict, goal_cos: float) -> tuple[int, str]:
        cfg = self.cfg
        p_stop = float(to_goal.within(cfg.stop_steps))
        p_near = float(to_goal.within(cfg.approach_steps))
        step["p_stop"], step["p_near"] = round(p_stop, 3), round(p_near, 3)
        if p_stop >= cfg.stop_threshold or self.detect_run >= cfg.stop_detect_steps:
            return int(Action.STOP), "stop"
        if self.arriving < 0 and goal_cos >= cfg.stop_cosine:
            self.arriving = cfg.arrive_steps
        if self.arriving < 0 and self.object_run >= cfg.stop_object_views:
            self.arriving = cfg.object_arrive_steps
        if self.arriving >= 0:  # the goal view matched: a few steps closer, then STOP
            if self.arriving == 0 or blocked:
                return int(Action.STOP), "stop"
            self.arriving -= 1
            return int(Action.MOVE_FORWARD), "arrive"
        if self.escape == 0 and len(self.recent) >= cfg.stall_window and math.dist(self.recent[0], self.recent[-1]) < cfg.stall_distance:
            self.escape, self.unstick_turns = cfg.escape_steps, 0
            self.recent.clear()
            if cfg.explore == "frontier" and self.last_mode in ("explore", "escape"):
                self.explorer.drop_target()  # the way to this frontier is where it got stuck
            self.pose, self.look_around, self.detour = None, 12, 0  # placed again from fresh views after the escape
        if self.escape > 0:
            self.escape -= 1
            return self._explore(blocked, collector=True), "escape"
        if p_near >= cfg.approach_threshold:
            if self.local_action is not None:
                return self.local_action, "approach"
            if blocked:
                return self._random_turn(), "approach"
            return int(to_goal.action_logits.argmax()), "approach"
        if self.unstick_turns > 0:  # `free_unstick`: turning after a blocked move until the view has room
            if self._room_ahead():
                self.unstick_turns = 0
                return int(Action.MOVE_FORWARD), "unstick"
            self.unstick_turns -= 1
            return self.unstick_dir if self.unstick_turns > 0 else int(Action.MOVE_FORWARD), "unstick"
        if self.detour:  # after a blocked move: a turn, then a step the new way
            self.detour -= 1
            return int(Action.MOVE_FORWARD), "unstick"
        # exploring by frontiers or walls: the explorer itself handles a refused move
        explorer_handles = self.last_mode in ("explore", "escape") and (
            cfg.explore == "wall" or (cfg.explore == "frontier" and self.explorer.target is not None))
        if blocked and not explorer_handles:
            on_map = self.last_mode in ("navigate", "goal_node")
            if on_map:
                # the map says the way is free: the estimate is wrong more often than the map
                self.blocked_on_map += 1
                if self.blocked_on_map >= cfg.blocked_relocalise:
                    self.pose, self.blocked_on_map = None, 0
                    self.look_around = 12  # relocalise while exploring, not by turning on the spot
            if not (on_map and cfg.plan_around and self.pose is not None):
                if cfg.free_unstick and self.free is not None:
                    self.unstick_dir = self._random_turn()
                    self.unstick_turns = self.turns_per_circle // 2
                    return self.unstick_dir, "unstick"
                self.detour = 1
                return self._random_turn(), "unstick"
        if self.pose is None or not self.goal_in_video or self.cost is None:
            if self.pose is None and self.map["graph"] is not None and self.look_around < 12:  # turn on the spot first: views to localise from
                self.look_around += 1
                return int(Action.TURN_LEFT), "localise"
            return self._explore(blocked), "explore"
        g = self.map["graph"]
        node, dist = self._follow_node()
        step["map_node"] = node
        if not np.isfinite(self.cost[node]):
            return self._explore(blocked), "explore"
        if self.pred[node] < 0 or node in self.active_goal_set and dist <= 1.0:
            # at a goal node: face its view; give it up if the goal does not show
            goal_h = g.poses[node, 2]
            self.at_goal_steps += 1
            if self.at_goal_steps > cfg.goal_visit_steps:
                near = g.tree.query_ball_point(g.poses[node, :2], 2.0)
                self.given_up.update(int(n) for n in near if n in self.active_goal_set)
                self.given_up.add(node)
                self.at_goal_steps = 0
                self._replan()
                return self._explore(blocked), "give_up"
            dh = float(wrap(goal_h - self.pose[2]))
            if abs(dh) > self.turn / 2 and not (cfg.face_once and self.faced_node == node):
                return int(Action.TURN_LEFT if dh > 0 else Action.TURN_RIGHT), "face_goal"
            self.faced_node = node
            if dist > 0.5:
                return self._steer(g.poses[node, :2]), "goal_node"
            return int(to_goal.action_logits.argmax()), "goal_node"
        self.at_goal_steps = 0
        wp = g.waypoint(node, self.pred, cfg.lookahead)
        step["waypoint"] = int(wp)
        return self._steer(g.poses[wp, :2]), "navigate"

    def _follow_node(self) -> tuple[int, float]:
        """The node whose way to the goal the robot follows, and its distance: the nearest
        (`follow_radius` 0), or the one within `follow_radius` steps beyond the nearest with the
        least distance plus way to go. Near a crossing of the walk the nearest node flips
        between passes whose ways differ, and the robot turns back and forth between them."""
        g = self.map["graph"]
        node, dist = g.nearest(self.pose[:2])
        if self.cfg.follow_radius <= 0 or self.cost is None:
            return int(node), float(dist)
        near = np.asarray(g.tree.query_ball_point(self.pose[:2], float(dist) + self.cfg.follow_radius), dtype=np.int64)
        if len(near) == 0:
            return int(node), float(dist)
        d = np.hypot(*(g.poses[near, :2] - np.asarray(self.pose[:2])).T)
        k = int(np.argmin(d + self.cost[near]))
        return int(near[k]), float(d[k])

    def _random_turn(self) -> int:
        return int(Action.TURN_LEFT if self.rng.random() < 0.5 else Action.TURN_RIGHT)
