"""One-file checkpoints: a trained run as a `.nolo` bundle to ship to a robot or a server.

    nolo export runs/nolo model.nolo              # or model.safetensors for the one-tensor-file form
    NoloPolicy("model.nolo")                     # anywhere a run folder is taken
    from_pretrained("model.nolo" | "user/repo")  # a local bundle or one on the Hugging Face hub

A bundle is never a pickle. Two forms, read alike:

* ``.nolo`` (default): a zip (stored, not compressed) holding ``nolo.json`` (the metadata below),
  ``model.safetensors`` (every model tensor, the run's own file) and, when the run's encoders
  load weights from local files, ``encoders/<role>.safetensors`` (so the bundle needs no file
  of the training machine).
* ``.safetensors``: one safetensors file; the model tensors under their own names, embedded
  encoder tensors under ``__encoder__.<role>.``, the metadata JSON in the header's
  ``__metadata__["nolo_bundle"]``.

Metadata: ``format`` ("nolo-bundle"), ``bundle_version`` (this module reads versions up to
BUNDLE_VERSION and refuses newer ones in one line), ``nolo_version``, ``created``, ``config``
(the run's full config.json), ``encoders`` (for the visual and goal encoder: name, weights as
configured, whether embedded, and ``fingerprint``: a SHA-256 of the encoder's tensors as built
at export), ``label_backend`` and ``labels`` (the pseudo-labeler to use on new context videos
and the label set the policy trained on), ``step`` (updates trained), ``weights_fingerprint`` (SHA-256 of the model tensors, checked on load).

Loading goes through `nolo.training.checkpoint.read_config` / `checkpoint_dir`: the weights
are extracted once into a cache folder keyed by their fingerprint (``$NOLO_CACHE`` or
``~/.cache/nolo``), so every loader of a run folder also loads a bundle.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import zipfile
from pathlib import Path
from typing import Any

FORMAT = "nolo-bundle"
BUNDLE_VERSION = 1
META_NAME = "nolo.json"
WEIGHTS_NAME = "model.safetensors"
ENCODER_PREFIX = "__encoder__."
ROLES = ("visual", "goal")


class BundleError(ValueError):
    """A file that is not a readable nolo bundle (one line)."""


def is_bundle(path) -> bool:
    """A path that names a bundle file rather than a run folder."""
    return isinstance(path, (str, os.PathLike)) and Path(path).is_file()


def _cache_root() -> Path:
    return Path(os.environ.get("NOLO_CACHE") or Path.home() / ".cache" / "nolo") / "bundles"


def tensors_fingerprint(tensors: dict) -> str:
    """SHA-256 over names, dtypes, shapes and bytes of a state dict, in name order."""
    import torch

    h = hashlib.sha256()
    for k in sorted(tensors):
        t = tensors[k].detach().cpu().contiguous()
        h.update(f"{k}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def encoder_fingerprint(name: str, weights: str | None) -> str:
    """The fingerprint of an encoder as this machine builds it (name + weights)."""
    from nolo.model.encoders import build_encoder

    return tensors_fingerprint(build_encoder(name, weights).state_dict())


def _encoder_roles(model_cfg: dict) -> dict[str, tuple[str, str | None]]:
    roles = {"goal": (model_cfg.get("goal_encoder"), model_cfg.get("goal_weights"))}
    if model_cfg.get("visual_mode") in ("frozen", "finetune"):
        roles["visual"] = (model_cfg.get("visual_encoder"), model_cfg.get("visual_weights"))
    return roles


# --------------------------------------------------------------------------- export


def export_bundle(run_dir: str | os.PathLike, out: str | os.PathLike, label_backend: str | None = None,
                  fingerprint: bool = True) -> dict[str, Any]:
    """Write the run's latest checkpoint as a bundle (``.safetensors``: the one-tensor-file form,
    anything else: the zip form); returns the metadata."""
    from safetensors.torch import load_file, save

    from nolo.fileio import read_json
    from nolo.model.encoders import load_weights_file
    from nolo.training.checkpoint import checkpoint_dir, read_config

    run_dir, out = Path(run_dir), Path(out)
    if is_bundle(run_dir):
        raise BundleError(f"{run_dir} is already a bundle")
    cfg = read_config(run_dir)  # validates the config
    raw_cfg = read_json(run_dir / "config.json")
    ckpt = checkpoint_dir(run_dir)
    if ckpt is None:
        raise BundleError(f"run folder {run_dir} has no complete checkpoint")
    weights = (ckpt / WEIGHTS_NAME).read_bytes()  # the zip form keeps the run's own file
    state = read_json(ckpt / "state.json")
    encoders, embedded = {}, {}
    for role, (name, w) in _encoder_roles(raw_cfg["model"]).items():
        info: dict[str, Any] = {"name": name, "weights": w, "embedded": False}
        if w is not None and Path(str(w)).is_file():
            embedded[role] = load_weights_file(w)
            info["embedded"] = True
        if fingerprint and not (role == "visual" and raw_cfg["model"].get("visual_mode") == "finetune"):
            # a fine-tuned visual encoder's weights are model tensors: the goal encoder is what needs the match
            info["fingerprint"] = encoder_fingerprint(name, w)
        encoders[role] = info
    if label_backend is None:
        labels = cfg.train.labels
        label_backend = labels if labels in _label_backends() else "dis"
    from nolo import __version__

    meta = {"format": FORMAT, "bundle_version": BUNDLE_VERSION, "nolo_version": __version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "source_run": run_dir.name,
            "config": raw_cfg, "encoders": encoders, "label_backend": label_backend, "labels": cfg.train.labels,
            "step": state.get("step"), "weights_fingerprint": tensors_fingerprint(load_file(str(ckpt / WEIGHTS_NAME)))}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    try:
        if out.suffix == ".safetensors":
            tensors = dict(load_file(str(ckpt / WEIGHTS_NAME)))
            for role, sd in embedded.items():
                tensors.update({f"{ENCODER_PREFIX}{role}.{k}": v.contiguous() for k, v in sd.items()})
            tmp.write_bytes(save(tensors, metadata={"nolo_bundle": json.dumps(meta)}))
        else:
            with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as z:
                z.writestr(META_NAME, json.dumps(meta, indent=1))
                z.writestr(WEIGHTS_NAME, weights)
                for role, sd in embedded.items():
                    z.writestr(f"encoders/{role}.safetensors", save({k: v.contiguous() for k, v in sd.items()}))
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return meta


def _label_backends() -> list[str]:
    try:
        from nolo.labeling import backend_names

        return list(backend_names())
    except Exception:  # noqa: BLE001 - the labeler's registry moved: fall back to the default
        return ["dis"]


# --------------------------------------------------------------------------- reading


def _check_meta(meta: Any, path: Path) -> dict:
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise BundleError(f"{path} is not a nolo bundle (no {FORMAT} metadata)")
    version = meta.get("bundle_version")
    if not isinstance(version, int) or version < 1:
        raise BundleError(f"{path}: bad bundle_version {version!r}")
    if version > BUNDLE_VERSION:
        raise BundleError(f"{path} is a version {version} bundle (made by nolo {meta.get('nolo_version')}); "
                          f"this nolo reads versions up to {BUNDLE_VERSION}: upgrade nolo")
    return meta


def read_metadata(path: str | os.PathLike) -> dict:
    """A bundle's metadata, checked (format and version)."""
    path = Path(path)
    if not path.is_file():
        raise BundleError(f"bundle not found: {path}")
    if zipfile.is_zipfile(path):
        try:
            with zipfile.ZipFile(path) as z:
                meta = json.loads(z.read(META_NAME))
        except (KeyError, json.JSONDecodeError, zipfile.BadZipFile) as exc:
            raise BundleError(f"{path} is a zip but not a nolo bundle: {exc}") from None
        return _check_meta(meta, path)
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
        meta = json.loads(header.get("nolo_bundle", "null"))
    except Exception as exc:  # noqa: BLE001 - safetensors raises its own error types
        raise BundleError(f"{path} is not a run folder and not a nolo bundle (a .nolo zip or a .safetensors "
                          f"bundle): {type(exc).__name__}") from None
    return _check_meta(meta, path)


