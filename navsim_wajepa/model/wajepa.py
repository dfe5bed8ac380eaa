"""WA-JEPA models: Stage-1 hybrid future-masked pre-training and the Stage-2 joint
future-action model, their losses, the EMA target encoder and planning inference.

One class, :class:`WAJEPA`, holds every trainable piece:

- ``encoder``: the multi-view V-JEPA 2 encoder E_theta (shared ViT over cameras, camera and
  temporal embeddings added after it);
- ``target_encoder``: the EMA copy E_theta_bar of the ViT (built only when the model trains);
- ``mask_token``: the learnable Z_mask used by the fill-and-scatter Phi;
- ``predictor``: the MMDiT-style joint predictor (streams ``context``, ``future`` and, in
  Stage 2, ``action``; its ``scene_projector`` maps encoder width to predictor width).

Stage 1 (``stage=1``) trains the future stream only; Stage 2 adds the action stream and is
initialised from a Stage-1 checkpoint. Every loss below is one function named after the
paper's equation.

Target normalisation: like V-JEPA 2 we apply a non-affine LayerNorm over the channel axis of
the target encoder's output (on top of its own final LayerNorm), so that the regression
target has unit scale per token; the flow noise eps ~ N(0, I) then has the same scale as the
data end of the path.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..vehicle import MODEL_CAMERA_ORDER
from . import cascaded
from . import encoder as encoder_lib
from .checkpoint import load_vjepa2_encoder
from .flow import euler_sample, interpolate, make_noise, sample_flow_time, scene_stream_seed, seed_generators
from .image_encoders import IMAGE_ENCODER_FAMILIES, build_image_encoder, load_image_encoder_weights
from .losses import action_loss, future_loss, stage2_total_loss
from .masking import MaskingConfig, fill_and_scatter, sample_future_masks
from .multiview import IMAGENET_MEAN, IMAGENET_STD, MultiViewEncoder
from .predictor import ContextCache, PredictorConfig, build_predictor

FUTURE_OBJECTIVES = ("flow", "regression", "none")
ENCODER_FAMILIES = ("vjepa2",) + IMAGE_ENCODER_FAMILIES  # ablation (a): the encoder's initialisation
STAGE2_DESIGNS = ("joint", "cascaded")


@dataclass
class WAJEPAConfig:
    """Everything that defines a WA-JEPA model. Defaults are the paper's recipe."""

    stage: int = 2
    # -- encoder (V-JEPA 2 ViT-L/16, tubelet 2)
    encoder_family: str = "vjepa2"  # vjepa2 | mae | siglip2 | dinov3 (ablation a; see image_encoders.py)
    encoder_arch: str = "vit_large"  # V-JEPA 2 size (vjepa2 only)
    encoder_overrides: Dict[str, object] = field(default_factory=dict)  # e.g. {"embed_dim": 64} for tests
    encoder_config_path: Optional[str] = None  # image families: the HF checkpoint whose config.json defines the model
    activation_checkpointing: bool = True  # recompute ViT and predictor blocks in backward: the full size needs it
    # Study control, not a paper setting: every camera image is replaced by a constant grey before the
    # encoder (training targets included), so the model sees only the ego state and history poses.
    blind: bool = False
    num_cameras: int = len(MODEL_CAMERA_ORDER)  # the agent and Stage 1 derive it from their camera list
    history_frames: int = 4
    future_frames: int = 8
    image_size: Tuple[int, int] = (256, 512)  # (H, W)
    # -- predictor (MMDiT); the paper does not state its size: ours is a ViT-B sized predictor
    predictor_width: int = 768
    predictor_depth: int = 12
    predictor_heads: int = 12
    predictor_mlp_ratio: float = 4.0
    causal_context: bool = False  # False: full joint attention (paper); True: causal context with K/V cache (speed variant)
    # -- flow matching
    future_objective: str = "flow"  # flow | regression (ablation c, "Reg.") | none (joint, no future loss)
    time_sampling: str = "logit_normal"
    time_mean: float = 0.0
    time_std: float = 1.0
    num_sampling_steps: int = 4
    # -- Stage 1 masking (Stage 2 always uses Full-mask)
    masking: MaskingConfig = field(default_factory=MaskingConfig)
    # -- Stage 2
    stage2_design: str = "joint"  # joint | cascaded (ablation c, first two rows)
    lambda_future: float = 1.0
    lambda_act: float = 1.0
    action_dim: int = 3
    num_action_steps: int = 8
    ego_state_dim: int = 8
    action_conditioning: str = "tokens+modulation"  # tokens+modulation | tokens (see PredictorConfig)
    # -- EMA target encoder (V-JEPA 2: constant 0.99925)
    ema_momentum_start: float = 0.99925
    ema_momentum_end: float = 0.99925

    def __post_init__(self) -> None:
        if isinstance(self.masking, dict):
            self.masking = MaskingConfig(**self.masking)
        self.image_size = tuple(int(v) for v in self.image_size)  # type: ignore[assignment]
        if self.stage not in (1, 2):
            raise ValueError(f"WAJEPAConfig.stage must be 1 or 2, got {self.stage!r}")
        if self.future_objective not in FUTURE_OBJECTIVES:
            raise ValueError(f"WAJEPAConfig.future_objective must be one of {FUTURE_OBJECTIVES}, got {self.future_objective!r}")
        if self.stage2_design not in STAGE2_DESIGNS:
            raise ValueError(f"WAJEPAConfig.stage2_design must be one of {STAGE2_DESIGNS}, got {self.stage2_design!r}")
        if self.encoder_family not in ENCODER_FAMILIES:
            raise ValueError(f"WAJEPAConfig.encoder_family must be one of {ENCODER_FAMILIES}, got {self.encoder_family!r}")
        if self.encoder_family != "vjepa2" and self.stage == 1:
            raise ValueError(f"WAJEPAConfig: encoder_family={self.encoder_family!r} is Stage 2 only (ablation a trains the "
                             "image encoders without Stage 1; Stage 1's Patch-mask needs V-JEPA 2's token masking)")
        if self.stage == 1 and self.future_objective == "none":
            raise ValueError("Stage 1 trains only the future objective: future_objective='none' needs stage=2")
        for name in ("history_frames", "future_frames"):
            if getattr(self, name) % 2:
                raise ValueError(f"WAJEPAConfig.{name} must be even (tubelet size 2), got {getattr(self, name)}")

    @property
    def has_future_stream(self) -> bool:
        """Cascaded designs run the action stream without joint future tokens."""
        return self.stage == 1 or self.stage2_design == "joint"

    @property
    def needs_targets(self) -> bool:
        """Whether training builds future latent targets (and thus the EMA target encoder)."""
        return self.future_objective != "none"

    @property
    def has_cascade_future(self) -> bool:
        """The cascaded ablation with a future objective: a separate future predictor whose
        (detached) predictions feed the action predictor as extra context."""
        return self.stage == 2 and self.stage2_design == "cascaded" and self.needs_targets

    def to_dict(self) -> Dict[str, object]:
        return asdict(self)


