"""An independent NumPy/trimesh reference for the section measurements (tests and benchmarks only).

The same plane (placed by the same landmark rule) cuts the sub-mesh of the measurement's
parts with ``trimesh.intersections.mesh_plane``; the girth is the perimeter of
``scipy.spatial.ConvexHull`` of the slice, breadth and depth its extents along e₁, e₂.
Nothing here is differentiable or fast; it exists to check :mod:`springjax.measurements`.
"""

import numpy as np
import trimesh
from scipy.spatial import ConvexHull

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
        pts = seg.reshape(-1, 3) - origin
        if len(pts) < 3:
            continue
        q = np.stack([pts @ e1, pts @ e2], axis=1)
        hull = ConvexHull(q)
        per = float(hull.area)  # the perimeter, for a 2-D hull
        if per > best[0]:
            best = (per, float(np.ptp(q[:, 0])), float(np.ptp(q[:, 1])))
    return best
