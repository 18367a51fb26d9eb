"""An independent NumPy/trimesh reference for the section and tape measurements (tests, benchmarks, docs).

The same plane (placed by the same landmark rule) cuts the sub-mesh of the measurement's
parts with ``trimesh.intersections.mesh_plane``; the girth is the perimeter of
``scipy.spatial.ConvexHull`` of the slice, breadth and depth its extents along e₁, e₂. Where
a measurement takes the longest piece of the section, the slice's segments are joined where
their ends meet (``scipy.sparse.csgraph``) and only the piece of greatest length is kept, if
it is closed (else every piece).
Nothing here is differentiable or fast; it exists to check :mod:`springjax.measurements`.
"""

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, cKDTree

from .measure_plan import (
    _faces_round,
    _ring_normal,
    link_ends,
    link_rows,
    links,
    planes,
    section_faces,
    shortest,
    tape_faces,
    tape_offsets,
)
from .measure_table import MEASUREMENTS
from .sections import _between_ends
from .template import Template


def reference_section(vertices: np.ndarray, name: str, template: Template) -> tuple[float, float, float]:
    """(perimeter, breadth, depth) of a section measurement by slicing and ``ConvexHull``; for a
    sweep, of the plane with the largest (or smallest) perimeter."""
    m = MEASUREMENTS[name]
    v = np.asarray(vertices, dtype=np.float64)
    faces = template.faces[section_faces(m, template)]  # the same faces (a definition, like the plane)
    sub = trimesh.Trimesh(v, faces, process=False)
    sign = 1.0 if m.extremum == "max" else -1.0
    best = (-np.inf, 0.0, 0.0)
    # The plane rule is the measurement's definition, shared; the slicing and hull are not.
    for origin, normal, ref in planes([v[template.landmarks[n]] for n in m.landmarks], m, np):
        n = normal / np.linalg.norm(normal)
        e1 = ref - (ref @ n) * n
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        seg = trimesh.intersections.mesh_plane(sub, n, origin)
        if m.pieces == "largest" and len(seg):
            seg = _longest_piece(seg)
        pts = seg.reshape(-1, 3) - origin
        if len(pts) < 3:
            continue
        q = np.stack([pts @ e1, pts @ e2], axis=1)
        hull = ConvexHull(q)
        per = float(hull.area)  # the perimeter, for a 2-D hull
        if sign * per > best[0]:
            best = (sign * per, float(np.ptp(q[:, 0])), float(np.ptp(q[:, 1])))
    return (sign * best[0] if np.isfinite(best[0]) else -1.0, best[1], best[2])


def _longest_piece(seg: np.ndarray) -> np.ndarray:
    """The segments (N, 2, 3) of the longest connected piece (segments joined where ends meet)."""
    ends = seg.reshape(-1, 3)
    pairs = cKDTree(ends).query_pairs(1e-9, output_type="ndarray")
    # End 2s and 2s+1 belong to segment s; ends that coincide join their segments.
    rows, cols = pairs[:, 0] // 2, pairs[:, 1] // 2
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(seg), len(seg)))
    _, label = connected_components(graph, directed=False)
    length = np.bincount(label, weights=np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1))
    best = np.argmax(length)
    # A closed piece has every end shared with another segment; an open one is cut by a part
    # boundary, and then every piece counts.
    shared = np.zeros(len(ends), dtype=bool)
    shared[pairs.ravel()] = True
    return seg if not shared[np.repeat(label == best, 2)].all() else seg[label == best]


def reference_tape(vertices: np.ndarray, name: str, template: Template) -> tuple[float, list[np.ndarray]]:
    """A tape length along the skin (a ``surface`` measurement) by slicing and ``ConvexHull``.

    Each link's plane (the same rule as :mod:`springjax.measure_plan`: through both ends,
    holding the bulge direction, and for a taut link each plane of its fan, the arc the fan's
    :func:`~springjax.measure_plan.shortest`) slices the tape's faces
    (:func:`~springjax.measure_plan.tape_faces`) with ``trimesh.intersections.mesh_plane`` (and
    the parallel planes of the tape's width); the tape is the hull of the slice points on the
    bulge side of the chord, between its ends, less the chord.

    Returns:
        ``(length, paths)``: metres, and per link the (k, 3) polyline of the tape (for drawing).
    """
    m = MEASUREMENTS[name]
    v = np.asarray(vertices, dtype=np.float64)
    sub = trimesh.Trimesh(v, template.faces[tape_faces(m, template)], process=False)
    pos = {n: v[template.landmarks[n]] for n in m.landmarks}
    total, paths = 0.0, []

    def normal_of(n):
        return _ring_normal(np, v, _faces_round(template.faces, template.landmarks[n]))

    for link in links(m):
        # The planes are part of the definition (like the sections'): the plan's own rule. A taut
        # link: each plane of its fan, and the fan's shortest (the path drawn is the least arc's).
        fan = [
            _slice_arc(sub, *ends, tape_offsets(m)) for ends in link_ends(np, link, pos, normal_of, link_rows(m, link))
        ]
        total += float(shortest(np, [arc for arc, _ in fan]))
        paths.append(min(fan, key=lambda x: x[0])[1])
    if m.to_floor:
        last = pos[m.landmarks[-1]]
        total += float(last[1] - v[:, 1].min())
        paths.append(np.stack([last, last * [1, 0, 1] + [0, v[:, 1].min(), 0]]))
    return total, paths


def _slice_arc(
    sub: trimesh.Trimesh, a: np.ndarray, b: np.ndarray, bulge: np.ndarray, offsets
) -> tuple[float, np.ndarray]:
    """One tape plane's arc from a to b by ``mesh_plane`` and ``ConvexHull``, and its polyline."""
    chord = b - a
    length = float(np.linalg.norm(chord))
    e1 = chord / length
    n = np.cross(chord, bulge)
    n /= np.linalg.norm(n)
    e2 = np.cross(n, e1)
    pts = [np.zeros((0, 3))]
    for s in offsets:
        pts.append(trimesh.intersections.mesh_plane(sub, n, a + s * n).reshape(-1, 3))
    p = np.concatenate(pts) - a
    q = np.stack([p @ e1, p @ e2], axis=1)
    # Past an end, a point counts at that end, lowered by how far past it is: the rule is part
    # of the definition, shared (like the planes); the slice and hull are not.
    q, _ = _between_ends(q, np.ones(len(q), bool), length, np)
    q = q[q[:, 1] > 1e-9]  # above round-off: a flat hull
    q = np.concatenate([q, [[0.0, 0.0], [length, 0.0]]])
    if len(q) < 3:  # a straight tape
        return length, np.stack([a, b])
    hull = ConvexHull(q)
    # The tape is the hull's upper chain over the chord: a graph over q₁ from one end to the other.
    top = [i for i in hull.vertices if i < len(q) - 2]
    top.sort(key=lambda i: (q[i, 0], q[i, 1] if q[i, 0] < length / 2 else -q[i, 1]))
    arc = [len(q) - 2, *top, len(q) - 1]
    return float(hull.area) - length, a + q[arc, :1] * e1 + q[arc, 1:] * e2
