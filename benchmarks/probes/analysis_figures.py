"""The paper's two analysis figures: where VN-Bert looks in its context frames with and without
the goal image (Grad-CAM), and how ordered in time each model's frame embeddings are (t-SNE).

    .venv/bin/python benchmarks/probes/analysis_figures.py DATASET --run NAME=RUN_DIR [--run ...] --out DIR
        [--place-model FILE] [--scene ID] [--family F] [--split unseen_room]
        [--episode 0 | --goal-frame K] [--obs-frame T] [--similar 3] [--others 2]
        [--no-goal zero|grey] [--perplexity 30] [--seed 0] [--cache-dir DIR]

The scene is ``--scene`` or the first scene of ``--split`` (``--family``: all families). Its
goal and observation: trajectory episode ``--episode`` of the scene (its goal image; the
observation is the context frame the episode starts from, ``context_step``), or with
``--goal-frame K`` frame K of the video as a hindsight goal (how training shows goals) and
the observation ``train.horizon`` kept frames before it. ``--obs-frame`` overrides either.

Writes into DIR:

    gradcam_<run>.png   one row per chosen context frame: the frame, its Grad-CAM saliency with
                        the real goal, the same without the goal (jet over the frame, each map
                        scaled to its own maximum), and in the last column the goal image and
                        the observation. Frames: the ``--similar`` context tokens most similar
                        to the goal (cosine of goal-encoder features centred on the video's
                        mean; never two within 2 tokens of each other), then ``--others``
                        tokens spread evenly over the rest of the video.
    tsne.png            one panel per model: the t-SNE (2-D, fixed random_state) of the
                        embeddings of the video's frames, coloured by frame index, consecutive
                        frames joined by a line.
    analysis.json       every number printed, per run and model.

Grad-CAM. The score is the one the run's greedy inference rule picks by: the Q value of the
action of A^beta (eq. 4, beta = 0.5) with the highest Q (a BC run, whose Q head never
trained: its policy logit), after one recurrent step from h_0 on the observation. Each
condition (with / without goal) takes the action it picks itself; both are printed. The
gradient of that score is taken with respect to the last spatial feature map of the frame
encoder (``nolo.model.encoders.build_encoder``, eval mode, not the batch-norm-folded copy the
feature cache is made with; a fine-tuned run's own encoder) for each chosen frame, re-encoded
with gradients and put back in its context token; the other tokens use the cached features
(``reencoded_max_rel_diff`` in the JSON: how far the re-encoded features are from the cached
ones, ~1e-6 when they agree). Frame features come from the feature cache training writes
(``--cache-dir``); a scene not in it is encoded once and added. The map is ReLU(sum_k mean(dS/dA_k) A_k). With EfficientNet-Lite0 at the ``cpu`` preset's
128 px that map is 4 x 4 cells: the saliency is coarse.

"Without the goal" (``--no-goal``): ``zero`` (default) gives the model zero goal features. The
goal enters VN-Bert only through a LayerNorm (``goal_norm``), which maps any constant vector
to its own bias: the candidates then see a fixed vector that carries no image at all. ``grey``
encodes a uniform mid-grey image instead (a real image, of nothing).

Printed per run: the mean absolute difference between the max-normalised maps with and
without the goal (0: the same focus, 1: disjoint; the mean over the chosen frames), and,
where the scene records per-frame object visibility (episode goals), the share of the raw
saliency of all chosen frames that falls on frames where the goal object is visible, with
and without the goal. The dataset has no object masks, so focus on the object itself within a
frame is not measured.

t-SNE. The frames are the video's frames without blocked moves (the first run's label set,
as it trained). VN-Bert: e^s, the adapter's output, which the temporal coherence loss (eq. 5)
acts on through the utility head. Place model (``--place-model``): its embedding of the
frozen features centred on the video's mean (``PlaceModel.embed``). Printed per model: the
mean distance between consecutive frames divided by the mean distance between all pairs, in
the 2-D t-SNE layout and in the embedding itself (lower: more ordered in time; about 1: no
temporal order). The same ratios, with no panel, for the frozen features the first run's
adapter reads (``tsne_reference``): the order there is before any training, so what the
adapter (and its temporal coherence loss) adds shows.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from nolo.actions import from_semantic
from nolo.data.dataset import Dataset, SceneRecord
from nolo.model.encoders import FeatureCache, build_encoder, build_goal_encoder, encode_frames, resize_frames
from nolo.model.vn_bert import NO_ACTION, allowed_actions
from nolo.serving.policy import action_scores, default_rank_by
from nolo.training.data import dedup_indices, scene_semantic_labels, select_context
from nolo.training.trainer import load_policy

MIN_GAP = 2  # tokens between two "most similar" frames, so they do not all show one view


@dataclass
class RunScene:
    """One run and the scene prepared as the run sees it (raw frame indices throughout)."""

    name: str
    model: torch.nn.Module
    cfg: object
    kept: np.ndarray  # (M,) frames left once blocked moves are dropped
    tokens: np.ndarray  # (L,) frames of the context tokens
    token_actions: np.ndarray  # (L,) semantic action ids of the tokens (NO_ACTION: the last frame)
    goal_feats: Tensor  # (N, Dg) goal-encoder features of every frame
    visual: Tensor  # (N, D) frozen visual features, or (N, 3, S, S) uint8 pixels in finetune mode


def action_name(k: int) -> str:
    action, repeat = from_semantic(k)
    return f"{action.name} x{repeat}"


def scene_features(cache: FeatureCache, scene: SceneRecord, encoder: str, weights: str | None, size: int) -> Tensor:
    """(N, D) frozen features of every frame of ``scene``: read from the feature cache training
    wrote, computed (and cached) where missing."""
    return cache.get(scene, encoder, size, weights)


def prepare_run(name: str, run_dir: str, scene: SceneRecord, cache: FeatureCache) -> RunScene:
    """Load a run and select its context tokens of ``scene`` as at test time: blocked moves
    dropped by the label file's flags, near-duplicates dropped (``dedup``), bin centres."""
    model, cfg = load_policy(run_dir)
    model.requires_grad_(False)  # gradients are wanted for activations only
    m, t = cfg.model, cfg.train
    semantic, _, kept = scene_semantic_labels(scene, t.labels, t.drop_blocked)
    goal_feats = scene_features(cache, scene, m.goal_encoder, m.goal_weights, m.image_size)
    if m.visual_mode == "frozen":
        same = (m.visual_encoder, m.visual_weights) == (m.goal_encoder, m.goal_weights)
        visual = goal_feats if same else scene_features(cache, scene, m.visual_encoder, m.visual_weights, m.image_size)
    else:
        visual = resize_frames(scene.frames(), m.image_size)
    candidates = np.arange(len(kept))
    if m.context_select == "dedup":
        candidates = dedup_indices(goal_feats[torch.from_numpy(kept)], m.dedup_threshold)
    pos = select_context(candidates, m.context_length, None)
    acts = np.full(len(pos), NO_ACTION, dtype=np.int64)
    has_action = pos < len(kept) - 1
    acts[has_action] = semantic[pos[has_action]]
    return RunScene(name, model, cfg, kept, kept[pos], acts, goal_feats, visual)


