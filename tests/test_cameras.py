from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from PIL import Image, ImageDraw, ImageFilter

from navsim_wajepa.data import cameras
from navsim_wajepa.data.cameras import (
    CAMERA_ORDER,
    FAST_DECODE_MEAN_ABS_BOUND,
    FAST_DECODE_P999_ABS_BOUND,
    CameraImageError,
    aspect_crop_box,
    decode_jpeg_payload,
    decode_jpeg_to_size,
    encode_jpeg_payload,
    load_camera_image,
    preprocess_image,
    reference_preprocess_jpeg,
    stack_camera_frames,
    stack_cameras,
)
from navsim_wajepa.devkit import Camera, Cameras


def _camera_like_jpeg(seed: int, width: int = 1920, height: int = 1080, quality: int = 90) -> bytes:
    """A full-size JPEG with sky/road gradients, sharp shapes, lane-like lines and sensor noise."""
    rng = np.random.default_rng(seed)
    rows = np.linspace(0.0, 1.0, height, dtype=np.float32)[:, None, None]
    cols = np.linspace(0.0, 1.0, width, dtype=np.float32)[None, :, None]
    sky = np.array([120, 160, 230], np.float32) + rows * np.array([80, 40, -60], np.float32) + 0 * cols
    road = np.array([90, 90, 95], np.float32) + 30 * cols + 0 * rows
    array = np.where(rows > 0.55, road, sky)
    image = Image.fromarray(np.clip(array, 0, 255).astype(np.uint8))
    draw = ImageDraw.Draw(image)
    for _ in range(30):
        x0, y0 = int(rng.integers(0, width)), int(rng.integers(0, height))
        box = [x0, y0, x0 + int(rng.integers(20, 300)), y0 + int(rng.integers(20, 300))]
        colour = tuple(int(c) for c in rng.integers(0, 255, 3))
        (draw.rectangle if rng.random() < 0.5 else draw.ellipse)(box, fill=colour)
    for _ in range(8):
        start, end = tuple(int(v) for v in rng.integers(0, width, 2)), tuple(int(v) for v in rng.integers(0, height, 2))
        draw.line([start, end], fill=(255, 255, 255), width=int(rng.integers(2, 12)))
    image = image.filter(ImageFilter.GaussianBlur(1.0))
    noisy = np.asarray(image).astype(np.int16) + rng.normal(0, 2.5, (height, width, 3)).astype(np.int16)
    buffer = io.BytesIO()
    Image.fromarray(np.clip(noisy, 0, 255).astype(np.uint8)).save(buffer, format="JPEG", quality=quality)
    return buffer.getvalue()


@pytest.fixture(scope="module")
def full_size_jpegs():
    return [_camera_like_jpeg(seed) for seed in range(2)]


def _flat(height, width, colour):
    return np.broadcast_to(np.array(colour, np.uint8), (height, width, 3)).copy()


def test_camera_order_is_left_front_right_rear():
    assert CAMERA_ORDER == ("cam_l0", "cam_f0", "cam_r0", "cam_b0")


def test_crop_box_keeps_full_width_of_tall_images_and_full_height_of_wide_ones():
    assert aspect_crop_box(1080, 1920, 256, 512) == (60, 0, 1020, 1920)
    assert aspect_crop_box(1000, 1000, 256, 512) == (250, 0, 750, 1000)
    assert aspect_crop_box(100, 300, 256, 512) == (0, 50, 100, 250)
    assert aspect_crop_box(37, 64, 16, 32) == (2, 0, 34, 64)  # odd surplus row goes to the bottom
    assert aspect_crop_box(256, 512, 256, 512) == (0, 0, 256, 512)
    assert aspect_crop_box(1080, 1920, 1080, 1920) == (0, 0, 1080, 1920)


def test_preprocess_drops_the_rows_above_and_below_the_1_to_2_crop():
    image = _flat(1080, 1920, (0, 200, 0))
    image[:60] = (255, 0, 0)
    image[-60:] = (0, 0, 255)
    out = preprocess_image(image)
    assert out.shape == (3, 256, 512) and out.dtype == torch.uint8 and out.is_contiguous()
    assert int(out[0].max()) <= 2 and int(out[2].max()) <= 2 and int(out[1].min()) >= 198


