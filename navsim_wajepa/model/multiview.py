"""Multi-camera wrapper around the V-JEPA 2 encoder: normalisation, shared-weight per-camera encoding, and
camera-view / temporal embeddings added after the encoder.

Why the embeddings come AFTER the encoder: the pre-trained ViT must see inputs like those of its pre-training
(single-view normalised video, positions only through its own 3D RoPE), and the released weights have no camera or
absolute-time embeddings to load. Adding them inside would perturb every layer of a network trained without them.
They are zero-initialised, so at initialisation the wrapper returns exactly the pre-trained features.

RoPE temporal offset: ``time_offset`` (tubelets) is forwarded to the encoder and added to the temporal RoPE position
of every token, and the temporal embedding is indexed by the same absolute tubelet time ``time_offset + t'``. The
intended use is: the history clip with ``time_offset=0`` (positions 0..T'_h-1) and the future clip, encoded on its
own, with ``time_offset=T'_h`` (positions T'_h..), i.e. the positions it would have if history and future were one
video. This matters because the released RoPE layout (tiled frequencies) is not a
true rotation, so a common temporal shift is NOT a no-op; the paper defaults (2 history + 4 future tubelets, 12
frames) stay inside the 0..7 temporal range of V-JEPA 2's 16-frame pre-training.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple

import torch
from torch import nn

from navsim_wajepa.model.encoder import VJEPA2Encoder
from navsim_wajepa.vehicle import MODEL_CAMERA_ORDER

# V-JEPA 2 pre-processing: scale to [0, 1], then ImageNet normalisation.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class MultiViewEncoder(nn.Module):
    """Encode ``clips`` [B, C, T, 3, H, W] camera by camera with one shared VJEPA2Encoder.

    num_cameras: C, the number of views (and rows of the camera embedding).
    max_time_tokens: rows of the temporal embedding, i.e. the largest absolute tubelet time + 1 that can be
        embedded (paper default 2 history + 4 future tubelets = 6; default 8 leaves room).
    """

    def __init__(
        self,
        backbone: VJEPA2Encoder,
        num_cameras: int = len(MODEL_CAMERA_ORDER),
        max_time_tokens: int = 8,
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
    ):
        super().__init__()
        if len(mean) != backbone.in_chans or len(std) != backbone.in_chans:
            raise ValueError(f"mean/std: expected {backbone.in_chans} values each, got {len(mean)} and {len(std)}")
        self.backbone = backbone
        self.num_cameras = num_cameras
        self.max_time_tokens = max_time_tokens
        self.embed_dim = backbone.embed_dim
        self.camera_embed = nn.Parameter(torch.zeros(num_cameras, backbone.embed_dim))
        self.time_embed = nn.Parameter(torch.zeros(max_time_tokens, backbone.embed_dim))
        # Non-persistent: constants of the pre-processing, not weights.
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(-1, 1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(-1, 1, 1, 1), persistent=False)

    def _check_clips(self, clips: torch.Tensor, encoder: VJEPA2Encoder) -> Tuple[int, int, int]:
        """Checks the clip layout; returns the encoder's token grid (T', H', W') of one camera."""
        if clips.dim() != 6:
            raise ValueError(f"clips: expected [B, C, T, 3, H, W] (6 dims), got shape {tuple(clips.shape)}")
        _, cameras, frames, channels, height, width = clips.shape
        if cameras != self.num_cameras:
            raise ValueError(f"clips: expected {self.num_cameras} cameras in dim 1, got {cameras}")
        if channels != encoder.in_chans:
            raise ValueError(f"clips: expected {encoder.in_chans} colour channels in dim 3, got {channels}")
        return encoder.token_grid(frames, height, width)  # raises on odd T, H / W not multiples of the patch

    def normalise(self, clips: torch.Tensor) -> torch.Tensor:
        """Video [..., 3, T, H, W], uint8 in [0, 255] or float in [0, 1] -> float32 (x - mean) / std with x in
        [0, 1], computed on the video's device."""
        if clips.dtype == torch.uint8:
            video = clips.to(torch.float32).div_(255.0)
        elif clips.is_floating_point():
            video = clips.to(torch.float32)
        else:
            raise TypeError(f"clips: expected uint8 or float pixels, got {clips.dtype}")
        mean = self.mean.to(video.device)
        std = self.std.to(video.device)
        return (video - mean) / std

    def forward(
        self,
        clips: torch.Tensor,
        keep: Optional[torch.Tensor] = None,
        time_offset: int = 0,
        backbone: Optional[VJEPA2Encoder] = None,
        add_embeddings: bool = True,
    ) -> torch.Tensor:
        """[B, C, T, 3, H, W] -> [B, C, T', H', W', D], or [B, C, K, D] with ``keep``.

        keep: optional int64 [B, C, K] indices into each camera's flattened (t', h', w') grid; only those tokens are
            encoded (per camera, see VJEPA2Encoder.forward).
        time_offset: absolute tubelet time of this clip's first tubelet (RoPE and temporal embedding).
        backbone: encoder to use instead of ``self.backbone`` (e.g. the EMA target copy), same pre-processing.
        add_embeddings: add the learned camera / temporal embeddings (False: raw encoder features).
        """
        encoder = self.backbone if backbone is None else backbone
        if encoder.embed_dim != self.embed_dim:
            raise ValueError(f"backbone: embed_dim {encoder.embed_dim} differs from this wrapper's {self.embed_dim}")
        grid = self._check_clips(clips, encoder)
        batch, cameras, frames, channels, height, width = clips.shape
        if add_embeddings and (time_offset < 0 or time_offset + grid[0] > self.max_time_tokens):
            raise ValueError(
                f"time_offset={time_offset} with {grid[0]} tubelets needs temporal embeddings up to "
                f"{time_offset + grid[0]}, but max_time_tokens={self.max_time_tokens}"
            )

        # One batch of B*C single-camera videos [B*C, 3, T, H, W] (reshape copies the pixels once into the
        # contiguous layout the Conv3d wants; the normalised float video then inherits it).
        video = self.normalise(clips.transpose(2, 3).reshape(batch * cameras, channels, frames, height, width))
        if keep is not None:
            if keep.dim() != 3 or tuple(keep.shape[:2]) != (batch, cameras):
                raise ValueError(
                    f"keep: expected int64 [B={batch}, C={cameras}, K] per-camera token indices, "
                    f"got {keep.dtype} {tuple(keep.shape)}"
                )
            tokens = encoder(video, keep=keep.reshape(batch * cameras, -1), time_offset=time_offset)
            tokens = tokens.view(batch, cameras, keep.shape[2], -1)
            if add_embeddings:
                tubelet_time = time_offset + keep.to(tokens.device) // (grid[1] * grid[2])  # [B, C, K]
                tokens = tokens + self.camera_embed[None, :, None, :] + self.time_embed[tubelet_time]
            return tokens

        tokens = encoder(video, time_offset=time_offset).view(batch, cameras, *grid, -1)
        if add_embeddings:
            time_rows = self.time_embed[time_offset : time_offset + grid[0]]
            tokens = tokens + self.camera_embed[None, :, None, None, None, :] + time_rows[None, None, :, None, None, :]
        return tokens
