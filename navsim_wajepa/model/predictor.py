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

from dataclasses import dataclass
from typing import List, Optional

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from .blocks import (
    FinalLayer,
    JointBlock,
    Mlp,
    ModulatedStreamBlock,
    TimestepEmbedder,
    modulate,
    stop_gradient_tail,
)
from .predictor_config import PredictorConfig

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
