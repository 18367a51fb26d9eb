"""Triangle-mesh helpers on NumPy arrays: edges, adjacency, normals, areas, boundaries.

Pure functions of ``(vertices, faces)``; no file formats, no springjax state.
"""

import numpy as np
import scipy.sparse as sp

__all__ = [
    "boundary_loops",
    "connected_components",
    "edges",
    "face_areas",
    "face_normals",
    "signed_volume",
    "triangulate_quads",
    "vertex_adjacency",
    "vertex_normals",
]


def triangulate_quads(quads: np.ndarray) -> np.ndarray:
    """Split quads ``(a, b, c, d)`` into triangles ``(a, b, c)`` and ``(a, c, d)``.

    The split keeps each quad's winding, so an outward-oriented quad mesh gives an outward
    oriented triangle mesh. Quad ``q`` becomes triangles ``2q`` and ``2q + 1``: the split is
    fixed by topology (not by shape), so every body in correspondence has the same triangles.
    """
    quads = np.asarray(quads)
    tris = np.empty((2 * len(quads), 3), dtype=quads.dtype)
    tris[0::2] = quads[:, [0, 1, 2]]
    tris[1::2] = quads[:, [0, 2, 3]]
    return tris


def edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges ``(E, 2)`` with ``edge[:, 0] < edge[:, 1]``, sorted."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    return np.unique(e, axis=0)


def vertex_adjacency(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Symmetric 0/1 vertex adjacency matrix ``(V, V)`` in CSR form."""
    e = edges(faces)
    data = np.ones(2 * len(e), dtype=np.int8)
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    return sp.csr_matrix((data, (rows, cols)), shape=(n_vertices, n_vertices))


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit normals ``(F, 3)`` by the right-hand rule (counter-clockwise = outward)."""
    v = np.asarray(vertices)
    n = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Triangle areas ``(F,)``: half the norm of the edge cross product."""
    v = np.asarray(vertices)
    n = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    return 0.5 * np.linalg.norm(n, axis=1)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(V, 3)``."""
    v = np.asarray(vertices)
    n = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    out = np.zeros_like(v, dtype=np.float64)
    for k in range(3):
        np.add.at(out, faces[:, k], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume by the divergence theorem: positive for a closed, outward mesh."""
    v = np.asarray(vertices, dtype=np.float64)
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def connected_components(adjacency: sp.spmatrix, mask: np.ndarray | None = None) -> np.ndarray:
    """Component label per node of the graph restricted to ``mask`` (``-1`` outside the mask)."""
    n = adjacency.shape[0]
    if mask is None:
        mask = np.ones(n, dtype=bool)
    idx = np.flatnonzero(mask)
    sub = adjacency[idx][:, idx]
    _, lab = sp.csgraph.connected_components(sub, directed=False)
    out = np.full(n, -1, dtype=np.int64)
    out[idx] = lab
    return out


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Boundary loops as ordered vertex index arrays (empty list for a closed mesh).

    A boundary edge belongs to exactly one face; loops are followed along the faces'
    orientation. Non-manifold boundaries (a vertex on two loops) are split at that vertex.
    """
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(directed, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = directed[counts[inverse.ravel()] == 1]
    nxt: dict[int, list[int]] = {}
    for a, b in boundary:
        nxt.setdefault(int(a), []).append(int(b))
    loops = []
    while nxt:
        start = next(iter(nxt))
        loop = [start]
        cur = start
        while True:
            succ = nxt[cur].pop()
            if not nxt[cur]:
                del nxt[cur]
            if succ == start:
                break
            loop.append(succ)
            cur = succ
            if cur not in nxt:
                break
        loops.append(np.asarray(loop, dtype=np.int64))
    return loops
