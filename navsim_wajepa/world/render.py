"""Fast numpy rendering of the synthetic world through the 8 OpenScene pinhole cameras.

The world is flat (ground plane z = 0) plus axis-aligned-in-yaw boxes (vehicles, pedestrians,
buildings, traffic lights). Rendering one image is:

1. ground: every pixel ray of a camera hits the ground at a point that is fixed in the *ego*
   frame (the rig is rigid), so those points are precomputed once per camera; per frame they
   are moved by the ego pose and looked up in a top-down raster of the world (a mip pyramid,
   level chosen per pixel from its ground footprint, so far texture does not alias);
2. sky above the horizon and distance haze;
3. boxes with the painter's algorithm (far to near), back faces culled, faces clipped at
   the near plane and filled with PIL.

A vehicle box standing on the ground is always hit by a downward ray before the ground, so
drawing boxes over the ground is exact; between boxes the painter's order is approximate.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from PIL import Image, ImageDraw

from navsim_wajepa.world.geometry import cumulative_length

# Camera names in the order of the OpenScene ``cams`` dict.
OPENSCENE_CAMERA_NAMES: Tuple[str, ...] = (
    "CAM_F0", "CAM_L0", "CAM_R0", "CAM_L1", "CAM_R1", "CAM_L2", "CAM_R2", "CAM_B0",
)

# nuPlan-like rig at 1920x1080: one focal length for all cameras, yaw around the roof.
# f0 front, l0/r0 front-left/right, l1/r1 left/right, l2/r2 rear-left/right, b0 back.
NUPLAN_IMAGE_SIZE = (1920, 1080)
NUPLAN_FOCAL_PX = 1545.0
NUPLAN_PRINCIPAL_PX = (960.0, 560.0)
# name -> (yaw [deg, CCW from ego x], position in the ego frame [m], pitch down [deg])
CAMERA_MOUNTS: Dict[str, Tuple[float, Tuple[float, float, float], float]] = {
    "CAM_F0": (0.0, (2.00, 0.00, 1.75), 1.0),
    "CAM_L0": (55.0, (1.90, 0.50, 1.75), 1.0),
    "CAM_R0": (-55.0, (1.90, -0.50, 1.75), 1.0),
    "CAM_L1": (90.0, (1.20, 0.90, 1.75), 1.0),
    "CAM_R1": (-90.0, (1.20, -0.90, 1.75), 1.0),
    "CAM_L2": (130.0, (0.40, 0.80, 1.75), 1.0),
    "CAM_R2": (-130.0, (0.40, -0.80, 1.75), 1.0),
    "CAM_B0": (180.0, (-0.60, 0.00, 1.75), 1.0),
}
# The merged lidar sits on the roof; its frame is parallel to the ego frame.
LIDAR_TO_EGO_TRANSLATION = np.array([1.30, 0.0, 1.95])

# Axes of a camera (x right, y down, z forward) expressed in the ego frame (x fwd, y left, z up).
_CAMERA_AXES_IN_EGO = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclass
class CameraSpec:
    """One pinhole camera: intrinsics K (3x3) and the camera->ego / camera->lidar extrinsics."""

    name: str
    width: int
    height: int
    intrinsic: np.ndarray
    cam_to_ego_rotation: np.ndarray
    cam_to_ego_translation: np.ndarray

    @property
    def cam_to_lidar_rotation(self) -> np.ndarray:
        # the lidar frame is the ego frame translated, so rotations agree
        return self.cam_to_ego_rotation.copy()

    @property
    def cam_to_lidar_translation(self) -> np.ndarray:
        return self.cam_to_ego_translation - LIDAR_TO_EGO_TRANSLATION


def camera_rig(image_size: Tuple[int, int]) -> List[CameraSpec]:
    """The 8 cameras for images of ``image_size = (W, H)``: nuPlan intrinsics scaled to that size."""
    width, height = int(image_size[0]), int(image_size[1])
    if width < 8 or height < 8:
        raise ValueError(f"image_size must be at least 8x8 pixels, got {image_size}")
    sx, sy = width / NUPLAN_IMAGE_SIZE[0], height / NUPLAN_IMAGE_SIZE[1]
    intrinsic = np.array([
        [NUPLAN_FOCAL_PX * sx, 0.0, NUPLAN_PRINCIPAL_PX[0] * sx],
        [0.0, NUPLAN_FOCAL_PX * sy, NUPLAN_PRINCIPAL_PX[1] * sy],
        [0.0, 0.0, 1.0],
    ])
    rig = []
    for name in OPENSCENE_CAMERA_NAMES:
        yaw, position, pitch = CAMERA_MOUNTS[name]
        rotation = _rot_z(np.deg2rad(yaw)) @ _rot_y(np.deg2rad(pitch)) @ _CAMERA_AXES_IN_EGO
        rig.append(CameraSpec(name, width, height, intrinsic.copy(), rotation, np.array(position, dtype=float)))
    return rig


# --------------------------------------------------------------------------------------------
# Top-down world raster
# --------------------------------------------------------------------------------------------

# Surface classes of the raster and their base colour (RGB) and noise amplitudes (grain, patches).
SURFACE_GRASS, SURFACE_ROAD, SURFACE_JUNCTION, SURFACE_SIDEWALK = 0, 1, 2, 3
SURFACE_CARPARK, SURFACE_WHITE, SURFACE_YELLOW, SURFACE_DRIVEWAY = 4, 5, 6, 7
_SURFACE_COLOUR = np.array([
    [88, 118, 64], [72, 72, 76], [66, 66, 70], [168, 162, 150],
    [96, 96, 98], [226, 226, 222], [222, 182, 46], [80, 80, 84],
], dtype=np.int16)
_SURFACE_GRAIN = np.array([16, 9, 9, 10, 8, 6, 6, 9], dtype=np.float32)
_SURFACE_PATCH = np.array([22, 10, 10, 8, 8, 4, 4, 8], dtype=np.float32)
HAZE_COLOUR = np.array([178, 186, 196], dtype=np.float32)


@dataclass
class PaintPolygon:
    surface: int
    coords: np.ndarray  # (N, 2) world xy


@dataclass
class PaintLine:
    surface: int
    coords: np.ndarray  # (N, 2) world xy
    width_m: float
    dash_m: Optional[Tuple[float, float]] = None  # (on, off) lengths, None = solid


class GroundRaster:
    """A top-down RGB picture of the ground with a mip pyramid; pixel (r, c) covers world
    x in [x0 + c*res, x0 + (c+1)*res), y in [y0 + r*res, ...) at level 0."""

    def __init__(self, x0: float, y0: float, resolution: float, levels: List[np.ndarray]):
        self.x0, self.y0, self.resolution, self.levels = float(x0), float(y0), float(resolution), levels
        # each level as one uint32 per texel (RGB + pad): one gather per lookup instead of three
        self.packed = []
        for level in levels:
            rgba = np.zeros(level.shape[:2] + (4,), dtype=np.uint8)
            rgba[..., :3] = level
            self.packed.append(rgba.reshape(-1).view(np.uint32))

    @staticmethod
    def build(
        bounds: Tuple[float, float, float, float],
        items: Sequence[object],
        rng: np.random.Generator,
        resolution: float = 0.1,
        max_pixels: int = 36_000_000,
        num_levels: int = 6,
    ) -> GroundRaster:
        xmin, ymin, xmax, ymax = bounds
        extent_px = (xmax - xmin) * (ymax - ymin) / resolution**2
        if extent_px > max_pixels:  # coarsen rather than run out of memory on huge worlds
            resolution *= float(np.sqrt(extent_px / max_pixels))
        width = int(np.ceil((xmax - xmin) / resolution))
        height = int(np.ceil((ymax - ymin) / resolution))
        labels = Image.new("L", (width, height), SURFACE_GRASS)
        draw = ImageDraw.Draw(labels)

        def to_px(coords: np.ndarray) -> List[Tuple[float, float]]:
            px = (np.asarray(coords, dtype=np.float64) - (xmin, ymin)) / resolution
            return [tuple(p) for p in px]

        for item in items:  # painted in order: later items cover earlier ones
            if isinstance(item, PaintPolygon):
                if len(item.coords) >= 3:
                    draw.polygon(to_px(item.coords), fill=int(item.surface))
                continue
            for piece in _dash_pieces(np.asarray(item.coords, dtype=np.float64), item.dash_m):
                if len(piece) >= 2:
                    draw.line(to_px(piece), fill=int(item.surface), width=max(1, int(round(item.width_m / resolution))))
        label_arr = np.asarray(labels, dtype=np.uint8)

        # low-frequency patches (resampled coarse noise) + per-pixel grain, per surface class
        coarse = rng.standard_normal((max(2, height // 24), max(2, width // 24))).astype(np.float32)
        patches = np.asarray(Image.fromarray(coarse, mode="F").resize((width, height), Image.BILINEAR))
        rgb = np.empty((height, width, 3), dtype=np.uint8)
        chunk = 512
        # per-texel grain from one random 512x512 tile (repeats every 51 m: invisible, much cheaper)
        tile = rng.standard_normal((chunk, chunk), dtype=np.float32)
        grain_rows = np.tile(tile, (1, width // chunk + 1))[:, :width]
        base_colour = _SURFACE_COLOUR.astype(np.float32)
        for r0 in range(0, height, chunk):
            # in place, np.take on the small per-class tables: half the time of fancy indexing
            lab = label_arr[r0:r0 + chunk]
            shade = np.take(_SURFACE_GRAIN, lab)
            shade *= grain_rows[: len(lab)]
            shade += patches[r0:r0 + chunk] * np.take(_SURFACE_PATCH, lab)
            colour = np.take(base_colour, lab, axis=0)
            colour += shade[..., None]
            np.clip(colour, 0, 255, out=colour)
            rgb[r0:r0 + chunk] = colour  # float -> uint8 truncation, as astype(np.uint8)
        levels = [rgb]
        for _ in range(num_levels - 1):
            prev = levels[-1]
            h2, w2 = prev.shape[0] // 2, prev.shape[1] // 2
            if h2 < 2 or w2 < 2:
                break
            # 2x2 box average, rounded: rows summed first (uint16 cannot overflow 4 * 255)
            rows = np.add(prev[0:2 * h2:2, : 2 * w2], prev[1:2 * h2:2, : 2 * w2], dtype=np.uint16)
            quad = rows[:, 0::2] + rows[:, 1::2]
            quad += 2
            quad >>= 2
            levels.append(quad.astype(np.uint8))
        return GroundRaster(xmin, ymin, resolution, levels)


def _dash_pieces(coords: np.ndarray, dash: Optional[Tuple[float, float]]) -> List[np.ndarray]:
    """Cut a polyline into the 'on' pieces of a dash pattern (solid: the polyline itself)."""
    if dash is None or len(coords) < 2:
        return [coords]
    on, off = dash
    s = cumulative_length(coords)
    pieces = []
    start = 0.0
    while start < s[-1]:
        end = min(start + on, s[-1])
        ts = np.concatenate([[start], s[(s > start) & (s < end)], [end]])
        pieces.append(np.stack([np.interp(ts, s, coords[:, 0]), np.interp(ts, s, coords[:, 1])], axis=1))
        start += on + off
    return pieces


# --------------------------------------------------------------------------------------------
# Boxes
# --------------------------------------------------------------------------------------------

BOX_PLAIN, BOX_VEHICLE = 0, 1

# unit-cube corners (x, y, z) in {-0.5, 0.5}; faces as corner indices in CCW order seen from outside
_UNIT_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
_FACES = np.array([
    [4, 6, 7, 5],  # +x front
    [0, 1, 3, 2],  # -x back
    [2, 3, 7, 6],  # +y left
    [0, 4, 5, 1],  # -y right
    [1, 5, 7, 3],  # +z top
])
_FACE_NORMALS = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0]])
_SUN = np.array([0.45, 0.25, 0.86]) / np.linalg.norm([0.45, 0.25, 0.86])


def box_corners(centre: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N, 8, 3) corners of boxes with centre (N, 3) (z = centre height), size (N, 3) = l, w, h and yaw (N,).
    Corner ``4 * ix + 2 * iy + iz`` is at the low (0) or high (1) end of each axis, so two corners share an edge
    exactly when their indices differ in one bit."""
    centre, size, yaw = np.asarray(centre, float), np.asarray(size, float), np.asarray(yaw, float)
    local = _UNIT_CORNERS[None] * size[:, None, :]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = local[..., 0] * c - local[..., 1] * s
    y = local[..., 0] * s + local[..., 1] * c
    return np.stack([x, y, local[..., 2]], axis=-1) + centre[:, None, :]


