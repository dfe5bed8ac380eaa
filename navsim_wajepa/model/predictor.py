"""The MMDiT-style joint future-action flow predictor P_psi (paper Sec. Method).

Three token streams share every block's attention but each has its own weights (MMDiT, Esser et
al. 2024): per-stream normalisation/modulation, fused qkv, output projection and MLP.

- ``context``: the history scene tokens Z_ctx (encoder width -> ``scene_projector``). With full
  joint attention (the paper's design, default) it is an MMDiT stream like the others: adaLN-Zero
  modulated by the flow time t, attending jointly. With the causal context (speed variant) it is a
  plain pre-norm transformer stream, **not modulated by t**, so that its keys/values can be cached.
- ``future``: the future scene tokens, input ``Linear(z_t) + scene_projector(Z_cond) + pos``,
  adaLN-Zero modulated by the flow time t; output head -> clean latents (x-prediction).
- ``action`` (Stage 2): T_act = Concat[F_n(Y~_t) (K tokens), F_h(Y_1:H) (1 token), F_s(s)
  (1 token)], adaLN-Zero modulated by t and (default, ``action_conditioning``) by the ego state and
  history: its adaLN vector is the time embedding plus an MLP of [Y_1:H, s], as SD3 adds its pooled
  text vector; output head on the first K tokens -> clean actions.

Attention rules, one ``scaled_dot_product_attention`` per query stream and no attention masks:

- full joint (default, ``causal_context=False``; paper: "joint self-attention between context
  scene tokens and future scene tokens"): context and future queries see
  [context, future, sg(action)]; action queries see [context, future, action] with gradients.
  The context stream depends on t, the future and the actions, so nothing can be cached: every
  sampling step and seed runs all three streams.
- causal context (``causal_context=True``, speed variant): context queries see only context keys;
  future queries see [context, future, sg(action)]; action queries see [context, future, action].
  Then the context stream does not depend on t, the future or the actions: :meth:`encode_context`
  computes its per-layer keys/values once per scene (:class:`ContextCache`), reused over all
  sampling steps and seeds.

Stop-gradient (paper, sg(T_act)): scene-stream queries (future and, in full joint mode, context)
see the action keys/values with their gradient blocked, so a loss on the future output gives
exactly zero gradient to every action-stream parameter.

Positions: learnable factorised embeddings, added to context and future tokens:
camera + absolute time index (history 0..T'h-1, future T'h..T'h+T'f-1) + row + column.
Action tokens get a learnable per-step embedding on the K noisy-action tokens.

Style and init follow facebookresearch/DiT ``models.py``: xavier-uniform linears, zero-initialised
adaLN modulation and output heads (each modulated block starts as the identity and the first
forward outputs zeros).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

# ----------------------------------------------------------------------------- config

ACTION_CONDITIONINGS = ("tokens+modulation", "tokens")


@dataclass
class PredictorConfig:
    """Joint predictor hyper-parameters. The paper does not state the predictor size; the default
    is ViT-B sized (width 768, 12 blocks, 12 heads). Grids are per camera (T', H', W')."""

    width: int = 768
    depth: int = 12
    num_heads: int = 12
    mlp_ratio: float = 4.0
    scene_dim: int = 1024  # encoder width D of Z_ctx / Z_cond (scene projector input)
    target_dim: int = 1024  # width of the latent targets Z* (= D)
    num_cameras: int = 4
    context_grid: Tuple[int, int, int] = (2, 16, 32)  # (T'h, H', W')
    future_grid: Tuple[int, int, int] = (4, 16, 32)  # (T'f, H', W')
    causal_context: bool = False  # False: full joint attention (paper); True: causal context with K/V cache
    action_stream: bool = False
    future_stream: bool = True  # False: action-only ablation, no future scene tokens at all
    noisy_future_input: bool = True  # False: regression ablation, no z_t input layer is built
    num_action_steps: int = 8  # K
    action_dim: int = 3  # (x, y, heading), normalised
    history_steps: int = 4  # H past poses (0: no history token)
    history_dim: int = 3
    ego_state_dim: int = 8  # velocity 2, acceleration 2, driving command 4 (0: no ego token)
    qk_norm: bool = False  # per-head RMSNorm of q and k (SD3.5)
    # How the ego state and history reach the action stream: "tokens+modulation" (their tokens, and an MLP
    # of them added to the action stream's adaLN vector, as SD3 adds its pooled condition to the timestep
    # embedding) or "tokens" (the tokens alone; see the README's choices for why the default adds both).
    action_conditioning: str = "tokens+modulation"
    time_frequency_dim: int = 256  # DiT TimestepEmbedder
    activation_checkpointing: bool = False  # recompute each block in backward (training only): memory for time
    time_scale: float = 1000.0  # t in [0, 1] is embedded as t * 1000 (DiT / SD3 timestep range)

    def __post_init__(self) -> None:
        self.context_grid = tuple(int(v) for v in self.context_grid)  # type: ignore[assignment]
        self.future_grid = tuple(int(v) for v in self.future_grid)  # type: ignore[assignment]
        for name in ("context_grid", "future_grid"):
            grid = getattr(self, name)
            if len(grid) != 3 or min(grid) < 1:
                raise ValueError(f"PredictorConfig.{name} must be three positive ints (T', H', W'), got {grid}")
        if self.context_grid[1:] != self.future_grid[1:]:
            raise ValueError(
                f"PredictorConfig: context_grid {self.context_grid} and future_grid {self.future_grid} must share (H', W')"
            )
        if self.width % self.num_heads:
            raise ValueError(f"PredictorConfig.width {self.width} must be divisible by num_heads {self.num_heads}")
        if self.depth < 1:
            raise ValueError(f"PredictorConfig.depth must be >= 1, got {self.depth}")
        if not (self.future_stream or self.action_stream):
            raise ValueError("PredictorConfig: at least one of future_stream / action_stream must be on")
        if self.action_stream and self.num_action_steps < 1:
            raise ValueError(f"PredictorConfig.num_action_steps must be >= 1, got {self.num_action_steps}")
        if self.action_conditioning not in ACTION_CONDITIONINGS:
            raise ValueError(f"PredictorConfig.action_conditioning must be one of {ACTION_CONDITIONINGS}, "
                             f"got {self.action_conditioning!r}")

    @property
    def head_dim(self) -> int:
        return self.width // self.num_heads

    @property
    def num_context_tokens(self) -> int:
        return self.num_cameras * math.prod(self.context_grid)

    @property
    def num_future_tokens(self) -> int:
        return self.num_cameras * math.prod(self.future_grid)

    @property
    def num_action_tokens(self) -> int:
        return self.num_action_steps + int(self.history_steps > 0) + int(self.ego_state_dim > 0)


# ----------------------------------------------------------------------------- small modules


def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    """adaLN modulation (DiT): x * (1 + scale) + shift, with per-sample ``[B, W]`` shift/scale."""
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class TimestepEmbedder(nn.Module):
    """Flow time t -> vector: sinusoidal features of ``t * time_scale`` then a 2-layer MLP (DiT)."""

    def __init__(self, width: int, frequency_dim: int = 256, time_scale: float = 1000.0):
        super().__init__()
        self.frequency_dim = frequency_dim
        self.time_scale = time_scale
        self.mlp = nn.Sequential(nn.Linear(frequency_dim, width), nn.SiLU(), nn.Linear(width, width))

    @staticmethod
    def sinusoidal(t: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
        half = dim // 2
        freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
        args = t.float()[:, None] * freqs[None]
        emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
        if dim % 2:
            emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
        return emb

    def forward(self, t: Tensor) -> Tensor:
        freq = self.sinusoidal(t * self.time_scale, self.frequency_dim)
        return self.mlp(freq.to(self.mlp[0].weight.dtype))


class Mlp(nn.Module):
    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden_dim)
        self.act = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(hidden_dim, out_dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class HeadRMSNorm(nn.Module):
    """RMSNorm over the head dimension of ``[B, h, N, d]`` (qk-norm); keeps the input dtype."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        xf = x.float()
        xf = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        return (xf * self.weight.float()).to(x.dtype)


class _BlockTailGradient(torch.autograd.Function):
    """Identity on ``x [B, h, N, d]`` whose backward zeroes the gradient of the last ``n`` tokens.

    This is sg() on the action keys/values for the scene-stream queries, without building a second
    concatenated key/value tensor: future and action queries attend to the same tensor, and only
    the scene queries' path blocks the gradient into the action tokens.
    """

    @staticmethod
    def forward(ctx, x: Tensor, n: int) -> Tensor:  # type: ignore[override]
        ctx.n = n
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        grad = grad.clone()
        grad[:, :, grad.shape[2] - ctx.n:] = 0
        return grad, None


def stop_gradient_tail(x: Tensor, n: int) -> Tensor:
    """sg() on the last ``n`` tokens (axis 2) of ``x`` for gradients only; forward values unchanged."""
    if n == 0 or not (torch.is_grad_enabled() and x.requires_grad):
        return x
    return _BlockTailGradient.apply(x, n)


def _concat_tokens(context_part: Tensor, seeds_per_scene: int, parts: Sequence[Tensor]) -> Tensor:
    """Concatenate keys (or values) along the token axis 2: the context part (batch B0, repeated
    ``seeds_per_scene`` times sample-major, i.e. scene b's seeds are rows b*S .. b*S+S-1) then
    ``parts`` (batch B0*S). The repeat is written straight into the output: no repeated copy."""
    dtype = parts[0].dtype if parts else context_part.dtype
    context_part = context_part.to(dtype)
    if seeds_per_scene == 1:
        return torch.cat([context_part, *parts], dim=2) if parts else context_part
    b0, h, nc, d = context_part.shape
    total = nc + sum(p.shape[2] for p in parts)
    out = context_part.new_empty(b0 * seeds_per_scene, h, total, d)
    out.view(b0, seeds_per_scene, h, total, d)[:, :, :, :nc] = context_part.unsqueeze(1)
    offset = nc
    for p in parts:
        out[:, :, offset:offset + p.shape[2]] = p
        offset += p.shape[2]
    return out


# ----------------------------------------------------------------------------- per-stream blocks


class ContextStreamBlock(nn.Module):
    """Context-stream weights of one joint block: pre-norm attention input and MLP, no t modulation.
    ``pre_only`` (last block): only keys/values are needed, as in SD3's last block."""

    def __init__(self, cfg: PredictorConfig, pre_only: bool):
        super().__init__()
        w = cfg.width
        self.num_heads = cfg.num_heads
        self.pre_only = pre_only
        self.norm1 = nn.LayerNorm(w, eps=1e-6)
        self.qkv = nn.Linear(w, 3 * w)
        self.q_norm = HeadRMSNorm(cfg.head_dim) if cfg.qk_norm else nn.Identity()
        self.k_norm = HeadRMSNorm(cfg.head_dim) if cfg.qk_norm else nn.Identity()
        if not pre_only:
            self.proj = nn.Linear(w, w)
            self.norm2 = nn.LayerNorm(w, eps=1e-6)
            self.mlp = Mlp(w, int(w * cfg.mlp_ratio), w)

    def qkv_heads(self, x: Tensor) -> Tuple[Optional[Tensor], Tensor, Tensor]:
        """Queries (None for ``pre_only``), keys and values ``[B, h, N, d]``."""
        h = self.norm1(x)
        if self.pre_only:  # skip the unused query third of the fused projection
            w = self.qkv.weight.shape[1]
            kv = F.linear(h, self.qkv.weight[w:], self.qkv.bias[w:])
            k, v = rearrange(kv, "b n (two h d) -> two b h n d", two=2, h=self.num_heads)
            return None, self.k_norm(k), v
        q, k, v = rearrange(self.qkv(h), "b n (three h d) -> three b h n d", three=3, h=self.num_heads)
        return self.q_norm(q), self.k_norm(k), v

    def finish(self, x: Tensor, attn: Tensor) -> Tensor:
        x = x + self.proj(rearrange(attn, "b h n d -> b n (h d)"))
        return x + self.mlp(self.norm2(x))


class ModulatedStreamBlock(nn.Module):
    """One stream's weights in one joint block, adaLN-Zero modulated by the time embedding (the
    future and action streams, and the context stream with full joint attention): shift/scale/gate
    for the attention and MLP branches, fused qkv, output projection, MLP. ``pre_only`` (the
    context stream's last block): only its keys/values are used, so only the attention input's
    shift/scale exist (SD3's ``context_pre_only``)."""

    def __init__(self, cfg: PredictorConfig, pre_only: bool = False):
        super().__init__()
        w = cfg.width
        self.num_heads = cfg.num_heads
        self.pre_only = pre_only
        self.norm1 = nn.LayerNorm(w, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(w, 3 * w)
        self.q_norm = HeadRMSNorm(cfg.head_dim) if cfg.qk_norm else nn.Identity()
        self.k_norm = HeadRMSNorm(cfg.head_dim) if cfg.qk_norm else nn.Identity()
        if not pre_only:
            self.proj = nn.Linear(w, w)
            self.norm2 = nn.LayerNorm(w, elementwise_affine=False, eps=1e-6)
            self.mlp = Mlp(w, int(w * cfg.mlp_ratio), w)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(w, (2 if pre_only else 6) * w))

    def modulation(self, c: Tensor) -> Tuple[Tensor, ...]:
        """(shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp), each ``[B, W]``
        (``pre_only``: (shift_msa, scale_msa))."""
        return self.adaLN_modulation(c).chunk(2 if self.pre_only else 6, dim=-1)

    def qkv_heads(self, x: Tensor, mod: Tuple[Tensor, ...]) -> Tuple[Optional[Tensor], Tensor, Tensor]:
        """Queries (None for ``pre_only``), keys and values ``[B, h, N, d]``."""
        h = modulate(self.norm1(x), mod[0], mod[1])
        if self.pre_only:  # skip the unused query third of the fused projection
            w = self.qkv.weight.shape[1]
            k, v = rearrange(F.linear(h, self.qkv.weight[w:], self.qkv.bias[w:]), "b n (two h d) -> two b h n d",
                             two=2, h=self.num_heads)
            return None, self.k_norm(k), v
        q, k, v = rearrange(self.qkv(h), "b n (three h d) -> three b h n d", three=3, h=self.num_heads)
        return self.q_norm(q), self.k_norm(k), v

    def finish(self, x: Tensor, attn: Tensor, mod: Tuple[Tensor, ...]) -> Tensor:
        x = x + mod[2].unsqueeze(1) * self.proj(rearrange(attn, "b h n d -> b n (h d)"))
        return x + mod[5].unsqueeze(1) * self.mlp(modulate(self.norm2(x), mod[3], mod[4]))


class JointBlock(nn.Module):
    """One MMDiT block: per-stream weights (``context``, ``future``, ``action``), joint attention.
    The context stream is modulated by t with full joint attention and plain with the causal
    context; in the last block only its keys/values are computed."""

    def __init__(self, cfg: PredictorConfig, last: bool):
        super().__init__()
        self.causal_context = cfg.causal_context
        self.context: nn.Module = (ContextStreamBlock(cfg, pre_only=last) if cfg.causal_context
                                   else ModulatedStreamBlock(cfg, pre_only=last))
        self.future = ModulatedStreamBlock(cfg) if cfg.future_stream else None
        self.action = ModulatedStreamBlock(cfg) if cfg.action_stream else None

    def context_forward(self, x_ctx: Tensor) -> Tuple[Optional[Tensor], Tensor, Tensor]:
        """Causal rule: context attends to context only. Returns (next x_ctx or None, k, v)."""
        q, k, v = self.context.qkv_heads(x_ctx)
        if q is None:
            return None, k, v
        return self.context.finish(x_ctx, F.scaled_dot_product_attention(q, k, v)), k, v

    def forward(self, c: Tensor, x_fut: Optional[Tensor], x_act: Optional[Tensor], ctx_k: Optional[Tensor] = None,
                ctx_v: Optional[Tensor] = None, seeds_per_scene: int = 1, x_ctx: Optional[Tensor] = None,
                c_act: Optional[Tensor] = None):
        """Joint step of the streams. Causal mode: pass the context keys/values ``ctx_k, ctx_v``
        (from the cache). Full-joint mode: pass ``x_ctx``; the modulated context queries then attend
        to [context, future, sg(action)]. Returns (x_ctx, x_fut, x_act, (context k, context v))."""
        q_c, mod_c = None, None
        if x_ctx is not None:
            mod_c = self.context.modulation(c)
            q_c, ctx_k, ctx_v = self.context.qkv_heads(x_ctx, mod_c)
        assert ctx_k is not None and ctx_v is not None
        k_parts, v_parts = [], []
        if self.future is not None:
            mod_f = self.future.modulation(c)
            q_f, k_f, v_f = self.future.qkv_heads(x_fut, mod_f)
            k_parts.append(k_f)
            v_parts.append(v_f)
        num_act = 0
        if self.action is not None:
            mod_a = self.action.modulation(c if c_act is None else c_act)
            q_a, k_a, v_a = self.action.qkv_heads(x_act, mod_a)
            k_parts.append(k_a)
            v_parts.append(v_a)
            num_act = k_a.shape[2]
        keys = _concat_tokens(ctx_k, seeds_per_scene, k_parts)  # [context, future, action]
        values = _concat_tokens(ctx_v, seeds_per_scene, v_parts)
        # Scene-stream queries see sg(action): same tensors, gradient into the action tail blocked.
        scene_keys, scene_values = stop_gradient_tail(keys, num_act), stop_gradient_tail(values, num_act)

        if q_c is not None:
            x_ctx = self.context.finish(x_ctx, F.scaled_dot_product_attention(q_c, scene_keys, scene_values), mod_c)
        elif x_ctx is not None:
            x_ctx = None  # last block in full-joint mode: the context output is never used
        if self.future is not None:
            x_fut = self.future.finish(x_fut, F.scaled_dot_product_attention(q_f, scene_keys, scene_values), mod_f)
        if self.action is not None:
            x_act = self.action.finish(x_act, F.scaled_dot_product_attention(q_a, keys, values), mod_a)
        return x_ctx, x_fut, x_act, (ctx_k, ctx_v)


class FinalLayer(nn.Module):
    """DiT output head: non-affine LayerNorm, adaLN (shift, scale) from t, linear to ``out_dim``."""

    def __init__(self, width: int, out_dim: int):
        super().__init__()
        self.norm_final = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(width, out_dim)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))

    def forward(self, x: Tensor, c: Tensor) -> Tensor:
        shift, scale = self.adaLN_modulation(c).chunk(2, dim=-1)
        return self.linear(modulate(self.norm_final(x), shift, scale))


# ----------------------------------------------------------------------------- cache and outputs


@dataclass
class ContextCache:
    """Per-layer context keys/values ``[B0, h, N_ctx, d]`` of the causal context stream.

    ``seeds_per_scene`` S > 1 means the cache stands for a batch of B0 * S samples, sample-major
    (scene b's seeds are rows b*S .. b*S+S-1, as ``Tensor.repeat_interleave(S, 0)``), without
    copying the keys/values. ``reusable`` is False for the keys/values reported by a full-joint
    forward, which depend on the future/action tokens and cannot be reused.
    """

    keys: List[Tensor]
    values: List[Tensor]
    seeds_per_scene: int = 1
    reusable: bool = True

    @property
    def batch_size(self) -> int:
        return self.keys[0].shape[0] * self.seeds_per_scene

    def expand_seeds(self, num_seeds: int) -> ContextCache:
        """The cache for ``num_seeds`` seeds per scene (batch B * num_seeds, sample-major)."""
        if num_seeds < 1:
            raise ValueError(f"ContextCache.expand_seeds: num_seeds must be >= 1, got {num_seeds}")
        return ContextCache(self.keys, self.values, self.seeds_per_scene * int(num_seeds), self.reusable)

    def repeat_interleave(self, repeats: int) -> ContextCache:
        """Same as :meth:`expand_seeds` (named after ``Tensor.repeat_interleave(repeats, dim=0)``)."""
        return self.expand_seeds(repeats)


@dataclass
class PredictorOutput:
    """``future [B, N_f_total, target_dim]`` (clean latents) and ``action [B, K, action_dim]``
    (clean normalised actions), None for an absent stream; ``context_cache`` only on request."""

    future: Optional[Tensor]
    action: Optional[Tensor]
    context_cache: Optional[ContextCache] = None


# ----------------------------------------------------------------------------- the predictor


class JointPredictor(nn.Module):
    """P_psi^future and P_psi^act: the MMDiT-style joint future-action flow predictor."""

    def __init__(self, cfg: PredictorConfig):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.scene_projector = nn.Linear(cfg.scene_dim, w)  # own learning rate (paper: 1e-4)
        self.time_embedder = TimestepEmbedder(w, cfg.time_frequency_dim, cfg.time_scale)
        _, h, wd = cfg.future_grid
        self.camera_embed = nn.Parameter(torch.zeros(cfg.num_cameras, w))
        self.time_index_embed = nn.Parameter(torch.zeros(cfg.context_grid[0] + cfg.future_grid[0], w))
        self.row_embed = nn.Parameter(torch.zeros(h, w))
        self.col_embed = nn.Parameter(torch.zeros(wd, w))
        if cfg.future_stream:
            self.future_latent_embed = nn.Linear(cfg.target_dim, w) if cfg.noisy_future_input else None
            self.future_head = FinalLayer(w, cfg.target_dim)
        if cfg.action_stream:
            self.action_noisy_embed = nn.Linear(cfg.action_dim, w)  # F_n (linear)
            self.action_step_embed = nn.Parameter(torch.zeros(cfg.num_action_steps, w))
            if cfg.history_steps > 0:  # F_h: MLP of all H past poses -> one token
                self.action_history_embed = Mlp(cfg.history_steps * cfg.history_dim, w, w)
            if cfg.ego_state_dim > 0:  # F_s: MLP of the ego state -> one token
                self.action_ego_embed = Mlp(cfg.ego_state_dim, w, w)
            if cfg.action_conditioning == "tokens+modulation":
                self.action_condition_embed = Mlp(cfg.history_steps * cfg.history_dim + cfg.ego_state_dim, w, w)
            self.action_head = FinalLayer(w, cfg.action_dim)
        self.blocks = nn.ModuleList([JointBlock(cfg, last=i == cfg.depth - 1) for i in range(cfg.depth)])
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """DiT init: xavier-uniform linears with zero bias, N(0, 0.02) embeddings and time MLP,
        zero adaLN modulation in every modulated stream (so each modulated block starts as the
        identity) and zero output heads."""

        def _basic_init(module: nn.Module) -> None:
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

        self.apply(_basic_init)
        for p in (self.camera_embed, self.time_index_embed, self.row_embed, self.col_embed):
            nn.init.normal_(p, std=0.02)
        nn.init.normal_(self.time_embedder.mlp[0].weight, std=0.02)
        nn.init.normal_(self.time_embedder.mlp[2].weight, std=0.02)
        for block in self.blocks:
            for stream in (block.context, block.future, block.action):
                if isinstance(stream, ModulatedStreamBlock):
                    nn.init.zeros_(stream.adaLN_modulation[-1].weight)
                    nn.init.zeros_(stream.adaLN_modulation[-1].bias)
        heads = []
        if self.cfg.future_stream:
            heads.append(self.future_head)
        if self.cfg.action_stream:
            nn.init.normal_(self.action_step_embed, std=0.02)
            heads.append(self.action_head)
        for head in heads:
            for layer in (head.adaLN_modulation[-1], head.linear):
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)

    # ------------------------------------------------------------------ embeddings
    def scene_positions(self, time_offset: int, time_steps: int) -> Tensor:
        """Factorised positions ``[C * T * H' * W', W]`` in (camera, t', h', w') order:
        camera + time index (time_offset + t') + row + column."""
        cam = self.camera_embed[:, None, None, None]
        time = self.time_index_embed[time_offset:time_offset + time_steps][None, :, None, None]
        pos = cam + time + self.row_embed[None, None, :, None] + self.col_embed[None, None, None, :]
        return pos.reshape(-1, pos.shape[-1])

    def _check_tokens(self, name: str, x: Tensor, batch: Optional[int], tokens: int, dim: int) -> None:
        expected = (batch if batch is not None else x.shape[0], tokens, dim)
        if x.dim() != 3 or tuple(x.shape) != expected:
            raise ValueError(f"JointPredictor: {name} must be [B, {tokens}, {dim}] (B={expected[0]}), got {tuple(x.shape)}")

    def embed_context(self, context: Tensor) -> Tensor:
        cfg = self.cfg
        self._check_tokens("context", context, None, cfg.num_context_tokens, cfg.scene_dim)
        return self.scene_projector(context) + self.scene_positions(0, cfg.context_grid[0])

    def embed_future(self, future_cond: Optional[Tensor], z_t: Optional[Tensor], batch: int) -> Tensor:
        """Future-stream input: Linear(z_t) + scene_projector(Z_cond) + pos (no z_t: regression)."""
        cfg = self.cfg
        if future_cond is None:
            raise ValueError("JointPredictor: future_cond [B, C*N_f, scene_dim] is required with the future stream "
                             "(Full-mask: all mask tokens, see masking.fill_and_scatter)")
        self._check_tokens("future_cond", future_cond, batch, cfg.num_future_tokens, cfg.scene_dim)
        x = self.scene_projector(future_cond) + self.scene_positions(cfg.context_grid[0], cfg.future_grid[0])
        if z_t is not None:
            if self.future_latent_embed is None:
                raise ValueError("JointPredictor: z_t given but the config has noisy_future_input=False")
            self._check_tokens("z_t", z_t, batch, cfg.num_future_tokens, cfg.target_dim)
            x = x + self.future_latent_embed(z_t)
        return x

    def embed_actions(self, y_t: Optional[Tensor], history_actions: Optional[Tensor], ego_state: Optional[Tensor],
                      batch: int) -> Tensor:
        """Eq. T_act = Concat[F_n(Y~_t), F_h(Y_1:H), F_s(s)]: ``[B, K (+1) (+1), W]``."""
        cfg = self.cfg
        if y_t is None:
            raise ValueError(f"JointPredictor: y_t [B, {cfg.num_action_steps}, {cfg.action_dim}] is required with the action stream")
        self._check_tokens("y_t", y_t, batch, cfg.num_action_steps, cfg.action_dim)
        tokens = [self.action_noisy_embed(y_t) + self.action_step_embed]
        if cfg.history_steps > 0:
            if history_actions is None:
                raise ValueError(f"JointPredictor: history_actions [B, {cfg.history_steps}, {cfg.history_dim}] is required")
            self._check_tokens("history_actions", history_actions, batch, cfg.history_steps, cfg.history_dim)
            tokens.append(self.action_history_embed(history_actions.flatten(1))[:, None])
        if cfg.ego_state_dim > 0:
            if ego_state is None or tuple(ego_state.shape) != (batch, cfg.ego_state_dim):
                got = None if ego_state is None else tuple(ego_state.shape)
                raise ValueError(f"JointPredictor: ego_state must be [B={batch}, {cfg.ego_state_dim}], got {got}")
            tokens.append(self.action_ego_embed(ego_state)[:, None])
        dtype = tokens[0].dtype
        return torch.cat([tok.to(dtype) for tok in tokens], dim=1)

    # ------------------------------------------------------------------ forward
    def encode_context(self, context: Tensor) -> ContextCache:
        """Run the causal context stream once: per-layer context keys/values (independent of t,
        the future and the actions), to be reused over sampling steps and seeds."""
        if not self.cfg.causal_context:
            raise ValueError("JointPredictor.encode_context needs causal_context=True: with full joint attention the "
                             "context keys/values depend on the future and action tokens")
        x = self.embed_context(context)
        keys, values = [], []
        for block in self.blocks:
            x, k, v = block.context_forward(x)
            keys.append(k)
            values.append(v)
        return ContextCache(keys, values)

    def forward(self, context: Optional[Tensor], t: Tensor, future_cond: Optional[Tensor] = None,
                z_t: Optional[Tensor] = None, y_t: Optional[Tensor] = None, history_actions: Optional[Tensor] = None,
                ego_state: Optional[Tensor] = None, context_cache: Optional[ContextCache] = None,
                return_context_kv: bool = False) -> PredictorOutput:
        """Eq. (joint predictor) Z_hat_future = P^future(Z_ctx, Z_cond, Z_t, sg(T_act), t) and
        Y_hat = P^act(Z_ctx, Z_cond, Z_t, T_act, t) (Stage 1: Z_hat_future = P^future(Z_ctx, Z_cond,
        Z_t, t)): clean-endpoint predictions of the future latents and/or the normalised actions.

        ``context [B, C*N_ctx, scene_dim]`` encoder tokens (None when ``context_cache`` is given),
        ``t [B]`` flow time, ``future_cond [B, C*N_f, scene_dim]`` (Phi output), ``z_t [B, C*N_f,
        target_dim]`` (None: regression), ``y_t [B, K, action_dim]``, ``history_actions [B, H,
        history_dim]``, ``ego_state [B, ego_state_dim]``. ``return_context_kv`` adds the per-layer
        context keys/values to the output (for inspection; not reusable in full-joint mode).
        """
        cfg = self.cfg
        if t.dim() != 1:
            raise ValueError(f"JointPredictor: t must be [B], got {tuple(t.shape)}")
        batch = t.shape[0]
        cache: Optional[ContextCache] = None
        if context_cache is not None:
            if context is not None:
                raise ValueError("JointPredictor: pass either context or context_cache, not both")
            if not cfg.causal_context:
                raise ValueError("JointPredictor: a context_cache needs causal_context=True (full joint attention "
                                 "recomputes the context with the future and action tokens)")
            if not context_cache.reusable:
                raise ValueError("JointPredictor: this ContextCache came from a full-joint forward and cannot be reused")
            if context_cache.batch_size != batch:
                raise ValueError(f"JointPredictor: context_cache is for batch {context_cache.batch_size}, t has batch {batch}")
            if len(context_cache.keys) != cfg.depth:
                raise ValueError(f"JointPredictor: context_cache has {len(context_cache.keys)} layers, model depth {cfg.depth}")
            cache = context_cache
        elif context is None:
            raise ValueError("JointPredictor: context tokens or a context_cache are required")
        elif context.shape[0] != batch:
            raise ValueError(f"JointPredictor: context has batch {context.shape[0]}, t has batch {batch}")
        elif cfg.causal_context:
            cache = self.encode_context(context)

        c = self.time_embedder(t)
        x_fut = self.embed_future(future_cond, z_t, batch) if cfg.future_stream else None
        x_act = self.embed_actions(y_t, history_actions, ego_state, batch) if cfg.action_stream else None
        c_act = None
        if cfg.action_stream and cfg.action_conditioning == "tokens+modulation":
            c_act = c + self.action_condition_embed(torch.cat([history_actions.flatten(1), ego_state], dim=1).to(c.dtype))

        recompute = cfg.activation_checkpointing and self.training and torch.is_grad_enabled()

        def run(block, *args, **kwargs):
            return checkpoint(block, *args, use_reentrant=False, **kwargs) if recompute else block(*args, **kwargs)

        if cache is not None:
            for i, block in enumerate(self.blocks):
                _, x_fut, x_act, _ = run(block, c, x_fut, x_act, cache.keys[i], cache.values[i], cache.seeds_per_scene,
                                         c_act=c_act)
        else:  # full joint attention: the context stream runs with the others, layer by layer
            x_ctx: Optional[Tensor] = self.embed_context(context)
            keys, values = [], []
            for block in self.blocks:
                x_ctx, x_fut, x_act, (k, v) = run(block, c, x_fut, x_act, x_ctx=x_ctx, c_act=c_act)
                keys.append(k)
                values.append(v)
            cache = ContextCache(keys, values, reusable=False)

        future = self.future_head(x_fut, c) if cfg.future_stream else None
        action = self.action_head(x_act[:, : cfg.num_action_steps], c if c_act is None else c_act) if cfg.action_stream else None
        return PredictorOutput(future=future, action=action, context_cache=cache if return_context_kv else None)

    def action_parameter_names(self) -> List[str]:
        """Names of the action-stream parameters (``action*`` or containing ``.action.``)."""
        return [n for n, _ in self.named_parameters() if n.startswith("action") or ".action." in n]


def build_predictor(cfg: PredictorConfig) -> JointPredictor:
    return JointPredictor(cfg)


__all__ = [
    "ContextCache",
    "JointPredictor",
    "PredictorConfig",
    "PredictorOutput",
    "build_predictor",
    "modulate",
    "stop_gradient_tail",
]
