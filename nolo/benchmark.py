"""The full protocol: train every method with several seeds, evaluate all of them, one report.

    nolo benchmark DATA --out bench/                   # everything (hours on 2 cores)
    nolo benchmark DATA --out bench/ --family apartments --seeds 0 --method NOLO --method BC

For every training family (apartments, buildings) and every learned method (NOLO and the
paper's ablations, below) it trains one `cpu`-preset run per seed on that family's train split,
then evaluates the runs of a family on the family's test splits beside the baselines (random,
topological graph), and the cross-domain pairs (trained on one family, tested on the other:
the paper's R2H / H2R). Every stage resumes: finished runs are not trained again, finished
episodes are not run again. The report of each evaluation is the usual results folder
(`nolo eval`); `<out>/benchmark.md` gathers their tables.

    <out>/runs/<family>/<method>/s<seed>/      training runs
    <out>/results/<family>/                    in-domain evaluation (index.html, tables)
    <out>/results/cross-domain/                trained on one family, tested on the other
    <out>/benchmark.md                         every table, and how it was made
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path

from nolo.evaluation.episode import MAX_STEPS
from nolo.simulator.scenes import TEST_SPLITS

# The learned methods: training overrides on top of the preset. NOLO(M) learns from keypoint-
# matching pseudo labels, the oracle from the simulator's true actions (an upper bound).
# "NOLO-C (retrained)" is a second model trained without the context video; the paper's NOLO-C
# is NOLO's own runs evaluated without it (EVALUATED).
LEARNED = {
    "NOLO": "",
    "NOLO-C (retrained)": "model.use_context=false",
    "NOLO-T": "train.temporal=false",
    "NOLO(M)": "train.labels=matching",
    "BC": "train.bc_only=true",
    "NOLO (oracle labels)": "train.labels=ground_truth",
}
# Methods that train nothing: another method's runs evaluated with other policy settings.
# NOLO-C as the paper defines it: the trained NOLO "without context videos, with other
# configurations unchanged" (NoloPolicy(use_context=False)).
EVALUATED = {
    "NOLO-C": ("NOLO", {"use_context": False}),
}
# The hierarchical navigator: a place model (nolo train-place) per seed, trained on the train
# split of every family in the dataset, and the context video as a map (nolo.navigation).
NAVIGATORS = ("NOLO-H",)
METHODS = ("NOLO", "NOLO-C", *(m for m in LEARNED if m != "NOLO"), *NAVIGATORS)
# run folders that keep their earlier name, so benchmark folders made before the rename resume
FOLDERS = {"NOLO-C (retrained)": "nolo-c"}
BASELINES = {
    "Random": {"kind": "random"},
    "Topological": {"kind": "topological"},
}
# cross-domain: (trained on, tested on split)
CROSS_DOMAIN = {"apartments": "buildings/test", "buildings": "apartments/unseen_room"}


@dataclass
class BenchmarkConfig:
    """What the benchmark trains and evaluates; the defaults are the whole protocol."""

    families: tuple[str, ...] = ("apartments", "buildings")
    """Training families; each is evaluated on its own test splits and across domains."""
    methods: tuple[str, ...] = METHODS
    """Methods to train and evaluate (names of LEARNED, or of EVALUATED: these evaluate the
    runs of the method they name, trained if needed)."""
    baselines: tuple[str, ...] = tuple(BASELINES)
    """Baselines evaluated beside them (names of BASELINES)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Training seeds per method; tables give the mean and std over them."""
    ablation_seeds: tuple[int, ...] | None = None
    """Seeds of the learned methods other than NOLO (None: the same as ``seeds``); fewer saves
    compute where only NOLO's spread is needed."""
    preset: str = "cpu"
    """Training preset of every run."""
    train_overrides: str = ""
    """Extra key=value training settings for every run, e.g. "train.steps=3000"."""
    policy_args: str = ""
    """Extra NoloPolicy settings of every learned method at evaluation, "key=value,key=value",
    e.g. "stop_threshold=1.0" (the termination head never ends an episode)."""
    splits: tuple[str, ...] | None = None
    """Only these test splits ("family/split", e.g. "apartments/unseen_room"); None: every
    test split of the training families."""
    protocol: str = "both"
    """Start protocol(s): random, trajectory or both."""
    success: str = "visible"
    """visible (the paper) or stop (Habitat)."""
    max_steps: int = MAX_STEPS
    """Step budget per episode, the same for every method."""
    max_episodes: int | None = None
    """At most this many episodes per scene and protocol (None: all)."""
    cross_domain: bool = True
    """Also evaluate NOLO trained on one family on the other family's test split."""
    workers: int = 2
    """Evaluation worker processes."""
    train_jobs: int = 0
    """Training runs side by side, one process each (0: one per CPU core on the CPU, one on a GPU)."""
    labels: str = "dis"
    """Pseudo labels of the learned methods (NOLO(M) and the oracle use their own)."""

    def validate(self) -> None:
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown:
            raise ValueError(f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)}")
        unknown = [b for b in self.baselines if b not in BASELINES]
        if unknown:
            raise ValueError(f"unknown baseline(s) {', '.join(unknown)}; choose from {', '.join(BASELINES)}")
        unknown = [f for f in self.families if f not in TEST_SPLITS]
        if unknown:
            raise ValueError(f"unknown family {', '.join(unknown)}; choose from {', '.join(TEST_SPLITS)}")
        if not self.seeds or (self.ablation_seeds is not None and not self.ablation_seeds):
            raise ValueError("at least one training seed is needed")
        if self.train_jobs < 0:
            raise ValueError(f"train_jobs must be >= 0 (0: one per CPU core), got {self.train_jobs}")
        self.policy_kwargs()  # a malformed policy_args fails here, before any training
        known = [f"{f}/{s}" for f, splits in TEST_SPLITS.items() for s in splits]
        unknown = [s for s in self.splits or () if s not in known]
        if unknown:
            raise ValueError(f"unknown test split(s) {', '.join(unknown)}; choose from {', '.join(known)}")

    def policy_kwargs(self) -> dict:
        """``policy_args`` as keyword arguments of the learned methods' policies."""
        if not self.policy_args.strip():
            return {}
        from nolo.evaluation.api import parse_methods

        args = ",".join(pair.strip() for pair in self.policy_args.split(","))
        spec = parse_methods([f"x=nolo:{args}"])["x"][0]
        spec.pop("kind")
        bad = [k for k in spec if k in ("run_dir", "labels")]
        if bad:
            raise ValueError(f"policy_args cannot set {', '.join(bad)}: the benchmark sets them")
        # an unknown name is refused now, not after hours of training when the first episode starts
        import inspect

        from nolo.serving.policy import NoloPolicy

        known = set(inspect.signature(NoloPolicy).parameters) - {"run_dir"}
        unknown = sorted(set(spec) - known)
        if unknown:
            raise ValueError(f"unknown policy_args {', '.join(unknown)}; NoloPolicy takes {', '.join(sorted(known))}")
        return spec

    def seeds_of(self, method: str) -> tuple[int, ...]:
        """Training seeds of a method; an evaluated-only method has those of the runs it uses."""
        method = EVALUATED.get(method, (method,))[0]
        return self.seeds if method == "NOLO" or self.ablation_seeds is None else self.ablation_seeds

    def trained_methods(self) -> list[str]:
        """The methods of LEARNED whose runs the chosen methods need, in LEARNED's order."""
        need = {EVALUATED.get(m, (m,))[0] for m in self.methods}
        return [m for m in LEARNED if m in need]


