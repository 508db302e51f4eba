"""Experiments measured against the paper's NOLO and kept out of its main path.

Each is off by default and switched on with an ``experiment.`` setting of a training run
(``nolo train ... experiment.context_cue=true``; nolo.experimental.config):

* ``context_cue``: a retrieval cue from the context video at every step
  (nolo.experimental.model.ExperimentalVNBert).
* ``termination_from="view"``: a termination head on the goal and the current view only, and
  ``termination_negatives``, far views of the same video as "do not stop" pairs for it.
* ``negative_goals``: samples whose goal is a far frame, never reached
  (nolo.experimental.training.NegativeGoalSampler).
* ``hide_observed``: each sample's observed frames masked out of its context.

And one of NOLO-H (nolo.navigation.navigator), off by default: ``explore="frontier"`` or
``"wall"``, walks off the map by frontiers of the free-space head's range readings or by the
right-hand rule instead of the collector's walk (nolo.experimental.exploration). The goal
object's size in a view (nolo.experimental.object_match), once an approach cue of NOLO-H, is
left for benchmarks/probes/object_size.py.

The training loop and the policy reach them only through ``build_model``, ``sampler_class``
and ``training_hooks`` below (nolo.training.trainer), so nolo.model.vn_bert stays the paper's
model. This package imports torch only when one of them is asked for.
"""

from __future__ import annotations


def build_model(model_cfg, experiment, visual_encoder=None):
    """VN-Bert with the experiments that change the network (context cue, view termination head)."""
    from nolo.experimental.model import ExperimentalVNBert

    return ExperimentalVNBert(model_cfg, experiment, visual_encoder)


def sampler_class(experiment):
    """The training sampler for ``experiment`` (negative goals need their own)."""
    from nolo.experimental.training import NegativeGoalSampler
    from nolo.training.data import Sampler

    return NegativeGoalSampler if experiment.negative_goals > 0 else Sampler


def training_hooks(experiment):
    """The loss hooks for ``experiment`` (hidden observed frames, far termination negatives)."""
    from nolo.experimental.training import ExperimentHooks

    return ExperimentHooks(experiment)