def extract(path: str | os.PathLike) -> tuple[dict, Path]:
    """(metadata, cache folder with model.safetensors and <role>.safetensors) for a bundle;
    extracted once per content, checked against weights_fingerprint."""
    from safetensors.torch import load, save

    path = Path(path)
    meta = read_metadata(path)
    folder = _cache_root() / meta["weights_fingerprint"][:32]
    done = folder / "complete.json"
    if done.is_file():
        return meta, folder
    roles = [r for r, e in meta.get("encoders", {}).items() if e.get("embedded")]
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as z:
            weights = z.read(WEIGHTS_NAME)
            enc = {r: z.read(f"encoders/{r}.safetensors") for r in roles}
    else:
        tensors = load(path.read_bytes())
        model = {k: v for k, v in tensors.items() if not k.startswith(ENCODER_PREFIX)}
        enc = {}
        for r in roles:
            p = f"{ENCODER_PREFIX}{r}."
            enc[r] = save({k[len(p):]: v for k, v in tensors.items() if k.startswith(p)})
        weights = save(model)
    if tensors_fingerprint(load(weights)) != meta["weights_fingerprint"]:
        raise BundleError(f"{path}: the model tensors do not match the bundle's fingerprint (damaged file?)")
    folder.mkdir(parents=True, exist_ok=True)
    from nolo.fileio import write_json

    for name, data in [(WEIGHTS_NAME, weights)] + [(f"{r}.safetensors", d) for r, d in enc.items()]:
        tmp = folder / f".{name}.{os.getpid()}.tmp"
        tmp.write_bytes(data)
        os.replace(tmp, folder / name)
    write_json(done, {"bundle": str(path.resolve()), "weights_fingerprint": meta["weights_fingerprint"]})
    return meta, folder