@dataclass
class BoxSet:
    """Boxes in world coordinates: centre (N, 3) (z = centre height), size (N, 3) = l, w, h,
    yaw (N,), colour (N, 3) uint8, kind (N,) BOX_PLAIN / BOX_VEHICLE."""

    centre: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    colour: np.ndarray
    kind: np.ndarray

    @staticmethod
    def empty() -> BoxSet:
        return BoxSet(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3), np.uint8), np.zeros(0, int))

    @staticmethod
    def concat(sets: Sequence[BoxSet]) -> BoxSet:
        sets = [s for s in sets if len(s.yaw)]
        if not sets:
            return BoxSet.empty()
        return BoxSet(*(np.concatenate([getattr(s, f) for s in sets]) for f in ("centre", "size", "yaw", "colour", "kind")))

    def to_ego(self, ego_pose: Tuple[float, float, float], radius: float) -> BoxSet:
        """The boxes whose centre is less than ``radius`` from the ego position (in the plane),
        in the ego frame of ``ego_pose = (x, y, yaw)``; heights and sizes unchanged."""
        x, y, yaw = ego_pose
        cy, sy = np.cos(yaw), np.sin(yaw)
        rel = self.centre[:, :2] - (x, y)
        near = np.hypot(rel[:, 0], rel[:, 1]) < radius
        local = BoxSet(self.centre[near].copy(), self.size[near], self.yaw[near] - yaw, self.colour[near], self.kind[near])
        r = rel[near]
        local.centre[:, 0] = r[:, 0] * cy + r[:, 1] * sy
        local.centre[:, 1] = -r[:, 0] * sy + r[:, 1] * cy
        return local

    def corners(self) -> np.ndarray:
        """(N, 8, 3) world corners."""
        return box_corners(self.centre, self.size, self.yaw)

    def face_colours(self) -> np.ndarray:
        """(N, 5, 3) float shaded colour per face."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        normals_world = np.empty((len(self.yaw), 5, 3))
        normals_world[:, :, 0] = _FACE_NORMALS[None, :, 0] * c[:, None] - _FACE_NORMALS[None, :, 1] * s[:, None]
        normals_world[:, :, 1] = _FACE_NORMALS[None, :, 0] * s[:, None] + _FACE_NORMALS[None, :, 1] * c[:, None]
        normals_world[:, :, 2] = _FACE_NORMALS[None, :, 2]
        light = 0.55 + 0.45 * np.clip(normals_world @ _SUN, 0.0, 1.0)
        colour = self.colour[:, None, :].astype(np.float64) * light[..., None]
        vehicle = self.kind == BOX_VEHICLE
        # vehicles: lighter front (windscreen/lights), reddish back (tail lights) -> heading is visible
        colour[vehicle, 0] = 0.5 * colour[vehicle, 0] + 0.5 * np.array([215.0, 225.0, 235.0])
        colour[vehicle, 1] = 0.45 * colour[vehicle, 1] + 0.55 * np.array([170.0, 30.0, 30.0])
        return np.clip(colour, 0, 255)


NEAR_PLANE_M = 0.1  # the cameras' near plane: what of a box is nearer than this (or behind the camera) is not drawn


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (K, 3) against z >= near."""
    out = []
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        a_in, b_in = a[2] >= near, b[2] >= near
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