def build_vit(cfg: WAJEPAConfig) -> nn.Module:
    """The encoder backbone: a V-JEPA 2 ViT of ``encoder_arch``, or an image encoder of ``encoder_family``."""
    if cfg.encoder_family != "vjepa2":
        return build_image_encoder(cfg.encoder_family, cfg.encoder_config_path, cfg.encoder_overrides,
                                   activation_checkpointing=cfg.activation_checkpointing)
    factories = {"vit_tiny": encoder_lib.vit_tiny, "vit_large": encoder_lib.vit_large,
                 "vit_huge": encoder_lib.vit_huge, "vit_giant": encoder_lib.vit_giant}
    if cfg.encoder_arch not in factories:
        raise ValueError(f"encoder_arch must be one of {sorted(factories)}, got {cfg.encoder_arch!r}")
    return factories[cfg.encoder_arch](activation_checkpointing=cfg.activation_checkpointing, **cfg.encoder_overrides)


def normalize_target(latents: Tensor) -> Tensor:
    """V-JEPA 2 target normalisation: non-affine LayerNorm over channels of sg(E_bar(x))."""
    return F.layer_norm(latents, (latents.shape[-1],))


def ema_update(target: nn.Module, online: nn.Module, momentum: float) -> None:
    """EMA of the target encoder: theta_bar <- mu theta_bar + (1 - mu) theta."""
    with torch.no_grad():
        t_params = list(target.parameters())
        o_params = [p.detach().to(t.dtype) for p, t in zip(online.parameters(), t_params)]
        # one fused multi-tensor kernel: theta_bar + (1 - mu)(theta - theta_bar)
        torch._foreach_lerp_(t_params, o_params, 1.0 - momentum)


