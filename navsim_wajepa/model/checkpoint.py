"""Load released V-JEPA 2 encoder weights (Meta ``.pt`` or Hugging Face ``facebook/vjepa2-*``) into VJEPA2Encoder.

Formats:

- Meta ``.pt`` (``https://dl.fbaipublicfiles.com/vjepa2/vitl.pt``, ...): a dict with top-level ``encoder`` and
  ``target_encoder`` state dicts (plus ``predictor``, ``opt``, ``epoch``, ...), keys prefixed ``module.backbone.``.
  After stripping ``module.`` then ``backbone.`` the names are exactly ours.
- Hugging Face (``facebook/vjepa2-vitl-fpc64-256``, ...): a directory with ``model.safetensors`` (or a sharded
  ``model.safetensors.index.json``, or ``pytorch_model.bin``) or the ``.safetensors`` file itself. Keys
  ``encoder.embeddings.patch_embeddings.*``, ``encoder.layer.{i}.attention.{query,key,value,proj}.*``,
  ``encoder.layernorm.*`` (``vjepa2.``-prefixed in the video-classification models); q/k/v are re-fused into
  ``attn.qkv``. The predictor (and the classifier's pooler / head) is not part of the encoder and is skipped.

Which weights by default: ``key="encoder"``. Both ``encoder`` and ``target_encoder`` are in every released ``.pt``.
Meta's hub loader, its demo notebook and the Hugging Face conversion all take ``encoder`` (so the HF weights ARE the
``encoder`` weights), while Meta's frozen-probe evaluations read ``target_encoder`` (the EMA copy). Defaulting to
``encoder`` means the ``.pt`` and the HF download give the same network; ``key="target_encoder"`` selects the EMA
weights the evaluations use (only available from the ``.pt``). Whether the two differ in the releases is not
verified.

Loading is strict (design decision 8): any missing, unexpected or mis-shaped key raises ``CheckpointError`` listing
all of them; ``torch.load`` runs with ``weights_only=True`` where torch supports it.
"""

from __future__ import annotations

import inspect
import json
import os
import re
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import torch
from torch import nn

META_KEYS = ("encoder", "target_encoder")
META_PREFIXES = ("module.", "backbone.")
HF_SKIPPED_PREFIXES = ("predictor.", "pooler.", "classifier.")
HF_FILES = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin")

_HF_LAYER_ATTENTION = re.compile(r"^blocks\.(\d+)\.attn\.(query|key|value)\.(weight|bias)$")


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded: unreadable file, unknown layout, or key / shape mismatch."""


def load_checkpoint_file(path: str) -> object:
    """torch.load on CPU, weights_only=True where supported, memory-mapped where possible (a released .pt is
    ~5 GB of which the encoder is ~1.2 GB)."""
    parameters = inspect.signature(torch.load).parameters
    kwargs = {"map_location": "cpu"}
    if "weights_only" in parameters:
        kwargs["weights_only"] = True
    attempts = [dict(kwargs, mmap=True), kwargs] if "mmap" in parameters else [kwargs]
    error: Optional[Exception] = None
    for attempt in attempts:
        try:
            return torch.load(path, **attempt)
        except Exception as exc:  # noqa: BLE001 - re-raised below with the file name
            error = exc
    raise CheckpointError(f"checkpoint file {path!r} could not be read (truncated or corrupt?): {error}") from error


def _load_safetensors(path: str) -> Dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    try:
        return load_file(path, device="cpu")
    except Exception as exc:  # noqa: BLE001 - re-raised with the file name
        raise CheckpointError(
            f"safetensors file {path!r} could not be read (truncated or corrupt?): {exc}"
        ) from exc


def _load_hf_directory(directory: str) -> Dict[str, torch.Tensor]:
    single = os.path.join(directory, "model.safetensors")
    index = os.path.join(directory, "model.safetensors.index.json")
    legacy = os.path.join(directory, "pytorch_model.bin")
    if os.path.isfile(single):
        return _load_safetensors(single)
    if os.path.isfile(index):
        try:
            with open(index) as handle:
                shard_names = sorted(set(json.load(handle)["weight_map"].values()))
        except (OSError, ValueError, KeyError) as exc:
            raise CheckpointError(f"safetensors index {index!r} is unreadable or has no 'weight_map': {exc}") from exc
        state: Dict[str, torch.Tensor] = {}
        for shard in shard_names:
            state.update(_load_safetensors(os.path.join(directory, shard)))
        return state
    if os.path.isfile(legacy):
        loaded = load_checkpoint_file(legacy)
        if not isinstance(loaded, dict):
            raise CheckpointError(f"{legacy!r}: expected a state dict, got {type(loaded).__name__}")
        return loaded
    raise CheckpointError(f"checkpoint directory {directory!r} has none of {', '.join(HF_FILES)}")


def _is_hf_layout(state: Mapping[str, object]) -> bool:
    return any(k.startswith(("encoder.embeddings.", "vjepa2.encoder.embeddings.")) for k in state)


def strip_meta_prefixes(state: Mapping[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """Remove the DDP ``module.`` and wrapper ``backbone.`` prefixes of Meta's training checkpoints."""
    stripped = {}
    for name, tensor in state.items():
        for prefix in META_PREFIXES:
            if name.startswith(prefix):
                name = name[len(prefix) :]
        stripped[name] = tensor
    return stripped


