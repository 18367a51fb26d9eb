"""Mesh files: write bodies as OBJ or PLY, atomically (:func:`springjax.store.atomic_write_bytes`)."""

import os
from pathlib import Path

import numpy as np
import trimesh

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
        face_colours: (F, 3) RGB in [0, 1] (PLY only).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _SUFFIXES:
        raise ValueError(f"unsupported mesh format {path.suffix!r} for {path}; use .obj or .ply")
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
        raise ValueError(f"vertices must be a finite (V, 3) array, got shape {v.shape}")
    m = trimesh.Trimesh(v, f, process=False)
    if face_colours is not None:
        if suffix != ".ply":
            raise ValueError("per-face colours need a .ply file")
        rgba = np.concatenate([np.asarray(face_colours), np.ones((len(f), 1))], axis=1)
        m.visual.face_colors = (rgba * 255).round().astype(np.uint8)  # type: ignore[union-attr]
    data = m.export(file_type=suffix[1:])
    if isinstance(data, str):  # OBJ is text
        data = data.encode()
    if not isinstance(data, bytes):
        raise TypeError(f"trimesh exported a {type(data).__name__} for {suffix}, not the file's bytes")
    return atomic_write_bytes(path, data)
