"""A GIF of one closed-loop episode: the front camera the client saw, beside a bird's-eye view of the ego
(blue), its plan (orange dots), the other agents (grey; pedestrians green) and the log's route (dashed),
one picture per 0.25 s step. A red-light stop, a crash into the stopped truck, or a drive through a red
light can be watched."""

from __future__ import annotations

from pathlib import Path
from typing import List

import numpy as np

BEV_HALF_M = 30.0  # the bird's-eye view spans this far around the ego
PANEL_PX = 240


def _bev(sim, k: int) -> np.ndarray:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon as Patch

    from .world_sim import ego_polygon

    frame = sim.frames[k]
    x, y, yaw = frame.ego[:3]
    fig, ax = plt.subplots(figsize=(PANEL_PX / 80, PANEL_PX / 80), dpi=80)
    ax.set_facecolor("#dcdcdc")
    area = sim.drivable
    for poly in getattr(area, "geoms", [area]):
        ax.fill(*poly.exterior.xy, color="white", lw=0)
        for hole in poly.interiors:
            ax.fill(*hole.xy, color="#dcdcdc", lw=0)
    ax.plot(sim.route_xy[: sim.route_points, 0], sim.route_xy[: sim.route_points, 1], "k--", lw=0.6)
    for i, poly in frame.agents.polygons(sim.sizes):
        colour = "#3a9a4a" if sim.tracks[i].name == "pedestrian" else "#707070"
        ax.add_patch(Patch(np.asarray(poly.exterior.coords), color=colour))
    ax.add_patch(Patch(np.asarray(ego_polygon(x, y, yaw).exterior.coords), color="#d62728" if frame.collision else "#1f5fbf"))
    if frame.plan_xy is not None:
        ax.plot(frame.plan_xy[:, 0], frame.plan_xy[:, 1], "o", color="#ff7f0e", ms=2.5)
    ax.set_xlim(x - BEV_HALF_M, x + BEV_HALF_M)
    ax.set_ylim(y - BEV_HALF_M, y + BEV_HALF_M)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(f"t = {frame.time_s:.2f} s  v = {frame.ego[3]:.1f} m/s", fontsize=6)
    fig.tight_layout(pad=0.2)
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return image


def episode_gif(sim, front_images: List[np.ndarray], path: Path, fps: float = 4.0) -> Path:
    """Write the episode's GIF (front camera | bird's-eye view) atomically to ``path``."""
    from PIL import Image

    if not front_images or len(front_images) < len(sim.frames):
        raise ValueError(f"episode {sim.spec.name}: {len(front_images)} front images for {len(sim.frames)} frames "
                         "(record them with WorldSim.record_front = True)")
    pictures = []
    for k in range(len(sim.frames)):
        front = Image.fromarray(front_images[k])
        front = front.resize((int(front.width * PANEL_PX / front.height), PANEL_PX), Image.BILINEAR)
        bev = Image.fromarray(_bev(sim, k)).resize((PANEL_PX, PANEL_PX), Image.BILINEAR)
        canvas = Image.new("RGB", (front.width + PANEL_PX, PANEL_PX), "white")
        canvas.paste(front, (0, 0))
        canvas.paste(bev, (front.width, 0))
        pictures.append(canvas.convert("P", palette=Image.ADAPTIVE))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    pictures[0].save(partial, format="GIF", save_all=True, append_images=pictures[1:], duration=int(1000 / fps), loop=0)
    partial.replace(path)
    return path


__all__ = ["episode_gif"]
