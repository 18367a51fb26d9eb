"""A body-scanner simulator with ground truth, and scan files (PLY + sidecar).

:func:`simulate_scan` turns a body in correspondence with the template into what a body
scanner delivers, keeping everything needed to score a registration against the truth:

* **new topology** — ``kind="points"``: ``n_points`` samples drawn uniformly by area on the
  surface, with normals interpolated from the vertex normals; ``kind="mesh"``: the surface
  re-triangulated by subdividing every edge longer than ``mesh_edge`` (new vertices, new
  faces, no vertex of the template's list kept by index);
* **holes** where scanners leave them (:data:`DEFAULT_HOLES`): every sample within a hole's
  radius of its centre landmark (Euclidean, on the body) is removed; the soles go entirely
  (samples below ``sole_height`` whose normal points down). A hole larger than
  ``max_hole_fraction`` of the surface is an error;
* **noise** — isotropic Gaussian, ``noise`` metres (1 mm by default);
* **outliers** — optional, ``outlier_fraction`` of extra points uniform in the bounding box;
* **pose** — optional: the body is posed by linear blend skinning (:func:`springjax.pose.lbs`)
  before it is scanned; :func:`springjax.pose_sampling.sample_standing_poses` draws the poses
  people stand in;
* **orientation** — the scanner's frame: ``up`` (``"y"``, the template's, or ``"z"``), the
  body turned about its vertical axis by ``facing_deg`` (``None``: a random facing);
* **rigid motion** — then a random rotation of at most ``max_rotation_deg`` about a random axis
  and a translation of at most ``max_translation`` per axis, applied to samples and markers;
* **markers** — the template landmarks on the body, each with its own Gaussian noise
  (``marker_noise``), like CAESAR's 73 markers; ``markers=False`` gives none, as most
  scanners (phones, depth cameras, booths) do.

The ground truth (:class:`ScanTruth`) holds the source vertices, the rigid motion, for each
scan sample the source face and barycentric coordinates of its noise-free origin, which
samples lie within ``boundary_band`` of a hole boundary, and which template vertices lie in
a hole.
"""

import dataclasses
import json
import os
import zipfile
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import trimesh
from jaxtyping import Float

from . import mesh, validate
from ._typing import AnyArray
from .errors import InputError
from .pose import N_POSE_ROWS, lbs
from .skeleton import skeleton_for
from .store import atomic_write_bytes, npz_bytes, read_npz
from .template import Template, load_template

__all__ = ["DEFAULT_HOLES", "Scan", "ScanTruth", "read_scan", "simulate_scan", "write_scan"]

# hole name -> (centre landmark, radius in metres)
DEFAULT_HOLES: dict[str, tuple[str, float]] = {
    "armpit_l": ("axilla_l", 0.045),
    "armpit_r": ("axilla_r", 0.045),
    "crotch": ("crotch", 0.05),
    "top_of_head": ("top_of_head", 0.05),
}


@dataclasses.dataclass(frozen=True)
class ScanTruth:
    """What the simulator knows and a scanner would not.

    Attributes:
        source_vertices: (V, 3) the body the scan was made of, posed if it was (before the
            orientation and rigid motion).
        rotation: (3, 3), translation: (3,): scan = source @ rotation.T + translation.
        face_index: (P,) source face of each sample's noise-free origin (−1 for outliers).
        barycentric: (P, 3) barycentric coordinates of that origin in the source face.
        near_hole: (P,) the sample lies within ``boundary_band`` of a hole's edge.
        is_outlier: (P,) the sample is an added outlier.
        vertex_in_hole: (V,) the template vertex lies inside a hole (no data there).
        rest_vertices: (V, 3) the body in the template's pose (equal to ``source_vertices``
            for an unposed scan).
        pose: (17, 3) the pose it was scanned in (zeros for an unposed scan).
    """

    source_vertices: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    face_index: np.ndarray
    barycentric: np.ndarray
    near_hole: np.ndarray
    is_outlier: np.ndarray
    vertex_in_hole: np.ndarray
    rest_vertices: np.ndarray | None = None  # absent from truth files written before poses
    pose: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class Scan:
    """A raw scan: points with normals (and faces for a mesh scan), markers, optional truth.

    Attributes:
        points: (P, 3) float32 metres.
        normals: (P, 3) float32 unit normals.
        faces: (G, 3) int32 triangles over ``points`` for a mesh scan, else ``None``.
        markers: marker name -> (3,) position.
        truth: the :class:`ScanTruth` when the scan is simulated.
        meta: settings the scan was made with.
    """

    points: np.ndarray
    normals: np.ndarray
    faces: np.ndarray | None
    markers: dict[str, np.ndarray]
    truth: ScanTruth | None = None
    meta: dict = dataclasses.field(default_factory=dict)

    @property
    def kind(self) -> str:
        return "mesh" if self.faces is not None else "points"