def goal_features(rs: RunScene, encoder: torch.nn.Module, image: np.ndarray | None) -> Tensor:
    """e^g (1, goal_dim) of an RGB image with the run's frozen goal encoder; None: zeros."""
    if image is None:
        return torch.zeros(1, rs.cfg.model.goal_dim)
    return encode_frames(encoder, resize_frames(np.asarray(image)[None], rs.cfg.model.image_size))


def choose_tokens(similarity: np.ndarray, n_similar: int, n_others: int) -> list[int]:
    """Token positions: the ``n_similar`` most similar (at least MIN_GAP + 1 apart), then
    ``n_others`` spread evenly over the remaining tokens, in video order."""
    picked: list[int] = []
    for i in np.argsort(-similarity):
        if len(picked) == n_similar:
            break
        if all(abs(int(i) - j) > MIN_GAP for j in picked):
            picked.append(int(i))
    rest = [i for i in range(len(similarity)) if i not in picked]
    if n_others and rest:
        spread = np.linspace(0, len(rest) - 1, min(n_others, len(rest))).round().astype(int)
        picked += [rest[i] for i in spread]
    return picked


def similarity_to_goal(rs: RunScene, goal_feat: Tensor) -> np.ndarray:
    """Cosine of each context token's goal-encoder features to the goal's, both centred on the
    video's mean feature (raw CNN features of one house are all alike)."""
    mean = rs.goal_feats[torch.from_numpy(rs.kept)].mean(0)
    f = F.normalize(rs.goal_feats[torch.from_numpy(rs.tokens)] - mean, dim=-1)
    return (f @ F.normalize(goal_feat[0] - mean, dim=-1)).numpy()


