"""Configuration of the WA-JEPA NAVSIM agent (the paper's recipe by default).

``WAJEPAAgentConfig`` *is* a ``WAJEPAConfig`` (the model's config, the one source of every model
field and default) plus what only the agent needs: which cameras, where the weights come from,
the action normalisation, the feature cache format, the optimiser and the inference seeds. So
every ablation of the paper stays one ``agent.config.<field>=`` override. The model fields the
agent derives are not settable: ``stage`` (2), ``num_cameras`` (``len(cameras)``), ``masking``
(Stage 2 always uses Full-mask), ``encoder_config_path`` (an image family's checkpoint folder),
and ``action_dim`` / ``ego_state_dim`` (fixed by NAVSIM's trajectories and our feature builder).
``num_action_steps`` must equal the trajectory sampling's ``num_poses`` (checked by the agent).

The hydra yaml ``agent_configs/agent/wa_jepa_agent.yaml`` instantiates this dataclass as
``agent.config``; a test keeps its values equal to the defaults here, and every other yaml of
that folder sets only what it changes. ``tiny_agent_config`` reads the CPU-sized preset from
``wa_jepa_agent_tiny.yaml``, its one definition.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

from ..data.camera_list import resolve_cameras
from ..model.masking import MaskingConfig
from ..model.wajepa import WAJEPAConfig
from ..vehicle import MODEL_CAMERA_ORDER

# Paper: "a fixed set of 10 seeds"; the paper does not list them, ours are 0..9.
DEFAULT_SEEDS: Tuple[int, ...] = tuple(range(10))



def _agent_config_dir() -> Path:
    """``agent_configs/agent`` of the installed package ``navsim_wajepa.agent_configs`` (the top-level
    ``agent_configs/`` folder of the repository, mapped into the package by pyproject.toml)."""
    import importlib.util

    spec = importlib.util.find_spec("navsim_wajepa.agent_configs")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("navsim_wajepa.agent_configs is not installed: reinstall navsim-wajepa (pip install -e .)")
    return Path(list(spec.submodule_search_locations)[0]) / "agent"


AGENT_CONFIG_DIR = _agent_config_dir()


# The model fields the agent derives, and what to set instead (the message of a refused override).
DERIVED_FIELDS: Dict[str, str] = {
    "stage": "stage is 2 (Stage 1 is `wajepa pretrain`)",
    "num_cameras": "num_cameras is len(cameras): set cameras, e.g. agent.config.cameras=[cam_l0,cam_f0,cam_r0] "
                   "(the model sees them in that order)",
    "masking": "masking is Full-mask in Stage 2 (Stage 1's masking is pretrain.yaml's model.masking)",
    "encoder_config_path": "encoder_config_path is encoder_checkpoint for an image encoder family",
    "action_dim": "action_dim is 3 (x, y, heading of NAVSIM's poses)",
    "ego_state_dim": "ego_state_dim is 8 (velocity, acceleration, driving command)",
}


@dataclass
class WAJEPAAgentConfig(WAJEPAConfig):
    # -- model fields the agent derives (see the module docstring); every other field of
    #    WAJEPAConfig is inherited with its default and meaning
    stage: int = field(default=2, init=False)
    num_cameras: int = field(default=len(MODEL_CAMERA_ORDER), init=False)
    masking: MaskingConfig = field(default_factory=lambda: MaskingConfig(strategy="full"), init=False)
    encoder_config_path: Optional[str] = field(default=None, init=False)
    action_dim: int = field(default=3, init=False)
    ego_state_dim: int = field(default=8, init=False)

    # -- cameras (the model sees them in this order; None: MODEL_CAMERA_ORDER, the one default).
    #    Checkpoints record the list, and loading one trained with another list or order is an error.
    cameras: Optional[Tuple[str, ...]] = MODEL_CAMERA_ORDER

    # -- initialisation (applied at construction: NAVSIM never calls initialize() in training)
    encoder_checkpoint: Optional[str] = None  # V-JEPA 2 .pt or HF dir / .safetensors; image families: their HF dir
    encoder_checkpoint_key: str = "encoder"
    stage1_checkpoint: Optional[str] = None  # a `wajepa pretrain` checkpoint (.ckpt)

    # -- action normalisation (run `wajepa action-stats` on your training split and paste here)
    action_mean: List[Any] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    action_std: List[Any] = field(default_factory=lambda: [10.0, 2.0, 0.2])

    # -- camera cache format of the feature/target builders: uint8 | jpeg
    camera_cache: str = "uint8"
    jpeg_quality: int = 90
    jpeg_max_bytes: Optional[int] = None  # bytes per image (default H*W); an image that does not fit is an error

    # -- optimisation (paper: AdamW, lr encoder 1e-5, projector 1e-4, predictor 1.5e-4, wd 0.04)
    lr_encoder: float = 1e-5
    lr_scene_projector: float = 1e-4
    lr_predictor: float = 1.5e-4
    weight_decay: float = 0.04
    warmup_steps: int = 1000
    total_steps: int = 100000  # cosine horizon in optimiser steps
    min_lr_ratio: float = 0.01

    # -- inference
    seed: int = 0  # the seed of compute_trajectory (single-submission rule: seed 0)
    eval_seeds: Tuple[int, ...] = DEFAULT_SEEDS
    autocast_dtype: Optional[str] = "bfloat16"  # on CUDA; None disables autocast

    def __new__(cls, *args: Any, **kwargs: Any) -> WAJEPAAgentConfig:
        # The dataclass __init__ would answer a derived field with a bare TypeError ("unexpected keyword
        # argument"); say what to set instead. __new__ sees the same arguments before __init__ does.
        derived = sorted(set(kwargs) & set(DERIVED_FIELDS))
        if derived:
            raise ValueError(f"agent config: {', '.join(derived)} cannot be set, the agent derives "
                             f"{'them' if len(derived) > 1 else 'it'}: " + "; ".join(DERIVED_FIELDS[name] for name in derived))
        return super().__new__(cls)

    def __post_init__(self) -> None:
        self.cameras = resolve_cameras(self.cameras, "agent config cameras")
        self.num_cameras = len(self.cameras)
        # An image encoder's architecture is its checkpoint's config.json (read at construction; the
        # weights themselves are loaded only when training starts from it).
        self.encoder_config_path = self.encoder_checkpoint if self.encoder_family != "vjepa2" else None
        self.encoder_overrides = dict(self.encoder_overrides)
        self.eval_seeds = tuple(int(s) for s in self.eval_seeds)
        if self.camera_cache not in ("uint8", "jpeg"):
            raise ValueError(f"camera_cache must be 'uint8' or 'jpeg', got {self.camera_cache!r}")
        super().__post_init__()  # the model fields, with the model's own messages
        if self.encoder_family != "vjepa2" and self.stage1_checkpoint:
            raise ValueError(f"stage1_checkpoint is set, but encoder_family={self.encoder_family!r} has no Stage 1 "
                             "(ablation a): set stage1_checkpoint=null and encoder_checkpoint to its HF directory")

    def model_config(self) -> WAJEPAConfig:
        """The model's part of this config, as the model's own dataclass."""
        values = {f.name: getattr(self, f.name) for f in fields(WAJEPAConfig)}
        return WAJEPAConfig(**{**values, "masking": MaskingConfig(strategy="full"),
                               "encoder_overrides": dict(self.encoder_overrides)})

def agent_preset_overrides(name: str) -> Dict[str, Any]:
    """The ``config:`` block of ``agent_configs/agent/<name>.yaml``: what that preset changes
    from the defaults (hydra's ``_target_`` / ``_convert_`` keys dropped)."""
    from omegaconf import OmegaConf

    path = AGENT_CONFIG_DIR / f"{name}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"no agent config {name!r}: {path} does not exist")
    block = OmegaConf.to_container(OmegaConf.load(path).get("config", {}), resolve=True)
    return {key: value for key, value in block.items() if not key.startswith("_")}


def tiny_agent_config(**overrides: Any) -> WAJEPAAgentConfig:
    """The CPU-sized preset ``wa_jepa_agent_tiny`` (tiny ViT, tiny predictor, 32x64 images: the study's toy
    configuration), with ``overrides`` on top: what the tests, the demo, ``wajepa profile --tiny`` and the study
    build on."""
    return WAJEPAAgentConfig(**{**agent_preset_overrides("wa_jepa_agent_tiny"), **overrides})
