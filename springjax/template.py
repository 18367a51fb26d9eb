"""The springjax template: the MakeHuman body in metres with 16 parts, landmarks and regions.

The template is the MakeHuman hm08 base mesh (its ``body`` group) converted to metres and
placed on the floor: Y up, +Z forward, X towards the body's left, lowest vertex at y = 0,
the mid-sagittal plane at x = 0. Each quad ``q`` is split into triangles ``2q`` and
``2q + 1`` (:func:`springjax.mesh.triangulate_quads`).

**Parts** (like SCAPE's 16 rigid parts) come from the default rig's skinning weights: each
vertex takes the bone with the largest weight, and the bone maps to a part by
:data:`BONE_TO_PART`. A part's stray pieces (none on hm08, but a rule must not depend on it)
are merged into the neighbouring part they touch most, so every part is one connected
piece; a face takes the part most of its vertices have.

**Landmarks** are vertex indices found by geometric rules on the template (see
:data:`LANDMARK_RULES`, documented in ``docs/template.md``): extremes of a part, of the
ring where two parts meet, or of the mid-sagittal profile. They are computed once on the
template and then hold for every body in correspondence.

**Regions** are vertex sets the registration and the measurements need: hands, soles, the
top of the head, armpits and crotch.

Parts, landmarks and regions are derived once and kept in the cache folder (deriving them
reads the rig's skinning weights, most of a process's template load), keyed by the data
files' hashes and this module's and :mod:`springjax.mesh`'s source, which hold the rules.
"""

import dataclasses
import hashlib
from functools import cache, cached_property
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from . import assets, mesh, mpfb
from .store import FileCache

__all__ = ["BONE_TO_PART", "LANDMARK_RULES", "PART_NAMES", "Template", "load_template"]

PART_NAMES: tuple[str, ...] = (
    "head",
    "neck",
    "upper_torso",
    "lower_torso",
    "upper_arm_l",
    "forearm_l",
    "hand_l",
    "upper_arm_r",
    "forearm_r",
    "hand_r",
    "thigh_l",
    "calf_l",
    "foot_l",
    "thigh_r",
    "calf_r",
    "foot_r",
)

# Bone-name prefix of the MakeHuman default rig -> part (sided bones end in .L / .R, the
# body's left / right). Bones not listed (jaw, eyes, tongue and the facial muscles
# levator*, oculi*, orbicularis*, oris*, risorius*, temporalis*, special*) are head bones.
BONE_TO_PART: dict[str, str] = {
    "neck01": "neck",
    "neck02": "neck",
    "neck03": "neck",
    "spine01": "upper_torso",
    "spine02": "upper_torso",
    "spine03": "upper_torso",
    "clavicle": "upper_torso",
    "breast": "upper_torso",
    "shoulder01": "upper_torso",
    "spine04": "lower_torso",
    "spine05": "lower_torso",
    "root": "lower_torso",
    "pelvis": "lower_torso",
    "upperarm01": "upper_arm",
    "upperarm02": "upper_arm",
    "lowerarm01": "forearm",
    "lowerarm02": "forearm",
    "wrist": "hand",
    "metacarpal": "hand",
    "finger": "hand",
    "upperleg01": "thigh",
    "upperleg02": "thigh",
    "lowerleg01": "calf",
    "lowerleg02": "calf",
    "foot": "foot",
    "toe": "foot",
}


def bone_part(bone: str) -> str:
    """The part a rig bone belongs to, by :data:`BONE_TO_PART` (head for unlisted bones)."""
    base, _, side = bone.partition(".")
    suffix = {"L": "_l", "R": "_r"}.get(side, "")
    for prefix, part in BONE_TO_PART.items():
        if base == prefix or (base.startswith(prefix) and base[len(prefix) :][:1].isdigit()):
            return part + suffix if part not in ("neck", "upper_torso", "lower_torso") else part
    return "head"