def slug(name: str) -> str:
    """A folder name for a method name: "NOLO (oracle labels)" -> "nolo-oracle-labels"."""
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def run_dir(out: Path, family: str, method: str, seed: int) -> Path:
    return out / "runs" / family / FOLDERS.get(method, slug(method)) / f"s{seed}"


def place_model_path(out: Path, seed: int) -> Path:
    return out / "runs" / "place" / f"s{seed}.safetensors"


def method_specs(out: Path, cfg: BenchmarkConfig, family: str, method: str) -> list[dict]:
    """The evaluation specs of a learned or evaluated-only method, one per training seed."""
    if method in NAVIGATORS:
        return [{"kind": "hierarchical", "place_model": str(place_model_path(out, s)), "seed": s,
                 "feature_cache": str(out / "cache" / "navigator")} for s in cfg.seeds]
    runs_of, settings = EVALUATED.get(method, (method, {}))
    return [{"kind": "nolo", "run_dir": str(run_dir(out, family, runs_of, s)), **cfg.policy_kwargs(), **settings}
            for s in cfg.seeds_of(method)]


def run_benchmark(dataset_root: str | Path, out: str | Path, cfg: BenchmarkConfig | None = None, log=print,
                  sim=None) -> dict:
    """Train and evaluate everything `cfg` names; returns {"markdown": path, "results": {...}}.
    `sim`: a simulator to evaluate in (single-worker runs in a process that already holds one)."""
    from nolo.data.dataset import Dataset
    from nolo.evaluation import evaluate
    from nolo.labeling import label_dataset
    from nolo.training.jobs import TrainJob, default_train_jobs, train_runs

    cfg = cfg or BenchmarkConfig()
    cfg.validate()
    out = Path(out)
    t0 = time.time()

    def stage(text: str) -> None:
        log(f"[benchmark {time.time() - t0:7.0f} s] {text}")

    ds = Dataset(dataset_root)
    # 1. labels every method needs, train and test scenes alike: a run's own label source also
    # labels the context videos it is tested with (resumable: valid files are skipped)
    label_sources = {cfg.labels}
    label_sources |= {"matching"} if "NOLO(M)" in cfg.methods else set()
    label_families = set(cfg.families) | ({"apartments", "buildings"} if cfg.cross_domain else set())
    for family in sorted(label_families):
        if not ds.scene_ids(family=family):
            continue
        for source in sorted(label_sources):
            stage(f"labels {source!r} for {family}")
            failed = label_dataset(dataset_root, source, family=family)["failed"]
            if failed:  # each was reported as it failed; training and evaluation need every scene's labels
                raise ValueError(f"{len(failed)} scenes could not be labelled {source!r}: {', '.join(failed)}")

    def present(splits: list[str]) -> list[str]:
        """The family/split names that have scenes here; a subset of the dataset skips the rest."""
        keep = [s for s in splits if ds.scene_ids(family=s.split("/")[0], split=s.split("/")[1])]
        for s in splits:
            if s not in keep:
                stage(f"no scene of {s} in {dataset_root}: skipped")
        return keep

    # 2. training runs, side by side
    jobs = []
    for family in cfg.families:
        for method in cfg.trained_methods():
            extra = LEARNED[method]
            labels = "" if "train.labels=" in extra else f"train.labels={cfg.labels}"
            for seed in cfg.seeds_of(method):
                overrides = f"train.family={family} train.seed={seed} {labels} {extra} {cfg.train_overrides}"
                jobs.append(TrainJob(f"{method} on {family}, seed {seed}", dataset_root,
                                     run_dir(out, family, method, seed), cfg.preset, overrides.split()))
    train_runs(jobs, workers=cfg.train_jobs or default_train_jobs(), log=stage)
    if any(m in NAVIGATORS for m in cfg.methods):
        from nolo.training.place import PlaceTrainConfig, train_place_model

        for seed in cfg.seeds:
            path = place_model_path(out, seed)
            if not path.is_file():  # written whole or not at all: a finished model is not trained again
                stage(f"place model, seed {seed}")
                train_place_model([dataset_root], path, PlaceTrainConfig(labels=cfg.labels, seed=seed), log=stage)

    def specs(family: str, method: str) -> list[dict]:
        return method_specs(out, cfg, family, method)

    # 3. in-domain evaluation, then cross-domain
    results = {}
    for family in cfg.families:
        methods = {m: specs(family, m) for m in cfg.methods}
        methods.update({b: BASELINES[b] for b in cfg.baselines})
        splits = present([f"{family}/{s}" for s in TEST_SPLITS[family]
                          if cfg.splits is None or f"{family}/{s}" in cfg.splits])
        if not splits:
            continue
        stage(f"evaluate {len(methods)} methods on {', '.join(splits)}")
        results[family] = evaluate(dataset_root, methods, out / "results" / family, splits=splits,
                                   protocol=cfg.protocol, success=cfg.success, max_steps=cfg.max_steps,
                                   max_episodes=cfg.max_episodes, workers=cfg.workers, sim=sim)
    if cfg.cross_domain and "NOLO" in cfg.methods:
        for family in cfg.families:
            split = CROSS_DOMAIN[family]
            if (cfg.splits is not None and split not in cfg.splits) or not present([split]):
                continue
            name = f"NOLO trained on {family}"
            methods = {name: specs(family, "NOLO")}
            methods.update({b: BASELINES[b] for b in cfg.baselines})
            stage(f"cross-domain: {name} on {split}")
            results[f"cross-{family}"] = evaluate(dataset_root, methods, out / "results" / "cross-domain",
                                                  splits=[split], protocol=cfg.protocol, success=cfg.success,
                                                  max_steps=cfg.max_steps, max_episodes=cfg.max_episodes,
                                                  workers=cfg.workers, sim=sim)
    md = write_markdown(out, cfg, results, time.time() - t0)
    stage(f"done: {md}")
    return {"markdown": str(md), "results": results}


