"""What a command checks before it starts, in one place.

The rule every command (`nolo label`, `collect`, `train`, `eval`, `info`, `map`, `benchmark`)
and `NoloPolicy` follows:

1. **Check first, then work.** Before any simulation, decoding or encoding starts, and before
   any file or folder is created, every input is checked: numbers in their range, names plain
   identifiers, input files readable and whole, output places writable (or creatable). A bad
   input is answered with one line, ``error: ...`` naming the input and what is wrong, exit
   code 2, and nothing is written.
2. **One bad item of many does not stop a long job.** A job over many items (the scenes of a
   dataset being labelled) that meets one bad item (an unopenable video) reports it in one line,
   goes on with the others, and at the end prints a summary naming the bad items and exits 1.
3. **Nothing is silently wrong.** A result that is known to be unreliable (a truncated video,
   a failed self-calibration) is refused or reported, never written as if it were good.

The checks raise `InputError` (a ValueError), which the CLI turns into the one line.
"""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

import numpy as np

# exit codes of the command line
EXIT_BAD_INPUT = 2
EXIT_SOME_ITEMS_FAILED = 1

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")


class InputError(ValueError):
    """An input that a command refuses before it starts."""


def check_int(option: str, value: int | None, lo: int | None = None, hi: int | None = None) -> None:
    """``value`` (None: not given, always fine) must be an integer in [lo, hi]."""
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(f"{option} must be an integer, got {value!r}")
    if lo is not None and hi is not None and not lo <= value <= hi:
        raise InputError(f"{option} must be in {lo}..{hi}, got {value}")
    if lo is not None and value < lo:
        raise InputError(f"{option} must be >= {lo}, got {value}")
    if hi is not None and value > hi:
        raise InputError(f"{option} must be <= {hi}, got {value}")


def check_name(option: str, name: str | None) -> None:
    """A name that becomes part of a file name (a label set, a method) is a plain identifier."""
    if name is None:
        return
    if not isinstance(name, str) or not _NAME.match(name):
        raise InputError(f"{option} must be a plain name (letters, digits, '_' and '-', at most 64), got {name!r}")


def check_output_dir(path: str | os.PathLike, option: str = "--out") -> Path:
    """A folder that a command will create or write into: an existing writable folder, or a
    path whose nearest existing parent is a writable folder. Creates nothing that stays."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{option} {path} is a file, not a folder")
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(f"{option} {path} cannot be created: {probe} is a file, not a folder")
    if not _writable(probe):
        what = "is not writable" if probe == path else f"cannot be created: {probe} is not writable"
        raise InputError(f"{option} {path} {what}")
    return path


def _writable(folder: Path) -> bool:
    """True when a file can be created in ``folder`` (tried for real: os.access does not see a
    read-only mount or every permission rule); the probe file is removed at once."""
    if not os.access(folder, os.W_OK | os.X_OK):
        return False
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".nolo-write-check-")
    except OSError:
        return False
    os.close(fd)
    os.unlink(tmp)
    return True


def check_output_file(path: str | os.PathLike, option: str = "output") -> Path:
    """A file that a command will write (replacing it if it exists): its folder must be writable."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{option} {path} is a folder, not a file")
    check_output_dir(path.parent, f"the folder of {option} {path}")
    return path