# Landmark name -> the rule that finds it (the docs table is generated from this).
LANDMARK_RULES: dict[str, str] = {
    "top_of_head": "highest vertex",
    "glabella": "most forward mid-sagittal head point in the 4 cm above the sellion",
    "sellion": "least forward mid-sagittal front-profile point 1-7 cm above the nose tip (nose bridge)",
    "pronasale": "most forward head vertex (nose tip)",
    "chin": "lowest mid-sagittal head vertex in front of the neck (menton)",
    "opisthocranion": "most backward head vertex above the sellion's height minus 2 cm",
    "cervicale": "mid-sagittal back vertex at the height of the back of the neck / upper-torso ring (C7)",
    "nuchale": "mid-sagittal back vertex at the height of the back of the head / neck ring",
    "suprasternale": "most forward vertex of the neck / upper-torso ring (jugular notch)",
    "omphalion": "deepest point of the navel: mid-sagittal torso front, most recessed against its neighbours",
    "crotch": "lowest mid-sagittal lower-torso vertex",
    "ear_lateral_{s}": "most lateral head vertex",
    "acromion_{s}": "highest vertex of the upper-arm / upper-torso ring",
    "axilla_{s}": "lowest vertex of the upper-arm / upper-torso ring (armpit)",
    "radiale_{s}": "thumb-side vertex of the upper-arm / forearm ring (lateral elbow)",
    "medial_epicondyle_{s}": "little-finger-side vertex of the upper-arm / forearm ring",
    "stylion_{s}": "thumb-side vertex of the forearm / hand ring (radial styloid)",
    "ulnar_stylion_{s}": "little-finger-side vertex of the forearm / hand ring",
    "dactylion_{s}": "middle-finger vertex farthest from the wrist ring (fingertip)",
    "nipple_{s}": "most forward upper-torso vertex more than 5 cm from the mid-sagittal plane (bust point)",
    "iliac_crest_{s}": "most lateral lower-torso vertex in the top 40% of the part's height",
    "trochanter_{s}": "most lateral thigh or lower-torso vertex, 9 cm above the crotch to 3 cm below the iliac crest",
    "gluteal_{s}": "most backward vertex from 5 cm below to 20 cm above crotch height, on that side (buttock)",
    "knee_lateral_{s}": "most lateral vertex of the thigh / calf ring (lateral femoral epicondyle)",
    "knee_medial_{s}": "most medial vertex of the thigh / calf ring",
    "lateral_malleolus_{s}": "most lateral vertex of the calf / foot ring",
    "medial_malleolus_{s}": "most medial vertex of the calf / foot ring",
    "heel_{s}": "most backward foot vertex",
    "toe_tip_{s}": "most forward foot vertex",
    "side_neck_point_{s}": (
        "neck or upper-torso vertex at the neck's mid-depth (within 1.2 cm), above the acromion less 2 cm, whose "
        "normal is nearest 45° between lateral and up (where the side of the neck turns into the shoulder)"
    ),
    "back_armpit_fold_{s}": (
        "vertex of the upper-arm / upper-torso ring behind the armpit, nearest the height a quarter of the way "
        "armpit to acromion (posterior axillary fold)"
    ),
    "side_waist_{s}": "most lateral torso vertex within 1 cm of the natural waist height",
    "front_waist": "mid-sagittal front torso vertex nearest the natural waist height (15% of the way navel to bust)",
    "back_waist": "mid-sagittal back torso vertex nearest the natural waist height",
    "buttock_back": "mid-sagittal back lower-torso vertex nearest the height of the buttock points",
}


