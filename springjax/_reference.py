"""An independent NumPy/trimesh reference for the section measurements (tests and benchmarks only).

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

from .measurements import MEASUREMENTS, _planes
from .template import Template


def reference_section(vertices: np.ndarray, name: str, template: Template) -> tuple[float, float, float]:
    """(perimeter, breadth, depth) of a section measurement by slicing and ``ConvexHull``."""
    m = MEASUREMENTS[name]
    v = np.asarray(vertices, dtype=np.float64)
    faces = template.faces[np.isin(template.face_parts, [template.part_index(p) for p in m.parts])]
    sub = trimesh.Trimesh(v, faces, process=False)
    best = (-1.0, 0.0, 0.0)
    # The plane rule is the measurement's definition, shared; the slicing and hull are not.
    for origin, normal, ref in _planes([v[template.landmarks[n]] for n in m.landmarks], m, np):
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
        if per > best[0]:
            best = (per, float(np.ptp(q[:, 0])), float(np.ptp(q[:, 1])))
    return best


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
