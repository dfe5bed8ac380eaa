"""V-JEPA 2 video encoder (ViT with tubelet patches and 3D RoPE), compatible with Meta's released weights.

The architecture is exactly the one of the released checkpoints (facebookresearch/vjepa2,
``src/models/vision_transformer.py`` with ``use_rope=True``):

- ``patch_embed.proj``: Conv3d(3, D, kernel = stride = (2, 16, 16)); tokens flattened (t', h', w') row-major.
- ``blocks.{i}``: pre-norm blocks ``x + attn(norm1(x))``, ``x + mlp(norm2(x))`` with a fused ``attn.qkv``
  Linear(D, 3D), 3D RoPE on q and k (never v), ``F.scaled_dot_product_attention``, ``attn.proj``; MLP
  ``fc1`` -> exact (erf) GELU -> ``fc2``. No layer scale, no cls/register tokens, no absolute position embedding.
- ``norm``: final LayerNorm(D, eps 1e-6) on the patch tokens.

Parameter names equal Meta's state-dict names once the ``module.`` / ``backbone.`` prefixes are stripped, so loading
a release is a plain strict ``load_state_dict`` (see ``checkpoint.py``).

Speed: the RoPE cos/sin tables are built once per forward (not per block and per q/k as in the original and in
Hugging Face), cover the whole head with an identity tail, and rotate q and k in one fused elementwise pass.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

ROPE_BASE = 10000.0


def rope_axis_dim(head_dim: int) -> int:
    """Dims of a head given to EACH of the time, height and width axes: 2 * floor(floor(head_dim / 3) / 2).

    head_dim 64 -> 20 per axis (dims 0-19 time, 20-39 height, 40-59 width, 60-63 unrotated);
    head_dim 80 -> 26 per axis (78-79 unrotated). The unrotated tail is part of the released layout.
    """
    return 2 * ((head_dim // 3) // 2)


def video_token_grid(T: int, H: int, W: int, tubelet_size: int, patch_size: int) -> Tuple[int, int, int]:
    """(T / tubelet_size, H / patch_size, W / patch_size) of a [T, H, W] video; an error names the bad dimension."""
    if T <= 0 or T % tubelet_size != 0:
        raise ValueError(f"video frames T={T}: expected a positive multiple of tubelet_size={tubelet_size}")
    for name, size in (("H", H), ("W", W)):
        if size <= 0 or size % patch_size != 0:
            raise ValueError(f"video {name}={size}: expected a positive multiple of patch_size={patch_size}")
    return T // tubelet_size, H // patch_size, W // patch_size


def token_positions(
    token_index: torch.Tensor, grid: Tuple[int, int, int], time_offset: int = 0
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(p_t, p_h, p_w) of flat token indices n = t * H'W' + h * W' + w in the full T' x H' x W' grid.

    Raw integers as in the original (no rescaling to the training grid); ``time_offset`` (tubelets) is added to p_t
    only, so a clip encoded on its own can take temporal positions after another clip.
    """
    _, grid_h, grid_w = grid
    tokens_per_frame = grid_h * grid_w
    p_t = token_index // tokens_per_frame + time_offset
    p_h = (token_index % tokens_per_frame) // grid_w
    p_w = token_index % grid_w
    return p_t, p_h, p_w