@dataclasses.dataclass(frozen=True, eq=False)
class Template:
    """The template body mesh and its annotations (NumPy arrays, metres).

    Attributes:
        vertices: (V, 3) float64 positions in metres (V = 13,380). Float64 because every
            solve set up on the template (Poisson, deformation gradients) wants it.
        faces: (F, 3) int32 outward-oriented triangles (F = 26,756).
        quads: (Q, 4) int32 the original quads (Q = 13,378); quad q = faces 2q, 2q+1.
        vertex_parts: (V,) int32 part index per vertex, into ``part_names``.
        face_parts: (F,) int32 part index per face.
        part_names: the 16 part names (:data:`PART_NAMES`).
        landmarks: landmark name -> vertex index.
        regions: region name -> sorted vertex indices.
        vertex_bones: (V,) the rig bone with the largest skinning weight, per vertex.
    """

    vertices: np.ndarray
    faces: np.ndarray
    quads: np.ndarray
    vertex_parts: np.ndarray
    face_parts: np.ndarray
    part_names: tuple[str, ...]
    landmarks: dict[str, int]
    regions: dict[str, np.ndarray]
    vertex_bones: tuple[str, ...]

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @cached_property
    def floor_vertices(self) -> np.ndarray:
        """(n,) int64 the vertices that can be a body's lowest: the feet's vertices within 3 cm
        of the template's floor (the soles and the toes). A body standing in correspondence
        touches the floor with some of them, so its floor height is their lowest y."""
        feet = np.flatnonzero(np.isin(self.vertex_parts, [self.part_index("foot_l"), self.part_index("foot_r")]))
        return feet[self.vertices[feet, 1] < 0.03]

    @cached_property
    def edges(self) -> np.ndarray:
        """(E, 2) unique undirected edges."""
        return mesh.edges(self.faces)

    @cached_property
    def vertex_adjacency(self) -> sp.csr_matrix:
        """(V, V) symmetric vertex adjacency."""
        return mesh.vertex_adjacency(self.faces, self.n_vertices)

    @cached_property
    def face_normals(self) -> np.ndarray:
        """(F, 3) unit outward face normals."""
        return mesh.face_normals(self.vertices, self.faces)

    @cached_property
    def face_areas(self) -> np.ndarray:
        """(F,) face areas in m²."""
        return mesh.face_areas(self.vertices, self.faces)

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        """(V, 3) area-weighted unit vertex normals."""
        return mesh.vertex_normals(self.vertices, self.faces)

    @cached_property
    def boundary_loops(self) -> list[np.ndarray]:
        """Ordered boundary loops (empty: the MakeHuman body is closed)."""
        return mesh.boundary_loops(self.faces)

    @property
    def stature(self) -> float:
        """Height from the floor to the top of the head, metres."""
        return float(self.vertices[:, 1].max() - self.vertices[:, 1].min())

    def part_index(self, name: str) -> int:
        """Index of a part by name (raises ``ValueError`` naming the valid parts)."""
        try:
            return self.part_names.index(name)
        except ValueError:
            raise ValueError(f"unknown part {name!r}; parts are {', '.join(self.part_names)}") from None

    def part_vertices(self, name: str) -> np.ndarray:
        """Vertex indices of a part."""
        return np.flatnonzero(self.vertex_parts == self.part_index(name))

    def part_faces(self, name: str) -> np.ndarray:
        """Face indices of a part."""
        return np.flatnonzero(self.face_parts == self.part_index(name))

    def to_trimesh(self, vertices: np.ndarray | None = None):
        """A ``trimesh.Trimesh`` of the template (or of ``vertices`` in correspondence)."""
        import trimesh  # noqa: PLC0415 (here: most commands never need trimesh)

        v = self.vertices if vertices is None else np.asarray(vertices, dtype=np.float64)
        return trimesh.Trimesh(v, self.faces, process=False)


def _vertex_parts_from_weights(n_vertices: int, adjacency: sp.csr_matrix) -> tuple[np.ndarray, list[str]]:
    weights = mpfb.load_skin_weights()
    bones = sorted(weights)
    w = np.zeros((n_vertices, len(bones)))
    for j, bone in enumerate(bones):
        idx, val = weights[bone]
        keep = idx < n_vertices
        w[idx[keep], j] = val[keep]
    if np.any(w.sum(axis=1) <= 0):
        raise ValueError("some body vertices have no skinning weight; cannot derive parts")
    best = w.argmax(axis=1)
    bone_parts = np.array([PART_NAMES.index(bone_part(b)) for b in bones])
    labels = bone_parts[best]
    return _make_parts_connected(labels, adjacency), [bones[i] for i in best]


def _make_parts_connected(labels: np.ndarray, adjacency: sp.csr_matrix) -> np.ndarray:
    """Merge every non-largest component of a part into the neighbouring part it touches most."""
    labels = labels.copy()
    coo = adjacency.tocoo()
    for _ in range(10):
        changed = False
        for p in range(len(PART_NAMES)):
            comp = mesh.connected_components(adjacency, labels == p)
            ids, counts = np.unique(comp[comp >= 0], return_counts=True)
            if len(ids) <= 1:
                continue
            for cid in ids[np.argsort(counts)[:-1]]:
                members = comp == cid
                touch = members[coo.row] & ~members[coo.col]
                neighbour = np.bincount(labels[coo.col[touch]], minlength=len(PART_NAMES))
                labels[members] = int(neighbour.argmax())
                changed = True
        if not changed:
            break
    return labels


