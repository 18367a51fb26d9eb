"""Mesh files: write bodies as OBJ or PLY atomically (temp file + rename)."""

import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["atomic_write_bytes", "write_mesh", "write_template"]

_SUFFIXES = (".obj", ".ply")


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename.

    A reader never sees a half-written file, and an interrupted write leaves the old file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        # mkstemp creates 0600 files; give the result the mode a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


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
    import trimesh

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
        m.visual.face_colors = (rgba * 255).round().astype(np.uint8)
    data = m.export(file_type=suffix[1:])
    return atomic_write_bytes(path, data if isinstance(data, bytes) else data.encode())


def write_template(path: str | os.PathLike, template) -> Path:
    """Write the template; a PLY gets one colour per part (:data:`springjax.render.PART_COLOURS`)."""
    from .render import PART_COLOURS

    colours = PART_COLOURS[template.face_parts] if Path(path).suffix.lower() == ".ply" else None
    return write_mesh(path, template.vertices, template.faces, face_colours=colours)
