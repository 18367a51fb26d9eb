"""Simple matplotlib renders of body meshes (front and side), for docs and the CLI.

Flat-shaded triangles drawn with a painter's sort; no OpenGL, so it works headless.
"""

import numpy as np
from matplotlib.collections import PolyCollection

__all__ = ["PART_COLOURS", "render_views"]

# 16 distinguishable colours (tab20 without the greys), one per part, left/right alike.
PART_COLOURS = np.array(
    [
        (0.84, 0.15, 0.16), (0.58, 0.40, 0.74), (0.12, 0.47, 0.71), (0.17, 0.63, 0.17),
        (1.00, 0.50, 0.05), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (1.00, 0.73, 0.47),
        (0.77, 0.69, 0.84), (0.97, 0.71, 0.82), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81),
        (0.60, 0.87, 0.54), (0.86, 0.86, 0.55), (0.62, 0.85, 0.90), (0.68, 0.78, 0.91),
    ]
)  # fmt: skip


def _shade(vertices, faces, colours, view_dir):
    """Headlight shading: brightness follows how squarely a face looks at the camera."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    lam = 0.35 + 0.65 * np.abs(n @ view_dir)
    return np.clip(colours * lam[:, None], 0, 1)


def render_views(
    ax_list,
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    face_colours: np.ndarray | None = None,
    points: np.ndarray | None = None,
    views: tuple[str, ...] = ("front", "side"),
    point_colour: str = "k",
    offset_x: float = 0.0,
) -> None:
    """Draw orthographic views of a mesh onto matplotlib axes (one axis per view).

    Args:
        ax_list: matplotlib axes, one per entry of ``views``.
        vertices: (V, 3) metres, Y up, +Z forward.
        faces: (F, k) polygons: triangles, or the template's quads (half as many polygons to
            draw, the same picture), each facing the way its first three corners turn.
        face_colours: (F, 3) RGB in [0, 1]; a light skin tone by default.
        points: optional (P, 3) points (e.g. landmarks) drawn on top, visible side only.
        views: ``"front"`` (looking along -Z), ``"side"`` (from the body's left, along -X),
            ``"back"``.
        offset_x: horizontal shift of the drawing (to place several bodies on one axis).
    """
    v = np.asarray(vertices, dtype=np.float64)
    if face_colours is None:
        face_colours = np.tile([0.93, 0.78, 0.67], (len(faces), 1))
    for ax, view in zip(ax_list, views, strict=True):
        if view == "front":
            u, depth, d = v[:, 0], v[:, 2], np.array([0.0, 0.0, 1.0])
        elif view == "back":
            u, depth, d = -v[:, 0], -v[:, 2], np.array([0.0, 0.0, -1.0])
        elif view == "side":
            u, depth, d = -v[:, 2], v[:, 0], np.array([1.0, 0.0, 0.0])
        else:
            raise ValueError(f"unknown view {view!r}; use 'front', 'side' or 'back'")
        tri = v[faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        visible = n @ d > 0
        order = np.argsort(depth[faces].mean(axis=1)[visible])
        fidx = np.flatnonzero(visible)[order]
        uv = np.stack([u + offset_x, v[:, 1]], axis=1)
        cols = _shade(v, faces[fidx], face_colours[fidx], d)
        ax.add_collection(PolyCollection(uv[faces[fidx]], facecolors=cols, edgecolors="none"))
        if points is not None:
            p = np.asarray(points)
            pu = {"front": p[:, 0], "back": -p[:, 0], "side": -p[:, 2]}[view] + offset_x
            pd = {"front": p[:, 2], "back": -p[:, 2], "side": p[:, 0]}[view]
            front_side = pd >= np.median(pd) - 1.0 if view != "side" else pd >= -0.02
            ax.scatter(pu[front_side], p[front_side, 1], s=9, c=point_colour, zorder=5)
        ax.set_aspect("equal")
        ax.autoscale_view()
        ax.axis("off")