def _face_parts(faces: np.ndarray, vertex_parts: np.ndarray) -> np.ndarray:
    fp = vertex_parts[faces]
    a, b, c = fp[:, 0], fp[:, 1], fp[:, 2]
    # Majority of the three corners; with three different parts, the first corner's.
    return np.where((b == c) & (a != b), b, a).astype(np.int32)


def _ring(vertex_parts: np.ndarray, adjacency: sp.csr_matrix, a: int, b: int) -> np.ndarray:
    """Vertices of part ``a`` that have a neighbour in part ``b``."""
    coo = adjacency.tocoo()
    hit = (vertex_parts[coo.row] == a) & (vertex_parts[coo.col] == b)
    return np.unique(coo.row[hit])


def _compute_landmarks(
    v: np.ndarray, parts: np.ndarray, bones: list[str], adjacency: sp.csr_matrix, normals: np.ndarray
) -> dict[str, int]:
    """Apply :data:`LANDMARK_RULES` to the template (see the table there)."""
    pi = PART_NAMES.index
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    allv = np.arange(len(v))

    def argbest(idx: np.ndarray, score: np.ndarray) -> int:
        idx = np.asarray(idx)
        if idx.size == 0:
            raise ValueError("a landmark rule selected no vertex")
        return int(idx[np.argmax(score[idx])])

    def ring(pa: str, pb: str) -> np.ndarray:
        return _ring(parts, adjacency, pi(pa), pi(pb))

    head = allv[parts == pi("head")]
    mid = np.abs(x) < 1e-6  # hm08 is mirror-symmetric: 188 vertices lie exactly on x = 0
    lm: dict[str, int] = {}
    lm["top_of_head"] = argbest(allv, y)
    lm["pronasale"] = argbest(head, z)
    tip = v[lm["pronasale"]]
    bridge = head[mid[head] & (y[head] > tip[1] + 0.01) & (y[head] < tip[1] + 0.07) & (z[head] > tip[2] - 0.03)]
    lm["sellion"] = argbest(bridge, -z)
    sel = v[lm["sellion"]]
    brow = head[mid[head] & (y[head] > sel[1]) & (y[head] < sel[1] + 0.04)]
    lm["glabella"] = argbest(brow, z)
    neck_ring = ring("neck", "upper_torso")
    neck_front = z[allv[parts == pi("neck")]].max()
    chin = head[mid[head] & (z[head] > neck_front)]
    lm["chin"] = argbest(chin, -y)
    lm["opisthocranion"] = argbest(head[y[head] > sel[1] - 0.02], -z)
    back_ring_y = y[neck_ring[z[neck_ring] < 0]].mean()
    nape = allv[mid & (z < 0) & ((parts == pi("neck")) | (parts == pi("upper_torso")))]
    lm["cervicale"] = argbest(nape, -np.abs(y - back_ring_y))
    skull_ring = ring("head", "neck")
    skull_back_y = y[skull_ring[z[skull_ring] < 0]].mean()
    occiput = allv[mid & (z < 0) & ((parts == pi("head")) | (parts == pi("neck")))]
    lm["nuchale"] = argbest(occiput, -np.abs(y - skull_back_y))
    lm["suprasternale"] = argbest(neck_ring, z)
    crotch_cands = allv[(parts == pi("lower_torso")) & mid]
    lm["crotch"] = argbest(crotch_cands, -y)
    crotch_y = y[lm["crotch"]]
    # Navel: mid-sagittal front vertices of the torso; the one most recessed relative to
    # the mean depth of its neighbours (the navel is the one deep pit of the abdomen).
    torso = (parts == pi("lower_torso")) | (parts == pi("upper_torso"))
    front = allv[torso & mid & (z > 0.0)]
    deg = np.asarray(adjacency.sum(axis=1)).ravel()
    mean_nb_z = adjacency @ z / np.maximum(deg, 1)
    band = front[(y[front] > crotch_y + 0.05) & (y[front] < y[lm["suprasternale"]] - 0.2)]
    lm["omphalion"] = argbest(band, mean_nb_z - z)

    for s, sign in (("l", 1.0), ("r", -1.0)):
        sx = sign * x
        side = sx > 0.0

        def part(name: str, s: str = s) -> np.ndarray:
            return allv[parts == pi(f"{name}_{s}")]

        hand = part("hand")
        thumb = np.array([b.startswith("finger1-") for b in bones])
        middle_tip = np.array([b.startswith("finger3-3") for b in bones])
        lm[f"ear_lateral_{s}"] = argbest(head, sx)
        shoulder = ring(f"upper_arm_{s}", "upper_torso")
        lm[f"acromion_{s}"] = argbest(shoulder, y)
        lm[f"axilla_{s}"] = argbest(shoulder, -y)
        elbow = ring(f"upper_arm_{s}", f"forearm_{s}")
        wrist = ring(f"forearm_{s}", f"hand_{s}")
        axis = v[wrist].mean(0) - v[elbow].mean(0)
        axis /= np.linalg.norm(axis)
        to_thumb = v[hand[thumb[hand]]].mean(0) - v[hand].mean(0)
        to_thumb -= axis * (to_thumb @ axis)
        to_thumb /= np.linalg.norm(to_thumb)
        thumbness = v @ to_thumb
        lm[f"radiale_{s}"] = argbest(elbow, thumbness)
        lm[f"medial_epicondyle_{s}"] = argbest(elbow, -thumbness)
        lm[f"stylion_{s}"] = argbest(wrist, thumbness)
        lm[f"ulnar_stylion_{s}"] = argbest(wrist, -thumbness)
        wc = v[wrist].mean(0)
        tips = hand[middle_tip[hand]]
        lm[f"dactylion_{s}"] = argbest(tips, np.linalg.norm(v - wc, axis=1))
        upper = allv[(parts == pi("upper_torso")) & (sx > 0.05)]
        lm[f"nipple_{s}"] = argbest(upper, z)
        lower = allv[(parts == pi("lower_torso")) & side]
        top = y[lower].max()
        lm[f"iliac_crest_{s}"] = argbest(lower[y[lower] > top - 0.4 * (top - crotch_y)], sx)
        hip = allv[((parts == pi(f"thigh_{s}")) | (parts == pi("lower_torso"))) & side]
        crest_y = y[lm[f"iliac_crest_{s}"]]
        band = (y[hip] > crotch_y + 0.09) & (y[hip] < crest_y - 0.03)
        lm[f"trochanter_{s}"] = argbest(hip[band], sx)
        seat = allv[side & (sx > 0.01) & (y > crotch_y - 0.05) & (y < crotch_y + 0.2)]
        lm[f"gluteal_{s}"] = argbest(seat, -z)
        knee = ring(f"thigh_{s}", f"calf_{s}")
        lm[f"knee_lateral_{s}"] = argbest(knee, sx)
        lm[f"knee_medial_{s}"] = argbest(knee, -sx)
        ankle = ring(f"calf_{s}", f"foot_{s}")
        lm[f"lateral_malleolus_{s}"] = argbest(ankle, sx)
        lm[f"medial_malleolus_{s}"] = argbest(ankle, -sx)
        foot = part("foot")
        lm[f"heel_{s}"] = argbest(foot, -z)
        lm[f"toe_tip_{s}"] = argbest(foot, z)
        neck_z = z[parts == pi("neck")].mean()
        base = allv[
            ((parts == pi("neck")) | (parts == pi("upper_torso")))
            & side
            & (np.abs(z - neck_z) < 0.012)
            & (y > y[lm[f"acromion_{s}"]] - 0.02)
        ]
        lm[f"side_neck_point_{s}"] = argbest(base, normals @ np.array([sign, 1.0, 0.0]))
        ax, ac = v[lm[f"axilla_{s}"]], v[lm[f"acromion_{s}"]]
        behind = shoulder[z[shoulder] < ax[2]]
        lm[f"back_armpit_fold_{s}"] = argbest(behind, -np.abs(y - (ax[1] + 0.25 * (ac[1] - ax[1]))))
    waist_y = y[lm["omphalion"]] + 0.15 * (y[lm["nipple_l"]] - y[lm["omphalion"]])
    lm["front_waist"] = argbest(allv[torso & mid & (z > 0)], -np.abs(y - waist_y))
    lm["back_waist"] = argbest(allv[torso & mid & (z < 0)], -np.abs(y - waist_y))
    for s, sign in (("l", 1.0), ("r", -1.0)):
        lm[f"side_waist_{s}"] = argbest(allv[torso & (np.abs(y - waist_y) < 0.01)], sign * x)
    seat_y = y[lm["gluteal_l"]]
    lm["buttock_back"] = argbest(allv[(parts == pi("lower_torso")) & mid & (z < 0)], -np.abs(y - seat_y))
    return lm


