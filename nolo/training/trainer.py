"""The NOLO training loop: hindsight samples, a full recurrent unroll, BC + BCQ + temporal losses.

Entry point: ``train(config, dataset_root, run_dir)``. Calling it again on the same run folder
resumes exactly where the last checkpoint left off (weights, optimizer, update count, data
order, random state). Multi-process data parallel: launch with
``torchrun --nproc_per_node=K`` (gloo on CPU, NCCL on GPU); each process draws its own share
of the batch and gradients are averaged with all-reduce.
"""

from __future__ import annotations

import json
import math
import os
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor

from nolo.model.encoders import build_encoder
from nolo.model.vn_bert import VNBert
from nolo.training import losses as L
from nolo.training.checkpoint import (
    PARTIAL,
    check_config,
    checkpoint_dir,
    load_checkpoint,
    load_model_weights,
    read_config,
    save_checkpoint,
    save_rank_state,
    write_config,
)
from nolo.training.config import Config, make_config
from nolo.training.data import Sampler, TrainingData, batch_memory

LOSS_NAMES = ("action", "termination", "q", "logit_reg", "temporal", "total")


def build_model(cfg: Config, pretrained: bool = True) -> VNBert:
    """VN-Bert for ``cfg`` (the experimental subclass when ``cfg.experiment`` changes the network)."""
    m = cfg.model
    encoder = build_encoder(m.visual_encoder, m.visual_weights, pretrained=pretrained) if m.visual_mode == "finetune" else None
    if cfg.experiment.model_changes():
        from nolo import experimental

        return experimental.build_model(m, cfg.experiment, encoder)
    return VNBert(m, encoder)


def training_hooks(cfg: Config):
    """The experiments' hooks into ``compute_losses`` (None for the paper's method)."""
    if not cfg.experiment.active():
        return None
    from nolo import experimental

    return experimental.training_hooks(cfg.experiment)


def make_sampler(data: TrainingData, cfg: Config, seed: int) -> Sampler:
    if cfg.experiment.negative_goals > 0:
        from nolo import experimental

        return experimental.sampler_class(cfg.experiment)(data, cfg, seed)
    return Sampler(data, cfg, seed)


def parameter_groups(model: torch.nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """minGPT-style groups: decay on Linear / Conv weight matrices only; none on biases, norms,
    embeddings and free-standing parameters."""
    decay, seen = set(), set()
    for module in model.modules():
        if isinstance(module, torch.nn.Linear | torch.nn.Conv2d):
            p = module.weight if not hasattr(module, "parametrizations") else module.parametrizations.weight.original
            if p.requires_grad:
                decay.add(id(p))
    groups: dict[bool, list[Tensor]] = {True: [], False: []}
    for p in model.parameters():
        if p.requires_grad and id(p) not in seen:
            seen.add(id(p))
            groups[id(p) in decay].append(p)
    return [{"params": groups[True], "weight_decay": weight_decay}, {"params": groups[False], "weight_decay": 0.0}]


def augment_images(ctx: Tensor) -> Tensor:
    """Authors' context augmentation for pixel inputs (G, L, 3, S, S) uint8 -> float in [0, 1]:
    RandomResizedCrop(scale 0.9-1, ratio 0.8-1.2) + ColorJitter(0.1), one draw per context video."""
    from torchvision.transforms import v2

    size = ctx.shape[-1]
    tf = v2.Compose([
        v2.RandomResizedCrop(size, scale=(0.9, 1.0), ratio=(0.8, 1.2), antialias=True),
        v2.ColorJitter(0.1, 0.1, 0.1, 0.1),
    ])
    return torch.stack([tf(c.float() / 255.0).clamp(0, 1) for c in ctx])


def compute_losses(model: VNBert, batch: dict[str, Tensor], cfg: Config, augment: bool,
                   hooks=None) -> tuple[Tensor, dict[str, Tensor]]:
    """Forward a batch and return (weighted total, each loss and metric as a 0-d tensor).
    ``hooks`` (``training_hooks(cfg)``): the experiments' context encoding and extra losses."""
    t = cfg.train
    ctx_in = batch["ctx_inputs"]
    if model.encoder is not None and augment:
        ctx_in = augment_images(ctx_in)
    ctx_e = model.embed_frames(ctx_in)  # (G, L, Dv) e^s of the context frames
    memory = batch_memory(model, batch, ctx_e) if hooks is None else hooks.context_memory(model, batch, ctx_e, t.horizon)
    obs_e = model.embed_frames(batch["obs_inputs"])  # (B, T, Dv)
    valid = batch.get("valid")  # (B, T) real steps; samples shorter than the horizon are front-padded
    out = model.unroll(memory, obs_e, batch["goal"], valid=valid)
    logits, q, term = out["logits"].float(), out["q"].float(), out["termination"].float()
    actions, done, reward = batch["actions"], batch["done"], batch["reward"]
    step_weight = None if valid is None else valid.float()

    parts: dict[str, Tensor] = {}
    weight = batch["confidence"] if t.confidence_weighting else None
    if step_weight is not None:
        weight = step_weight if weight is None else weight * step_weight
    parts["action"] = L.action_loss(logits, actions, weight)
    parts["termination"] = L.termination_loss(term, done, step_weight)
    extra = {} if hooks is None else hooks.extra_losses(model, batch, ctx_e, cfg)
    parts.update({k: v for k, (v, _) in extra.items()})
    parts["logit_reg"] = L.logit_regularisation(logits, 1.0, step_weight)
    if not t.bc_only:
        with torch.no_grad():
            q_target = model.q_target(out["states"]).float()
        # the next state of step t is step t + 1; the last step is terminal (the sample ends; for
        # a reached goal also done) so its bootstrap term is multiplied by zero: pad it with zeros.
        nxt = lambda x: torch.cat([x[:, 1:], torch.zeros_like(x[:, :1])], 1)  # noqa: E731
        y = L.bcq_target(reward, batch["terminal"], nxt(logits.detach()), nxt(q.detach()), nxt(q_target), t.gamma, t.bcq_beta)
        parts["q"] = L.bcq_loss(q, actions, y, step_weight)
    if t.temporal and t.temporal_weight > 0:
        rows, pos = L.sample_frame_pairs(batch["ctx_len"], t.temporal_pairs)
        u = model.utility_head(ctx_e).float()  # (G, L)
        parts["temporal"] = L.temporal_coherence_loss(u[rows, pos[:, 1]], u[rows, pos[:, 0]])
    weights = {"action": t.action_weight, "termination": t.termination_weight, "logit_reg": t.logit_reg_weight,
               "q": t.q_weight, "temporal": t.temporal_weight, **{k: w for k, (_, w) in extra.items()}}
    total = sum(weights[k] * v for k, v in parts.items())
    parts["total"] = total
    with torch.no_grad():
        parts["action_acc"] = L.masked_mean((logits.argmax(-1) == actions).float(), step_weight)
        parts["termination_acc"] = L.masked_mean((term.argmax(-1) == done.long()).float(), step_weight)
        if "q" in parts:
            parts["q_mean"] = L.masked_mean(q.mean(-1), step_weight)
    return total, parts


def _device(cfg: Config, local_rank: int) -> torch.device:
    name = cfg.train.device
    if name == "auto":
        name = f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"train.device={name} but CUDA is not available")
    return torch.device(name)


