"""Readers for the MakeHuman (MPFB2) data files springjax uses.

Pure parsers (``parse_*``) take bytes or text and return NumPy arrays, so they are testable
on hand-written snippets; the ``load_*`` functions read the files through
:mod:`springjax.assets` (which verifies them). Coordinates are returned in the files' own
unit, decimetres; :data:`DECIMETRE` converts to metres.

Files read:

* ``3dobjs/base.obj`` — the hm08 base mesh: 19,158 vertices, of which 0..13379 are the body;
  the ``body`` group holds the 13,378 body quads. The rest is helper geometry (eyes, teeth,
  tongue, clothes proxies, joint cubes), dropped by :func:`load_base_mesh`.
* ``targets/**/*.target.gz`` — gzip text, one ``index dx dy dz`` row per moved vertex.
* ``targets/target.json`` — the modifier catalogue (categories, opposite pairs).
* ``rigs/standard/weights.default.json`` — skinning weights per bone: ``[[vertex, w], …]``.
* ``mesh_metadata/basemesh_vertex_groups.json`` — named vertex groups as inclusive index ranges.
"""

import dataclasses
import difflib
import gzip
import json
from functools import cache

import numpy as np

from . import assets
from .store import FileCache

__all__ = [
    "BODY_VERTEX_COUNT",
    "DECIMETRE",
    "BaseMesh",
    "Target",
    "list_targets",
    "load_base_mesh",
    "load_skin_weights",
    "load_target",
    "load_target_catalogue",
    "load_vertex_groups",
    "parse_obj",
    "parse_target",
]

DECIMETRE = 0.1  # metres per MakeHuman unit
BODY_VERTEX_COUNT = 13380
BODY_QUAD_COUNT = 13378


@dataclasses.dataclass(frozen=True)
class BaseMesh:
    """The body part of the MakeHuman base mesh, in decimetres.

    Attributes:
        vertices: (13380, 3) float64 body vertex positions (decimetres, Y up, +Z forward).
        quads: (13378, 4) int32 body quads, 0-based, counter-clockwise seen from outside.
        uv_quads: (13378, 4) int32 texture-coordinate indices of each quad corner.
        uvs: (T, 2) float64 texture coordinates.
    """

    vertices: np.ndarray
    quads: np.ndarray
    uv_quads: np.ndarray
    uvs: np.ndarray


@dataclasses.dataclass(frozen=True)
class Target:
    """A sparse MakeHuman shape target: ``body += weight * offsets`` at ``indices``.

    Attributes:
        name: path under ``targets/`` without ``.target.gz`` (e.g. ``legs/measure-calf-circ-incr``).
        indices: (k,) int32 vertex indices (sorted, unique).
        offsets: (k, 3) float32 offsets in decimetres.
    """

    name: str
    indices: np.ndarray
    offsets: np.ndarray


def parse_obj(
    text: str,
) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray, dict[str, np.ndarray]]:
    """Parse an OBJ file's vertices, per-group polygon faces and texture coordinates.

    Returns ``(vertices (n, 3), {group: (m, k) 0-based vertex indices}, uvs (t, 2),
    {group: (m, k) 0-based uv indices})``. Groups whose polygons have mixed sizes are
    rejected, since springjax only needs the all-quad body group.
    """
    verts: list[list[float]] = []
    uvs: list[list[float]] = []
    faces: dict[str, list[list[int]]] = {}
    uv_faces: dict[str, list[list[int]]] = {}
    group = "default"
    for lineno, line in enumerate(text.splitlines(), 1):
        if line.startswith("v "):
            parts = line.split()
            if len(parts) < 4:
                raise ValueError(f"OBJ line {lineno}: a vertex needs 3 coordinates: {line!r}")
            verts.append([float(x) for x in parts[1:4]])
        elif line.startswith("vt "):
            uvs.append([float(x) for x in line.split()[1:3]])
        elif line.startswith("g "):
            group = line.split(maxsplit=1)[1].strip()
        elif line.startswith("f "):
            corners = line.split()[1:]
            vidx = [int(c.split("/")[0]) for c in corners]
            tidx = [int(c.split("/")[1]) if c.count("/") >= 1 and c.split("/")[1] else 0 for c in corners]
            n = len(verts)
            faces.setdefault(group, []).append([i - 1 if i > 0 else n + i for i in vidx])
            uv_faces.setdefault(group, []).append([i - 1 for i in tidx])
    out_faces = {}
    out_uv = {}
    for g, polys in faces.items():
        sizes = {len(p) for p in polys}
        if len(sizes) != 1:
            continue
        out_faces[g] = np.asarray(polys, dtype=np.int32)
        out_uv[g] = np.asarray(uv_faces[g], dtype=np.int32)
    return (
        np.asarray(verts, dtype=np.float64).reshape(-1, 3),
        out_faces,
        np.asarray(uvs, dtype=np.float64).reshape(-1, 2),
        out_uv,
    )


_BASE_MESH_CACHE = FileCache(assets.cache_dir, "basemesh")
_BASE_MESH_FORMAT = 1  # bump when parse_obj or the kept arrays change