def _compute_regions(
    v: np.ndarray, parts: np.ndarray, normals: np.ndarray, landmarks: dict[str, int]
) -> dict[str, np.ndarray]:
    pi = PART_NAMES.index
    allv = np.arange(len(v))
    feet = (parts == pi("foot_l")) | (parts == pi("foot_r"))
    hands = (parts == pi("hand_l")) | (parts == pi("hand_r"))
    top = v[:, 1].max()

    def near(name: str, radius: float) -> np.ndarray:
        return np.linalg.norm(v - v[landmarks[name]], axis=1) < radius

    regions = {
        "hand_l": allv[parts == pi("hand_l")],
        "hand_r": allv[parts == pi("hand_r")],
        "hands": allv[hands],
        "soles": allv[feet & (v[:, 1] < 0.015) & (normals[:, 1] < -0.5)],
        "top_of_head": allv[(parts == pi("head")) & (v[:, 1] > top - 0.04)],
        "armpit_l": allv[near("axilla_l", 0.04)],
        "armpit_r": allv[near("axilla_r", 0.04)],
        "crotch": allv[near("crotch", 0.05)],
    }
    regions["armpits"] = np.union1d(regions["armpit_l"], regions["armpit_r"])
    return regions


_TEMPLATE_CACHE = FileCache(assets.cache_dir, "template")
_DATA_FILES = ("3dobjs/base.obj", "rigs/standard/weights.default.json")