# --------------------------------------------------------------------------------------------
# Renderer
# --------------------------------------------------------------------------------------------


def _texels(packed: np.ndarray, flat_idx: np.ndarray) -> np.ndarray:
    """RGB (M, 3) float32 of packed uint32 texels."""
    return packed.take(flat_idx).view(np.uint8).reshape(-1, 4)[:, :3].astype(np.float32)


@dataclass
class _CameraCache:
    spec: CameraSpec
    ground_idx: List[np.ndarray]  # per mip level: flat pixel indices
    ground_xy: List[np.ndarray]  # per level: (M, 2) ground hit points in the ego frame
    fog: List[np.ndarray]  # per level: (M,) weight of the texture vs haze
    background: np.ndarray  # (H*W, 3) uint8 sky / haze


class WorldRenderer:
    """Renders the 8 cameras for an ego pose; everything that does not depend on the pose is
    precomputed in the constructor."""

    def __init__(self, rig: Sequence[CameraSpec], raster: GroundRaster, max_ground_distance: float = 400.0):
        self.rig = list(rig)
        self.raster = raster
        self._cache = [self._precompute(spec, max_ground_distance) for spec in self.rig]

    def _precompute(self, spec: CameraSpec, max_distance: float) -> _CameraCache:
        h, w = spec.height, spec.width
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        pix = np.stack([u.ravel(), v.ravel(), np.ones(h * w)], axis=0)
        rays = spec.cam_to_ego_rotation @ (np.linalg.inv(spec.intrinsic) @ pix)  # (3, HW) in ego frame
        norm = np.linalg.norm(rays, axis=0)
        down = -rays[2] / norm  # sine of the angle below the horizon
        origin = spec.cam_to_ego_translation
        hits = down > 1e-4
        lam = np.where(hits, origin[2] / np.maximum(-rays[2], 1e-12), np.inf)
        distance = lam * norm
        hits &= distance < max_distance
        ground = origin[:2, None] + rays[:2] * lam  # (2, HW)

        # sky gradient by elevation; haze near the horizon
        elevation = np.clip(-down, -1.0, 1.0)
        t = np.clip(elevation * 3.0, 0.0, 1.0)[:, None]
        sky = (1 - t) * HAZE_COLOUR[None] + t * np.array([[92.0, 142.0, 212.0]])
        background = sky.astype(np.uint8)

        # mip level from the ground footprint of one pixel (geometric mean of its two axes)
        focal = spec.intrinsic[0, 0]
        footprint = distance / focal / np.sqrt(np.maximum(down, 1e-3))
        level = np.clip(np.floor(np.log2(np.maximum(footprint / self.raster.resolution, 1.0))), 0, len(self.raster.levels) - 1)
        fog = np.exp(-distance / 350.0)
        idx_all = np.nonzero(hits)[0]
        ground_idx, ground_xy, fogs = [], [], []
        for lvl in range(len(self.raster.levels)):
            sel = idx_all[level[idx_all] == lvl]
            ground_idx.append(sel)
            ground_xy.append(ground[:, sel].T.copy())
            fogs.append(fog[sel].astype(np.float32))
        return _CameraCache(spec, ground_idx, ground_xy, fogs, background)

    def render(self, ego_pose: Tuple[float, float, float], boxes: BoxSet) -> Dict[str, np.ndarray]:
        """Images (H, W, 3) uint8 RGB for every camera of the rig at ``ego_pose = (x, y, yaw)``."""
        x, y, yaw = ego_pose
        cy, sy = np.cos(yaw), np.sin(yaw)
        local = boxes.to_ego(ego_pose, 250.0)  # boxes in the ego frame, culled beyond 250 m
        corners = local.corners()
        face_colours = local.face_colours()
        images = {}
        for cache in self._cache:
            img = self._render_ground(cache, x, y, cy, sy)
            images[cache.spec.name] = self._draw_boxes(img, cache.spec, local, corners, face_colours)
        return images

    def _render_ground(self, cache: _CameraCache, x: float, y: float, cy: float, sy: float) -> np.ndarray:
        spec = cache.spec
        flat = cache.background.copy()
        raster = self.raster
        for lvl, packed in enumerate(raster.packed):
            idx = cache.ground_idx[lvl]
            if len(idx) == 0:
                continue
            height, width = raster.levels[lvl].shape[:2]
            g = cache.ground_xy[lvl]
            scale = raster.resolution * (2**lvl)
            fx = (x - raster.x0 + g[:, 0] * cy - g[:, 1] * sy) / scale
            fy = (y - raster.y0 + g[:, 0] * sy + g[:, 1] * cy) / scale
            colour = np.empty((len(idx), 3), dtype=np.float32)
            colour[:] = _SURFACE_COLOUR[SURFACE_GRASS]
            if lvl == 0:
                # magnified near field: bilinear between the 4 nearest texels
                fx -= 0.5
                fy -= 0.5
                c0, r0 = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
                inside = (c0 >= 0) & (r0 >= 0) & (c0 + 1 < width) & (r0 + 1 < height)
                flat_idx = r0[inside] * width + c0[inside]
                tx, ty = (fx[inside] - c0[inside])[:, None], (fy[inside] - r0[inside])[:, None]
                top = _texels(packed, flat_idx) * (1 - tx) + _texels(packed, flat_idx + 1) * tx
                bottom = _texels(packed, flat_idx + width) * (1 - tx) + _texels(packed, flat_idx + width + 1) * tx
                colour[inside] = top * (1 - ty) + bottom * ty
            else:
                col, row = fx.astype(np.int64), fy.astype(np.int64)
                inside = (fx >= 0) & (fy >= 0) & (col < width) & (row < height)
                colour[inside] = packed.take(row[inside] * width + col[inside]).view(np.uint8).reshape(-1, 4)[:, :3]
            f = cache.fog[lvl][:, None]
            flat[idx] = (colour * f + HAZE_COLOUR * (1.0 - f)).astype(np.uint8)
        return flat.reshape(spec.height, spec.width, 3)

    @staticmethod
    def _draw_boxes(img: np.ndarray, spec: CameraSpec, boxes: BoxSet, corners: np.ndarray, face_colours: np.ndarray) -> np.ndarray:
        if len(boxes.yaw) == 0:
            return img
        near = NEAR_PLANE_M
        rot, t = spec.cam_to_ego_rotation, spec.cam_to_ego_translation
        cam = (corners - t) @ rot  # (N, 8, 3): R^T (p - t) for each corner
        z = cam[..., 2]
        k = spec.intrinsic
        width, height = spec.width, spec.height
        with np.errstate(divide="ignore", invalid="ignore"):
            u = k[0, 0] * cam[..., 0] / z + k[0, 2]
            v = k[1, 1] * cam[..., 1] / z + k[1, 2]
        in_front = z.min(axis=1) > near
        off_image = in_front & ((u.max(1) < 0) | (u.min(1) >= width) | (v.max(1) < 0) | (v.min(1) >= height))
        faces = cam[:, _FACES]  # (N, 5, 4, 3)
        # back-face culling: keep faces whose outward normal points towards the camera (origin)
        e1, e2 = faces[:, :, 1] - faces[:, :, 0], faces[:, :, 2] - faces[:, :, 0]
        normal = np.stack([e1[..., 1] * e2[..., 2] - e1[..., 2] * e2[..., 1],
                           e1[..., 2] * e2[..., 0] - e1[..., 0] * e2[..., 2],
                           e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]], axis=-1)
        visible = (normal * faces[:, :, 0]).sum(-1) < 0
        keep = (z.max(axis=1) > near) & ~off_image & visible.any(axis=1)
        if not keep.any():
            return img
        pil = Image.fromarray(img)
        draw = ImageDraw.Draw(pil)
        centre_dist = np.linalg.norm(cam.mean(axis=1), axis=1)
        for b in np.nonzero(keep)[0][np.argsort(-centre_dist[keep])]:  # painter's algorithm: far to near
            for f in np.nonzero(visible[b])[0]:
                idx = _FACES[f]
                if in_front[b]:
                    fu, fv = u[b, idx], v[b, idx]
                else:
                    poly = _clip_near(faces[b, f], near)
                    if len(poly) < 3:
                        continue
                    fu = k[0, 0] * poly[:, 0] / poly[:, 2] + k[0, 2]
                    fv = k[1, 1] * poly[:, 1] / poly[:, 2] + k[1, 2]
                if fu.max() < 0 or fv.max() < 0 or fu.min() >= width or fv.min() >= height:
                    continue
                fu = np.clip(fu, -4 * width, 5 * width)
                fv = np.clip(fv, -4 * height, 5 * height)
                draw.polygon(list(zip(fu.tolist(), fv.tolist())), fill=tuple(int(c) for c in face_colours[b, f]))
        return np.asarray(pil)