def write_markdown(out: Path, cfg: BenchmarkConfig, results: dict, seconds: float) -> Path:
    """Gather every results folder's tables into <out>/benchmark.md."""
    from nolo.fileio import write_text

    lines = ["# nolo benchmark", "",
             f"Seeds {list(cfg.seeds)} (NOLO), {list(cfg.ablation_seeds or cfg.seeds)} (the other learned methods), preset `{cfg.preset}` {cfg.train_overrides}, "
             f"{f'policy settings `{cfg.policy_args}`, ' if cfg.policy_args else ''}protocol {cfg.protocol}, "
             f"success {cfg.success}, budget {cfg.max_steps} steps, "
             f"{'all episodes' if cfg.max_episodes is None else f'{cfg.max_episodes} episodes per scene and protocol'}; "
             f"{seconds / 60:.1f} min wall (including the stages resumed from earlier runs).", ""]
    for key, res in results.items():
        folder = Path(res["index"]).parent
        lines += [f"## {key}", "", f"{res['episodes']} episodes; report `{folder / 'index.html'}`", ""]
        for table in sorted(folder.glob("*/comparison.md")) + sorted(folder.glob("*/ablation.md")):
            lines += [f"### {table.parent.name}: {table.stem}", "", table.read_text().strip(), ""]
    path = out / "benchmark.md"
    write_text(path, "\n".join(lines) + "\n")
    return path