def _to(batch: dict[str, Tensor], device: torch.device) -> dict[str, Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


class Trainer:
    def __init__(self, cfg: Config, dataset_root: str | os.PathLike, run_dir: str | os.PathLike):
        cfg.validate()
        self.cfg, self.run_dir = cfg, Path(run_dir)
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        t = cfg.train
        if t.batch_size % self.world:
            raise ValueError(f"train.batch_size ({t.batch_size}) must be divisible by the {self.world} processes")
        if t.num_threads:
            torch.set_num_threads(t.num_threads)
        self.device = _device(cfg, local_rank)
        if self.world > 1 and not dist.is_initialized():
            backend = "nccl" if self.device.type == "cuda" else "gloo"
            if self.device.type == "cuda":
                torch.cuda.set_device(self.device)
            dist.init_process_group(backend)
        self.is_main = self.rank == 0
        self.run_dir.mkdir(parents=True, exist_ok=True)
        check_config(self.run_dir, cfg)

        torch.manual_seed(t.seed)  # same initial weights in every process
        self.model = build_model(cfg).to(self.device)
        self.opt = torch.optim.AdamW(parameter_groups(self.model, t.weight_decay), lr=t.lr, betas=t.betas)
        self.data = TrainingData(cfg, dataset_root, log=self._log_line)
        self.sampler = make_sampler(self.data, cfg, seed=t.seed * 1000 + self.rank)
        self.hooks = training_hooks(cfg)
        self.loss_names = LOSS_NAMES + (self.hooks.loss_names if self.hooks is not None else ())
        self.eval_data = None
        if t.eval_split is not None and self.is_main:
            eval_cfg = Config.from_dict(cfg.to_dict())
            eval_cfg.train.split = t.eval_split
            self.eval_data = TrainingData(eval_cfg, dataset_root, log=self._log_line)
        self.step = 0
        self.use_amp = t.amp and self.device.type == "cuda"
        self.amp_dtype = torch.bfloat16 if self.use_amp and torch.cuda.is_bf16_supported() else torch.float16
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp and self.amp_dtype == torch.float16)
        # per-process RNG streams: the same across restarts, different across ranks
        torch.manual_seed(t.seed * 1000 + 1 + self.rank)
        ckpt = checkpoint_dir(self.run_dir)
        if ckpt is not None:
            state = load_checkpoint(ckpt, self.model, self.opt, self.rank)
            self.step = int(state["step"])
            scenes = [sd.scene_id for sd in self.data.scenes]
            if state.get("scenes", scenes) != scenes:
                self._log_line("note: the training scenes changed since the checkpoint; the data order will differ")
            self.sampler.set_state(state["sampler"])
            torch.set_rng_state(state["torch_rng"])
            if self.device.type == "cuda" and state["cuda_rng"]:
                torch.cuda.set_rng_state(state["cuda_rng"][0], self.device)
            self._log_line(f"resumed {self.run_dir} at update {self.step}")
        elif self.is_main:
            write_config(self.run_dir, cfg)
        if self.world > 1:
            for p in self.model.state_dict().values():
                dist.broadcast(p, 0)

    def _log_line(self, msg: str) -> None:
        if self.rank == 0:
            print(msg, flush=True)

    def _lr(self, step: int) -> float:
        w = self.cfg.train.warmup_steps
        return self.cfg.train.lr * (min(1.0, (step + 1) / w) if w > 0 else 1.0)

    def train_step(self) -> dict[str, float]:
        t = self.cfg.train
        batch = _to(self.sampler.sample(t.batch_size // self.world), self.device)
        self.model.train()
        for g in self.opt.param_groups:
            g["lr"] = self._lr(self.step)
        ctx = torch.autocast("cuda", dtype=self.amp_dtype) if self.use_amp else nullcontext()
        with ctx:
            total, parts = compute_losses(self.model, batch, self.cfg, augment=t.context_aug, hooks=self.hooks)
        if not torch.isfinite(total):
            raise FloatingPointError(f"non-finite loss at update {self.step}: {({k: float(v) for k, v in parts.items()})}")
        self.opt.zero_grad(set_to_none=True)
        self.scaler.scale(total).backward()
        if self.world > 1:
            self._all_reduce_grads()
        self.scaler.unscale_(self.opt)
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), t.grad_clip if t.grad_clip > 0 else math.inf)
        self.scaler.step(self.opt)
        self.scaler.update()
        self.model.update_target(t.tau)
        self.step += 1
        out = {k: float(v.detach()) for k, v in parts.items()}
        out["grad_norm"] = float(grad_norm)
        out["lr"] = self._lr(self.step - 1)
        return out

    @torch.no_grad()
    def evaluate(self) -> dict[str, float]:
        """Mean losses and accuracies on fixed held-out samples (same samples at every evaluation).
        Runs on a forked RNG so that evaluating does not change the training run's randomness."""
        t = self.cfg.train
        sampler = make_sampler(self.eval_data, self.cfg, seed=12345)
        self.model.eval()
        sums: dict[str, float] = {}
        with torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []):
            torch.manual_seed(12345)
            for _ in range(t.eval_batches):
                batch = _to(sampler.sample(t.batch_size, augment=False), self.device)
                _, parts = compute_losses(self.model, batch, self.cfg, augment=False, hooks=self.hooks)
                for k, v in parts.items():
                    sums[k] = sums.get(k, 0.0) + float(v) / t.eval_batches
        self.model.train()
        return sums

    def _all_reduce_grads(self) -> None:
        grads = [p.grad for p in self.model.parameters() if p.grad is not None]
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat)
        flat /= self.world
        i = 0
        for g in grads:
            n = g.numel()
            g.copy_(flat[i : i + n].view_as(g))
            i += n

    def save(self) -> None:
        partial = self.run_dir / PARTIAL
        if self.world > 1:
            dist.barrier()  # everyone finished the update before rank files appear
        cuda_rng = [torch.cuda.get_rng_state(self.device)] if self.device.type == "cuda" else []
        save_rank_state(partial, self.rank, torch.get_rng_state(), cuda_rng, self.sampler.state())
        if self.world > 1:
            dist.barrier()
        if self.is_main:
            save_checkpoint(self.run_dir, self.model, self.opt, {"step": self.step, "world_size": self.world, "scenes": [sd.scene_id for sd in self.data.scenes]})
        if self.world > 1:
            dist.barrier()

    def run(self) -> dict[str, Any]:
        t = self.cfg.train
        metrics_path = self.run_dir / "metrics.jsonl"
        history: list[dict[str, float]] = []
        writer = None
        if self.is_main:
            _truncate_metrics(metrics_path, self.step)
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(self.run_dir / "tb"), purge_step=self.step + 1)
        bar = None
        if self.is_main and t.progress:
            from tqdm import tqdm

            bar = tqdm(total=t.steps, initial=self.step, desc="train", dynamic_ncols=True)
        samples_per_update = t.batch_size
        t0, steps0 = time.perf_counter(), self.step
        try:
            while self.step < t.steps:
                out = self.train_step()
                if self.step % t.log_every == 0 or self.step == t.steps:
                    elapsed = max(time.perf_counter() - t0, 1e-9)
                    out["samples_per_s"] = (self.step - steps0) * samples_per_update / elapsed
                    if self.is_main:
                        rec = {"step": self.step, **out}
                        history.append(rec)
                        with open(metrics_path, "a") as f:
                            f.write(json.dumps(rec) + "\n")
                        for k, v in out.items():
                            group = "loss" if k in self.loss_names else "metric"
                            writer.add_scalar(f"{group}/{k}", v, self.step)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(action=f"{out['action']:.3f}", total=f"{out['total']:.3f}")
                if self.eval_data is not None and (self.step % t.eval_every == 0 or self.step == t.steps):
                    ev = self.evaluate()
                    with open(metrics_path, "a") as f:
                        f.write(json.dumps({"step": self.step, "eval": ev}) + "\n")
                    for k, v in ev.items():
                        writer.add_scalar(f"eval/{k}", v, self.step)
                    if history and history[-1]["step"] == self.step:
                        history[-1]["eval"] = ev
                if self.step % t.checkpoint_every == 0 or self.step == t.steps:
                    self.save()
        finally:
            if bar is not None:
                bar.close()
            if writer is not None:
                writer.close()
        if self.is_main:
            plot_loss_curves(metrics_path, self.run_dir / "loss_curves.png")
        return {"run_dir": str(self.run_dir), "step": self.step, "history": history}


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop lines logged after the checkpoint we resume from (they will be logged again)."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["step"] <= step:
                keep.append(line)
        except (json.JSONDecodeError, KeyError):
            continue  # a line cut by a kill
    path.write_text("".join(k + "\n" for k in keep))