def check_input_file(path: str | os.PathLike, what: str) -> Path:
    """An existing, readable, non-empty file."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{what} not found: {path}")
    if not path.is_file():
        raise InputError(f"{what} {path} is not a file")
    try:
        with open(path, "rb") as f:
            head = f.read(1)
    except OSError as exc:
        raise InputError(f"{what} {path} cannot be read: {exc.strerror or exc}") from None
    if not head:
        raise InputError(f"{what} {path} is empty")
    return path


def read_image(image, what: str = "image") -> np.ndarray:
    """An RGB uint8 (H, W, 3) array from an image file or an array (grey and RGBA accepted);
    anything else, or an image with no pixels, is one clear InputError."""
    if isinstance(image, (str, os.PathLike)):
        import imageio.v3 as iio

        path = check_input_file(image, what)
        try:
            arr = np.asarray(iio.imread(path))
        except Exception as exc:  # imageio raises many types for a file that is not an image
            raise InputError(f"{what} {path} is not a readable image: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
        where = f"{what} {path}"
    else:
        try:
            arr = np.asarray(image)
        except ValueError as exc:
            raise InputError(f"{what} is not an array: {exc}") from None
        where = what
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=-1)
    if arr.ndim != 3 or arr.shape[-1] not in (3, 4):
        raise InputError(f"{where} must be (H, W, 3) RGB, got shape {arr.shape}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise InputError(f"{where} has no pixels ({arr.shape[1]}x{arr.shape[0]})")
    if arr.dtype != np.uint8:
        raise InputError(f"{where} must be uint8, got {arr.dtype}")
    return np.ascontiguousarray(arr[..., :3])


def check_frames(frames, what: str = "context frames") -> np.ndarray:
    """Frames given as an array or a list of arrays: one (N, H, W, 3) uint8 array, every frame the
    same size and not empty."""
    if isinstance(frames, np.ndarray):
        arr = frames
    else:
        frames = list(frames)
        sizes = sorted({tuple(np.shape(f)) for f in frames})
        if len(sizes) > 1:
            raise InputError(f"{what} have mixed sizes: {', '.join('x'.join(map(str, s)) for s in sizes[:4])}")
        arr = np.asarray(frames)
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
        raise InputError(f"{what} must be (N, H, W, 3) uint8, got shape {arr.shape} {arr.dtype}")
    if arr.shape[1] == 0 or arr.shape[2] == 0:
        raise InputError(f"{what} have no pixels ({arr.shape[2]}x{arr.shape[1]})")
    return arr


def check_safetensors(path: str | os.PathLike, what: str = "weights file") -> Path:
    """A whole safetensors file: its header reads and every tensor's bytes are there."""
    from safetensors import safe_open

    path = check_input_file(path, what)
    try:
        with safe_open(str(path), framework="pt") as f:
            f.keys()
    except Exception as exc:  # SafetensorError, or OSError for an unreadable file
        raise InputError(f"damaged {what} {path}: {exc}") from None
    return path


def check_run_weights(run_dir: str | os.PathLike) -> None:
    """A training run folder's complete checkpoint, if it has one, holds readable weights."""
    from nolo.training.checkpoint import checkpoint_dir

    ckpt = checkpoint_dir(run_dir)
    if ckpt is None:
        return
    for name in ("model.safetensors", "optimizer.safetensors"):
        if (ckpt / name).exists():
            check_safetensors(ckpt / name, "checkpoint file")



# ----------------------------------------------------------------------------- evaluation methods

# spec keys that may differ between the seeds of one method
_SEED_KEYS = ("run_dir", "place_model", "seed")


def _method_core(spec: dict) -> dict:
    return {k: v for k, v in spec.items() if k not in _SEED_KEYS}


def method_seeds(methods: dict[str, list[dict]]) -> set[tuple[str, int]]:
    """The (name, seed) pairs an evaluation of ``methods`` (normalised: {name: [spec, ...]}) runs."""
    return {(name, int(spec.get("seed", i))) for name, specs in methods.items() for i, spec in enumerate(specs)}


def check_method_seeds(methods: dict[str, list[dict]]) -> None:
    """A name given several times names seeds of one method: the same kind and settings, only
    run_dir (or place_model) or seed differ, and no seed or run folder twice."""
    for name, specs in methods.items():
        cores = [_method_core(s) for s in specs]
        for core in cores[1:]:
            if core != cores[0]:
                raise InputError(f"method {name!r} is given as two different methods, {specs[0]} and "
                                 f"{specs[cores.index(core)]}: a name repeated means seeds of one method; use two names")
        seeds = [int(s.get("seed", i)) for i, s in enumerate(specs)]
        if len(set(seeds)) < len(seeds):
            raise InputError(f"method {name!r} lists seed {max(seeds, key=seeds.count)} twice")
        runs = [str(Path(s["run_dir"]).resolve()) for s in specs if "run_dir" in s]
        if len(set(runs)) < len(runs):
            raise InputError(f"method {name!r} lists run_dir {max(runs, key=runs.count)} twice: one trained run is one seed")


def check_method_arguments(name: str, spec: dict) -> None:
    """Every key of a built-in policy's spec is an argument of its constructor; a NOLO run folder
    has a whole checkpoint."""
    import inspect

    kind = spec.get("kind")
    if kind == "nolo":
        from nolo.training.checkpoint import checkpoint_dir

        run_dir = spec.get("run_dir")
        if run_dir is None or checkpoint_dir(run_dir) is None:
            raise InputError(f"method {name!r}: run_dir {run_dir!r} has no complete checkpoint (train it first)")
        check_run_weights(run_dir)
    if kind == "random":
        from nolo.evaluation.policies import RandomPolicy as cls
    elif kind == "nolo":
        from nolo.serving.policy import NoloPolicy as cls
    elif kind == "topological":
        from nolo.evaluation.baselines import TopologicalPolicy as cls
    elif kind == "lmm":
        from nolo.evaluation.lmm import LMMPolicy as cls
    else:
        return
    params = inspect.signature(cls).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    unknown = [k for k in spec if k not in ("kind", "labels") and k not in params]
    if unknown:
        raise InputError(f"method {name!r}: a {kind!r} policy has no argument {unknown[0]!r}; it takes {', '.join(params)}")