def rope_tables(
    p_t: torch.Tensor, p_h: torch.Tensor, p_w: torch.Tensor, head_dim: int
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Cos and signed-sin tables [..., head_dim] (float32) of V-JEPA 2's 3D RoPE.

    Per axis a in (t, h, w), with d = rope_axis_dim(head_dim), m = d / 2 and w_j = 10000^(-j/m):
    theta_j = p_a * w_j, and the m angles are TILED over the d dims of that axis ([theta_0..theta_{m-1},
    theta_0..theta_{m-1}], the released "duplicated-frequency" layout, not repeat-interleave). The axes are laid
    out [time | height | width | tail]; the tail (head_dim - 3d dims) is unrotated: cos 1, sin 0.

    The sin table carries the sign of the pair rotation (-sin on even dims, +sin on odd dims), so that
    ``apply_rope`` is one multiply-add with a pair swap.
    Angles are computed in float32 (the original computes them in q's dtype, i.e. bf16 under autocast; in fp32
    the two are identical).
    """
    axis_dim = rope_axis_dim(head_dim)
    half = axis_dim // 2
    device = p_t.device
    omega = torch.arange(half, dtype=torch.float32, device=device) / half
    omega = 1.0 / ROPE_BASE**omega
    angle_parts = []
    for position in (p_t, p_h, p_w):
        angle = position.to(torch.float32).unsqueeze(-1) * omega  # [..., m]
        angle_parts.append(torch.cat([angle, angle], dim=-1))  # tiled -> [..., d]
    angles = torch.cat(angle_parts, dim=-1)  # [..., 3d]
    cos = angles.cos()
    sin = angles.sin().unflatten(-1, (-1, 2))
    sin = torch.stack((-sin[..., 0], sin[..., 1]), dim=-1).flatten(-2)  # -sin on even dims, +sin on odd dims
    tail = head_dim - 3 * axis_dim
    if tail > 0:
        cos = torch.cat([cos, cos.new_ones(*cos.shape[:-1], tail)], dim=-1)
        sin = torch.cat([sin, sin.new_zeros(*sin.shape[:-1], tail)], dim=-1)
    return cos, sin


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """V-JEPA 2 RoPE: u'_i = u_i c_i + r_i s_i with r_{2k} = -u_{2k+1},
    r_{2k+1} = u_{2k}; the minus sign lives in ``sin`` (see ``rope_tables``), so r becomes a plain pair swap."""
    pairs = x.unflatten(-1, (-1, 2))
    rotated = torch.stack((pairs[..., 1], pairs[..., 0]), dim=-1).flatten(-2)  # fresh tensor: in-place is safe
    return rotated.mul_(sin.to(x.dtype)).addcmul_(x, cos.to(x.dtype))


class PatchEmbed3D(nn.Module):
    """Tubelet embedding: Conv3d with kernel = stride = (tubelet, patch, patch), tokens in (t', h', w') order."""

    def __init__(self, embed_dim: int, patch_size: int, tubelet_size: int, in_chans: int):
        super().__init__()
        kernel = (tubelet_size, patch_size, patch_size)
        self.proj = nn.Conv3d(in_chans, embed_dim, kernel_size=kernel, stride=kernel, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class RoPEAttention(nn.Module):
    """Multi-head self-attention with a fused qkv projection and 3D RoPE on q and k."""

    def __init__(self, embed_dim: int, num_heads: int, qkv_bias: bool):
        super().__init__()
        if embed_dim % num_heads != 0:
            raise ValueError(f"embed_dim ({embed_dim}) must be a multiple of num_heads ({num_heads})")
        self.num_heads = num_heads
        self.head_dim = embed_dim // num_heads
        self.qkv = nn.Linear(embed_dim, 3 * embed_dim, bias=qkv_bias)
        self.proj = nn.Linear(embed_dim, embed_dim)

    def forward(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        batch, tokens, width = x.shape
        # Rows [0:D] of qkv are q, [D:2D] k, [2D:3D] v; heads contiguous inside each (released layout).
        qkv = self.qkv(x).view(batch, tokens, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        qk = apply_rope(qkv[:2], cos, sin)  # q and k rotated together: [2, B, heads, N, head_dim]
        out = F.scaled_dot_product_attention(qk[0], qk[1], qkv[2])
        return self.proj(out.transpose(1, 2).reshape(batch, tokens, width))


class MLP(nn.Module):
    def __init__(self, embed_dim: int, hidden_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(embed_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, embed_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))  # exact erf GELU, as nn.GELU() in the release


class Block(nn.Module):
    def __init__(self, embed_dim: int, num_heads: int, mlp_ratio: float, qkv_bias: bool, norm_eps: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(embed_dim, eps=norm_eps)
        self.attn = RoPEAttention(embed_dim, num_heads, qkv_bias)
        self.norm2 = nn.LayerNorm(embed_dim, eps=norm_eps)
        self.mlp = MLP(embed_dim, int(embed_dim * mlp_ratio))

    def forward(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), cos, sin)
        return x + self.mlp(self.norm2(x))


class VJEPA2Encoder(nn.Module):
    """V-JEPA 2 ViT encoder. ``forward(x [B, 3, T, H, W], keep=None, time_offset=0) -> [B, N or K, D]``.

    ``x`` is a normalised float video (ImageNet mean/std, see ``multiview.py``); T a multiple of the tubelet size,
    H and W multiples of the patch size, any aspect ratio (positions use the input's own grid).
    """

    def __init__(
        self,
        embed_dim: int,
        depth: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        patch_size: int = 16,
        tubelet_size: int = 2,
        in_chans: int = 3,
        qkv_bias: bool = True,
        norm_eps: float = 1e-6,
        activation_checkpointing: bool = False,
    ):
        super().__init__()
        self.embed_dim = embed_dim
        self.depth = depth
        self.num_heads = num_heads
        self.head_dim = embed_dim // num_heads
        self.patch_size = patch_size
        self.tubelet_size = tubelet_size
        self.in_chans = in_chans
        self.activation_checkpointing = activation_checkpointing
        self.patch_embed = PatchEmbed3D(embed_dim, patch_size, tubelet_size, in_chans)
        self.blocks = nn.ModuleList(
            [Block(embed_dim, num_heads, mlp_ratio, qkv_bias, norm_eps) for _ in range(depth)]
        )
        self.norm = nn.LayerNorm(embed_dim, eps=norm_eps)
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self, init_std: float = 0.02) -> None:
        """Initialisation of the original (only matters when training from scratch): truncated normal(0.02) for
        Linear and Conv3d weights, zero biases, LayerNorm (1, 0); then block i's (1-based) attn.proj and mlp.fc2
        weights are divided by sqrt(2 i)."""
        for module in self.modules():
            if isinstance(module, (nn.Linear, nn.Conv3d)):
                nn.init.trunc_normal_(module.weight, std=init_std)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
            elif isinstance(module, nn.LayerNorm):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)
        for layer_id, block in enumerate(self.blocks, start=1):
            block.attn.proj.weight.div_(math.sqrt(2.0 * layer_id))
            block.mlp.fc2.weight.div_(math.sqrt(2.0 * layer_id))

    def token_grid(self, T: int, H: int, W: int) -> Tuple[int, int, int]:
        """Token grid (T', H', W') = (T / tubelet, H / patch, W / patch) of a [T, H, W] video; checks divisibility."""
        return video_token_grid(T, H, W, self.tubelet_size, self.patch_size)

    def _check_keep(self, keep: torch.Tensor, batch: int, num_tokens: int) -> None:
        if keep.dtype != torch.int64 or keep.dim() != 2 or keep.shape[0] != batch:
            raise ValueError(
                f"keep: expected int64 [B={batch}, K] token indices, got {keep.dtype} {tuple(keep.shape)}"
            )
        if keep.numel() > 0:
            low, high = (int(v) for v in torch.aminmax(keep))  # one device sync, not two
            if low < 0 or high >= num_tokens:
                raise ValueError(f"keep: indices must lie in [0, {num_tokens}), got range [{low}, {high}]")

    def forward(self, x: torch.Tensor, keep: Optional[torch.Tensor] = None, time_offset: int = 0) -> torch.Tensor:
        """Encode ``x`` [B, 3, T, H, W] to [B, N, D] (N = T'H'W'), or to [B, K, D] for the tokens in ``keep``.

        keep: optional int64 [B, K] indices into the flattened (t', h', w') grid of this input. Only kept tokens go
            through the blocks (masked context encoding); their RoPE positions are their true positions in the full
            grid, never renumbered 0..K-1. Output row k is token keep[b, k].
        time_offset: int (tubelets) added to every token's temporal RoPE position.
        """
        if x.dim() != 5 or x.shape[1] != self.in_chans:
            raise ValueError(f"x: expected a video [B, {self.in_chans}, T, H, W], got shape {tuple(x.shape)}")
        if isinstance(time_offset, bool) or not isinstance(time_offset, int):
            raise TypeError(f"time_offset: expected an int (tubelets), got {type(time_offset).__name__}")
        batch = x.shape[0]
        grid = self.token_grid(*x.shape[2:])
        num_tokens = grid[0] * grid[1] * grid[2]

        tokens = self.patch_embed(x.to(self.patch_embed.proj.weight.dtype))  # [B, N, D]
        if keep is None:
            token_index = torch.arange(num_tokens, device=x.device)  # tables [N, hd] broadcast over the batch
        else:
            self._check_keep(keep, batch, num_tokens)
            token_index = keep.to(x.device)
            tokens = tokens.gather(1, token_index.unsqueeze(-1).expand(-1, -1, self.embed_dim))
        cos, sin = rope_tables(*token_positions(token_index, grid, time_offset), self.head_dim)
        if keep is not None:
            cos, sin = cos.unsqueeze(1), sin.unsqueeze(1)  # [B, 1, K, hd]: broadcast over heads

        use_checkpointing = self.activation_checkpointing and self.training and torch.is_grad_enabled()
        for block in self.blocks:
            if use_checkpointing:
                tokens = checkpoint(block, tokens, cos, sin, use_reentrant=False)
            else:
                tokens = block(tokens, cos, sin)
        return self.norm(tokens)


def vit_tiny(**kwargs) -> VJEPA2Encoder:
    """Test configuration (not a release): width 64, 2 blocks, 4 heads (head_dim 16)."""
    return VJEPA2Encoder(**{"embed_dim": 64, "depth": 2, "num_heads": 4, **kwargs})


def vit_large(**kwargs) -> VJEPA2Encoder:
    """ViT-L/16 of ``vitl.pt``: width 1024, 24 blocks, 16 heads, MLP 4096 (303,885,312 parameters)."""
    return VJEPA2Encoder(**{"embed_dim": 1024, "depth": 24, "num_heads": 16, "mlp_ratio": 4.0, **kwargs})


def vit_huge(**kwargs) -> VJEPA2Encoder:
    """ViT-H/16 of ``vith.pt``: width 1280, 32 blocks, 16 heads (head_dim 80), MLP 5120."""
    return VJEPA2Encoder(**{"embed_dim": 1280, "depth": 32, "num_heads": 16, "mlp_ratio": 4.0, **kwargs})


def vit_giant(**kwargs) -> VJEPA2Encoder:
    """ViT-g/16 of ``vitg.pt`` / ``vitg-384.pt`` (Meta's ``vit_giant_xformers``): width 1408, 40 blocks,
    22 heads (head_dim 64), MLP 6144 (ratio 48/11)."""
    return VJEPA2Encoder(**{"embed_dim": 1408, "depth": 40, "num_heads": 22, "mlp_ratio": 48 / 11, **kwargs})
