"""Camera images -> uint8 model tensors: aspect crop, resize, multi-view stacking, JPEG payloads.

Everything returns ``torch.uint8`` in channel-first RGB; normalisation to the encoder's mean/std
happens on the device inside the model, never here.

Crop rule (``aspect_crop_box``): the crop has the aspect ratio of the target size (1:2 H:W for
the default 256x512) and is as large as possible, centred:
- image taller than the target aspect (e.g. 1920x1080, H/W = 0.5625 > 0.5): keep the full width,
  drop rows symmetrically (1080 -> 960 rows: 60 at the top, 60 at the bottom);
- image wider than the target aspect: keep the full height, drop columns symmetrically;
- an odd surplus puts the extra row/column at the bottom/right.
Then resize to the target with antialiased bilinear filtering.

Two paths give the same shape, dtype and view order:
- array path (``preprocess_image``): an already-decoded HxWx3 uint8 array (NAVSIM's
  ``Camera.image``, or any non-JPEG file);
- JPEG path (``decode_jpeg_to_size``, ``load_camera_image``): libjpeg-turbo decodes straight to the
  smallest DCT scale (n/8) whose crop still covers the target (1920x1080 -> 960x540 for 256x512),
  via ``simplejpeg`` (fallback: PIL ``Image.draft``), then crop + resize. This skips most of the
  IDCT, colour conversion and resize work of a full decode. Measured (scripts/bench_cameras.py, 1 core,
  1920x1080 -> 256x512, interleaved medians): 4.7-6.1 ms/image vs 16.6-22.7 ms for the NAVSIM-style path
  (full PIL decode, crop, PIL resize) on 224 kB files, i.e. 3.5-3.7x; 4.3x on 134 kB files, 2.9x on 378 kB
  files. Huffman decoding, which no DCT scale skips, is about half of our time (a 1/8-scale decode of
  the same files takes 51-56% of it) and grows with the file size; the rest is the 1/2-scale IDCT and
  colour conversion (~1 ms) and the resize (~1 ms), neither of which a covering decode can drop.
  Measured difference to the full-decode reference (``reference_preprocess_jpeg``: full decode ->
  array path) on synthetic 1920x1080 quality-90 JPEGs (gradients, shapes, lines, noise) resized
  to 256x512: mean |diff| 0.18-0.44 grey levels, 99.9th percentile 6, max 16 (on sharp edges:
  the scaled IDCT is a slightly different low-pass than antialiased bilinear). The bounds the
  tests assert: ``FAST_DECODE_MEAN_ABS_BOUND = 1.0`` and ``FAST_DECODE_P999_ABS_BOUND = 10``.

Resize (measured on 1 core): torch ``interpolate(uint8, bilinear, antialias=True)`` on the
channels-last view costs about 0.9 ms for 960x480 -> 512x256 and 1.5 ms from 1920x960, PIL
BILINEAR 2.8 ms / 8 ms, float torch 55 ms; the two uint8 filters differ by < 0.01 levels on average.
Torch's uint8 path is used where this torch has it, PIL otherwise.

JPEG cache payload (``encode_jpeg_payload`` / ``decode_jpeg_payload``): fixed-length uint8 byte
rows + lengths, so cached samples keep one shape for the default collate and decode on the GPU
with ``torchvision.io.decode_jpeg`` when available.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from ..devkit.constants import MODEL_CAMERA_ORDER
from ..fileio import CameraImageError, encode_jpeg

try:
    import simplejpeg
except ImportError:  # PIL fallbacks below
    simplejpeg = None

__all__ = [
    "CAMERA_ORDER",
    "DEFAULT_IMAGE_SIZE",
    "FAST_DECODE_MEAN_ABS_BOUND",
    "FAST_DECODE_P999_ABS_BOUND",
    "CameraImageError",
    "aspect_crop_box",
    "preprocess_image",
    "is_jpeg",
    "decode_jpeg_to_size",
    "reference_preprocess_jpeg",
    "load_camera_image",
    "stack_cameras",
    "stack_camera_frames",
    "default_jpeg_max_bytes",
    "encode_jpeg_payload",
    "decode_jpeg_payload",
]

# Model view order: left, front, right, rear (the paper's camera order).
CAMERA_ORDER: Tuple[str, ...] = MODEL_CAMERA_ORDER
DEFAULT_IMAGE_SIZE: Tuple[int, int] = (256, 512)  # (height, width)

# Fast (DCT-scaled) vs full-decode JPEG path, 8-bit levels; see module docstring for measurements.
FAST_DECODE_MEAN_ABS_BOUND = 1.0
FAST_DECODE_P999_ABS_BOUND = 10

ImageSize = Tuple[int, int]
PathLike = Union[str, Path]


# Every reader says the same about 4-channel images (a CMYK JPEG or an RGBA file): Stage 1's JPEG
# decoder, its array path, and the Stage-2 builders fed by NAVSIM's np.array(Image.open(path)).
# Greyscale images are converted (the channel repeated) on every path.
FOUR_CHANNEL_MESSAGE = ("has 4 channels (a CMYK JPEG or an RGBA image); WA-JEPA reads RGB camera images: convert the "
                        "file to RGB, e.g. PIL's Image.open(path).convert('RGB').save(path)")


def _check_size(size: Sequence[int]) -> ImageSize:
    if len(size) != 2 or int(size[0]) < 1 or int(size[1]) < 1:
        raise ValueError(f"image size must be (height, width) with both >= 1, got {tuple(size)}")
    return int(size[0]), int(size[1])


def aspect_crop_box(height: int, width: int, target_height: int, target_width: int) -> Tuple[int, int, int, int]:
    """Centred crop (top, left, bottom, right) of an HxW image to the target's aspect ratio.

    Taller than the target aspect: full width, rows cropped symmetrically; wider: full height,
    columns cropped symmetrically; the odd pixel goes to the bottom/right.
    """
    if height < 1 or width < 1:
        raise ValueError(f"image must be at least 1x1, got {height}x{width}")
    if height * target_width > width * target_height:  # too tall
        crop_height = max(1, min(height, int(round(width * target_height / target_width))))
        top = (height - crop_height) // 2
        return top, 0, top + crop_height, width
    if height * target_width < width * target_height:  # too wide
        crop_width = max(1, min(width, int(round(height * target_width / target_height))))
        left = (width - crop_width) // 2
        return 0, left, height, left + crop_width
    return 0, 0, height, width


_TORCH_UINT8_ANTIALIAS: Optional[bool] = None


def _torch_has_uint8_antialias() -> bool:
    """Whether this torch resizes uint8 with antialias (fast CPU kernel; torch >= 2.1)."""
    global _TORCH_UINT8_ANTIALIAS
    if _TORCH_UINT8_ANTIALIAS is None:
        try:
            probe = torch.zeros(1, 3, 8, 8, dtype=torch.uint8)
            F.interpolate(probe, size=(4, 4), mode="bilinear", antialias=True, align_corners=False)
            _TORCH_UINT8_ANTIALIAS = True
        except (RuntimeError, NotImplementedError):
            _TORCH_UINT8_ANTIALIAS = False
    return _TORCH_UINT8_ANTIALIAS


def _crop_resize_hwc(image: np.ndarray, box: Tuple[int, int, int, int], size: ImageSize) -> torch.Tensor:
    """Crop an HxWx3 uint8 array to ``box`` and resize to ``size`` -> contiguous uint8 [3, H, W]."""
    top, left, bottom, right = box
    height, width = size
    if _torch_has_uint8_antialias():
        with warnings.catch_warnings():
            # Read-only arrays (e.g. from np.frombuffer) are only read here.
            warnings.simplefilter("ignore", UserWarning)
            view = torch.from_numpy(image)
        view = view.permute(2, 0, 1)[None, :, top:bottom, left:right]  # channels-last view, no copy
        if view.shape[-2:] != (height, width):
            view = F.interpolate(view, size=(height, width), mode="bilinear", antialias=True, align_corners=False)
        return view[0].contiguous()
    pil_image = Image.fromarray(np.ascontiguousarray(image))
    if (bottom - top, right - left) != (height, width) or (top, left) != (0, 0):
        pil_image = pil_image.resize((width, height), Image.BILINEAR, box=(left, top, right, bottom))
    return torch.from_numpy(np.array(pil_image)).permute(2, 0, 1).contiguous()


def _as_hwc_uint8(image: Any, name: str) -> np.ndarray:
    if isinstance(image, torch.Tensor):
        image = image.detach().cpu().numpy()
    if not isinstance(image, np.ndarray):
        raise CameraImageError(f"{name}: expected an HxWx3 uint8 numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise CameraImageError(f"{name}: expected dtype uint8, got {image.dtype} (shape {image.shape})")
    if image.ndim == 3 and image.shape[2] == 4:
        raise CameraImageError(f"{name} {FOUR_CHANNEL_MESSAGE}")
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):  # greyscale, as the JPEG decoders convert it
        image = np.repeat(image.reshape(image.shape[0], image.shape[1], 1), 3, axis=2)
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
        raise CameraImageError(f"{name}: expected shape (H, W, 3) RGB, got {image.shape}")
    return image


def preprocess_image(image: Any, size: Sequence[int] = DEFAULT_IMAGE_SIZE, name: str = "image") -> torch.Tensor:
    """Array path: HxWx3 uint8 RGB (numpy or torch) -> aspect crop -> resize -> uint8 [3, H, W]."""
    height, width = _check_size(size)
    array = _as_hwc_uint8(image, name)
    box = aspect_crop_box(array.shape[0], array.shape[1], height, width)
    return _crop_resize_hwc(array, box, (height, width))


_STREAM_SIZES: Dict[str, Tuple[int, int]] = {}  # camera folder -> the size of its first frame
_WARNED_SIZES: set = set()


def warn_odd_frame_size(stream: str, height: int, width: int, source: str) -> None:
    """Warn (once per stream and size) when a frame's size differs from the first frame of its stream
    (the camera folder of a log): it is still cropped to the target aspect and resized, but a 200x300
    frame in a 384x216 stream is a different image, not a different resolution of the same view."""
    first = _STREAM_SIZES.setdefault(stream, (height, width))
    if first != (height, width) and (stream, height, width) not in _WARNED_SIZES:
        _WARNED_SIZES.add((stream, height, width))
        warnings.warn(f"camera image {source} is {width}x{height}, the other frames of {stream} are "
                      f"{first[1]}x{first[0]}; it is cropped to the model's aspect and resized like them",
                      stacklevel=3)


def is_jpeg(data: Union[bytes, bytearray, memoryview, np.ndarray]) -> bool:
    """JPEG files start with the SOI marker FF D8 FF."""
    return bytes(data[:3]) == b"\xff\xd8\xff"


def _dct_reduction(height: int, width: int, target_height: int, target_width: int) -> int:
    """Largest power-of-two DCT reduction (8, 4, 2, else 1) whose scaled aspect crop covers the target.

    Only 1/1, 1/2, 1/4, 1/8 are used: libjpeg-turbo has SIMD IDCTs for them. (Other n/8 scales, e.g.
    3/8, were slower here.) The full-resolution crop offset must also be a multiple of the reduction,
    so that the scaled crop is the full-resolution crop on a coarser pixel grid (no half-pixel shift).
    """
    top, left, bottom, right = aspect_crop_box(height, width, target_height, target_width)
    for reduction in (8, 4, 2):
        covers = (bottom - top) // reduction >= target_height and (right - left) // reduction >= target_width
        if covers and top % reduction == 0 and left % reduction == 0:
            return reduction
    return 1


def _scaled_box(box: Tuple[int, int, int, int], reduction: int, decoded_shape: Sequence[int]) -> Tuple[int, int, int, int]:
    top, left, bottom, right = box
    return (
        top // reduction,
        left // reduction,
        min(int(decoded_shape[0]), int(round(bottom / reduction))),
        min(int(decoded_shape[1]), int(round(right / reduction))),
    )


def decode_jpeg_to_size(
    data: Union[bytes, bytearray, memoryview, np.ndarray],
    size: Sequence[int] = DEFAULT_IMAGE_SIZE,
    source: str = "<jpeg bytes>",
) -> torch.Tensor:
    """JPEG path: decode at the smallest covering DCT scale, aspect crop, resize -> uint8 [3, H, W].

    ``source`` names the file in errors; a corrupt or truncated JPEG raises ``CameraImageError``.
    """
    height, width = _check_size(size)
    try:
        if simplejpeg is not None:
            full_height, full_width, colorspace, _ = simplejpeg.decode_jpeg_header(data)
            if source != "<jpeg bytes>":
                warn_odd_frame_size(str(Path(source).parent), full_height, full_width, source)
            if colorspace in ("CMYK", "YCCK"):
                raise CameraImageError(f"{source} {FOUR_CHANNEL_MESSAGE}")
            reduction = _dct_reduction(full_height, full_width, height, width)
            # libjpeg-turbo picks the smallest scale n/8 whose output is >= these sizes: exactly 1/reduction.
            decoded = simplejpeg.decode_jpeg(
                data,
                colorspace="RGB",
                min_height=-(-full_height // reduction),
                min_width=-(-full_width // reduction),
                strict=True,  # recoverable corruption is an error too
            )
        else:
            pil_image = Image.open(io.BytesIO(bytes(data)))
            if pil_image.mode in ("CMYK", "RGBA"):
                raise CameraImageError(f"{source} {FOUR_CHANNEL_MESSAGE}")
            full_width, full_height = pil_image.size
            reduction = _dct_reduction(full_height, full_width, height, width)
            # draft() picks the largest reduction in {1, 2, 4, 8} still >= the requested size.
            pil_image.draft("RGB", (-(-full_width // reduction), -(-full_height // reduction)))
            decoded = np.asarray(pil_image.convert("RGB"))
    except CameraImageError:
        raise
    except (ValueError, OSError, SyntaxError) as error:
        raise CameraImageError(f"corrupt or unreadable JPEG {source}: {error}") from error
    reduction = int(round(full_width / decoded.shape[1]))
    box = _scaled_box(aspect_crop_box(full_height, full_width, height, width), reduction, decoded.shape)
    return _crop_resize_hwc(decoded, box, (height, width))


def _decode_full(data: Union[bytes, bytearray, memoryview, np.ndarray], source: str) -> np.ndarray:
    """Full-resolution RGB decode, as NAVSIM's ``np.array(Image.open(path))``."""
    try:
        pil_image = Image.open(io.BytesIO(bytes(data)))
        if pil_image.mode in ("CMYK", "RGBA"):
            raise CameraImageError(f"{source} {FOUR_CHANNEL_MESSAGE}")
        return np.array(pil_image.convert("RGB") if pil_image.mode != "RGB" else pil_image)
    except CameraImageError:
        raise
    except (ValueError, OSError, SyntaxError) as error:
        raise CameraImageError(f"corrupt or unreadable image {source}: {error}") from error


