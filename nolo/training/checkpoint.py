"""Run folders: config.json, safetensors weights and JSON state; no pickle anywhere.

    <run_dir>/
      config.json                   the full Config (model + train)
      checkpoint/
        model.safetensors           every model tensor (incl. the target Q head)
        optimizer.safetensors       AdamW moments and step counters
        state.json                  update count, optimizer hyper-parameters, data-order and RNG state
        rank<r>.safetensors / .json per-process torch / numpy RNG state (one pair per DDP rank)
      metrics.jsonl                 logged losses, one JSON object per line
      tb/                           TensorBoard event files
      loss_curves.png               written at the end of a run

A checkpoint is written to ``checkpoint.partial`` and swapped in by renames, so a kill at any
moment leaves a complete checkpoint (``checkpoint`` or, mid-swap, ``checkpoint.old``).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file as _load_file
from safetensors.torch import save_file

from nolo.fileio import read_json, write_json
from nolo.training.config import Config, config_differences

CKPT, PARTIAL, OLD = "checkpoint", "checkpoint.partial", "checkpoint.old"


def load_file(path: str) -> dict[str, torch.Tensor]:
    """The tensors of a safetensors file; a damaged or half-written file is one-line ValueError."""
    try:
        return _load_file(path)
    except Exception as exc:  # safetensors' SafetensorError, or OSError
        raise ValueError(f"damaged weights file {path}: {exc}") from None


def checkpoint_dir(run_dir: str | os.PathLike) -> Path | None:
    """The complete checkpoint folder of a run, or None; for a bundle file (nolo/training/bundle.py)
    the folder its weights are extracted to."""
    run_dir = Path(run_dir)
    if run_dir.is_file():
        from nolo.training.bundle import extract

        return extract(run_dir)[1]
    for name in (CKPT, OLD):
        d = run_dir / name
        if (d / "state.json").is_file():
            return d
    return None


def check_config(run_dir: str | os.PathLike, cfg: Config) -> None:
    """Refuse to continue a run folder made with a different config (one-line ValueError)."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        return
    diffs = config_differences(read_json(path), cfg.to_dict())
    if diffs:
        more = f" (and {len(diffs) - 1} more)" if len(diffs) > 1 else ""
        raise ValueError(f"run folder {run_dir} was made with a different config: {diffs[0]}{more}; use a new run folder")


def write_config(run_dir: str | os.PathLike, cfg: Config) -> None:
    write_json(Path(run_dir) / "config.json", cfg.to_dict())


def read_config(run_dir: str | os.PathLike) -> Config:
    """The Config of a run folder or of a bundle file."""
    if Path(run_dir).is_file():
        from nolo.training.bundle import bundle_config

        return bundle_config(run_dir)
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise ValueError(f"not a training run folder (no config.json): {run_dir}")
    return Config.from_dict(read_json(path))


def _optimizer_to_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors, extra = {}, {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"{pid}/{k}"] = v.detach().cpu().contiguous()
            else:
                extra[f"{pid}/{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "extra": extra}


def _optimizer_from_tensors(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for key, v in list(tensors.items()) + list(meta["extra"].items()):
        pid, k = key.split("/", 1)
        state.setdefault(int(pid), {})[k] = v
    groups = meta["param_groups"]
    for g in groups:
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
    return {"state": state, "param_groups": groups}


def save_rank_state(partial: Path, rank: int, torch_rng: torch.Tensor, cuda_rng: list[torch.Tensor], sampler_state: dict) -> None:
    partial.mkdir(parents=True, exist_ok=True)
    tensors = {"torch_rng": torch_rng}
    for i, s in enumerate(cuda_rng):
        tensors[f"cuda_rng_{i}"] = s
    save_file(tensors, str(partial / f"rank{rank}.safetensors"))
    write_json(partial / f"rank{rank}.json", {"sampler": sampler_state})


def save_checkpoint(run_dir: str | os.PathLike, model: torch.nn.Module, opt: torch.optim.Optimizer, state: dict[str, Any]) -> Path:
    """Write model/optimizer/state into checkpoint.partial (rank files already there) and swap it in."""
    run_dir = Path(run_dir)
    partial = run_dir / PARTIAL
    partial.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, str(partial / "model.safetensors"))
    tensors, meta = _optimizer_to_tensors(opt)
    save_file(tensors, str(partial / "optimizer.safetensors"))
    write_json(partial / "state.json", {**state, "optimizer": meta})
    final, old = run_dir / CKPT, run_dir / OLD
    if old.exists():
        shutil.rmtree(old)
    if final.exists():
        os.replace(final, old)
    os.replace(partial, final)
    if old.exists():
        shutil.rmtree(old)
    return final


def load_model_weights(model: torch.nn.Module, path: str | os.PathLike) -> None:
    """Strict load; a mismatch is reported in one line."""
    sd = load_file(str(path))
    own = model.state_dict()
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    wrong = [k for k in own if k in sd and own[k].shape != sd[k].shape]
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"missing {missing[0]} (+{len(missing) - 1})")
        if unexpected:
            parts.append(f"unexpected {unexpected[0]} (+{len(unexpected) - 1})")
        if wrong:
            parts.append(f"shape of {wrong[0]} {tuple(sd[wrong[0]].shape)} != {tuple(own[wrong[0]].shape)}")
        raise ValueError(f"weights {path} do not fit this model config: {'; '.join(parts)}")
    model.load_state_dict(sd, strict=True)


def load_checkpoint(ckpt: Path, model: torch.nn.Module, opt: torch.optim.Optimizer | None, rank: int = 0) -> dict[str, Any]:
    """Load weights (and optimizer) from a checkpoint folder; returns state.json plus this rank's RNG state."""
    load_model_weights(model, ckpt / "model.safetensors")
    state = read_json(ckpt / "state.json")
    if opt is not None:
        opt.load_state_dict(_optimizer_from_tensors(load_file(str(ckpt / "optimizer.safetensors")), state["optimizer"]))
    rank_file = ckpt / f"rank{rank}.safetensors"
    if not rank_file.is_file():
        raise ValueError(f"checkpoint {ckpt} has no state for process rank {rank} (was it written with fewer processes?)")
    rng = load_file(str(rank_file))
    state["torch_rng"] = rng["torch_rng"]
    state["cuda_rng"] = [rng[k] for k in sorted(k for k in rng if k.startswith("cuda_rng_"))]
    state["sampler"] = read_json(ckpt / f"rank{rank}.json")["sampler"]
    return state