def _derived_key() -> str:
    """What the derived arrays depend on: the data files and the code of their rules."""
    h = hashlib.sha256()
    for rel in _DATA_FILES:
        h.update(assets.file_digest(rel).encode())
    for module in (__file__, mesh.__file__, mpfb.__file__):
        h.update(Path(module).read_bytes())
    return h.hexdigest()[:24]


def _derive(v: np.ndarray, faces: np.ndarray) -> dict[str, np.ndarray]:
    """The template's parts (per vertex, and its bone), landmarks and regions, from the rules."""
    adjacency = mesh.vertex_adjacency(faces, len(v))
    vparts, bones = _vertex_parts_from_weights(len(v), adjacency)
    normals = mesh.vertex_normals(v, faces)
    landmarks = _compute_landmarks(v, vparts, bones, adjacency, normals)
    regions = _compute_regions(v, vparts, normals, landmarks)
    return {
        "vertex_parts": vparts.astype(np.int32),
        "vertex_bones": np.asarray(bones),
        "landmark_names": np.asarray(list(landmarks)),
        "landmark_index": np.asarray(list(landmarks.values()), np.int64),
        **{f"region/{k}": np.asarray(r) for k, r in regions.items()},
    }


@cache
def load_template() -> Template:
    """Load the template body (cached per process; the arrays are read-only).

    Returns:
        A :class:`Template`: 13,380 vertices in metres (Y up, +Z forward, feet at y = 0),
        26,756 outward triangles, the 13,378 source quads, 16 parts, landmarks, regions.

    Example:
        >>> t = load_template()
        >>> t.vertices.shape, t.faces.shape, len(t.part_names)
        ((13380, 3), (26756, 3), 16)
    """
    base = mpfb.load_base_mesh()
    v = base.vertices * mpfb.DECIMETRE
    v[:, 1] -= v[:, 1].min()
    quads = base.quads.astype(np.int32)
    faces = mesh.triangulate_quads(quads)
    derived = _TEMPLATE_CACHE.get(_derived_key(), lambda: _derive(v, faces))
    vparts = derived["vertex_parts"].astype(np.int32)
    fparts = _face_parts(faces, vparts)
    landmarks = {str(n): int(i) for n, i in zip(derived["landmark_names"], derived["landmark_index"], strict=True)}
    regions = {k.removeprefix("region/"): a for k, a in derived.items() if k.startswith("region/")}
    bones = [str(b) for b in derived["vertex_bones"]]
    for arr in (v, faces, quads, vparts, fparts, *regions.values()):
        arr.setflags(write=False)
    return Template(
        vertices=v,
        faces=faces,
        quads=quads,
        vertex_parts=vparts,
        face_parts=fparts,
        part_names=PART_NAMES,
        landmarks=landmarks,
        regions=regions,
        vertex_bones=tuple(bones),
    )