def bundle_config(path: str | os.PathLike):
    """The run config of a bundle, with embedded encoder weights pointing at their extracted files."""
    from nolo.training.config import Config

    meta, folder = extract(path)
    raw = json.loads(json.dumps(meta["config"]))
    for role, info in meta.get("encoders", {}).items():
        if info.get("embedded"):
            raw["model"][f"{role}_weights"] = str(folder / f"{role}.safetensors")
    try:
        return Config.from_dict(raw)
    except ValueError as exc:
        raise BundleError(f"{path}: its config does not fit this nolo (bundle made by nolo "
                          f"{meta.get('nolo_version')}): {exc}") from None


def check_encoders(path: str | os.PathLike) -> None:
    """Refuse a bundle whose frozen encoders this machine builds with other weights (one line)."""
    meta, folder = extract(path)
    cfg = bundle_config(path).model
    for role, info in meta.get("encoders", {}).items():
        want = info.get("fingerprint")
        if not want:
            continue
        got = encoder_fingerprint(info["name"], getattr(cfg, f"{role}_weights"))
        if got != want:
            raise BundleError(f"{path}: the {role} encoder {info['name']} (weights {info.get('weights') or 'default'}) "
                              "builds with other weights here than at export; install the same weights")


def from_pretrained(name_or_path: str | os.PathLike, *, filename: str = "model.nolo", revision: str | None = None,
                    check: bool = True, **kwargs):
    """A NoloPolicy from a local bundle or run folder, or a Hugging Face hub repo holding
    ``filename``; the bundle's label backend is used for new context videos unless given."""
    from nolo.serving.policy import NoloPolicy

    path = Path(name_or_path)
    if not path.exists():
        if "/" not in str(name_or_path) or str(name_or_path).startswith((".", "/")):
            raise BundleError(f"no such bundle or run folder: {name_or_path}")
        try:
            from huggingface_hub import hf_hub_download
        except ImportError:
            raise BundleError(f"{name_or_path} is not a local path and huggingface_hub is not installed") from None
        try:
            path = Path(hf_hub_download(str(name_or_path), filename, revision=revision))
        except Exception as exc:  # noqa: BLE001 - offline, no such repo, no such file
            raise BundleError(f"cannot fetch {filename} from the hub repo {name_or_path}: {type(exc).__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else ''}") from None
    if is_bundle(path):
        if check:
            check_encoders(path)
        kwargs.setdefault("label_backend", read_metadata(path).get("label_backend", "dis"))
    return NoloPolicy(path, **kwargs)


def describe(path: str | os.PathLike) -> str:
    meta = read_metadata(path)
    m = meta["config"]["model"]
    enc = ", ".join(f"{r} {e['name']}{' (embedded)' if e.get('embedded') else ''}" for r, e in meta["encoders"].items())
    return (f"nolo bundle v{meta['bundle_version']} ({Path(path).stat().st_size / 2**20:.1f} MiB): step {meta.get('step')}, "
            f"hidden {m.get('hidden')}, {m.get('image_size')} px, encoders {enc}, labels {meta.get('labels')}, "
            f"label backend {meta.get('label_backend')}")


__all__ = ["BUNDLE_VERSION", "BundleError", "bundle_config", "check_encoders", "describe", "export_bundle", "extract",
           "from_pretrained", "is_bundle", "read_metadata"]