@cache
def load_base_mesh() -> BaseMesh:
    """Read ``3dobjs/base.obj`` and keep the body: vertices 0..13379 and the ``body`` quads.

    The parsed arrays are kept in the cache folder, keyed by the file's sha256: parsing the
    OBJ text in Python is most of a process's model load, and the file never changes.
    """

    def parse() -> dict[str, np.ndarray]:
        data = assets.read_bytes("3dobjs/base.obj")
        verts, groups, uvs, uv_groups = parse_obj(data.decode("utf-8"))
        if "body" not in groups:
            raise assets.AssetError("3dobjs/base.obj has no 'body' group; the data is not MPFB2 hm08.")
        return {"vertices": verts, "quads": groups["body"], "uvs": uvs, "uv_quads": uv_groups["body"]}

    key = f"{assets.file_digest('3dobjs/base.obj')[:16]}-f{_BASE_MESH_FORMAT}"  # read only to parse
    arrays = _BASE_MESH_CACHE.get(key, parse)
    verts, quads = arrays["vertices"], arrays["quads"]
    if quads.shape != (BODY_QUAD_COUNT, 4) or quads.max() >= BODY_VERTEX_COUNT:
        raise assets.AssetError(
            f"3dobjs/base.obj body group has shape {quads.shape} (expected ({BODY_QUAD_COUNT}, 4)) "
            "or references helper vertices; the data is not MPFB2 hm08."
        )
    body = verts[:BODY_VERTEX_COUNT].copy()
    for arr in (body, quads):
        arr.setflags(write=False)
    return BaseMesh(vertices=body, quads=quads, uv_quads=arrays["uv_quads"], uvs=arrays["uvs"])


def parse_target(data: bytes, name: str = "<bytes>") -> Target:
    """Parse a ``.target.gz`` file (gzip-compressed or already plain text).

    Each non-empty, non-comment line is ``index dx dy dz``. Empty files are valid targets
    that move nothing (MakeHuman uses them for corners equal to the base mesh).
    """
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError) as err:
            raise ValueError(f"target {name}: not a valid gzip file ({err})") from err
    text = data.decode("ascii")
    if "#" in text:
        text = "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("#"))
    lines = [ln for ln in text.splitlines() if ln.strip()]
    fields = text.split()
    if len(fields) != 4 * len(lines):
        bad = next(ln for ln in lines if len(ln.split()) != 4)
        raise ValueError(f"target {name}: expected 'index dx dy dz' rows, got {bad.strip()!r}")
    try:
        table = np.array(fields, dtype=np.float64).reshape(-1, 4)
    except ValueError as err:
        raise ValueError(f"target {name}: non-numeric value ({err})") from err
    idx = table[:, 0].astype(np.int32)
    if not np.array_equal(idx, table[:, 0]):
        raise ValueError(f"target {name}: vertex indices must be integers")
    off = table[:, 1:].astype(np.float32)
    order = np.argsort(idx, kind="stable")
    idx, off = idx[order], off[order]
    if len(np.unique(idx)) != len(idx):
        raise ValueError(f"target {name}: a vertex index appears twice")
    return Target(name=name, indices=idx, offsets=off)


@cache
def list_targets() -> tuple[str, ...]:
    """Names of all shape targets (paths under ``targets/`` without ``.target.gz``), sorted."""
    root = assets.data_dir() / "targets"
    return tuple(sorted(str(p.relative_to(root))[: -len(".target.gz")] for p in root.rglob("*.target.gz")))


@cache
def load_target(name: str) -> Target:
    """Read one shape target by name, e.g. ``"legs/measure-calf-circ-incr"``.

    Raises:
        ValueError: no target of that name; the message suggests the closest names.
    """
    names = list_targets()
    if name not in names:
        close = difflib.get_close_matches(name, names, n=3, cutoff=0.5)
        hint = f" Did you mean {', '.join(close)}?" if close else ""
        raise ValueError(f"No MakeHuman target named {name!r}.{hint}")
    target = parse_target(assets.read_bytes(f"targets/{name}.target.gz"), name)
    if target.indices.size and target.indices.max() >= BODY_VERTEX_COUNT + 10_000:
        raise assets.AssetError(f"target {name} indexes vertex {target.indices.max()}, beyond the mesh")
    return target


@cache
def load_target_catalogue() -> dict:
    """``targets/target.json``: MakeHuman's modifier categories and their opposite targets."""
    return json.loads(assets.read_bytes("targets/target.json"))


@cache
def load_skin_weights() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Skinning weights of the default rig: ``{bone: (vertex indices, weights)}``."""
    raw = json.loads(assets.read_bytes("rigs/standard/weights.default.json"))["weights"]
    out = {}
    for bone, pairs in raw.items():
        arr = np.asarray(pairs, dtype=np.float64).reshape(-1, 2)
        out[bone] = (arr[:, 0].astype(np.int32), arr[:, 1])
    return out


@cache
def load_vertex_groups() -> dict[str, np.ndarray]:
    """Named vertex groups of the base mesh, expanded from inclusive ranges to index arrays."""
    raw = json.loads(assets.read_bytes("mesh_metadata/basemesh_vertex_groups.json"))
    return {
        name: np.concatenate([np.arange(a, b + 1, dtype=np.int32) for a, b in ranges])
        if ranges
        else np.zeros(0, np.int32)
        for name, ranges in raw.items()
    }