def plot_loss_curves(metrics_path: str | os.PathLike, png_path: str | os.PathLike) -> Path | None:
    """One panel per loss (log scale where positive) from metrics.jsonl."""
    metrics_path = Path(metrics_path)
    if not metrics_path.is_file():
        return None
    recs = [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]
    if not recs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in (*LOSS_NAMES, "action_acc") if any(n in r for r in recs)]
    cols = 4
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names, strict=False):
        pts = [(r["step"], r[name]) for r in recs if name in r]
        steps, vals = zip(*pts, strict=True)
        ax.plot(steps, vals, lw=1, label="train")
        ev = [(r["step"], r["eval"][name]) for r in recs if name in r.get("eval", {})]
        if ev:
            ax.plot(*zip(*ev, strict=True), "o--", ms=3, lw=1, label="eval")
            ax.legend(fontsize=7)
            vals = vals + tuple(v for _, v in ev)
        ax.set_title(name)
        ax.set_xlabel("update")
        if name != "action_acc" and min(vals) > 0:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(png_path, dpi=90)
    plt.close(fig)
    return Path(png_path)


def train(
    config: Config | str = "cpu",
    dataset_root: str | os.PathLike = "data",
    run_dir: str | os.PathLike = "runs/nolo",
    overrides: str | list[str] | None = None,
) -> dict[str, Any]:
    """Train (or resume) a VN-Bert policy.

    ``config`` is a Config, a preset name ("cpu", "paper") or "resume" (the run folder's own
    config.json); ``overrides`` are key=value strings
    such as "model.hidden=128 train.steps=500". When ``run_dir`` already holds a run, it is
    resumed; a different config is refused. Returns {"run_dir", "step", "history"}.
    """
    if config == "resume":
        config = read_config(run_dir)  # continue a run with exactly its saved settings
        if overrides:
            from nolo.training.config import apply_overrides

            config = apply_overrides(config, overrides)
    elif isinstance(config, str):
        config = make_config(config, overrides)
    elif overrides:
        from nolo.training.config import apply_overrides

        config = apply_overrides(config, overrides)
    trainer = Trainer(config, dataset_root, run_dir)
    try:
        return trainer.run()
    finally:
        if trainer.world > 1 and dist.is_initialized():
            dist.destroy_process_group()


def load_policy(run_dir: str | os.PathLike, device: str = "cpu") -> tuple[VNBert, Config]:
    """The trained model of a run folder (eval mode) and its config. The encoder is built
    without downloading (weights come from the checkpoint)."""
    cfg = read_config(run_dir)
    ckpt = checkpoint_dir(run_dir)
    if ckpt is None:
        raise ValueError(f"run folder {run_dir} has no complete checkpoint")
    model = build_model(cfg, pretrained=False)
    load_model_weights(model, ckpt / "model.safetensors")
    return model.to(device).eval(), cfg


__all__ = ["Trainer", "build_model", "compute_losses", "load_policy", "make_sampler", "parameter_groups", "plot_loss_curves",
           "train", "training_hooks"]