def test_preprocess_drops_the_columns_beside_the_crop_of_wide_images():
    image = _flat(100, 400, (0, 200, 0))
    image[:, :100] = (255, 0, 0)
    image[:, 300:] = (0, 0, 255)
    out = preprocess_image(image, size=(32, 64))
    assert out.shape == (3, 32, 64)
    assert int(out[0].max()) <= 2 and int(out[2].max()) <= 2


@pytest.mark.parametrize("shape", [(1080, 1920), (300, 300), (90, 400), (10, 10)])
def test_preprocess_gives_the_target_shape_for_any_input_resolution(shape):
    rng = np.random.default_rng(0)
    out = preprocess_image(rng.integers(0, 255, shape + (3,), dtype=np.uint8), size=(64, 128))
    assert out.shape == (3, 64, 128) and out.dtype == torch.uint8


def test_torch_and_pil_resize_agree(monkeypatch):
    rng = np.random.default_rng(1)
    image = np.asarray(Image.fromarray(rng.integers(0, 255, (270, 480, 3), dtype=np.uint8)).filter(ImageFilter.GaussianBlur(2)))
    with_torch = preprocess_image(image, size=(64, 128)).int()
    monkeypatch.setattr(cameras, "_TORCH_UINT8_ANTIALIAS", False)
    with_pil = preprocess_image(image, size=(64, 128)).int()
    assert with_pil.shape == with_torch.shape
    assert (with_pil - with_torch).abs().float().mean() < 0.5


def test_bad_arrays_are_errors_naming_the_input():
    with pytest.raises(CameraImageError, match="front.*uint8.*float32"):
        preprocess_image(np.zeros((10, 20, 3), np.float32), name="front")
    assert preprocess_image(np.zeros((10, 20), np.uint8), (8, 16), name="front").shape == (3, 8, 16)  # greyscale: converted
    with pytest.raises(CameraImageError, match="front.*\\(H, W, 3\\)"):
        preprocess_image(np.zeros((10, 20, 2), np.uint8), name="front")
    with pytest.raises(CameraImageError, match="front.*\\(H, W, 3\\)"):
        preprocess_image(np.zeros((3, 10, 20), np.uint8), name="front")
    with pytest.raises(ValueError, match="height, width"):
        preprocess_image(np.zeros((10, 20, 3), np.uint8), size=(0, 4))


def _cameras(height=90, width=160, missing=(), dtype=np.uint8):
    names = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")
    fields = {}
    for index, name in enumerate(names):
        image = None if name in missing else _flat(height, width, (10 + 30 * index, 5, 5)).astype(dtype)
        fields[name] = Camera(image=image)
    return Cameras(**fields)


def test_stack_cameras_orders_views_left_front_right_rear():
    stacked = stack_cameras(_cameras(), size=(16, 32))
    assert stacked.shape == (4, 3, 16, 32) and stacked.dtype == torch.uint8
    # red channel encodes the NAVSIM field index: f0=0, l0=1, r0=4, b0=7
    assert [int(stacked[v, 0, 8, 16]) for v in range(4)] == [40, 10, 130, 220]
    subset = stack_cameras(_cameras(), camera_names=("cam_b0", "cam_f0"), size=(16, 32))
    assert [int(subset[v, 0, 8, 16]) for v in range(2)] == [220, 10]


def test_stack_camera_frames_is_camera_major_then_time():
    frames = [_cameras(), _cameras(), _cameras()]
    frames[1].cam_r0.image[:] = 77
    clip = stack_camera_frames(frames, size=(16, 32))
    assert clip.shape == (4, 3, 3, 16, 32)
    assert int(clip[2, 1, 0, 8, 8]) == 77 and int(clip[2, 0, 0, 8, 8]) == 130


def test_missing_or_bad_camera_image_is_an_error_naming_the_camera():
    with pytest.raises(CameraImageError, match="cam_b0 has no image"):
        stack_cameras(_cameras(missing=("cam_b0",)))
    with pytest.raises(CameraImageError, match="frame 1: camera cam_r0 has no image"):
        stack_camera_frames([_cameras(), _cameras(missing=("cam_r0",))])
    with pytest.raises(CameraImageError, match="camera cam_l0 image.*uint8.*float64"):
        stack_cameras(_cameras(dtype=np.float64))
    with pytest.raises(CameraImageError, match="unknown camera 'cam_x1'"):
        stack_cameras(_cameras(), camera_names=("cam_x1",))