def encode_with_map(encoder: torch.nn.Module, images: Tensor) -> tuple[Tensor, Tensor]:
    """(pooled features, last spatial feature map) of float images: the map is the output of
    the last module to produce a 4-D tensor with more than one cell (before global pooling)."""
    maps: list[Tensor] = []

    def keep(_module, _inputs, out):
        if isinstance(out, Tensor) and out.ndim == 4 and min(out.shape[-2:]) > 1:
            maps.append(out)

    handles = [mod.register_forward_hook(keep) for mod in encoder.modules() if mod is not encoder]
    try:
        pooled = encoder(images)
    finally:
        for h in handles:
            h.remove()
    if not maps:
        raise ValueError(f"encoder {type(encoder).__name__} produced no spatial feature map to take Grad-CAM on")
    return pooled, maps[-1]


def policy_choice(rs: RunScene, ctx_e: Tensor, obs_e: Tensor, goal: Tensor) -> tuple[Tensor, int]:
    """(score of the chosen action, its semantic id) after one step from h_0: the greedy
    inference rule, A^beta (beta = 0.5) ranked by Q (a BC run: by its policy logits)."""
    model = rs.model
    memory = model.encode_context(ctx_e[None], torch.from_numpy(rs.token_actions)[None])
    out = model.step(memory, memory.h0, obs_e, goal)
    scores = action_scores(out, default_rank_by(rs.cfg.train.bc_only))[0]
    allowed = allowed_actions(out.logits, 0.5)[0]
    k = int(torch.where(allowed, scores, torch.full_like(scores, -torch.inf)).argmax())
    return scores[k], k


def grad_cam(rs: RunScene, encoder: torch.nn.Module, pixels: Tensor, chosen: list[int], obs_frame: int,
             goal: Tensor) -> dict:
    """Grad-CAM maps (k, h, w) of the chosen tokens' frames for one goal, with the action and score."""
    model = rs.model
    with torch.no_grad():
        ctx_e = model.embed_frames(rs.visual[torch.from_numpy(rs.tokens)])
        obs_e = model.embed_frames(rs.visual[obs_frame][None])
    images = pixels[torch.from_numpy(rs.tokens[chosen])].float() / 255.0
    pooled, fmap = encode_with_map(encoder, images.requires_grad_(True))
    ctx_e = ctx_e.clone()
    ctx_e[torch.tensor(chosen)] = model.adapter(pooled)
    score, k = policy_choice(rs, ctx_e, obs_e, goal)
    (grad,) = torch.autograd.grad(score, fmap, allow_unused=True)
    if grad is None:  # a run that ignores its context (NOLO-C): no path from the frames
        grad = torch.zeros_like(fmap)
    cam = torch.relu((grad.mean((2, 3), keepdim=True) * fmap).sum(1)).detach()
    out = {"cam": cam.numpy(), "action": k, "score": float(score.detach())}
    if rs.cfg.model.visual_mode == "frozen":  # the unfolded encoder should give the cached features back
        cached = rs.visual[torch.from_numpy(rs.tokens[chosen])]
        out["reencoded_max_rel_diff"] = float((pooled.detach() - cached).abs().max() / cached.abs().max())
    return out


def normalised(cam: np.ndarray) -> np.ndarray:
    """Each map scaled to its own maximum (an all-zero map stays zero)."""
    peak = cam.reshape(len(cam), -1).max(1)[:, None, None]
    return np.divide(cam, peak, out=np.zeros_like(cam), where=peak > 0)


def sig(values) -> list[float]:
    """Plain floats with 4 significant digits, for the JSON."""
    return [float(f"{float(v):.4g}") for v in np.ravel(values)]


