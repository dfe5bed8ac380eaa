"""Building blocks of the MMDiT-style joint predictor (``predictor.py`` says how they attend):
adaLN-Zero modulation, the flow-time embedder, the per-stream blocks of one joint layer, and the
output layer. Style and init follow facebookresearch/DiT ``models.py``.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from .predictor_config import PredictorConfig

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