def test_fast_jpeg_path_matches_full_decode_within_the_documented_bound(full_size_jpegs):
    for data in full_size_jpegs:
        fast = decode_jpeg_to_size(data)
        reference = reference_preprocess_jpeg(data)
        assert fast.shape == reference.shape == (3, 256, 512) and fast.dtype == reference.dtype == torch.uint8
        diff = (fast.int() - reference.int()).abs().float()
        assert diff.mean() <= FAST_DECODE_MEAN_ABS_BOUND
        assert torch.quantile(diff.flatten(), 0.999) <= FAST_DECODE_P999_ABS_BOUND


def test_fast_jpeg_path_without_simplejpeg_uses_pil_draft_within_the_bound(full_size_jpegs, monkeypatch):
    with_simplejpeg = decode_jpeg_to_size(full_size_jpegs[0], size=(128, 256))
    monkeypatch.setattr(cameras, "simplejpeg", None)
    with_pil = decode_jpeg_to_size(full_size_jpegs[0], size=(128, 256))
    reference = reference_preprocess_jpeg(full_size_jpegs[0], size=(128, 256))
    assert with_pil.shape == (3, 128, 256)
    assert (with_pil.int() - reference.int()).abs().float().mean() <= FAST_DECODE_MEAN_ABS_BOUND
    assert (with_pil.int() - with_simplejpeg.int()).abs().float().mean() <= 0.5


def test_load_camera_image_takes_the_jpeg_path_for_jpegs_and_the_array_path_otherwise(tmp_path, full_size_jpegs):
    jpeg_path = tmp_path / "front.jpg"
    jpeg_path.write_bytes(full_size_jpegs[0])
    assert torch.equal(load_camera_image(jpeg_path, (64, 128)), decode_jpeg_to_size(full_size_jpegs[0], (64, 128)))
    array = np.array(Image.open(io.BytesIO(full_size_jpegs[1])))[:540:2, ::2]
    png_path = tmp_path / "front.png"
    Image.fromarray(array).save(png_path)
    assert torch.equal(load_camera_image(png_path, (64, 128)), preprocess_image(array, (64, 128)))
    with pytest.raises(FileNotFoundError, match="missing.jpg"):
        load_camera_image(tmp_path / "missing.jpg")


