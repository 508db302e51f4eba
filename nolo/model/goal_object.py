"""The goal-object head: is the goal image's object in this view, and is the view inside its success region?

NOLO-H's STOP under the Habitat rule (`stop_object`, nolo.navigation.navigator). Unlike the
place model it is not learned from the videos alone: it is trained once, by
`nolo train-object` (nolo.training.goal_object), on the annotated training scenes of the
embedded simulator (which objects each frame shows, and how far away), as a detector is
trained on labelled images, and then used as is on new videos. Input: a view's and a goal
image's frozen features, each centred on the context video's mean feature and scaled to unit
length (what every cosine of the navigator compares). Output: two logits, (the goal's object
in view, the view inside the object's success region).
"""

from __future__ import annotations

import torch
from torch import nn

ENCODER = "efficientnet_lite0"
"""The frozen encoder (nolo.model.encoders) whose features the head reads, as the place model's default."""
FEATURE_DIM = 1280


class GoalObjectHead(nn.Module):
    def __init__(self, feature_dim: int = FEATURE_DIM, hidden: int = 256, dropout: float = 0.0):
        super().__init__()
        self.pf = nn.Linear(feature_dim, hidden)
        self.pg = nn.Linear(feature_dim, hidden)
        layers = [nn.Linear(3 * hidden + 1, hidden), nn.ReLU(), nn.Linear(hidden, 2)]
        if dropout:
            layers = [nn.Dropout(dropout), layers[0], layers[1], nn.Dropout(dropout), layers[2]]
        self.mlp = nn.Sequential(*layers)

    def forward(self, view: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """(B, D) centred unit view features and (B, D) goal features -> (B, 2) logits."""
        a, b = self.pf(view), self.pg(goal)
        cos = (view * goal).sum(1, keepdim=True)
        return self.mlp(torch.cat([a * b, (a - b).abs(), a + b, cos], 1))


def load_goal_object_head(path) -> GoalObjectHead:
    """A head from its safetensors file, in eval mode, with ``encoder`` and ``image_size`` (the
    encoder and the side, pixels, of the frames its features were taken with); a one-line
    ValueError for a missing or unreadable file."""
    import json
    from pathlib import Path

    from safetensors import safe_open
    from safetensors.torch import load_file

    if not Path(path).is_file():
        raise ValueError(f"goal-object head not found: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        state = load_file(str(path))
        head = GoalObjectHead(dropout=0.3 if "mlp.1.weight" in state else 0.0)
        head.load_state_dict(state)
    except Exception as exc:  # noqa: BLE001 - a damaged or foreign file, said in one line
        raise ValueError(f"cannot read goal-object head {path}: {type(exc).__name__}: {exc}") from None
    train = json.loads(meta.get("train", "{}"))
    head.image_size = int(train.get("image_size", 128))
    head.encoder = str(train.get("encoder", ENCODER))
    return head.eval()