# --------------------------------------------------------------------------------------------
# Lidar (sparse ray casting against the ground and the boxes), written as nuPlan-readable .pcd
# --------------------------------------------------------------------------------------------


def lidar_rays(num_beams: int = 16, num_azimuths: int = 360) -> np.ndarray:
    """Unit ray directions (R, 3) of a spinning lidar, elevations -25..+5 degrees."""
    elevation = np.deg2rad(np.linspace(-25.0, 5.0, num_beams))
    azimuth = np.linspace(-np.pi, np.pi, num_azimuths, endpoint=False)
    el, az = np.meshgrid(elevation, azimuth, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)


def simulate_lidar(
    ego_pose: Tuple[float, float, float], boxes: BoxSet, rays: np.ndarray, num_beams: int = 16, max_range: float = 70.0
) -> np.ndarray:
    """Points (6, N) float32 = x, y, z, intensity, ring, lidar_id in the lidar frame."""
    origin = LIDAR_TO_EGO_TRANSLATION
    # ground hit (ego frame has its origin on the ground)
    t_hit = np.where(rays[:, 2] < -1e-6, origin[2] / np.maximum(-rays[:, 2], 1e-12), np.inf)
    intensity = np.full(len(rays), 12.0)
    local = boxes.to_ego(ego_pose, max_range + 10.0)
    if len(local.yaw):
        centre = local.centre
        half = local.size / 2.0
        ang = local.yaw
        ca, sa = np.cos(ang)[None], np.sin(ang)[None]
        o = origin[None, None, :] - centre[None]  # (1, M, 3)
        ob = np.stack([o[..., 0] * ca + o[..., 1] * sa, -o[..., 0] * sa + o[..., 1] * ca, o[..., 2]], axis=-1)
        d = rays[:, None, :]
        dz = np.broadcast_to(d[..., 2], (len(rays), len(centre)))
        db = np.stack([d[..., 0] * ca + d[..., 1] * sa, -d[..., 0] * sa + d[..., 1] * ca, dz], axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half[None] - ob) / db
            t2 = (half[None] - ob) / db
        # slab test; fmax/fmin skip the NaN of 0/0 (ray parallel to a slab) like nanmax/nanmin, 5x faster
        near_t, far_t = np.minimum(t1, t2), np.maximum(t1, t2)
        tmin = np.fmax(np.fmax(near_t[..., 0], near_t[..., 1]), near_t[..., 2])
        tmax = np.fmin(np.fmin(far_t[..., 0], far_t[..., 1]), far_t[..., 2])
        hit = (tmax >= np.maximum(tmin, 0.0))
        t_box = np.where(hit, np.maximum(tmin, 0.0), np.inf).min(axis=1)
        closer = t_box < t_hit
        t_hit = np.where(closer, t_box, t_hit)
        intensity = np.where(closer, 40.0, intensity)
    keep = t_hit < max_range
    pts = rays[keep] * t_hit[keep, None]
    ring = (np.arange(len(rays)) // (len(rays) // num_beams))[keep]
    return np.stack([pts[:, 0], pts[:, 1], pts[:, 2], intensity[keep], ring, np.zeros(len(pts))]).astype(np.float32)


def encode_pcd(points: np.ndarray) -> bytes:
    """Binary .pcd with fields x y z intensity ring lidar_info (what nuPlan's LidarPointCloud reads)."""
    n = points.shape[1]
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        "FIELDS x y z intensity ring lidar_info\nSIZE 4 4 4 4 4 4\nTYPE F F F F F F\nCOUNT 1 1 1 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    buf = io.BytesIO()
    buf.write(header.encode("utf8"))
    buf.write(np.ascontiguousarray(points.T, dtype="<f4").tobytes())
    return buf.getvalue()


def decode_pcd(data: bytes) -> np.ndarray:
    """Inverse of :func:`encode_pcd` (6, N) float32; for tests and tools."""
    stream = io.BytesIO(data)
    fields, n = None, 0
    while True:
        line = stream.readline().decode("utf8").strip()
        if line.startswith("FIELDS"):
            fields = line.split()[1:]
        elif line.startswith("POINTS"):
            n = int(line.split()[1])
        elif line.startswith("DATA"):
            break
    if fields is None:
        raise ValueError("pcd header has no FIELDS line")
    arr = np.frombuffer(stream.read(4 * len(fields) * n), dtype="<f4").reshape(n, len(fields))
    return arr.T.copy()