def test_corrupt_jpeg_is_an_error_naming_the_file(tmp_path, full_size_jpegs, monkeypatch):
    path = tmp_path / "CAM_F0" / "abc.jpg"
    path.parent.mkdir()
    path.write_bytes(full_size_jpegs[0][: len(full_size_jpegs[0]) // 3])
    with pytest.raises(CameraImageError, match="corrupt.*CAM_F0/abc.jpg"):
        load_camera_image(path)
    path.write_bytes(b"\xff\xd8\xff" + b"\x00" * 100)
    with pytest.raises(CameraImageError, match="CAM_F0/abc.jpg"):
        load_camera_image(path)
    monkeypatch.setattr(cameras, "simplejpeg", None)
    with pytest.raises(CameraImageError, match="CAM_F0/abc.jpg"):
        load_camera_image(path)


def _smooth_images(shape, seed=0):
    rng = np.random.default_rng(seed)
    small = torch.from_numpy(rng.integers(0, 255, shape[:-2] + (shape[-2] // 8, shape[-1] // 8), dtype=np.uint8))
    return torch.nn.functional.interpolate(
        small.reshape(-1, 3, shape[-2] // 8, shape[-1] // 8).float(), size=shape[-2:], mode="bilinear", align_corners=False
    ).round().to(torch.uint8).reshape(shape)


def test_jpeg_payload_round_trip_is_within_jpeg_tolerance():
    images = _smooth_images((2, 4, 3, 32, 64))
    payload, lengths = encode_jpeg_payload(images, quality=90)
    assert payload.dtype == torch.uint8 and payload.shape == (2, 4, 32 * 64)
    assert lengths.shape == (2, 4) and lengths.dtype == torch.int64
    assert int(lengths.min()) > 0 and torch.all(payload[0, 0, int(lengths[0, 0]):] == 0)
    decoded = decode_jpeg_payload(payload, lengths)
    assert decoded.shape == images.shape and decoded.dtype == torch.uint8
    assert (decoded.int() - images.int()).abs().float().mean() < 3.0
    sized, sized_lengths = encode_jpeg_payload(images[0, 0], max_bytes=4000)
    assert sized.shape == (4000,) and sized_lengths.shape == ()
    assert decode_jpeg_payload(sized, sized_lengths).shape == (3, 32, 64)


def test_jpeg_payload_without_simplejpeg_round_trips_through_pil(monkeypatch):
    images = _smooth_images((3, 3, 32, 64), seed=2)
    monkeypatch.setattr(cameras, "simplejpeg", None)
    payload, lengths = encode_jpeg_payload(images)
    decoded = decode_jpeg_payload(payload, lengths)
    assert decoded.shape == images.shape
    assert (decoded.int() - images.int()).abs().float().mean() < 3.0


def test_jpeg_payload_that_does_not_fit_is_an_error_naming_image_and_size():
    images = _smooth_images((2, 3, 3, 32, 64))
    _, lengths = encode_jpeg_payload(images)
    with pytest.raises(ValueError, match=r"image \(0, 0\) needs \d+ bytes.*max_bytes=100"):
        encode_jpeg_payload(images, max_bytes=100)
    needed = int(lengths.max())
    payload, _ = encode_jpeg_payload(images, max_bytes=needed)  # exactly enough is fine
    assert payload.shape[-1] == needed


def test_decode_jpeg_payload_rejects_bad_lengths_and_shapes():
    payload, lengths = encode_jpeg_payload(_smooth_images((2, 3, 32, 64)))
    with pytest.raises(ValueError, match="outside 1.."):
        decode_jpeg_payload(payload, torch.tensor([0, int(lengths[1])]))
    with pytest.raises(ValueError, match="lengths shape"):
        decode_jpeg_payload(payload, lengths[:1])
    with pytest.raises(CameraImageError, match="payload image 1"):
        decode_jpeg_payload(payload, torch.tensor([int(lengths[0]), 50]))


def test_greyscale_and_cmyk_jpegs_are_treated_alike_by_stage1_and_the_stage2_builders(tmp_path):
    """Stage 1 decodes the file; Stage 2's builders get NAVSIM's np.array(Image.open(path))."""
    from PIL import Image

    from navsim_wajepa.data.cameras import FOUR_CHANNEL_MESSAGE, load_camera_image, preprocess_image

    yy, xx = np.mgrid[0:72, 0:128]
    rgb = np.stack([xx * 2, yy * 3, (xx + yy)], axis=-1).clip(0, 255).astype(np.uint8)  # smooth: JPEG-friendly
    grey_path, cmyk_path = tmp_path / "grey.jpg", tmp_path / "cmyk.jpg"
    Image.fromarray(rgb).convert("L").save(grey_path, quality=95)
    Image.fromarray(rgb).convert("CMYK").save(cmyk_path, quality=95)
    stage1 = load_camera_image(grey_path, (32, 64)).float()
    stage2 = preprocess_image(np.array(Image.open(grey_path)), (32, 64), name=str(grey_path)).float()
    assert stage1.shape == stage2.shape == (3, 32, 64)
    assert (stage1 - stage2).abs().mean() < 2.0  # the same picture, within JPEG DCT-scaling tolerance
    assert torch.equal(stage2[0], stage2[1]) and torch.equal(stage2[1], stage2[2])
    messages = []
    for read in (lambda: load_camera_image(cmyk_path, (32, 64)),
                 lambda: preprocess_image(np.array(Image.open(cmyk_path)), (32, 64), name=str(cmyk_path))):
        with pytest.raises(CameraImageError) as error:
            read()
        messages.append(str(error.value))
    assert messages[0] == messages[1] == f"{cmyk_path} {FOUR_CHANNEL_MESSAGE}"