def _random_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(rng.uniform(-max_deg, max_deg))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


# scanner frame <- template frame (Y up): a Z-up scanner turns +Y onto +Z (about +X by 90°)
_UP = {"y": np.eye(3), "z": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])}


def _about_y(degrees: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(degrees)), np.sin(np.deg2rad(degrees))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _sample_surface(v, f, n, rng):
    areas = mesh.face_areas(v, f)
    face = rng.choice(len(f), size=n, p=areas / areas.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    return face, bary


def _subdivide(v, f, max_edge):
    """Re-triangulate by edge subdivision; returns new vertices, faces, and each vertex's
    (source face, barycentric) origin."""
    nv, nf, index = trimesh.remesh.subdivide_to_size(v, f, max_edge=max_edge, return_index=True)
    owner = np.full(len(nv), -1)
    owner[nf.reshape(-1)] = np.repeat(index, 3)
    tri = v[f[owner]]
    bary = trimesh.triangles.points_to_barycentric(tri, nv)
    return nv, nf, owner, np.clip(bary, 0, 1)


@dataclasses.dataclass(frozen=True)
class ScanSettings:
    """What :func:`simulate_scan` simulates (the module docstring says what each one does).

    Attributes:
        kind: ``"points"`` (a point cloud with normals) or ``"mesh"`` (a re-triangulated mesh).
        n_points: samples of a point cloud (at least 1,000).
        mesh_edge: longest edge of a mesh scan, metres.
        noise: sd of the isotropic Gaussian noise, metres.
        holes: ``{name: (centre landmark, radius in metres)}`` (default :data:`DEFAULT_HOLES`).
        sole_holes: remove the soles (samples below ``sole_height`` facing down).
        sole_height: metres above the floor that count as sole.
        boundary_band: samples this close to a hole boundary are marked ``near_hole``, metres.
        max_hole_fraction: the most of the surface the holes may remove.
        marker_noise: sd of each marker's Gaussian noise, metres.
        up: the scanner's up axis, ``"y"`` (the template's frame) or ``"z"``.
        facing_deg: the body's turn about its vertical axis, degrees (``None``: uniform random).
        markers: give the scan markers (``False``: none, as most scanners).
        max_rotation_deg: the rigid motion's largest rotation, degrees.
        max_translation: its largest translation per axis, metres.
        outlier_fraction: extra points uniform in the bounding box, as a share of the samples.
    """

    kind: str = "points"
    n_points: int = 150_000
    mesh_edge: float = 0.012
    noise: float = 0.001
    holes: dict[str, tuple[str, float]] | None = None
    sole_holes: bool = True
    sole_height: float = 0.012
    boundary_band: float = 0.01
    max_hole_fraction: float = 0.2
    marker_noise: float = 0.002
    up: str = "y"
    facing_deg: float | None = 0.0
    markers: bool = True
    max_rotation_deg: float = 5.0
    max_translation: float = 0.05
    outlier_fraction: float = 0.0

    def __post_init__(self):
        if self.kind not in ("points", "mesh"):
            raise ValueError(f"kind must be 'points' or 'mesh', got {self.kind!r}")
        if self.up not in ("y", "z"):
            raise ValueError(f"up must be 'y' or 'z', got {self.up!r}")
        if self.facing_deg is not None and not np.isfinite(self.facing_deg):
            raise ValueError(f"facing_deg must be finite or None, got {self.facing_deg}")
        if self.n_points < 1000:
            raise ValueError(f"n_points must be at least 1000, got {self.n_points}")
        for name in ("noise", "marker_noise", "outlier_fraction"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name, (_, radius) in (self.holes or {}).items():
            if radius <= 0:
                raise ValueError(f"hole {name!r} has radius {radius}; it must be > 0")


def simulate_scan(
    vertices: Float[AnyArray, "V 3"],
    *,
    seed: int = 0,
    settings: ScanSettings | None = None,
    template: Template | None = None,
    pose: Float[AnyArray, "17 3"] | None = None,
) -> Scan:
    """Simulate a raw body scan of ``vertices`` (V, 3), in correspondence with the template.

    See the module docstring for what is simulated, and :class:`ScanSettings` for the
    settings. Returns a :class:`Scan` whose ``truth`` holds the ground truth.

    Args:
        vertices: (V, 3) the body, metres.
        seed: the scan's random stream (noise, holes' samples, rigid motion, markers).
        settings: a :class:`ScanSettings` (default: ``ScanSettings()``).
        template: the template the body corresponds to (the default template).
        pose: (17, 3) pose parameters (:mod:`springjax.pose`) to scan the body in; ``None``
            scans it in the template's pose. Posing uses the template's skeleton.

    Example:
        >>> from springjax.population import sample_population
        >>> body = sample_population(1, seed=0).vertices[0]
        >>> scan = simulate_scan(body, seed=1, settings=ScanSettings(n_points=20_000))
        >>> scan.points.shape[1], sorted(scan.markers)[:2]
        (3, ['acromion_l', 'acromion_r'])
    """
    t = template or load_template()
    validate.bodies(vertices, t)
    if np.ndim(vertices) != 2:
        raise InputError(f"vertices must be one body (V, 3), got shape {np.shape(vertices)}")
    validate.number(seed, "seed", low=0, integer=True)
    s = settings or ScanSettings()
    if not isinstance(s, ScanSettings):
        raise InputError(f"settings must be a ScanSettings, got {type(s).__name__}")
    v = np.asarray(vertices, dtype=np.float64)
    rest = v
    theta = np.zeros((N_POSE_ROWS, 3))
    if pose is not None:
        theta = np.asarray(pose, dtype=np.float64)
        if theta.shape != (N_POSE_ROWS, 3) or not np.isfinite(theta).all():
            raise ValueError(f"pose must be a finite ({N_POSE_ROWS}, 3) array, got shape {theta.shape}")
        v = np.asarray(lbs(skeleton_for(t), jnp.asarray(v), jnp.asarray(theta)), dtype=np.float64)
    holes = DEFAULT_HOLES if s.holes is None else s.holes
    for name, (lm, _) in holes.items():
        if lm not in t.landmarks:
            raise ValueError(f"hole {name!r} is centred on unknown landmark {lm!r}")
    rng = np.random.default_rng(seed)
    f = t.faces
    vn = mesh.vertex_normals(v, f)
    if s.kind == "points":
        face, bary = _sample_surface(v, f, s.n_points, rng)
        clean = np.einsum("pk,pkj->pj", bary, v[f[face]])
        normals = np.einsum("pk,pkj->pj", bary, vn[f[face]])
        faces_out = None
    else:
        clean, faces_out, face, bary = _subdivide(v, f, s.mesh_edge)
        normals = np.einsum("pk,pkj->pj", bary, vn[f[face]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)

    # Holes: distance of each sample to each hole centre on the source body.
    removed = np.zeros(len(clean), dtype=bool)
    near = np.zeros(len(clean), dtype=bool)
    vertex_in_hole = np.zeros(t.n_vertices, dtype=bool)
    for _name, (lm, radius) in holes.items():
        c = v[t.landmarks[lm]]
        d = np.linalg.norm(clean - c, axis=1)
        removed |= d < radius
        near |= np.abs(d - radius) < s.boundary_band
        vertex_in_hole |= np.linalg.norm(v - c, axis=1) < radius
    if s.sole_holes:
        floor = v[:, 1].min()
        sole = (clean[:, 1] < floor + s.sole_height) & (normals[:, 1] < -0.5)
        sole_v = (v[:, 1] < floor + s.sole_height) & (vn[:, 1] < -0.5)
        ring = (clean[:, 1] < floor + s.sole_height + s.boundary_band) & ~sole
        removed |= sole
        near |= ring & (normals[:, 1] < 0.3)
        vertex_in_hole |= sole_v
    areas = mesh.face_areas(v, f)
    hole_faces = vertex_in_hole[f].all(axis=1)
    fraction = areas[hole_faces].sum() / areas.sum()
    if fraction > s.max_hole_fraction:
        raise ValueError(
            f"the holes cover {fraction:.0%} of the body surface (more than max_hole_fraction="
            f"{s.max_hole_fraction:.0%}); use smaller radii"
        )
    keep = ~removed
    if faces_out is not None:
        keep_faces = keep[faces_out].all(axis=1)
        faces_out = faces_out[keep_faces]
        used = np.zeros(len(clean), dtype=bool)
        used[faces_out.reshape(-1)] = True
        keep &= used
        remap = np.cumsum(keep) - 1
        faces_out = remap[faces_out].astype(np.int32)
    clean, normals, face, bary, near = clean[keep], normals[keep], face[keep], bary[keep], near[keep]
    pts = clean + rng.normal(scale=s.noise, size=clean.shape) if s.noise > 0 else clean.copy()

    n_out = round(s.outlier_fraction * len(pts)) if faces_out is None else 0
    is_out = np.zeros(len(pts) + n_out, dtype=bool)
    if n_out:
        lo, hi = v.min(0) - 0.1, v.max(0) + 0.1
        out_pts = rng.uniform(lo, hi, size=(n_out, 3))
        out_n = rng.normal(size=(n_out, 3))
        out_n /= np.linalg.norm(out_n, axis=1, keepdims=True)
        pts, normals = np.concatenate([pts, out_pts]), np.concatenate([normals, out_n])
        face = np.concatenate([face, np.full(n_out, -1)])
        bary = np.concatenate([bary, np.zeros((n_out, 3))])
        near = np.concatenate([near, np.zeros(n_out, dtype=bool)])
        is_out[-n_out:] = True

    facing = rng.uniform(0.0, 360.0) if s.facing_deg is None else s.facing_deg
    rot = _random_rotation(rng, s.max_rotation_deg) @ _UP[s.up] @ _about_y(facing)
    trans = rng.uniform(-s.max_translation, s.max_translation, size=3)
    pts = pts @ rot.T + trans
    normals = normals @ rot.T
    markers = {
        name: (v[i] + rng.normal(scale=s.marker_noise, size=3)) @ rot.T + trans for name, i in t.landmarks.items()
    }
    if not s.markers:
        markers = {}
    truth = ScanTruth(
        source_vertices=v.astype(np.float32),
        rotation=rot,
        translation=trans,
        face_index=face.astype(np.int32),
        barycentric=bary.astype(np.float32),
        near_hole=near,
        is_outlier=is_out,
        vertex_in_hole=vertex_in_hole,
        rest_vertices=rest.astype(np.float32),
        pose=theta,
    )
    meta = {
        "seed": seed,
        "kind": s.kind,
        "n_points": s.n_points,
        "mesh_edge": s.mesh_edge,
        "noise": s.noise,
        "holes": {k: list(val) for k, val in holes.items()},
        "sole_holes": s.sole_holes,
        "marker_noise": s.marker_noise,
        "up": s.up,
        "facing_deg": float(facing),
        "markers": s.markers,
        "posed": pose is not None,
        "max_rotation_deg": s.max_rotation_deg,
        "max_translation": s.max_translation,
        "outlier_fraction": s.outlier_fraction,
        "hole_fraction_of_surface": float(fraction),
    }
    return Scan(
        points=pts.astype(np.float32),
        normals=normals.astype(np.float32),
        faces=faces_out,
        markers={k: np.asarray(m, dtype=np.float64) for k, m in markers.items()},
        truth=truth,
        meta=meta,
    )


# ---- files ----------------------------------------------------------------------------------


def _ply_bytes(points: np.ndarray, normals: np.ndarray, faces: np.ndarray | None) -> bytes:
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment springjax scan (metres)",
        f"element vertex {len(points)}",
        *(f"property float {p}" for p in ("x", "y", "z", "nx", "ny", "nz")),
    ]
    if faces is not None:
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    body = np.concatenate([points, normals], axis=1).astype("<f4").tobytes()
    if faces is not None:
        rec = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        rec["n"] = 3
        rec["i"] = faces
        body += rec.tobytes()
    return ("\n".join(header) + "\n").encode("ascii") + body


def _sidecars(path: Path) -> tuple[Path, Path]:
    """``SCAN.markers.json`` and ``SCAN.truth.npz`` beside ``SCAN.ply``, the names
    :func:`write_scan` gives them."""
    stem = path.with_suffix("")
    return stem.with_name(stem.name + ".markers.json"), stem.with_name(stem.name + ".truth.npz")


def _sidecars_of(path: Path) -> tuple[Path | None, Path | None]:
    """The sidecars that belong to the scan file ``path``, or ``None`` for each it has none.

    ``NAME.EXT.markers.json`` (named by the whole file name) belongs to ``NAME.EXT``. The
    stem's ``NAME.markers.json`` belongs to ``NAME.ply`` (:func:`write_scan` writes only PLY),
    and to another ``NAME.EXT`` only where no ``NAME.ply`` lies beside it: ``p.obj`` must not
    read the markers of ``p.ply``.
    """
    ply_beside = path.suffix.lower() != ".ply" and any(path.with_suffix(e).is_file() for e in (".ply", ".PLY"))

    def pick(own: Path, of_stem: Path) -> Path | None:
        return own if own.is_file() else (None if ply_beside else of_stem)

    mj, tz = _sidecars(path)
    return pick(path.with_name(path.name + ".markers.json"), mj), pick(path.with_name(path.name + ".truth.npz"), tz)


def write_scan(path: str | os.PathLike, scan: Scan) -> Path:
    """Write ``SCAN.ply`` (binary, points + normals [+ faces]) and its sidecars:
    ``SCAN.markers.json`` (markers and settings) and, for simulated scans, ``SCAN.truth.npz``."""
    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise ValueError(f"scans are written as .ply, got {path}")
    mj, tz = _sidecars(path)
    side = {"markers": {k: [float(x) for x in m] for k, m in scan.markers.items()}, "meta": scan.meta, "units": "m"}
    # The sidecars first, the scan last: a scan file on disk always has its sidecars.
    atomic_write_bytes(mj, json.dumps(side, indent=1).encode())
    if scan.truth is not None:
        atomic_write_bytes(tz, npz_bytes(dataclasses.asdict(scan.truth)))
    else:
        tz.unlink(missing_ok=True)  # not the truth of another scan written here before
    atomic_write_bytes(path, _ply_bytes(scan.points, scan.normals, scan.faces))
    return path


def _read_markers(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """The markers and metadata of a ``.markers.json`` sidecar, checked."""
    want = 'a JSON object {"markers": {name: [x, y, z], ...}, "meta": {...}}'
    try:
        side = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"{path} is not readable JSON ({err}); it should hold {want}") from err
    if not isinstance(side, dict) or not isinstance(side.get("markers", {}), dict):
        raise ValueError(f"{path} holds a {type(side).__name__}; it should hold {want}")
    markers = {}
    for name, m in side.get("markers", {}).items():
        p = np.asarray(m, dtype=object)
        if p.shape != (3,) or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in p):
            raise ValueError(f"{path}: marker {name!r} must be 3 numbers [x, y, z], got {m!r}")
        markers[name] = p.astype(np.float64)
    meta = side.get("meta", {})
    return markers, meta if isinstance(meta, dict) else {}


def read_scan(path: str | os.PathLike) -> Scan:
    """Read a scan: a PLY/OBJ mesh or point cloud (via trimesh), plus sidecars if present.

    Normals come from the file when it has them; otherwise ``normals`` are estimated later by
    whoever needs them (registration), and are returned here as zeros. The sidecars read are
    ``NAME.EXT.markers.json`` / ``.truth.npz`` where they exist, else the stem's
    ``NAME.markers.json`` / ``NAME.truth.npz`` (:func:`write_scan`'s names) unless a
    ``NAME.ply`` beside the file owns them.

    Raises:
        ValueError: the file is missing or unreadable, holds a scene, has faces naming
            vertices it does not have, or a sidecar is damaged or malformed (the message
            names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no scan file at {path}")
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as err:  # trimesh raises many types for unreadable files
        raise ValueError(f"could not read {path} as a mesh or point cloud: {err}") from err
    faces, mesh_normals = None, None
    if isinstance(loaded, trimesh.Trimesh):
        points = np.asarray(loaded.vertices, dtype=np.float32)
        if len(loaded.faces):
            faces = np.asarray(loaded.faces, dtype=np.int32)
            if faces.min() < 0 or faces.max() >= len(points):
                raise ValueError(
                    f"{path} has faces that name vertex {int(faces.max())}, but it has {len(points)} vertices"
                )
            mesh_normals = loaded.vertex_normals
    elif isinstance(loaded, trimesh.PointCloud):
        points = np.asarray(loaded.vertices, dtype=np.float32)
    else:
        raise ValueError(f"{path} holds a {type(loaded).__name__}, expected one mesh or point cloud")
    normals = np.zeros_like(points)
    ply = loaded.metadata.get("_ply_raw", {}).get("vertex", {}).get("data") if hasattr(loaded, "metadata") else None
    if ply is not None and all(k in ply.dtype.names for k in ("nx", "ny", "nz")):
        normals = np.stack([ply["nx"], ply["ny"], ply["nz"]], axis=1).astype(np.float32)
    elif mesh_normals is not None:
        normals = np.asarray(mesh_normals, dtype=np.float32)
    mj, tz = _sidecars_of(path)
    markers: dict[str, np.ndarray] = {}
    meta: dict = {}
    if mj is not None and mj.is_file():
        markers, meta = _read_markers(mj)
    truth = None
    if tz is not None and tz.is_file():
        try:
            truth = ScanTruth(**read_npz(tz))
        except (OSError, EOFError, KeyError, TypeError, ValueError, zipfile.BadZipFile) as err:
            raise ValueError(f"{tz} is not a readable scan truth file (truncated or damaged?): {err}") from err
    return Scan(points=points, normals=normals, faces=faces, markers=markers, truth=truth, meta=meta)
