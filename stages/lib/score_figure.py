"""The score stage's qualitative figure: simulated tractor and trailer footprints over the scene."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon as Patch  # noqa: E402

from stages.lib.catalog import trajectory_style  # noqa: E402
from truckvla.scoring.scene import ScoringScene  # noqa: E402
from truckvla.scoring.windows import LOGGED  # noqa: E402
from truckvla.world.vehicles import box_corners, footprint_boxes  # noqa: E402

EVERY = 10  # footprints drawn once a second
VIEW_BEHIND, VIEW_AHEAD, VIEW_SIDE = 30.0, 200.0, 16.0  # metres around the window's start


def pick(candidates: list[tuple], n: int) -> list[tuple]:
    """n windows of different scenarios, the families taking turns, preferring windows where a drawn
    method violates something."""
    def violated(c):
        return any(c[2].scores[k]["first_violation"] for k in c[3])

    ranked = [c for c in candidates if violated(c)] + [c for c in candidates if not violated(c)]
    by_family: dict[str, list[tuple]] = {}
    for c in ranked:
        by_family.setdefault(c[0].split("-")[1], []).append(c)
    out, scenarios = [], set()
    while len(out) < n and any(by_family.values()):
        for queue in by_family.values():
            while queue and len(out) < n:
                c = queue.pop(0)
                if c[0].split("@")[0] not in scenarios:
                    out.append(c)
                    scenarios.add(c[0].split("@")[0])
                    break
    return out


def frame(origin: np.ndarray):
    """World xy (..., 2) -> the frame of `origin` (x, y, yaw): forward right, left up."""
    c, s = math.cos(origin[2]), math.sin(origin[2])

    def local(xy):
        d = np.asarray(xy, float) - origin[:2]
        return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)

    return local


def draw_boxes(ax, boxes: np.ndarray, local, **style) -> None:
    """Boxes (..., 5) as patches in the frame `local` maps to (matplotlib Patch keywords in `style`)."""
    for corners in box_corners(np.asarray(boxes, float).reshape(-1, 5)):
        ax.add_patch(Patch(local(corners), closed=True, **style))


def draw_scene(ax, scene: ScoringScene, local) -> None:
    """The travelled way (grey), the closed regions (red), the devices (orange) and the other statics."""
    layers = [(scene.lanes, "0.85", 1.0), *((g, "tab:red", 0.35) for g in scene.closed)]
    for geom, colour, alpha in layers:
        for poly in getattr(geom, "geoms", [geom]):
            if poly.geom_type == "Polygon":
                ax.add_patch(Patch(local(np.array(poly.exterior.coords)), closed=True, fc=colour,
                                   alpha=alpha, ec="none"))
    statics = scene.logged.statics
    draw_boxes(ax, statics[scene.is_device], local, fc="tab:orange", ec="none")
    draw_boxes(ax, statics[~scene.is_device], local, fc="0.4", ec="none")


def draw_footprints(candidates: list[tuple], path: Path, n: int) -> None:
    """candidates: [(window_id, ScoringScene, WindowResult, plan keys to draw)]; one panel per window
    in the window's t0 frame (forward right, left up), with the logged rollout for reference."""
    panels = pick(candidates, n)
    fig, axes = plt.subplots(max(len(panels), 1), 1, figsize=(11, 3.2 * max(len(panels), 1)), dpi=110,
                             squeeze=False)
    for ax, (window_id, scene, result, keys) in zip(axes[:, 0], panels, strict=False):
        local = frame(result.origin)
        draw_scene(ax, scene, local)
        t0 = float(window_id.split("@")[1])
        agents, valid = scene.logged.actor_boxes(np.array([t0]))
        draw_boxes(ax, agents[0][valid[0]], local, fc="none", ec="tab:purple", lw=1)
        for key in [LOGGED, *keys]:
            label, colour = trajectory_style(LOGGED if key == LOGGED else key[0])
            st = result.rollouts[key].states
            footprints = footprint_boxes(st[:, :3], st[:, 3], "truck")[::EVERY]
            draw_boxes(ax, footprints, local, fc="none", ec=colour, lw=0.8, ls="--" if key == LOGGED else "-")
            score = result.scores[key]
            ax.plot(*local(st[:, :2]).T, color=colour, lw=1.2, ls="--" if key == LOGGED else "-",
                    label=f"{label}: Truck-PDMS {score['pdms']:.2f}"
                    + (f" ({score['first_violation']} at {score['first_violation_t']:.1f} s)"
                       if score["first_violation"] else ""))
            if score["first_violation"]:
                ax.plot(*local(np.array([score["first_violation_x"], score["first_violation_y"]])), "x",
                        color=colour, ms=12, mew=2.5)
        ax.set_xlim(-VIEW_BEHIND, VIEW_AHEAD)
        ax.set_ylim(-VIEW_SIDE, VIEW_SIDE)
        ax.set_aspect("equal")
        ax.set_title(f"{window_id}: footprints every {EVERY * 0.1:.0f} s; grey lanes, red closed regions, "
                     "orange devices, purple agents at t0", fontsize=8)
        ax.legend(fontsize=6, loc="upper left")
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