def upsample(cam: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    return F.interpolate(torch.from_numpy(cam)[:, None], size=size, mode="bilinear", align_corners=False)[:, 0].numpy()


def saliency_summary(with_goal: dict, without: dict, visible_px: np.ndarray | None) -> dict:
    """The printed numbers: how much the focus moves, and where the raw saliency goes."""
    a, b = normalised(with_goal["cam"]), normalised(without["cam"])
    diff = np.abs(a - b).reshape(len(a), -1).mean(1)
    out = {"mean_abs_diff": float(diff.mean()), "per_frame_abs_diff": sig(diff),
           "action_with_goal": action_name(with_goal["action"]), "score_with_goal": with_goal["score"],
           "action_without_goal": action_name(without["action"]), "score_without_goal": without["score"],
           "raw_saliency_with_goal": sig(with_goal["cam"].sum((1, 2))),
           "raw_saliency_without_goal": sig(without["cam"].sum((1, 2))),
           "reencoded_max_rel_diff": with_goal.get("reencoded_max_rel_diff")}
    if visible_px is not None:
        vis = visible_px > 0
        for key, res in (("with_goal", with_goal), ("without_goal", without)):
            mass = res["cam"].sum((1, 2))
            out[f"share_on_goal_visible_frames_{key}"] = float(mass[vis].sum() / mass.sum()) if mass.sum() > 0 else None
    return out


def draw_gradcam(path: Path, rs: RunScene, frames: np.ndarray, chosen: list[int], sim: np.ndarray, res: dict,
                 goal_image: np.ndarray, goal_title: str, obs_frame: int, visible_px: np.ndarray | None,
                 no_goal: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    rows = max(len(chosen), 2)
    fig, axes = plt.subplots(rows, 4, figsize=(11, 2.9 * rows + 1.2), squeeze=False, layout="constrained")
    size = frames.shape[1:3]
    maps = {k: upsample(normalised(res[k]["cam"]), size) for k in ("with", "without")}
    titles = {"with": "with goal", "without": f"without goal ({no_goal} goal)"}
    for r, tok in enumerate(chosen):
        frame = frames[rs.tokens[tok]]
        seen = "" if visible_px is None else f", goal object {int(visible_px[r])} px"
        axes[r, 0].imshow(frame)
        axes[r, 0].set_title(f"frame {rs.tokens[tok]} (token {tok})\ncos to goal {sim[tok]:.2f}{seen}", fontsize=9)
        for c, key in ((1, "with"), (2, "without")):
            axes[r, c].imshow(frame)
            axes[r, c].imshow(maps[key][r], cmap="jet", alpha=0.5, vmin=0, vmax=1)
            raw = float(res[key]["cam"][r].max())
            axes[r, c].set_title(f"{titles[key]}\npeak {raw:.2e}", fontsize=9)
    axes[0, 3].imshow(goal_image)
    axes[0, 3].set_title(goal_title, fontsize=9)
    axes[1, 3].imshow(frames[obs_frame])
    axes[1, 3].set_title(f"observation: frame {obs_frame}", fontsize=9)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in axes[2:, 3]:
        ax.axis("off")
    fig.colorbar(ScalarMappable(Normalize(0, 1), "jet"), ax=axes[:, 1:3], location="bottom", shrink=0.8, aspect=40,
                 label="Grad-CAM saliency (each map / its maximum)")
    w, wo = res["with"], res["without"]
    fig.suptitle(f"{rs.name}: Grad-CAM of the chosen action's score on the context frames\n"
                 f"with goal: {action_name(w['action'])} ({w['score']:.3f}); without: "
                 f"{action_name(wo['action'])} ({wo['score']:.3f})", fontsize=11)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


# --------------------------------------------------------------------------- t-SNE


def frame_embeddings(rs: RunScene, frames: np.ndarray) -> Tensor:
    """e^s (M, visual_dim) of the given frames: what the temporal coherence loss shapes."""
    with torch.no_grad():
        return rs.model.embed_frames(rs.visual[torch.from_numpy(frames)])


def place_embeddings(path: str, scene: SceneRecord, cache: FeatureCache, frames: np.ndarray) -> Tensor:
    from nolo.model.place_model import load_place_model

    model = load_place_model(path)
    c = model.cfg
    feats = scene_features(cache, scene, c.encoder, c.encoder_weights, c.image_size)[torch.from_numpy(frames)]
    with torch.no_grad():
        return model.embed(feats, feats.mean(0))


def temporal_ratio(points: np.ndarray) -> float:
    """Mean distance between consecutive points / mean distance between all pairs."""
    from scipy.spatial.distance import pdist

    step = np.linalg.norm(np.diff(points, axis=0), axis=1).mean()
    return float(step / pdist(points).mean())


def tsne(points: np.ndarray, perplexity: float, seed: int) -> np.ndarray:
    from sklearn.manifold import TSNE
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        return TSNE(n_components=2, perplexity=perplexity, random_state=seed, init="pca").fit_transform(points)


def draw_tsne(path: Path, layouts: dict[str, np.ndarray], frames: np.ndarray, stats: dict, scene_id: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(layouts)
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 5), squeeze=False, layout="constrained")
    for ax, (name, xy) in zip(axes[0], layouts.items()):
        ax.plot(xy[:, 0], xy[:, 1], c="0.6", lw=0.4, zorder=1)
        sc = ax.scatter(xy[:, 0], xy[:, 1], c=frames, cmap="viridis", s=8, zorder=2)
        s = stats[name]
        ax.set_title(f"{name} ({s['dim']}-d {s['embedding']})\nconsecutive / all-pairs distance: "
                     f"{s['tsne_ratio']:.2f} (2-D), {s['embedding_ratio']:.2f} ({s['dim']}-d)", fontsize=9)
        ax.set_xlabel("t-SNE 1")
        ax.set_ylabel("t-SNE 2")
        fig.colorbar(sc, ax=ax, label="frame index (time)")
    fig.suptitle(f"t-SNE of the frame embeddings of {scene_id}'s context video ({len(frames)} frames; "
                 f"lower ratio: more ordered in time)", fontsize=11)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


# --------------------------------------------------------------------------- main


@dataclass
class Goal:
    """What the policy is asked to reach, and where it stands."""

    image: np.ndarray  # RGB (H, W, 3)
    title: str
    column: int | None  # the goal object's column in the scene's per-object arrays (None: a hindsight goal)
    obs_frame: int | None  # the observation's frame (None: derived from the hindsight goal's frame)
    frame: int | None  # the hindsight goal's frame


def observation_frame(rs: RunScene, goal: Goal, override: int | None) -> int:
    """``--obs-frame``, the episode's start frame, or for a hindsight goal the frame
    ``train.horizon`` kept frames before it (a training sample's first observation)."""
    if override is not None:
        return override
    if goal.obs_frame is not None:
        return goal.obs_frame
    j = int(np.searchsorted(rs.kept, goal.frame))
    return int(rs.kept[max(j - rs.cfg.train.horizon, 0)])


def gradcam_figure(rs: RunScene, scene: SceneRecord, goal: Goal, args, out: Path) -> dict:
    """Grad-CAM of one run with and without the goal: writes its PNG, prints and returns the numbers."""
    m = rs.cfg.model
    obs = observation_frame(rs, goal, args.obs_frame)
    goal_encoder = build_goal_encoder(m.goal_encoder, m.goal_weights)
    goal_feat = goal_features(rs, goal_encoder, goal.image)
    blank = goal_features(rs, goal_encoder, None if args.no_goal == "zero" else np.full_like(goal.image, 128))
    sim = similarity_to_goal(rs, goal_feat)
    chosen = choose_tokens(sim, args.similar, args.others)
    encoder = rs.model.encoder if rs.model.encoder is not None else build_encoder(m.visual_encoder, m.visual_weights)
    encoder.eval()
    frames = scene.frames()
    pixels = resize_frames(frames, m.image_size)
    res = {"with": grad_cam(rs, encoder, pixels, chosen, obs, goal_feat),
           "without": grad_cam(rs, encoder, pixels, chosen, obs, blank)}
    visible = None if goal.column is None else scene.visible_pixels[rs.tokens[chosen], goal.column]
    summary = saliency_summary(res["with"], res["without"], visible)
    summary.update(frames=rs.tokens[chosen].tolist(), observation=obs, cosine_to_goal=sig(sim[chosen]),
                   feature_map=list(res["with"]["cam"].shape[1:]),
                   goal_object_visible_px=None if visible is None else visible.tolist())
    png = out / f"gradcam_{rs.name}.png"
    draw_gradcam(png, rs, frames, chosen, sim, res, goal.image, goal.title, obs, visible, args.no_goal)
    share = ""
    if visible is not None:
        sw, so = summary["share_on_goal_visible_frames_with_goal"], summary["share_on_goal_visible_frames_without_goal"]
        share = (f"; share of saliency on frames showing the goal object ({int((visible > 0).sum())} of {len(visible)}): "
                 f"{'-' if sw is None else f'{sw:.3f}'} with goal, {'-' if so is None else f'{so:.3f}'} without")
    print(f"gradcam {rs.name}: action {summary['action_with_goal']} with goal, {summary['action_without_goal']} "
          f"without; mean |difference| of the normalised maps {summary['mean_abs_diff']:.3f}{share}; {png}")
    return summary


def embedding_stats(name: str, what: str, e: np.ndarray, perplexity: float, seed: int) -> tuple[np.ndarray, dict]:
    """The t-SNE layout of one embedding sequence and its two ratios; prints them."""
    layout = tsne(e, perplexity, seed)
    stats = {"embedding": what, "dim": int(e.shape[1]), "frames": len(e), "perplexity": perplexity,
             "tsne_ratio": temporal_ratio(layout), "embedding_ratio": temporal_ratio(e)}
    print(f"tsne {name}: consecutive / all-pairs distance {stats['tsne_ratio']:.3f} in 2-D, "
          f"{stats['embedding_ratio']:.3f} in the {stats['dim']}-d {what}")
    return layout, stats


def tsne_figure(prepared: list[RunScene], scene: SceneRecord, cache: FeatureCache, args, out: Path) -> tuple[dict, dict | None]:
    """One t-SNE panel per model over the first run's kept frames; writes tsne.png. Also the
    ratios of the frozen features the first run's adapter reads (no panel): the order any
    embedding of them starts from, so what training added shows."""
    video = prepared[0].kept
    perplexity = min(args.perplexity, (len(video) - 1) / 3)
    embeddings = {rs.name: ("e^s (adapter output)", frame_embeddings(rs, video)) for rs in prepared}
    if args.place_model:
        embeddings[f"place:{Path(args.place_model).stem}"] = ("place embedding",
                                                              place_embeddings(args.place_model, scene, cache, video))
    layouts, stats = {}, {}
    for name, (what, e) in embeddings.items():
        layouts[name], stats[name] = embedding_stats(name, what, e.float().numpy(), perplexity, args.seed)
    reference = None
    first = prepared[0]
    if first.cfg.model.visual_mode == "frozen":
        feats = first.visual[torch.from_numpy(video)].float().numpy()
        _, reference = embedding_stats(f"reference ({first.name}'s input)", f"frozen {first.cfg.model.visual_encoder} features",
                                       feats, perplexity, args.seed)
    draw_tsne(out / "tsne.png", layouts, video, stats, scene.scene_id)
    return stats, reference


def parse_runs(items: list[str]) -> dict[str, str]:
    """NAME=DIR items (a bare DIR is named after its folder); names must differ."""
    runs: dict[str, str] = {}
    for item in items:
        name, _, path = item.partition("=") if "=" in item else (Path(item).name, "", item)
        if not name or not path:
            raise ValueError(f"--run must look like NAME=RUN_DIR, got {item!r}")
        if name in runs:
            raise ValueError(f"--run name {name!r} given twice")
        runs[name] = path
    return runs


def pick_goal(scene: SceneRecord, args, ap) -> Goal:
    """The goal of ``--episode`` or ``--goal-frame``; one-line errors for ones the scene lacks."""
    import imageio.v3 as iio

    if args.goal_frame is not None:
        if args.goal_frame >= scene.num_frames:
            ap.error(f"--goal-frame must be below {scene.num_frames} (the frames of {scene.scene_id})")
        return Goal(scene.frames()[args.goal_frame], f"goal: frame {args.goal_frame} (hindsight)", None, None, args.goal_frame)
    episodes = scene.episodes("trajectory")
    if not episodes:
        ap.error(f"scene {scene.scene_id} has no trajectory episodes; give --goal-frame K")
    if args.episode >= len(episodes):
        ap.error(f"--episode must be in 0..{len(episodes) - 1} for {scene.scene_id}")
    ep = episodes[args.episode]
    category = next((g.category for g in scene.goals if g.path == ep.goal_image), None)
    caption = f"goal image: {ep.goal_image.name}" + (f" ({category})" if category else "")
    image = np.asarray(iio.imread(ep.goal_image))[..., :3]
    return Goal(image, caption, scene.object_column(ep.object_id), ep.context_step, None)


def main(argv: list[str] | None = None) -> int:
    from nolo.fileio import write_json
    from nolo.validation import InputError, check_output_dir

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--run", action="append", required=True, help="NAME=RUN_DIR of a trained VN-Bert run (repeat)")
    ap.add_argument("--out", required=True, help="folder for the PNGs and analysis.json")
    ap.add_argument("--place-model", help="a place model file (nolo train-place): one more t-SNE panel")
    ap.add_argument("--scene", help="scene id (default: the first scene of --split)")
    ap.add_argument("--family", default=None)
    ap.add_argument("--split", default="unseen_room")
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--episode", type=int, default=0, help="trajectory episode of the scene giving goal and observation")
    which.add_argument("--goal-frame", type=int, default=None, help="frame K of the video as the goal (hindsight)")
    ap.add_argument("--obs-frame", type=int, default=None, help="frame of the video given as the observation")
    ap.add_argument("--similar", type=int, default=3, help="context frames most similar to the goal")
    ap.add_argument("--others", type=int, default=2, help="more context frames, spread over the video")
    ap.add_argument("--no-goal", choices=["zero", "grey"], default="zero", help="what replaces the goal")
    ap.add_argument("--perplexity", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0, help="t-SNE random_state")
    ap.add_argument("--cache-dir", default=None, help="feature cache (default DATASET/.nolo_cache/features)")
    args = ap.parse_args(argv)
    if not Path(args.dataset).is_dir():
        ap.error(f"dataset folder not found: {args.dataset}")
    try:
        runs = parse_runs(args.run)
        out = check_output_dir(args.out)
    except (ValueError, InputError) as exc:
        ap.error(str(exc))
    for path in runs.values():
        if not Path(path).is_dir():
            ap.error(f"run folder not found: {path}")
    if args.place_model and not Path(args.place_model).is_file():
        ap.error(f"place model not found: {args.place_model}")
    for opt in ("episode", "goal_frame", "obs_frame", "others"):
        if getattr(args, opt) is not None and getattr(args, opt) < 0:
            ap.error(f"--{opt.replace('_', '-')} must be >= 0")
    if args.similar < 1:
        ap.error("--similar must be >= 1")
    if args.perplexity <= 0:
        ap.error("--perplexity must be > 0")
    torch.set_num_threads(1)

    dataset = Dataset(args.dataset)
    try:
        scene = dataset.scene(args.scene) if args.scene else dataset.scenes(args.family, args.split)[0]
    except IndexError:
        ap.error(f"no scenes of split {args.split!r}{'' if args.family is None else f' in family {args.family}'}")
    except ValueError as exc:
        ap.error(str(exc))
    if args.obs_frame is not None and args.obs_frame >= scene.num_frames:
        ap.error(f"--obs-frame must be below {scene.num_frames}")
    goal = pick_goal(scene, args, ap)
    cache = FeatureCache(args.cache_dir or Path(args.dataset) / ".nolo_cache" / "features")
    try:
        prepared = [prepare_run(name, path, scene, cache) for name, path in runs.items()]
    except ValueError as exc:
        ap.error(str(exc).splitlines()[0])
    out.mkdir(parents=True, exist_ok=True)
    report: dict = {"scene": scene.scene_id, "goal": goal.title, "no_goal": args.no_goal, "gradcam": {}}

    for rs in prepared:
        report["gradcam"][rs.name] = gradcam_figure(rs, scene, goal, args, out)
    report["tsne"], report["tsne_reference"] = tsne_figure(prepared, scene, cache, args, out)
    write_json(out / "analysis.json", report)
    print(f"wrote {out / 'tsne.png'} and {out / 'analysis.json'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