def check_evaluation(methods: dict[str, list[dict]], dataset_root, scene_ids: list[str], results_path) -> None:
    """What `evaluate` checks before it writes anything: the methods' seeds and arguments, the
    context labels each method needs in every scene, and that the results file holds no other
    method under one of these names."""
    from nolo.data.dataset import Dataset
    from nolo.evaluation.policies import labels_for

    check_method_seeds(methods)
    ds = Dataset(dataset_root)
    for name, specs in methods.items():
        for spec in specs:
            check_method_arguments(name, spec)
            labels = labels_for(spec)
            if labels and labels != "ground_truth":
                check_name(f"labels of method {name!r}", labels)
                missing = [sid for sid in scene_ids if not ds.scene(sid).has_labels(labels)]
                if missing:
                    raise InputError(f"method {name!r} needs labels {labels!r}, missing in {len(missing)} of "
                                     f"{len(scene_ids)} scenes, e.g. {missing[0]} (run `nolo label --name {labels}`)")
    check_results_compatible(results_path, methods)


def check_results_compatible(results_path, methods: dict[str, list[dict]]) -> None:
    """A results file already holding a name with another method (kind or settings), or the same
    seed with another run, is refused: results are never merged across methods."""
    from nolo.evaluation.runner import read_results

    try:
        existing = read_results(results_path)
    except ValueError:
        return  # a damaged file is reported by the runner
    held: dict[tuple[str, int], dict] = {}
    for rec in existing:
        held.setdefault((rec.get("method"), int(rec.get("seed", 0))), rec.get("spec") or {})
    for name, specs in methods.items():
        for i, spec in enumerate(specs):
            seed = int(spec.get("seed", i))
            for (old_name, old_seed), old in held.items():
                if old_name != name:
                    continue
                if (old_seed == seed and old != spec) or _method_core(old) != _method_core(spec):
                    raise InputError(f"{results_path} already holds method {name!r} seed {old_seed} as {old}, not {spec}: "
                                     "rename the method or use another output folder")



# ----------------------------------------------------------------------------- training


def check_training(preset: str, dataset_root, run_dir, overrides: list[str] | None = None) -> None:
    """What `nolo train` checks before the run folder is made or a feature encoded: the config,
    the dataset and its scenes of the training (and evaluation) split, the label set in every one
    of them, a writable run folder and, when it resumes, whole checkpoint weights."""
    from nolo.data.dataset import Dataset
    from nolo.training.checkpoint import check_config, read_config
    from nolo.training.config import apply_overrides, make_config

    if preset == "resume":
        cfg = read_config(run_dir)
        if overrides:
            cfg = apply_overrides(cfg, overrides)
    else:
        cfg = make_config(preset, overrides)
    cfg.validate()
    check_output_dir(run_dir, "--run")
    check_run_weights(run_dir)
    check_config(run_dir, cfg)
    t = cfg.train
    ds = Dataset(dataset_root)
    for split in (t.split, t.eval_split):
        if split is None:
            continue
        scenes = ds.scene_ids(family=t.family, split=split)
        if not scenes:
            raise InputError(f"no scenes with split={split!r} family={t.family!r} in {dataset_root}")
        if t.labels != "ground_truth":
            check_name("train.labels", t.labels)
            missing = [sid for sid in scenes if not ds.scene(sid).has_labels(t.labels)]
            if missing:
                raise InputError(f"labels {t.labels!r} missing in {len(missing)} of {len(scenes)} {split} scenes, "
                                 f"e.g. {missing[0]} (run `nolo label {dataset_root} --name {t.labels}`)")


__all__ = ["EXIT_BAD_INPUT", "EXIT_SOME_ITEMS_FAILED", "InputError", "check_evaluation", "check_frames", "check_input_file",
           "check_int", "check_method_arguments", "check_method_seeds", "check_name", "check_output_dir", "check_output_file",
           "check_results_compatible", "check_run_weights", "check_safetensors", "check_training", "method_seeds", "read_image"]
