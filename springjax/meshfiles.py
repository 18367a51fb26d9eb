"""Mesh files: write bodies as OBJ or PLY, atomically (:func:`springjax.store.atomic_write_bytes`).

Both formats are written here with NumPy, not through trimesh: a command that writes one mesh
(``springjax fit``) then never imports trimesh and the SciPy modules it pulls in, the largest
part of such a command's start-up after JAX itself. The files are the plain forms every
reader takes: OBJ ``v``/``f`` lines (1-based indices), and binary little-endian PLY with
``double`` positions and an ``int`` index list.
"""

import os
from pathlib import Path

import numpy as np

from .store import atomic_write_bytes

__all__ = ["write_mesh"]

_SUFFIXES = (".obj", ".ply")


def write_mesh(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    face_colours: np.ndarray | None = None,
) -> Path:
    """Write a triangle mesh as ``.obj`` or ``.ply`` (binary; optional per-face RGB colours).

    Args:
        path: output file; its suffix picks the format.
        vertices: (V, 3) positions in metres.
        faces: (F, 3) vertex indices.
        face_colours: (F, 3) RGB in [0, 1] (PLY only), written as 8-bit ``red green blue
            alpha`` face properties.

    Raises:
        ValueError: an unknown suffix, non-finite or misshapen vertices, faces that are not
            (F, 3) indices of those vertices, or colours for an OBJ file.

    Example:
        >>> import numpy as np, tempfile, pathlib
        >>> v = np.eye(3)
        >>> p = write_mesh(pathlib.Path(tempfile.mkdtemp()) / "tri.obj", v, np.array([[0, 1, 2]]))
        >>> p.read_text().splitlines()[-1]
        'f 1 2 3'
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _SUFFIXES:
        raise ValueError(f"unsupported mesh format {path.suffix!r} for {path}; use .obj or .ply")
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
        raise ValueError(f"vertices must be a finite (V, 3) array, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be an integer (F, 3) array, got {f.dtype} of shape {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"faces index vertices 0..{len(v) - 1}, but hold {f.min()}..{f.max()}")
    if face_colours is not None:
        if suffix != ".ply":
            raise ValueError("per-face colours need a .ply file")
        c = np.asarray(face_colours, dtype=np.float64)
        if c.shape != (len(f), 3):
            raise ValueError(f"face_colours must be ({len(f)}, 3), got shape {c.shape}")
        face_colours = c
    data = _obj(v, f) if suffix == ".obj" else _ply(v, f, face_colours)
    return atomic_write_bytes(path, data)


def _obj(v: np.ndarray, f: np.ndarray) -> bytes:
    """Wavefront OBJ text: a ``v x y z`` line per vertex (8 decimals: 10 nm in metres), an
    ``f a b c`` line per face, indices from 1."""
    lines = ("v %.8f %.8f %.8f\n" * len(v)) % tuple(v.ravel())
    lines += ("f %d %d %d\n" * len(f)) % tuple((f.astype(np.int64) + 1).ravel())
    return lines.encode()


def _ply(v: np.ndarray, f: np.ndarray, colours: np.ndarray | None) -> bytes:
    """Binary little-endian PLY: ``double`` x, y, z per vertex, then per face a ``uchar``
    count (3), three ``int`` indices and, with ``colours``, 8-bit RGBA."""
    fields = [("n", "u1"), ("index", "<i4", (3,))]
    header = [
        "ply",
        "format binary_little_endian 1.0",
        f"element vertex {len(v)}",
        *(f"property double {a}" for a in "xyz"),
        f"element face {len(f)}",
        "property list uchar int vertex_indices",
    ]
    if colours is not None:
        fields.append(("rgba", "u1", (4,)))
        header += [f"property uchar {c}" for c in ("red", "green", "blue", "alpha")]
    header.append("end_header")
    rows = np.zeros(len(f), dtype=np.dtype(fields))
    rows["n"], rows["index"] = 3, f
    if colours is not None:
        rows["rgba"][:, :3] = np.round(np.clip(colours, 0.0, 1.0) * 255)
        rows["rgba"][:, 3] = 255
    return ("\n".join(header) + "\n").encode("ascii") + v.astype("<f8").tobytes() + rows.tobytes()
