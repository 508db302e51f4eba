"""VN-Bert: the in-context navigation policy of NOLO, in one file.

Paper: "NOLO: Navigate Only Look Once", section 3.3 (In-Context Policy Modeling, eq. 1-2),
3.4 (BCQ, eq. 3-4, Q head), 3.5 (temporal coherence, eq. 5) and appendix "Model Architecture".
Equation numbers below follow the order of the numbered equations in the paper:
(1) the recurrent model, (2) action / termination losses, (3) the BCQ target, (4) the allowed
set A^beta, (5) the temporal coherence loss.

Data flow
---------
Initialisation, once per context video (``encode_context``):

    context token_t = Linear(concat(e^s_t, tanh(E_a(a_t))))        one token per kept frame
    e_init = [token_1 .. token_L, h_init = 0]                       zero state token at the back
    [e^c, h_0] = SA(e_init)                                         bidirectional self-attention

Each step t (``step``), with fixed e^c:

    candidate_k = LN(Linear(concat(e^g, e^s_t, E_a(k))))           one token per semantic action k
    X = [h_t, candidate_1 .. candidate_9]
    X = CA(X, e^c)            each layer: cross-attention to e^c, self-attention over X, MLP
    logits_k = mean over heads of the last layer's state->candidate attention score
    ctx_att  = softmax(state->context scores) . e^c
    cand_att = softmax(logits) . X[1:]
    h_{t+1}  = LN(Linear(concat(tanh(Linear(X[0])), LN(ctx_att * cand_att))))
    Q_t      = MLP(h_{t+1})        termination_t = Linear(h_{t+1})   (2 logits)

This is the Recurrent-VLN-BERT recipe the authors followed: the context is never updated
after initialisation, so its per-layer keys and values are computed once (``ContextMemory``)
and a step costs O(L) instead of O(L^2).

Differences from the authors' network, on purpose:
- Pre-LayerNorm transformer layers (trained from scratch here; the authors started from
  the post-LN Prevalent checkpoint, which is not available).
- The context can be shortened (``context_length`` / ``context_select``) so it trains on a CPU.
- The temporal utility head is an MLP with spectral norm, as in the authors' code (the paper
  mentions 1-D self-attention too).
- NOLO-C as the paper evaluates it (the trained model, no video) runs on ``empty_context``.

Experiments measured against this model (a retrieval cue, a termination head on the view)
live in nolo.experimental, as a subclass; nothing here depends on them.

The inference rule of the paper's appendix (A^beta, epsilon-greedy by Q) is applied by the
one policy class, nolo.serving.policy.NoloPolicy; ``allowed_actions`` below is eq. (4).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nolo.actions import NUM_SEMANTIC_ACTIONS

# Context action vocabulary: the 9 semantic classes plus one "no action" id for the last
# frame of a video (no action follows it) and for padded tokens.
NO_ACTION = NUM_SEMANTIC_ACTIONS
ACTION_VOCAB = NUM_SEMANTIC_ACTIONS + 1

CONTEXT_SELECT = ("all", "uniform", "dedup")
VISUAL_MODES = ("frozen", "finetune")


@dataclass
class VNBertConfig:
    """Every size and switch of the model. Presets: ``VNBertConfig.paper()`` / ``VNBertConfig.cpu()``."""

    hidden: int = 768
    """Width of every transformer token (BERT-base: 768)."""
    n_heads: int = 12
    """Attention heads in every layer; must divide ``hidden``."""
    n_sa_layers: int = 9
    """Self-attention (BERT) layers that encode the context once per video."""
    n_ca_layers: int = 4
    """Cross-attention (LXMERT-style) layers run at every step."""
    mlp_ratio: int = 4
    """Feed-forward width as a multiple of ``hidden``."""
    dropout: float = 0.1
    """Dropout on attention outputs and feed-forward outputs."""
    action_dim: int = 256
    """Action embedding size (shared by context tokens and candidate tokens)."""
    visual_dim: int = 512
    """Size of the visual embedding e^s of a frame (after the adapter)."""
    q_hidden: int = 512
    """Hidden width of the Q-value MLP."""
    q_dropout: float = 0.5
    """Dropout inside the Q-value MLP (authors: 0.5)."""
    utility_hidden: tuple[int, int] = (128, 32)
    """Hidden widths of the spectral-normalised temporal utility MLP (eq. 5)."""
    num_actions: int = NUM_SEMANTIC_ACTIONS
    """Semantic action classes the policy predicts (nolo.actions: 3 movements x up to 3 repeats)."""

    use_context: bool = True
    """False gives the NOLO-C ablation: no context video, a single learned null memory token instead."""
    context_positional: bool = False
    """Add a learned positional embedding over context tokens (authors: none; the context is a set)."""
    context_length: int = 900
    """Context tokens kept per video (also the size of the positional table). Videos that are
    shorter are padded and masked."""
    context_select: str = "all"
    """How ``context_length`` frames are chosen from a longer video: "all" (require N <= length,
    paper setting), "uniform" (one frame per equal-width bin; a random frame of each bin while
    training, the bin centre at test time) or "dedup" (drop near-duplicate frames by cosine
    similarity of their features, then "uniform")."""
    dedup_threshold: float = 0.98
    """Cosine similarity above which a frame counts as a near-duplicate of the last kept frame."""

    image_size: int = 224
    """Side length, pixels, frames are resized to before an encoder sees them."""
    visual_encoder: str = "resnet18"
    """Name of the trainable frame encoder (nolo.model.encoders.ENCODERS)."""
    visual_weights: str | None = None
    """Local weights file for the visual encoder (None: the encoder's offline default)."""
    visual_mode: str = "finetune"
    """"finetune": the encoder runs on pixels and trains. "frozen": encoder features are
    computed once per frame and cached on disk; only the adapter on top trains."""
    visual_feature_dim: int = 512
    """Output size of ``visual_encoder`` (set from the encoder name by ``resolve``)."""
    adapter_hidden: int = 512
    """Hidden width of the adapter MLP between encoder features and e^s."""
    goal_encoder: str = "clip_rn50"
    """Name of the frozen goal-image encoder."""
    goal_weights: str | None = None
    """Local weights file for the goal encoder."""
    goal_dim: int = 1024
    """Output size of ``goal_encoder`` (set from the encoder name by ``resolve``)."""

    @classmethod
    def paper(cls, **overrides: Any) -> VNBertConfig:
        """The paper's sizes: BERT-base, 9 SA + 4 CA layers, all 900 frames at 224 px."""
        return cls(**overrides).resolve()

    @classmethod
    def cpu(cls, **overrides: Any) -> VNBertConfig:
        """Small enough to train in about half an hour on two CPU cores.

        The context is cut to 128 tokens by removing near-duplicate frames (a blocked move or a
        slow turn changes little) and then sampling one frame per bin; the frame encoder is the
        offline pretrained EfficientNet-Lite0, frozen, with cached features and a trained adapter.
        """
        base = dict(
            hidden=192,
            n_heads=4,
            n_sa_layers=2,
            n_ca_layers=2,
            action_dim=64,
            visual_dim=128,
            q_hidden=128,
            adapter_hidden=256,
            context_length=128,
            context_select="dedup",
            image_size=128,
            visual_encoder="efficientnet_lite0",
            visual_mode="frozen",
            goal_encoder="efficientnet_lite0",
        )
        base.update(overrides)
        return cls(**base).resolve()

    def resolve(self) -> VNBertConfig:
        """Fill encoder output sizes from their names and check the values; returns self."""
        from nolo.model.encoders import encoder_output_dim

        self.visual_feature_dim = encoder_output_dim(self.visual_encoder)
        self.goal_dim = encoder_output_dim(self.goal_encoder)
        self.validate()
        return self

    def validate(self) -> None:
        if self.hidden % self.n_heads:
            raise ValueError(f"model.hidden ({self.hidden}) must be divisible by model.n_heads ({self.n_heads})")
        if self.context_select not in CONTEXT_SELECT:
            raise ValueError(f"model.context_select must be one of {CONTEXT_SELECT}, got {self.context_select!r}")
        if self.visual_mode not in VISUAL_MODES:
            raise ValueError(f"model.visual_mode must be one of {VISUAL_MODES}, got {self.visual_mode!r}")
        for name in ("hidden", "n_heads", "n_ca_layers", "action_dim", "visual_dim", "context_length", "image_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"model.{name} must be >= 1, got {getattr(self, name)}")
        if self.n_sa_layers < 0:
            raise ValueError(f"model.n_sa_layers must be >= 0, got {self.n_sa_layers}")
        if not 0.0 <= self.dropout < 1.0 or not 0.0 <= self.q_dropout < 1.0:
            raise ValueError("model.dropout and model.q_dropout must be in [0, 1)")
        self.utility_hidden = tuple(int(x) for x in self.utility_hidden)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["utility_hidden"] = list(self.utility_hidden)
        return d


# --------------------------------------------------------------------------- building blocks


class Attention(nn.Module):
    """Multi-head attention whose keys/values may be precomputed (for the fixed context)."""

    def __init__(self, hidden: int, n_heads: int, dropout: float):
        super().__init__()
        self.n_heads, self.head_dim = n_heads, hidden // n_heads
        self.q = nn.Linear(hidden, hidden)
        self.kv = nn.Linear(hidden, 2 * hidden)
        self.out = nn.Linear(hidden, hidden)
        self.dropout = dropout

    def split(self, x: Tensor) -> Tensor:
        b, n, _ = x.shape
        return x.view(b, n, self.n_heads, self.head_dim).transpose(1, 2)

    def keys_values(self, x: Tensor) -> tuple[Tensor, Tensor]:
        k, v = self.kv(x).chunk(2, dim=-1)
        return self.split(k), self.split(v)

    def forward(
        self,
        x: Tensor,
        kv: tuple[Tensor, Tensor] | None = None,
        key_mask: Tensor | None = None,
        need_scores: bool = False,
    ) -> tuple[Tensor, Tensor | None]:
        """x (B, Nq, H) attends to kv (default: to itself). key_mask (B, Nk) True = attend.

        With ``need_scores`` also returns the pre-softmax scores of query 0, averaged over heads:
        (B, Nk), masked keys at -inf.
        """
        k, v = kv if kv is not None else self.keys_values(x)
        q = self.split(self.q(x))
        attn_mask = None if key_mask is None else key_mask[:, None, None, :]
        drop = self.dropout if self.training else 0.0
        if need_scores:
            scores = (q @ k.transpose(-2, -1)) / math.sqrt(self.head_dim)
            if attn_mask is not None:
                scores = scores.masked_fill(~attn_mask, float("-inf"))
            probs = F.dropout(scores.softmax(-1), drop, self.training)
            y = probs @ v
            state_scores = scores[:, :, 0, :].mean(1)
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=drop)
            state_scores = None
        b, _, n, _ = y.shape
        y = y.transpose(1, 2).reshape(b, n, -1)
        return self.out(y), state_scores


class MLP(nn.Sequential):
    def __init__(self, hidden: int, ratio: int, dropout: float):
        super().__init__(nn.Linear(hidden, ratio * hidden), nn.GELU(), nn.Linear(ratio * hidden, hidden), nn.Dropout(dropout))


class SelfAttentionLayer(nn.Module):
    """A (pre-LN) BERT layer: the context encoder SA of the paper."""

    def __init__(self, cfg: VNBertConfig):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(cfg.hidden), nn.LayerNorm(cfg.hidden)
        self.attn = Attention(cfg.hidden, cfg.n_heads, cfg.dropout)
        self.mlp = MLP(cfg.hidden, cfg.mlp_ratio, cfg.dropout)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        x = x + self.drop(self.attn(self.ln1(x), key_mask=mask)[0])
        return x + self.mlp(self.ln2(x))


class CrossAttentionLayer(nn.Module):
    """An LXMERT-style layer as in Recurrent-VLN-BERT: the step tokens [state, candidates]
    attend to the fixed context, then to each other, then an MLP."""

    def __init__(self, cfg: VNBertConfig):
        super().__init__()
        self.ln_cross, self.ln_self, self.ln_mlp = (nn.LayerNorm(cfg.hidden) for _ in range(3))
        self.cross = Attention(cfg.hidden, cfg.n_heads, cfg.dropout)
        self.self_attn = Attention(cfg.hidden, cfg.n_heads, cfg.dropout)
        self.mlp = MLP(cfg.hidden, cfg.mlp_ratio, cfg.dropout)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(
        self, x: Tensor, ctx_kv: tuple[Tensor, Tensor], ctx_mask: Tensor, need_scores: bool = False
    ) -> tuple[Tensor, Tensor | None, Tensor | None]:
        y, ctx_scores = self.cross(self.ln_cross(x), kv=ctx_kv, key_mask=ctx_mask, need_scores=need_scores)
        x = x + self.drop(y)
        y, self_scores = self.self_attn(self.ln_self(x), need_scores=need_scores)
        x = x + self.drop(y)
        return x + self.mlp(self.ln_mlp(x)), ctx_scores, self_scores


class Adapter(nn.Module):
    """Maps encoder features to the visual embedding e^s (trained in both visual modes)."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(in_dim), nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class UtilityHead(nn.Module):
    """The temporal indicator u_phi of eq. 5: frame embedding -> scalar progress score.

    Spectral normalisation keeps it Lipschitz, so the loss has to shape the embedding rather
    than let the head blow up its output scale.
    """

    def __init__(self, in_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        layers: list[nn.Module] = []
        d = in_dim
        for h in hidden:
            layers += [nn.utils.parametrizations.spectral_norm(nn.Linear(d, h)), nn.SiLU()]
            d = h
        layers.append(nn.utils.parametrizations.spectral_norm(nn.Linear(d, 1)))
        self.net = nn.Sequential(*layers)

    def forward(self, e: Tensor) -> Tensor:
        return self.net(e).squeeze(-1)


@dataclass
class ContextMemory:
    """The encoded context of a batch of videos: fixed during an episode."""

    tokens: Tensor  # (G, L, H) e^c
    mask: Tensor  # (G, L) bool, True = real token
    h0: Tensor  # (G, H) initial recurrent state
    kv: list[tuple[Tensor, Tensor]] = field(default_factory=list)  # per CA layer: (G, heads, L, hd) x 2

    def select(self, index: Tensor) -> ContextMemory:
        """Rows ``index`` (B,), e.g. to share one encoded video among several samples."""
        return ContextMemory(self.tokens[index], self.mask[index], self.h0[index], [(k[index], v[index]) for k, v in self.kv])


@dataclass
class StepOutput:
    logits: Tensor  # (B, 9) policy logits over semantic actions
    state: Tensor  # (B, H) h_{t+1}
    q: Tensor  # (B, 9) Q-values
    termination: Tensor  # (B, 2) termination logits (index 1 = stop)


# --------------------------------------------------------------------------- the model


class VNBert(nn.Module):
    def __init__(self, cfg: VNBertConfig, visual_encoder: nn.Module | None = None):
        """``visual_encoder`` is needed in "finetune" mode (built by nolo.model.encoders)."""
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        H = cfg.hidden
        if cfg.visual_mode == "finetune":
            if visual_encoder is None:
                raise ValueError("visual_mode 'finetune' needs a visual_encoder module")
            self.encoder = visual_encoder
        else:
            self.encoder = None
        self.adapter = Adapter(cfg.visual_feature_dim, cfg.adapter_hidden, cfg.visual_dim)
        self.action_embed = nn.Embedding(ACTION_VOCAB, cfg.action_dim)
        self.context_proj = nn.Sequential(nn.Linear(cfg.visual_dim + cfg.action_dim, H), nn.LayerNorm(H))
        self.context_pos = nn.Embedding(cfg.context_length, H) if cfg.context_positional else None
        self.null_memory = nn.Parameter(torch.zeros(1, 1, H)) if not cfg.use_context else None
        self.sa_layers = nn.ModuleList(SelfAttentionLayer(cfg) for _ in range(cfg.n_sa_layers))
        self.sa_ln = nn.LayerNorm(H)
        # frozen goal features come at the scale of whichever encoder made them: normalise first
        self.goal_norm = nn.LayerNorm(cfg.goal_dim)
        self.candidate_proj = nn.Sequential(
            nn.Linear(cfg.goal_dim + cfg.visual_dim + cfg.action_dim, H), nn.LayerNorm(H)
        )
        self.ca_layers = nn.ModuleList(CrossAttentionLayer(cfg) for _ in range(cfg.n_ca_layers))
        self.state_pool = nn.Linear(H, H)
        self.fusion_ln = nn.LayerNorm(H)
        self.state_proj = nn.Sequential(nn.Linear(2 * H, H), nn.LayerNorm(H))
        self.q_head = nn.Sequential(
            nn.Linear(H, cfg.q_hidden), nn.ReLU(), nn.Dropout(cfg.q_dropout), nn.Linear(cfg.q_hidden, cfg.num_actions)
        )
        # Polyak-averaged copy of the Q head, the BCQ target network (authors: only the Q head).
        self.q_target = copy.deepcopy(self.q_head).requires_grad_(False)
        self.termination_head = nn.Linear(H, 2)
        self.utility_head = UtilityHead(cfg.visual_dim, cfg.utility_hidden)
        self.register_buffer("candidate_ids", torch.arange(cfg.num_actions), persistent=False)
        for name, child in self.named_children():
            if name != "encoder":  # a pretrained encoder keeps its weights
                child.apply(self._init_weights)
        self.q_target.load_state_dict(self.q_head.state_dict())

    def _init_weights(self, m: nn.Module) -> None:
        if isinstance(m, Attention):
            # Policy logits are query-key scores: with BERT's 0.02 init they start at ~0 with a
            # vanishing gradient (a product of two tiny projections). Xavier, as nn.MultiheadAttention.
            for lin in (m.q, m.kv):
                nn.init.xavier_uniform_(lin.weight)
                nn.init.zeros_(lin.bias)
        elif isinstance(m, nn.Linear) and not hasattr(m, "parametrizations"):
            nn.init.normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding) and m is not self.action_embed:
            # (the action embedding keeps PyTorch's N(0, 1): the 9 candidate tokens differ only by
            # it, and at 0.02 they start out identical and the policy logits with them)
            nn.init.normal_(m.weight, std=0.02)

    def train(self, mode: bool = True) -> VNBert:
        super().train(mode)
        self.q_target.eval()  # the target network never uses dropout
        return self

    # ---- frames -> e^s
    def embed_frames(self, x: Tensor) -> Tensor:
        """Visual embeddings e^s = E_zeta(f) of frames (..., C, H, W) in finetune mode, or of cached
        encoder features (..., D) in frozen mode. Returns (..., visual_dim)."""
        if self.encoder is not None:
            lead = x.shape[:-3]
            feats = self.encoder(x.reshape(-1, *x.shape[-3:]))
            x = feats.reshape(*lead, feats.shape[-1])
        return self.adapter(x)

    # ---- eq. (1), initialisation
    def encode_context(self, ctx_visual: Tensor, ctx_actions: Tensor, ctx_mask: Tensor | None = None) -> ContextMemory:
        """ctx_visual (G, L, visual_dim) embeddings e^s; ctx_actions (G, L) ids in 0..9 (9 = no
        action); ctx_mask (G, L) bool. Runs SA once: [e^c, h_0] = SA([tokens, h_init])."""
        G, L = ctx_actions.shape
        if ctx_visual.shape[:2] != (G, L):
            raise ValueError(f"context visual shape {tuple(ctx_visual.shape)} does not match actions {(G, L)}")
        if L > self.cfg.context_length:
            raise ValueError(f"context has {L} tokens, model.context_length is {self.cfg.context_length}")
        if not self.cfg.use_context:
            return self.empty_context(G)  # NOLO-C trained without the video: it is ignored
        if ctx_mask is None:
            ctx_mask = torch.ones(G, L, dtype=torch.bool, device=ctx_actions.device)
        # token = Linear(concat(e^s_t, tanh(E_a(a_t)))), authors' one-token-per-step layout
        tokens = self.context_proj(torch.cat([ctx_visual, torch.tanh(self.action_embed(ctx_actions))], -1))
        if self.context_pos is not None:
            tokens = tokens + self.context_pos(torch.arange(L, device=tokens.device))
        return self._self_attend(tokens, ctx_mask)

    def empty_context(self, G: int = 1) -> ContextMemory:
        """The memory of no context video (NOLO-C): a run trained without the video uses its
        learned null token; a run trained with one gets a single empty frame (zero e^s, no action)
        in place of the video, so cross-attention stays defined."""
        H = self.cfg.hidden
        if self.null_memory is not None:
            tokens = self.null_memory.expand(G, 1, H)
        else:
            dev = self.sa_ln.weight.device
            empty = torch.zeros(G, 1, self.cfg.visual_dim, device=dev)
            no_action = torch.full((G, 1), NO_ACTION, dtype=torch.long, device=dev)
            tokens = self.context_proj(torch.cat([empty, torch.tanh(self.action_embed(no_action))], -1))
        return self._self_attend(tokens, torch.ones(G, 1, dtype=torch.bool, device=tokens.device))

    def _self_attend(self, tokens: Tensor, ctx_mask: Tensor) -> ContextMemory:
        """[e^c, h_0] = SA([tokens, h_init]), and every CA layer's keys and values of e^c."""
        G, _, H = tokens.shape
        h_init = tokens.new_zeros(G, 1, H)  # zero state token, inserted at the back
        x = torch.cat([tokens, h_init], 1)
        mask = torch.cat([ctx_mask, ctx_mask.new_ones(G, 1)], 1)
        for layer in self.sa_layers:
            x = layer(x, mask)
        x = self.sa_ln(x)
        ctx, h0 = x[:, :-1], x[:, -1]
        kv = [layer.cross.keys_values(ctx) for layer in self.ca_layers]
        return ContextMemory(ctx, ctx_mask, h0, kv)

    # ---- eq. (1), one recurrent step
    def step(self, memory: ContextMemory, state: Tensor, obs_visual: Tensor, goal: Tensor) -> StepOutput:
        """memory with B rows, state h_t (B, H), obs_visual e^s_t (B, visual_dim), goal e^g (B, goal_dim)."""
        x = self.step_tokens(memory, state, obs_visual, goal)
        n = len(self.ca_layers)
        for i, layer in enumerate(self.ca_layers):
            x, ctx_scores, self_scores = layer(x, memory.kv[i], memory.mask, need_scores=i == n - 1)
        # policy logits = state->candidate attention scores of the last layer, averaged over heads
        logits = self_scores[:, 1:]
        ctx_att = torch.einsum("bl,blh->bh", ctx_scores.softmax(-1), memory.tokens)
        cand_att = torch.einsum("ba,bah->bh", logits.softmax(-1), x[:, 1:])
        pooled = torch.tanh(self.state_pool(x[:, 0]))
        # element-wise-product fusion (the red circle of the paper's figure 2), then Linear + LN
        new_state = self.state_proj(torch.cat([pooled, self.fusion_ln(ctx_att * cand_att)], -1))
        return StepOutput(logits, new_state, self.q_head(new_state), self.stop_logits(new_state, obs_visual, goal))

    def step_tokens(self, memory: ContextMemory, state: Tensor, obs_visual: Tensor, goal: Tensor) -> Tensor:
        """X = [h_t, candidate_1 .. candidate_9] (B, 1 + A, H), with
        candidate_k = LN(Linear(concat(LN(e^g), e^s_t, E_a(k))))."""
        B, A = state.shape[0], self.cfg.num_actions
        act = self.action_embed(self.candidate_ids).unsqueeze(0).expand(B, A, -1)
        goal = self.goal_norm(goal)
        cand_in = torch.cat([goal.unsqueeze(1).expand(B, A, -1), obs_visual.unsqueeze(1).expand(B, A, -1), act], -1)
        return torch.cat([state.unsqueeze(1), self.candidate_proj(cand_in)], 1)

    def stop_logits(self, state: Tensor, obs_visual: Tensor, goal: Tensor) -> Tensor:
        """Eq. (2)'s delta(d_t | g, o_t, T): stop logits (..., 2) read from h_{t+1}, which has seen
        the goal, the observation and the context (index 1 = stop)."""
        return self.termination_head(state)

    def unroll(self, memory: ContextMemory, obs_visual: Tensor, goal: Tensor, valid: Tensor | None = None) -> dict[str, Tensor]:
        """Run ``step`` over obs_visual (B, T, visual_dim) from h_0; full backprop through time.

        ``valid`` (B, T) bool marks the real steps of front-padded (shorter) samples: through
        the padding the state stays h_0, so each sample starts from h_0 on its first real step.
        Returns logits / q / termination (B, T, .) and states (B, T, H) = h_1..h_T.
        """
        state = memory.h0
        outs: list[StepOutput] = []
        for t in range(obs_visual.shape[1]):
            out = self.step(memory, state, obs_visual[:, t], goal)
            state = out.state if valid is None else torch.where(valid[:, t, None], out.state, state)
            outs.append(out)
        return {
            "logits": torch.stack([o.logits for o in outs], 1),
            "q": torch.stack([o.q for o in outs], 1),
            "termination": torch.stack([o.termination for o in outs], 1),
            "states": torch.stack([o.state for o in outs], 1),
        }

    @torch.no_grad()
    def update_target(self, tau: float) -> None:
        """Polyak update of the target Q head: theta' <- tau * theta + (1 - tau) * theta'."""
        for p_t, p in zip(self.q_target.parameters(), self.q_head.parameters(), strict=True):
            p_t.lerp_(p, tau)


# --------------------------------------------------------------------------- eq. (4)


def allowed_actions(logits: Tensor, beta: float) -> Tensor:
    """A^beta of eq. (4): actions whose probability is more than beta times the most likely one's."""
    probs = logits.softmax(-1)
    return probs / probs.max(-1, keepdim=True).values > beta