def convert_hf_state_dict(state: Mapping[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """Hugging Face ``VJEPA2Model`` / ``VJEPA2ForVideoClassification`` state dict -> our (= Meta's) encoder names.

    Renames ``encoder.embeddings.patch_embeddings.`` -> ``patch_embed.``, ``encoder.layer.`` -> ``blocks.``,
    ``attention.`` -> ``attn.``, ``encoder.layernorm.`` -> ``norm.``; re-fuses ``query``/``key``/``value`` into
    ``qkv`` (concatenated along dim 0 in that order); drops the ``predictor.`` (and classifier ``pooler.`` /
    ``classifier.``) keys. Any other key is passed through unchanged so that a strict load reports it.
    """
    renamed: Dict[str, torch.Tensor] = {}
    for name, tensor in state.items():
        if name.startswith("vjepa2."):
            name = name[len("vjepa2.") :]
        if name.startswith(HF_SKIPPED_PREFIXES):
            continue  # not the encoder
        if name.startswith("encoder.embeddings.patch_embeddings."):
            name = "patch_embed." + name[len("encoder.embeddings.patch_embeddings.") :]
        elif name.startswith("encoder.layernorm."):
            name = "norm." + name[len("encoder.layernorm.") :]
        elif name.startswith("encoder.layer."):
            name = "blocks." + name[len("encoder.layer.") :].replace(".attention.", ".attn.", 1)
        renamed[name] = tensor

    pieces: Dict[Tuple[str, str], Dict[str, str]] = {}
    for name in renamed:
        match = _HF_LAYER_ATTENTION.match(name)
        if match:
            layer, part, kind = match.groups()
            pieces.setdefault((layer, kind), {})[part] = name
    for (layer, kind), names in sorted(pieces.items()):
        if set(names) != {"query", "key", "value"}:
            continue  # incomplete: left as is, the strict load will name the missing qkv and the leftovers
        shapes = {part: tuple(renamed[names[part]].shape) for part in ("query", "key", "value")}
        if len(set(shapes.values())) != 1:
            raise CheckpointError(f"layer {layer} {kind}: query/key/value shapes differ: {shapes}")
        fused = torch.cat([renamed.pop(names[part]) for part in ("query", "key", "value")], dim=0)
        renamed[f"blocks.{layer}.attn.qkv.{kind}"] = fused
    return renamed


def check_state_dict(state: Mapping[str, torch.Tensor], model: nn.Module, source: str = "checkpoint",
                     allow_missing: Sequence[str] = ()) -> None:
    """Raise CheckpointError listing every missing (beyond the ``allow_missing`` prefixes),
    unexpected and mis-shaped key of ``state`` for ``model``."""
    expected = model.state_dict()
    missing = sorted(k for k in set(expected) - set(state) if not any(k.startswith(p) for p in allow_missing))
    unexpected = sorted(set(state) - set(expected))
    misshaped = []
    for name in sorted(set(state) & set(expected)):
        value, wanted = state[name], tuple(expected[name].shape)
        if not isinstance(value, torch.Tensor):
            misshaped.append(f"{name}: checkpoint holds a {type(value).__name__}, model expects a tensor {wanted}")
        elif tuple(value.shape) != wanted:
            misshaped.append(f"{name}: checkpoint {tuple(value.shape)} vs model {wanted}")
    if missing or unexpected or misshaped:
        lines: List[str] = [f"{source} does not match the {type(model).__name__}:"]
        for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
            if items:
                lines.append(f"  {title} ({len(items)}): " + ", ".join(items))
        raise CheckpointError("\n".join(lines))


def read_vjepa2_encoder_state(path: str, key: str = "encoder") -> Dict[str, torch.Tensor]:
    """Read the encoder state dict (our names) from a Meta ``.pt`` / HF directory / HF ``.safetensors``."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise CheckpointError(f"checkpoint {path!r} does not exist")
    if os.path.isdir(path):
        loaded: object = _load_hf_directory(path)
    elif path.endswith(".safetensors"):
        loaded = _load_safetensors(path)
    else:
        loaded = load_checkpoint_file(path)
    if not isinstance(loaded, dict):
        raise CheckpointError(f"{path!r}: expected a dict, got {type(loaded).__name__}")

    if _is_hf_layout(loaded):
        if key != "encoder":
            raise CheckpointError(
                f"{path!r} is a Hugging Face checkpoint: it holds only the 'encoder' weights, not {key!r}"
            )
        return convert_hf_state_dict(loaded)
    if any(name in loaded for name in META_KEYS):
        if key not in loaded or not isinstance(loaded[key], dict):
            available = sorted(k for k, v in loaded.items() if isinstance(v, dict))
            raise CheckpointError(f"{path!r} has no state dict under key {key!r}; dict entries: {available}")
        return strip_meta_prefixes(loaded[key])
    if loaded and all(isinstance(v, torch.Tensor) for v in loaded.values()):
        return strip_meta_prefixes(loaded)  # a bare encoder state dict
    raise CheckpointError(
        f"{path!r}: unknown layout; expected top-level {' / '.join(META_KEYS)} (Meta .pt), Hugging Face "
        f"'encoder.*' keys, or a bare state dict; top-level keys: {sorted(map(str, loaded))[:20]}"
    )


def load_lightning_state(path: str, prefix: str, keep_unprefixed: bool = False) -> Tuple[Dict[str, Any], Dict[str, torch.Tensor]]:
    """(checkpoint, state) of a Lightning checkpoint file: its ``state_dict`` with the leading ``prefix``
    stripped from the keys that have it (only the leading one: inner names may contain it too); keys without
    it are dropped, or kept as they are with ``keep_unprefixed``."""
    ckpt = load_checkpoint_file(path)
    state = ckpt.get("state_dict", ckpt) if isinstance(ckpt, dict) else None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: expected a Lightning checkpoint with a 'state_dict'")
    stripped = {k[len(prefix):] if k.startswith(prefix) else k: v for k, v in state.items()
                if keep_unprefixed or k.startswith(prefix)}
    return ckpt, stripped


def check_finite_state(state: Mapping[str, object], source: str = "checkpoint") -> None:
    """Raise CheckpointError naming every floating-point tensor of ``state`` that holds a NaN or an
    infinity (the weights of a diverged run: a model built from them only ever predicts NaN)."""
    bad = []
    for name, value in state.items():
        if isinstance(value, torch.Tensor) and value.is_floating_point() and value.numel():
            finite = torch.isfinite(value)
            if not bool(finite.all()):
                bad.append(f"{name} ({int((~finite).sum())} of {value.numel()} values)")
    if bad:
        shown = ", ".join(bad[:10]) + (f", and {len(bad) - 10} more" if len(bad) > 10 else "")
        raise CheckpointError(f"{source} holds non-finite weights (NaN or inf) in {len(bad)} tensor(s): {shown}; "
                              "the run that wrote it diverged. Use an earlier checkpoint")


def load_state_strictly(module: nn.Module, state: Mapping[str, torch.Tensor], source: str,
                        allow_missing: Sequence[str] = ()) -> None:
    """Load ``state`` into ``module``; any missing (beyond the ``allow_missing`` prefixes), unexpected or
    mis-shaped key is an error that lists them all (``check_state_dict``), and so is a non-finite
    tensor (``check_finite_state``)."""
    check_state_dict(state, module, source, allow_missing=allow_missing)
    check_finite_state(state, source)
    module.load_state_dict(state, strict=False)


def load_vjepa2_encoder(path: str, encoder: nn.Module, key: str = "encoder") -> nn.Module:
    """Load released V-JEPA 2 weights from ``path`` into ``encoder`` (a VJEPA2Encoder of the same size), strictly.

    path: Meta ``.pt`` (e.g. ``vitl.pt``), a Hugging Face checkpoint directory (e.g. a download of
        ``facebook/vjepa2-vitl-fpc64-256``), or its ``.safetensors`` file.
    key: which state dict of a Meta ``.pt`` to load. Default ``"encoder"``: the weights Meta's hub and the Hugging
        Face port use, so both downloads give the same network; ``"target_encoder"`` is the EMA copy that Meta's
        frozen evaluations read (``.pt`` only).
    Raises CheckpointError on an unreadable file, an unknown layout, or any missing / unexpected / mis-shaped key.
    Returns ``encoder``.
    """
    load_state_strictly(encoder, read_vjepa2_encoder_state(path, key), source=f"{os.fspath(path)!r} (key {key!r})")
    return encoder
