"""Settings of the experiments kept out of the paper's model (the ``experiment.`` section of a run).

Every one is off by default; a run that turns none on is the paper's NOLO. Each was measured
and did not help (see the experiment pages of the docs); they stay runnable so the
measurements can be repeated. Old run folders wrote them as ``model.context_cue``,
``model.termination_from``, ``train.hide_observed``, ``train.negative_goals`` and
``train.termination_negatives``: those names are still read (``LEGACY_KEYS``).
"""

from __future__ import annotations

from dataclasses import dataclass

TERMINATION_FROM = ("state", "view")

# old "section.key" of each setting, read from old config.json files and command lines
LEGACY_KEYS = {
    "model.context_cue": "context_cue",
    "model.termination_from": "termination_from",
    "train.hide_observed": "hide_observed",
    "train.negative_goals": "negative_goals",
    "train.termination_negatives": "termination_negatives",
}


@dataclass
class ExperimentConfig:
    """Experiments on top of VN-Bert and its training; the defaults are the paper's method."""

    context_cue: bool = False
    """Give every step a retrieval cue from the context. The observation and the goal are
    matched to the context frames by the cosine similarity of their embeddings e^s; the step is
    told the pseudo action the video took at the frame most like the observation, the actions
    the video took from there to the frame most like the goal, whether the goal comes later in
    the video, and how good both matches are. Needs the context (``model.use_context``) and goal
    features from the frame encoder (frozen mode, same encoder)."""
    termination_from: str = "state"
    """What the termination head reads. "state": the recurrent state h_{t+1}, as the paper.
    "view": only the goal e^g and the current view e^s_t (a small matching MLP), which cannot
    count steps; pair it with ``termination_negatives``."""
    hide_observed: int | None = None
    """Mask each sample's own observation frames, and this many frames before them, out of its
    context (None: the authors' shared context). Each sample then gets its own encoded context."""
    negative_goals: float = 0.0
    """Fraction of samples whose goal is swapped for a far frame of the same video (at least
    ``train.horizon`` frames from the observation window): reward 0 and no STOP at any step;
    the last step still ends the sample."""
    termination_negatives: int = 0
    """Extra "do not stop" pairs per sample for a view termination head: the sample's goal
    against this many context frames more than ``train.horizon`` frames away from it."""

    def active(self) -> bool:
        """True when any experiment is on (the run is not the paper's model)."""
        return self != ExperimentConfig()

    def model_changes(self) -> bool:
        """True when the network itself differs from VN-Bert (extra inputs or another head)."""
        return self.context_cue or self.termination_from != "state"

    def validate(self, model=None) -> None:
        """Check the values; with ``model`` (a VNBertConfig) also what they need of the model."""
        if self.termination_from not in TERMINATION_FROM:
            raise ValueError(f"experiment.termination_from must be one of {TERMINATION_FROM}, got {self.termination_from!r}")
        if self.hide_observed is not None and self.hide_observed < 0:
            raise ValueError(f"experiment.hide_observed must be >= 0, got {self.hide_observed}")
        if not 0 <= self.negative_goals < 1:
            raise ValueError(f"experiment.negative_goals must be in [0, 1), got {self.negative_goals}")
        if self.termination_negatives < 0:
            raise ValueError(f"experiment.termination_negatives must be >= 0, got {self.termination_negatives}")
        if self.termination_negatives and self.termination_from != "view":
            raise ValueError("experiment.termination_negatives needs a view termination head (experiment.termination_from=view)")
        if model is not None and self.context_cue:
            if not model.use_context:
                raise ValueError("experiment.context_cue needs the context video (model.use_context=true)")
            if model.visual_mode != "frozen" or (model.goal_encoder, model.goal_weights) != (model.visual_encoder, model.visual_weights):
                raise ValueError(
                    "experiment.context_cue compares goal and frame features, so it needs model.visual_mode 'frozen' "
                    "and the same goal_encoder / goal_weights as visual_encoder / visual_weights"
                )


def split_legacy(section: str, values: dict) -> tuple[dict, dict]:
    """(values without the old experiment keys of ``section``, those keys as experiment settings)."""
    keep, moved = {}, {}
    for k, v in values.items():
        name = LEGACY_KEYS.get(f"{section}.{k}")
        if name:
            moved[name] = v
        else:
            keep[k] = v
    return keep, moved