def ema_momentum(step: int, total_steps: int, start: float, end: float) -> float:
    """Linear momentum schedule from ``start`` to ``end`` over ``total_steps`` (V-JEPA 2)."""
    if total_steps <= 0 or start == end:
        return end
    frac = min(max(step / total_steps, 0.0), 1.0)
    return start + (end - start) * frac


class WAJEPA(nn.Module):
    """The WA-JEPA world-action model (Stage 1 or Stage 2 by ``cfg.stage``).

    Inputs are uint8 or float camera clips ``[B, C, T, 3, H, W]`` in the view order of the data
    (left, front, right, rear by default). History actions are ``[B, H, 3]`` poses in the
    current ego frame, the ego state ``[B, 8]`` is (velocity 2, acceleration 2, command 4), and
    actions are the normalised future poses ``[B, K, 3]``.
    """

    def __init__(self, cfg: WAJEPAConfig, build_target_encoder: bool = True):
        super().__init__()
        self.cfg = cfg
        vit = build_vit(cfg)
        h, w = cfg.image_size
        self.history_grid = vit.token_grid(cfg.history_frames, h, w)
        self.future_grid = vit.token_grid(cfg.future_frames, h, w)
        self.encoder = MultiViewEncoder(
            vit, num_cameras=cfg.num_cameras, max_time_tokens=self.history_grid[0] + self.future_grid[0],
            mean=getattr(vit, "pixel_mean", IMAGENET_MEAN), std=getattr(vit, "pixel_std", IMAGENET_STD),
        )
        dim = vit.embed_dim
        self.embed_dim = dim
        self.target_encoder: Optional[nn.Module] = None
        if build_target_encoder and cfg.needs_targets:
            self.target_encoder = copy.deepcopy(vit)
            self.target_encoder.requires_grad_(False)
        # Z_mask exists wherever a future stream does (the action-only cascade has none).
        self.mask_token: Optional[nn.Parameter] = None
        if cfg.has_future_stream or cfg.has_cascade_future:
            self.mask_token = nn.Parameter(torch.zeros(dim))
            nn.init.trunc_normal_(self.mask_token, std=0.02)
        self.predictor = build_predictor(self.predictor_config(dim))
        # The cascaded ablation (table c, row 2) adds a separate future predictor (model/cascaded.py).
        self.cascade_future: Optional[nn.Module] = None
        if cfg.has_cascade_future:
            self.cascade_future = build_predictor(cascaded.future_predictor_config(self.predictor_config(dim),
                                                                                     self.history_grid))

    # ------------------------------------------------------------------ construction
    def predictor_config(self, dim: int) -> PredictorConfig:
        """The joint predictor's configuration for an encoder of width ``dim``."""
        cfg = self.cfg
        context_grid = self.history_grid
        if cfg.has_cascade_future:
            context_grid = cascaded.action_context_grid(self.history_grid, self.future_grid)
        return PredictorConfig(
            width=cfg.predictor_width,
            depth=cfg.predictor_depth,
            num_heads=cfg.predictor_heads,
            mlp_ratio=cfg.predictor_mlp_ratio,
            scene_dim=dim,
            target_dim=dim,
            num_cameras=cfg.num_cameras,
            context_grid=tuple(context_grid),
            future_grid=tuple(self.future_grid),
            causal_context=cfg.causal_context,
            action_stream=cfg.stage == 2,
            future_stream=cfg.has_future_stream,
            num_action_steps=cfg.num_action_steps,
            action_dim=cfg.action_dim,
            history_steps=cfg.history_frames,
            history_dim=cfg.action_dim,
            ego_state_dim=cfg.ego_state_dim,
            action_conditioning=cfg.action_conditioning,
            activation_checkpointing=cfg.activation_checkpointing,
            # Regression and "no future objective" never feed noisy latents Z_t; building the
            # input projection anyway would leave parameters unused (DDP refuses those).
            noisy_future_input=cfg.future_objective == "flow",
        )

    @property
    def param_dtype(self) -> torch.dtype:
        """The floating dtype of the model's parameters."""
        return next(self.parameters()).dtype

    @property
    def num_future_tokens(self) -> int:
        return self.cfg.num_cameras * math.prod(self.future_grid)

    def parameter_groups(self) -> Dict[str, List[Tuple[str, nn.Parameter]]]:
        """Named trainable parameters split as the paper's learning rates are: ``encoder`` (the
        ViT), ``scene_projector`` (encoder width -> predictor width), ``predictor`` (the rest)."""
        groups: Dict[str, List[Tuple[str, nn.Parameter]]] = {"encoder": [], "scene_projector": [], "predictor": []}
        for name, param in self.named_parameters():
            if not param.requires_grad or name.startswith("target_encoder."):
                continue
            if name.startswith("encoder.backbone."):
                groups["encoder"].append((name, param))
            elif ".scene_projector." in f".{name}":
                groups["scene_projector"].append((name, param))
            else:
                groups["predictor"].append((name, param))
        return groups

    # ------------------------------------------------------------------ encoders
    def load_pretrained_encoder(self, path: str, key: str = "encoder") -> None:
        """Released encoder weights into the online encoder, and the EMA target (which starts equal to it):
        a V-JEPA 2 .pt / Hugging Face V-JEPA 2 (``key`` picks encoder or target_encoder in a .pt), or the
        Hugging Face checkpoint of an image encoder family."""
        if self.cfg.encoder_family == "vjepa2":
            load_vjepa2_encoder(path, self.encoder.backbone, key=key)
        elif key != "encoder":
            raise ValueError(f"encoder_checkpoint_key={key!r} picks a tensor set of a V-JEPA 2 .pt; a "
                             f"{self.cfg.encoder_family} Hugging Face checkpoint has one encoder: leave it 'encoder'")
        else:
            load_image_encoder_weights(self.encoder.backbone, path)
        if self.target_encoder is not None:
            self.target_encoder.load_state_dict(self.encoder.backbone.state_dict())

    def _pixels(self, clips: Tensor) -> Tensor:
        """The camera clips the encoder sees: as given, or (``blind``) a constant grey of the same shape."""
        if not self.cfg.blind:
            return clips
        grey = 128 if clips.dtype == torch.uint8 else 128 / 255
        return torch.full_like(clips, grey)

    def encode_context(self, history: Tensor) -> Tensor:
        """Eq. Z_ctx = E_theta(X_{1:H}): tokens ``[B, C * N_h, D]`` of the history clip."""
        tokens = self.encoder(self._pixels(history))
        return tokens.flatten(1, -2)

    @torch.no_grad()
    def future_targets(self, future: Tensor) -> Tensor:
        """Eq. Z*_future = E_theta_bar(X_{H+1:H+K}): EMA target tokens ``[B, C * N_f, D]`` of the
        unmasked future clip, encoded on its own with RoPE times after the history
        (``time_offset``), layer-normed as V-JEPA 2 does, without gradient."""
        if self.target_encoder is None:
            raise RuntimeError("this WAJEPA was built without a target encoder (inference only)")
        tokens = self.encoder(
            self._pixels(future), time_offset=self.history_grid[0], backbone=self.target_encoder, add_embeddings=False
        )
        return normalize_target(tokens.flatten(1, -2)).detach()

    def future_condition(self, future: Optional[Tensor], masks) -> Tensor:
        """Eq. Z_cond^(m) = Phi^(m)(Z_mask, E_theta(X_{H+1:H+K}, M^(m))): learnable mask tokens
        everywhere, with the online encoder's visible future tokens (Patch-mask rows only)
        scattered back to their positions. Under Full-mask it is all mask tokens."""
        visible = None
        if masks is not None and masks.patch_rows.numel() > 0 and masks.keep.shape[-1] > 0:
            assert future is not None
            visible = self.encoder(
                self._pixels(future.index_select(0, masks.patch_rows)), keep=masks.keep, time_offset=self.history_grid[0]
            )
        return fill_and_scatter(self.mask_token, visible, masks)

    def full_mask_condition(self, batch_size: int) -> Tensor:
        """Z_cond^(full): every future position holds the learnable mask token."""
        return self.mask_token.view(1, 1, -1).expand(batch_size, self.num_future_tokens, -1)

    # ------------------------------------------------------------------ Stage 1
    def stage1_loss(self, history: Tensor, future: Tensor, generator: Optional[torch.Generator] = None
                    ) -> Tuple[Tensor, Dict[str, Tensor]]:
        """Stage-1 hybrid future-masked pre-training step: returns L_Stage1 and logs."""
        return self.stage1_loss_encoded(self.encode_context(history), self.future_targets(future), future, generator)

    def stage1_loss_encoded(self, z_ctx: Tensor, targets: Tensor, future: Tensor,
                            generator: Optional[torch.Generator] = None) -> Tuple[Tensor, Dict[str, Tensor]]:
        """``stage1_loss`` on an already encoded context ``Z_ctx`` and targets ``Z*_future`` (the
        future clip is still needed: Patch-mask rows encode its visible tokens)."""
        masks = sample_future_masks(
            z_ctx.shape[0], self.cfg.num_cameras, tuple(self.future_grid), self.cfg.masking, generator=generator,
            device=z_ctx.device,
        )
        z_cond = self.future_condition(future, masks)
        target_mask = masks.target.flatten(1)
        pred, t = self.predict_future(z_ctx, z_cond, targets, generator)
        loss = future_loss(pred, targets, target_mask)
        logs = {
            "loss_future": loss.detach(),
            "masked_tokens": target_mask.float().sum(1).mean(),
            "full_mask_fraction": masks.is_full.float().mean(),
        }
        return loss, logs

    def noisy_future(self, targets: Tensor, t: Tensor, generator: Optional[torch.Generator]) -> Tensor:
        """Z_t: the targets on the flow path at time t (``flow.interpolate``) with fresh Gaussian noise."""
        noise = torch.randn(targets.shape, device=targets.device, dtype=targets.dtype, generator=generator)
        return interpolate(targets, noise, t)

    def predict_future(self, z_ctx: Tensor, z_cond: Tensor, targets: Tensor, generator: Optional[torch.Generator],
                        t: Optional[Tensor] = None, predictor: Optional[nn.Module] = None
                        ) -> Tuple[Tensor, Optional[Tensor]]:
        """One training prediction of the clean future latents and its flow time (flow: from Z_t at time
        ``t``, sampled first when not given, then the noise; regression: directly from Z_ctx and Z_cond at
        t = 1, no noise, time None). ``predictor`` defaults to the joint predictor."""
        predictor = self.predictor if predictor is None else predictor
        batch = z_ctx.shape[0]
        if self.cfg.future_objective == "flow":
            if t is None:
                t = self.sample_time(batch, z_ctx.device, generator)
            out = predictor(z_ctx, t, future_cond=z_cond, z_t=self.noisy_future(targets, t, generator))
            return out.future, t
        out = predictor(z_ctx, torch.ones(batch, device=z_ctx.device), future_cond=z_cond, z_t=None)
        return out.future, None

    def sample_time(self, batch: int, device: torch.device, generator: Optional[torch.Generator]) -> Tensor:
        return sample_flow_time(
            batch, device, mode=self.cfg.time_sampling, mean=self.cfg.time_mean, std=self.cfg.time_std,
            generator=generator,
        )

    # ------------------------------------------------------------------ Stage 2
    def stage2_loss(self, z_ctx: Tensor, future: Optional[Tensor], actions: Tensor, history_actions: Tensor,
                    ego_state: Tensor, generator: Optional[torch.Generator] = None
                    ) -> Tuple[Tensor, Dict[str, Tensor]]:
        """Stage-2 step on a pre-encoded context (the context is encoded once, by the agent's forward): returns L_Stage2 and logs.

        Full-mask only: future images build the targets Z* and are never seen by the predictor.
        The action path uses the same linear flow in the normalised action space with the same
        flow time t as the future latents."""
        if self.cfg.stage != 2:
            raise RuntimeError("stage2_loss needs a Stage-2 model (cfg.stage=2)")
        batch = z_ctx.shape[0]
        device = z_ctx.device
        t = self.sample_time(batch, device, generator)
        y_noise = torch.randn(actions.shape, device=device, dtype=actions.dtype, generator=generator)
        y_t = interpolate(actions, y_noise, t)
        targets = self.future_targets(future) if self.cfg.needs_targets else None
        if targets is not None and future is None:
            raise ValueError("Stage-2 training with a future objective needs the future camera clip")

        if self.cfg.stage2_design == "cascaded":
            l_future, l_act = cascaded.stage2_losses(self, z_ctx, targets, t, y_t, actions, history_actions, ego_state,
                                                     generator)
        else:
            z_cond = self.full_mask_condition(batch)
            z_t = None
            if targets is not None and self.cfg.future_objective == "flow":
                z_t = self.noisy_future(targets, t, generator)
            out = self.predictor(
                z_ctx, t, future_cond=z_cond, z_t=z_t, y_t=y_t, history_actions=history_actions, ego_state=ego_state
            )
            l_act = action_loss(out.action, actions)
            if targets is not None:
                l_future = future_loss(out.future, targets)
            else:
                # Joint design without future supervision: the future output is unused; a zero
                # multiple keeps every parameter in the graph so DDP's reducer stays happy.
                l_future = 0.0 * out.future.float().sum()
        loss = stage2_total_loss(l_future, l_act, self.cfg.lambda_future if targets is not None else 1.0, self.cfg.lambda_act)
        return loss, {"loss_future": l_future.detach(), "loss_action": l_act.detach()}

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def sample_actions(self, z_ctx: Tensor, history_actions: Tensor, ego_state: Tensor, seeds: Sequence[int],
                       return_future: bool = False, scene_seeds: Optional[Sequence[int]] = None) -> Dict[str, Tensor]:
        """Planning inference: future latents and normalised actions start from Gaussian noise
        and are integrated with ``num_sampling_steps`` Euler steps of the x-prediction.

        ``seeds`` is a batch axis: each (scene, seed) pair draws its noise from a generator seeded
        by that seed alone, so seed k gives the same sample alone, inside a batch of seeds, or in
        any scene order. The causal context is encoded once per scene and its per-layer keys and
        values are reused over all steps and seeds. With ``scene_seeds`` (one non-negative integer per
        scene), scene b's generator for seed k is seeded by ``scene_stream_seed(k, scene_seeds[b])``
        instead, so different scenes draw independent noise (the study's open-loop measure); still
        the same sample alone or in any batch. Returns ``actions`` ``[B, S, K, 3]`` (normalised) and,
        with ``return_future``, ``future`` ``[B, S, N_f, D]``."""
        if self.cfg.stage != 2:
            raise RuntimeError("sample_actions needs a Stage-2 model (cfg.stage=2)")
        seeds = [int(s) for s in seeds]
        b, s = z_ctx.shape[0], len(seeds)
        device = z_ctx.device
        # Generator per (scene, seed), each seeded by the seed alone (or by the seed and the scene's seed).
        if scene_seeds is None:
            generators = [g for _ in range(b) for g in seed_generators(seeds, device)]
        else:
            if len(scene_seeds) != b:
                raise ValueError(f"sample_actions: scene_seeds has {len(scene_seeds)} entries for a batch of {b} scenes")
            generators = [g for scene in scene_seeds
                          for g in seed_generators([scene_stream_seed(k, scene) for k in seeds], device)]
        rep = lambda x: x.repeat_interleave(s, dim=0)  # noqa: E731  (sample-major: scene b, then its seeds)
        hist, ego = rep(history_actions), rep(ego_state)
        act_shape = (self.cfg.num_action_steps, self.cfg.action_dim)
        sample_future = self.cfg.stage2_design == "joint" and self.cfg.future_objective == "flow"
        fut_shape = (self.num_future_tokens, self.embed_dim)
        # One noise draw per generator, future latents first, then actions, in a fixed order.
        noise: Dict[str, Tensor] = {}
        if sample_future or (self.cfg.stage2_design == "cascaded" and self.cfg.future_objective == "flow"):
            noise["future"] = make_noise(fut_shape, generators, device, z_ctx.dtype)
        noise["action"] = make_noise(act_shape, generators, device, z_ctx.dtype)

        if self.cfg.stage2_design == "cascaded":
            result = cascaded.sample_actions(self, z_ctx, noise, hist, ego, s)
        else:
            cond = self.full_mask_condition(b * s)
            ctx_arg, cache = self.sampling_context(self.predictor, z_ctx, s)

            def predict(state: Dict[str, Tensor], t: Tensor) -> Dict[str, Tensor]:
                out = self.predictor(ctx_arg, t, future_cond=cond, z_t=state.get("future"), y_t=state["action"],
                                     history_actions=hist, ego_state=ego, context_cache=cache)
                clean = {"action": out.action}
                if "future" in state:
                    clean["future"] = out.future
                return clean

            state0 = {"action": noise["action"]}
            if sample_future:
                state0["future"] = noise["future"]
            result = euler_sample(predict, state0, num_steps=self.cfg.num_sampling_steps)
        out = {"actions": result["action"].reshape(b, s, *act_shape)}
        if return_future and "future" in result:
            out["future"] = result["future"].reshape(b, s, *fut_shape)
        return out

    def sampling_context(self, predictor: nn.Module, context: Tensor, seeds_per_scene: int
                          ) -> Tuple[Optional[Tensor], Optional[ContextCache]]:
        """(context, context_cache) arguments of ``predictor`` for ``seeds_per_scene`` samples of each
        scene row of ``context``: with a causal context its keys/values are computed once per scene and
        shared by every sampling step and seed; otherwise the context is repeated per seed."""
        if self.cfg.causal_context:
            return None, predictor.encode_context(context).expand_seeds(seeds_per_scene)
        if seeds_per_scene == 1:
            return context, None
        return context.repeat_interleave(seeds_per_scene, dim=0), None

    @torch.no_grad()
    def predict_future_one_step(self, history: Tensor, future: Tensor, t: Optional[Tensor] = None,
                                generator: Optional[torch.Generator] = None) -> Tuple[Tensor, Tensor]:
        """Full-mask one-step x-prediction of the future latents at a sampled training time (flow)
        or the direct prediction (regression), with the targets: the inputs of the paper's
        temporal-representation metrics. Returns (prediction, target), both ``[B, C*N_f, D]``."""
        z_ctx, targets = self.encode_context(history), self.future_targets(future)
        return self.predict_future_one_step_encoded(z_ctx, targets, t=t, generator=generator)

    @torch.no_grad()
    def predict_future_one_step_encoded(self, z_ctx: Tensor, targets: Tensor, t: Optional[Tensor] = None,
                                        generator: Optional[torch.Generator] = None) -> Tuple[Tensor, Tensor]:
        """``predict_future_one_step`` on an already encoded context and targets."""
        pred, _ = self.predict_future(z_ctx, self.full_mask_condition(z_ctx.shape[0]), targets, generator, t=t)
        return pred, targets

    def update_target_encoder(self, momentum: float) -> None:
        """EMA update of E_theta_bar from E_theta's ViT, after an optimiser step."""
        if self.target_encoder is not None:
            ema_update(self.target_encoder, self.encoder.backbone, momentum)