def reference_preprocess_jpeg(
    data: Union[bytes, bytearray, memoryview, np.ndarray],
    size: Sequence[int] = DEFAULT_IMAGE_SIZE,
    source: str = "<jpeg bytes>",
) -> torch.Tensor:
    """Full PIL decode -> array path: the slow reference the JPEG path is measured against."""
    return preprocess_image(_decode_full(data, source), size, name=source)


def load_camera_image(path: PathLike, size: Sequence[int] = DEFAULT_IMAGE_SIZE) -> torch.Tensor:
    """One image file -> uint8 [3, H, W]: JPEG files take the fast path, others (PNG, ...) the array path.

    Non-RGB files are converted to RGB. A missing file raises FileNotFoundError naming it.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"camera image not found: {path}") from None
    if is_jpeg(data):
        return decode_jpeg_to_size(data, size, source=str(path))
    return preprocess_image(_decode_full(data, str(path)), size, name=str(path))


def _camera_image(cameras: Any, camera_name: str, context: str) -> np.ndarray:
    camera = getattr(cameras, camera_name, None)
    if camera is None:
        raise CameraImageError(f"{context}: unknown camera {camera_name!r}; NAVSIM cameras are cam_f0, cam_l0, "
                               "cam_l1, cam_l2, cam_r0, cam_r1, cam_r2, cam_b0")
    if camera.image is None:
        raise CameraImageError(
            f"{context}: camera {camera_name} has no image; the agent's SensorConfig must load {camera_name} "
            "for this frame index"
        )
    return _as_hwc_uint8(camera.image, f"{context}: camera {camera_name} image")


def stack_cameras(
    cameras: Any,
    camera_names: Sequence[str] = CAMERA_ORDER,
    size: Sequence[int] = DEFAULT_IMAGE_SIZE,
    context: str = "frame",
) -> torch.Tensor:
    """NAVSIM ``Cameras`` (decoded arrays) -> uint8 [C, 3, H, W] in ``camera_names`` order."""
    height, width = _check_size(size)
    out = torch.empty((len(camera_names), 3, height, width), dtype=torch.uint8)
    for view, name in enumerate(camera_names):
        image = _camera_image(cameras, name, context)
        out[view] = _crop_resize_hwc(image, aspect_crop_box(image.shape[0], image.shape[1], height, width), (height, width))
    return out


def stack_camera_frames(
    cameras_per_frame: Sequence[Any],
    camera_names: Sequence[str] = CAMERA_ORDER,
    size: Sequence[int] = DEFAULT_IMAGE_SIZE,
) -> torch.Tensor:
    """A list of ``Cameras`` (one per frame, oldest first) -> uint8 [C, T, 3, H, W]."""
    height, width = _check_size(size)
    if len(cameras_per_frame) == 0:
        raise CameraImageError("stack_camera_frames: got no frames")
    out = torch.empty((len(camera_names), len(cameras_per_frame), 3, height, width), dtype=torch.uint8)
    for frame_index, cameras in enumerate(cameras_per_frame):
        out[:, frame_index] = stack_cameras(cameras, camera_names, (height, width), context=f"frame {frame_index}")
    return out


# ---------------------------------------------------------------------------------------------
# JPEG cache payload
# ---------------------------------------------------------------------------------------------


def default_jpeg_max_bytes(height: int, width: int) -> int:
    """Default payload row length: H*W bytes (a third of the raw RGB size).

    A quality-90 JPEG of a camera image at 256x512 is ~30-60 kB, well under 131 kB; a fixed value
    per image size keeps every cached sample the same shape.
    """
    return int(height) * int(width)


def encode_jpeg_payload(
    images: Any,
    quality: int = 90,
    max_bytes: Optional[int] = None,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """uint8 images [..., 3, H, W] -> (payload uint8 [..., max_bytes], lengths int64 [...]).

    Each image is a 4:2:0 JPEG of the given quality, zero-padded to ``max_bytes`` (default
    ``default_jpeg_max_bytes(H, W)``). An image that does not fit raises ValueError naming its index
    and the size needed; nothing is ever truncated.
    """
    tensor = torch.as_tensor(images)
    if tensor.dtype != torch.uint8 or tensor.ndim < 3 or tensor.shape[-3] != 3:
        raise ValueError(f"encode_jpeg_payload: expected uint8 images [..., 3, H, W], got {tuple(tensor.shape)} {tensor.dtype}")
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"encode_jpeg_payload: quality must be in 1..100, got {quality}")
    height, width = int(tensor.shape[-2]), int(tensor.shape[-1])
    if max_bytes is None:
        max_bytes = default_jpeg_max_bytes(height, width)
    leading_shape = tuple(tensor.shape[:-3])
    flat = tensor.detach().cpu().reshape(-1, 3, height, width)
    payload = torch.zeros((flat.shape[0], int(max_bytes)), dtype=torch.uint8)
    lengths = torch.zeros(flat.shape[0], dtype=torch.int64)
    for index in range(flat.shape[0]):
        encoded = encode_jpeg(np.ascontiguousarray(flat[index].permute(1, 2, 0).numpy()), int(quality))
        if len(encoded) > max_bytes:
            position = tuple(int(i) for i in np.unravel_index(index, leading_shape)) if leading_shape else ()
            raise ValueError(
                f"encode_jpeg_payload: image {position} needs {len(encoded)} bytes at quality {quality}, "
                f"more than max_bytes={max_bytes}; raise max_bytes to at least {len(encoded)} or lower the quality"
            )
        payload[index, : len(encoded)] = torch.frombuffer(bytearray(encoded), dtype=torch.uint8)
        lengths[index] = len(encoded)
    return payload.reshape(leading_shape + (int(max_bytes),)), lengths.reshape(leading_shape)


def _decode_payload_row(row: np.ndarray, index: int) -> np.ndarray:
    try:
        if simplejpeg is not None:
            return simplejpeg.decode_jpeg(row, colorspace="RGB", strict=True)
        return np.array(Image.open(io.BytesIO(row.tobytes())).convert("RGB"))
    except (ValueError, OSError, SyntaxError) as error:
        raise CameraImageError(f"decode_jpeg_payload: payload image {index} is not a valid JPEG: {error}") from error


def decode_jpeg_payload(
    payload: torch.Tensor,
    lengths: torch.Tensor,
    device: Union[str, torch.device] = "cpu",
) -> torch.Tensor:
    """(payload uint8 [..., max_bytes], lengths [...]) -> uint8 images [..., 3, H, W] on ``device``.

    CUDA devices use ``torchvision.io.decode_jpeg`` (nvJPEG) when torchvision imports; otherwise the
    images are decoded on the CPU (simplejpeg, else PIL) and moved.
    """
    payload = torch.as_tensor(payload)
    lengths = torch.as_tensor(lengths)
    if payload.dtype != torch.uint8 or payload.ndim < 1:
        raise ValueError(f"decode_jpeg_payload: payload must be uint8 [..., max_bytes], got {tuple(payload.shape)} {payload.dtype}")
    if tuple(lengths.shape) != tuple(payload.shape[:-1]):
        raise ValueError(
            f"decode_jpeg_payload: lengths shape {tuple(lengths.shape)} must equal payload shape without its last "
            f"dim {tuple(payload.shape[:-1])}"
        )
    leading_shape = tuple(payload.shape[:-1])
    max_bytes = int(payload.shape[-1])
    flat_payload = payload.detach().reshape(-1, max_bytes).cpu()
    flat_lengths = lengths.detach().reshape(-1).cpu().tolist()
    for index, length in enumerate(flat_lengths):
        if not 0 < int(length) <= max_bytes:
            raise ValueError(f"decode_jpeg_payload: length {length} of image {index} is outside 1..{max_bytes}")
    device = torch.device(device)
    if device.type == "cuda" and _torchvision_decode_jpeg() is not None:
        images = _decode_payload_cuda(flat_payload, flat_lengths, device)
    else:
        decoded = [_decode_payload_row(flat_payload[i, : int(n)].numpy(), i) for i, n in enumerate(flat_lengths)]
        shapes = {image.shape for image in decoded}
        if len(shapes) > 1:
            raise CameraImageError(f"decode_jpeg_payload: images of different sizes in one payload: {sorted(shapes)}")
        images = torch.from_numpy(np.stack(decoded)).permute(0, 3, 1, 2).contiguous().to(device)
    return images.reshape(leading_shape + tuple(images.shape[1:]))


def gpu_jpeg_decoder_available() -> bool:
    """Whether ``decode_jpeg_payload`` decodes on a CUDA device (torchvision's nvJPEG ``decode_jpeg``)."""
    return torch.cuda.is_available() and _torchvision_decode_jpeg() is not None


def _torchvision_decode_jpeg() -> Any:
    try:
        from torchvision.io import decode_jpeg
    except ImportError:
        return None
    return decode_jpeg


def _decode_payload_cuda(flat_payload: torch.Tensor, flat_lengths: List[int], device: torch.device) -> torch.Tensor:
    decode_jpeg = _torchvision_decode_jpeg()
    rows = [flat_payload[i, : int(n)].clone() for i, n in enumerate(flat_lengths)]
    try:
        decoded = decode_jpeg(rows, device=device)  # batched nvJPEG (torchvision >= 0.19)
    except TypeError:
        decoded = [decode_jpeg(row, device=device) for row in rows]  # older torchvision: one at a time
    shapes = {tuple(image.shape) for image in decoded}
    if len(shapes) > 1:
        raise CameraImageError(f"decode_jpeg_payload: images of different sizes in one payload: {sorted(shapes)}")
    return torch.stack(decoded)
