"""A skeleton for every body in correspondence: a kinematic tree over the 16 parts, joint centres
regressed linearly from the vertices, and skinning weights.

**The tree.** Each part hangs from its parent at one joint (:data:`PARENT`): the lower torso is
the root, hung at the pelvis; the upper torso at the waist, the neck at its base, the head at
the skull's base; the upper arms at the shoulders, the forearms at the elbows, the hands at the
wrists; the thighs at the hips, the calves at the knees, the feet at the ankles. Joint k is part
k's (:data:`springjax.template.PART_NAMES` order).

**Joint centres.** The MakeHuman default rig (``rigs/standard/rig.default.json``, CC0) places
each bone's head at the centre of a small helper cube of the base mesh (``joint-l-elbow``, …).
The joint of part k is the head of the part's root-most bone (the bone whose parent belongs to
another part): ``upperarm01.L`` for the left upper arm, ``spine03`` for the upper torso, the
``joint-pelvis`` cube for the root. The helper cubes are not part of the body, so each joint is
regressed from body vertices, as SMPL's joint regressor does: J = W V with a fixed sparse W
(16 × V). Row k is the non-negative weight vector w closest to the uniform weights u over the
candidate vertices C_k (the boundary ring between part k and its parent, grown by
:data:`RING_GROWTH` rings of neighbours into both parts, more where the joint is not yet inside
them; the lower torso within :data:`ROOT_RADIUS` of the pelvis for the root)
that reproduces the rig's joint on the template exactly:

    min_w ‖w − u‖²  subject to  Σ_i w_i = 1,  Σ_i w_i v_i = j_k (template),  w ≥ 0

(solved as a bounded least-squares problem with the constraints weighted by :data:`TIGHT`). The
weights sum to 1, so the joints move with any rigid motion or scaling of the body, and they are
convex combinations of vertices near the joint, so they stay inside that stretch of the body.

**Skinning weights** are the default rig's per-bone weights summed per part and normalised,
(V, 16), what linear blend skinning (:mod:`springjax.pose`) blends the parts' motions with.
"""

import hashlib
import json
from functools import cache

import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jaxtyping import Array, Float

from . import assets, mpfb
from ._typing import AnyArray
from .store import FileCache, sparse_arrays, sparse_matrix
from .template import Template, bone_part, load_template

__all__ = ["JOINT_BONES", "PARENT", "Skeleton", "load_skeleton", "skeleton_for"]

# Part -> its parent part (the root, the lower torso, has none).
PARENT: dict[str, str | None] = {
    "lower_torso": None,
    "upper_torso": "lower_torso",
    "neck": "upper_torso",
    "head": "neck",
    "upper_arm_l": "upper_torso",
    "forearm_l": "upper_arm_l",
    "hand_l": "forearm_l",
    "upper_arm_r": "upper_torso",
    "forearm_r": "upper_arm_r",
    "hand_r": "forearm_r",
    "thigh_l": "lower_torso",
    "calf_l": "thigh_l",
    "foot_l": "calf_l",
    "thigh_r": "lower_torso",
    "calf_r": "thigh_r",
    "foot_r": "calf_r",
}
# Part -> the default rig's bone whose head is the part's joint (see the module docstring).
JOINT_BONES: dict[str, str] = {
    "lower_torso": "pelvis.L",  # its head is the joint-pelvis cube, the pelvis centre
    "upper_torso": "spine03",
    "neck": "neck01",
    "head": "head",
    "upper_arm_l": "upperarm01.L",
    "forearm_l": "lowerarm01.L",
    "hand_l": "wrist.L",
    "upper_arm_r": "upperarm01.R",
    "forearm_r": "lowerarm01.R",
    "hand_r": "wrist.R",
    "thigh_l": "upperleg01.L",
    "calf_l": "lowerleg01.L",
    "foot_l": "foot.L",
    "thigh_r": "upperleg01.R",
    "calf_r": "lowerleg01.R",
    "foot_r": "foot.R",
}
MAX_GROWTH = 12
ROOT_RADIUS = 0.15  # the root joint's candidates: lower-torso vertices this close to the pelvis centre
RING_GROWTH = 3  # rings of neighbours a joint's candidate vertices reach beyond the part boundary
TIGHT = 1e4  # weight of the regressor's constraints (per metre) against the closeness to uniform


class Skeleton:
    """The kinematic tree, the joint regressor and the skinning weights of one template.

    Attributes:
        part_names: the 16 parts, in :data:`~springjax.template.PART_NAMES` order; joint k is part k's.
        parents: (16,) int, each part's parent index (−1 for the root).
        order: the parts in an order where every parent comes before its children.
        regressor: (16, V) scipy CSR matrix W, J = W V.
        skin_weights: (V, 16) float64, rows summing to 1 (cast to the bodies' dtype when used).
        skin_slots: ``(parts (V, S) int32, weights (V, S) float64)``, the same weights stored
            sparsely: each vertex's S nonzero weights (S: the most any vertex has, 4 for the
            MakeHuman rig), padded with weight 0 on part 0. Skinning gathers them instead of
            multiplying by the mostly-zero (V, 16) matrix.
        template_joints: (16, 3) the template's joints (= W V_template; the rig's, to 1e-6 m).

    Args:
        template: the template the bodies correspond to.
        rig_joints: each part's joint to reproduce (metres); ``None`` for the default rig's
            (:func:`rig_joints`), whose regressor is kept in the cache folder.
        bone_weights: the rig's skinning weights per bone (:func:`springjax.mpfb.load_skin_weights`).

    Example:
        >>> s = load_skeleton()
        >>> s.part_names[s.root], s.parent_of("forearm_l")
        ('lower_torso', 'upper_arm_l')
    """

    def __init__(self, template: Template, rig_joints: dict[str, np.ndarray] | None, bone_weights: dict):
        self.part_names = tuple(template.part_names)
        index = {n: i for i, n in enumerate(self.part_names)}
        self.parents = np.array([index.get(PARENT[n] or "", -1) for n in self.part_names])
        self.root = int(np.flatnonzero(self.parents < 0)[0])
        order: list[int] = []
        seen: set[int] = set()
        while len(order) < len(self.part_names):
            for k, p in enumerate(self.parents):
                if k not in seen and (p < 0 or p in seen):
                    order.append(k)
                    seen.add(k)
        self.order = tuple(order)
        if rig_joints is None:
            self.regressor = _stored_regressor(template, self.parents)
        else:
            self.regressor = _regressor(template, self.parents, np.stack([rig_joints[n] for n in self.part_names]))
        self.skin_weights = _skin_weights(template, bone_weights)
        self.skin_slots = _slots(self.skin_weights)
        self.template_joints = self.regressor @ np.asarray(template.vertices, np.float64)
        w = self.regressor.tocoo()
        width = int(np.bincount(w.row, minlength=len(self.part_names)).max())
        idx = np.zeros((len(self.part_names), width), np.int32)
        val = np.zeros((len(self.part_names), width), np.float64)
        fill = np.zeros(len(self.part_names), int)
        for r, c, x in zip(w.row, w.col, w.data, strict=True):
            idx[r, fill[r]], val[r, fill[r]] = c, x
            fill[r] += 1
        self._index, self._weights = idx, val
        self._dense = self.regressor.toarray()
        support, local = np.unique(idx, return_inverse=True)
        self.support = (support.astype(np.int32), local.reshape(idx.shape).astype(np.int32), val)
        """(S,) the vertices the regressor reads, (16, width) each weight's position in them, the weights."""

    def parent_of(self, part: str) -> str | None:
        """The name of ``part``'s parent (``None`` for the root)."""
        p = self.parents[self.part_names.index(part)]
        return None if p < 0 else self.part_names[p]

    def joints(self, vertices: Float[AnyArray, "*batch V 3"]) -> Float[Array, "*batch 16 3"]:
        """Joint centres (…, 16, 3) of bodies (…, V, 3) in correspondence: J = W V.

        A fixed sparse linear map, so it is exact under ``jit``, ``vmap`` and ``grad``, and it
        commutes with translating, rotating and scaling the body.
        """
        v = jnp.asarray(vertices)
        if v.ndim == 2:
            w = jnp.asarray(self._weights, dtype=v.dtype)
            return jnp.sum(w[..., None] * v[self._index], axis=-2)
        # A batch: one product with the dense (16, V) regressor beats gathering per body.
        return jnp.einsum("jv,...vc->...jc", jnp.asarray(self._dense, dtype=v.dtype), v)


_REGRESSOR_CACHE = FileCache(assets.cache_dir, "regressor")
_REGRESSOR_FORMAT = 2  # bump when _regressor or _nearest_uniform change (2: the files' digests in the key)


def _stored_regressor(template: Template, parents: np.ndarray) -> sp.csr_matrix:
    """:func:`_regressor` for the default rig's joints (:func:`rig_joints`), kept in the cache
    folder: placing the rig parses the whole base mesh and each joint is a small bounded
    least-squares problem, work that every posing process would otherwise repeat.

    The key hashes what the weights derive from: the template's vertices and parts, the
    parents, and the rig and base-mesh files."""
    h = hashlib.sha256(f"{_REGRESSOR_FORMAT}".encode())
    for a in (template.vertices, template.vertex_parts, parents):
        h.update(np.ascontiguousarray(a).tobytes())
    for rel in ("rigs/standard/rig.default.json", "3dobjs/base.obj"):
        h.update(assets.file_digest(rel).encode())  # the manifest's sha256: the files are not read

    def build() -> dict[str, np.ndarray]:
        joints = rig_joints(template)
        return sparse_arrays(_regressor(template, parents, np.stack([joints[n] for n in template.part_names])))

    return sparse_matrix(_REGRESSOR_CACHE.get(h.hexdigest()[:24], build))


def _regressor(template: Template, parents: np.ndarray, targets: np.ndarray) -> sp.csr_matrix:
    """W (16, V): per joint, the non-negative weights nearest uniform that reproduce ``targets``."""
    v = np.asarray(template.vertices, np.float64)
    parts = np.asarray(template.vertex_parts)
    adjacency = template.vertex_adjacency
    rows, cols, vals = [], [], []
    a = adjacency.tocoo()
    for k, p in enumerate(parents):
        if p < 0:
            near = np.linalg.norm(v - targets[k], axis=1) < ROOT_RADIUS
            w, cand, miss = _nearest_uniform(v, np.flatnonzero((parts == k) & near), targets[k])
        else:
            cross = ((parts[a.row] == k) & (parts[a.col] == p)) | ((parts[a.row] == p) & (parts[a.col] == k))
            mask = np.zeros(len(v), bool)
            mask[a.row[cross]] = True
            # Grow the ring until the joint is a convex combination of it (3 rings for most joints).
            for growth in range(1, MAX_GROWTH + 1):
                mask |= (adjacency @ mask.astype(np.float64)) > 0
                if growth < RING_GROWTH:
                    continue
                w, cand, miss = _nearest_uniform(v, np.flatnonzero(mask & ((parts == k) | (parts == p))), targets[k])
                if miss <= 1e-5:
                    break
        if miss > 1e-5:
            raise assets.AssetError(
                f"the joint of {template.part_names[k]} is not a convex combination of the vertices round "
                f"its part boundary (off by {1000 * miss:.2f} mm): the rig does not fit this template"
            )
        keep = w > 0
        rows += [k] * int(keep.sum())
        cols += list(cand[keep])
        vals += list(w[keep])
    return sp.csr_matrix((vals, (rows, cols)), shape=(len(parents), len(v)))


def _nearest_uniform(v: np.ndarray, cand: np.ndarray, target: np.ndarray):
    """(w, cand, miss): min ‖w − u‖² s.t. Σw = 1, Σ w v = target, w ≥ 0 (constraints weighted)."""
    from scipy.optimize import lsq_linear  # noqa: PLC0415 (here: only building a skeleton needs it)

    n = len(cand)
    a_mat = np.vstack([np.eye(n), TIGHT * np.vstack([np.ones(n), v[cand].T])])
    b_vec = np.concatenate([np.full(n, 1.0 / n), TIGHT * np.concatenate([[1.0], target])])
    w = lsq_linear(a_mat, b_vec, bounds=(0.0, np.inf), method="bvls").x
    w[w < 1e-9] = 0.0
    w /= w.sum()
    return w, cand, float(np.linalg.norm(w @ v[cand] - target))


def _skin_weights(template: Template, bone_weights: dict) -> np.ndarray:
    """(V, 16): the rig's bone weights summed per part, rows normalised (a vertex no bone
    weighs takes its own part)."""
    out = np.zeros((template.n_vertices, len(template.part_names)))
    for bone, (idx, w) in bone_weights.items():
        ok = idx < template.n_vertices
        out[idx[ok], template.part_index(bone_part(bone))] += w[ok]
    empty = out.sum(axis=1) == 0
    out[np.flatnonzero(empty), np.asarray(template.vertex_parts)[empty]] = 1.0
    return out / out.sum(axis=1, keepdims=True)


def _slots(weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each row's nonzero entries, largest first: (V, S) column indices and values, S the most
    nonzeros of any row, short rows padded with (0, 0.0). Exact: Σ_s values[v, s]·X[parts[v, s]]
    equals weights[v] @ X for any X."""
    width = max(1, int((weights > 0).sum(axis=1).max()))
    parts = np.argsort(-weights, axis=1, kind="stable")[:, :width]
    values = np.take_along_axis(weights, parts, axis=1)
    return np.where(values > 0, parts, 0).astype(np.int32), values


def rig_joints(template: Template) -> dict[str, np.ndarray]:
    """The default rig's joint of each part on the template (metres, the template's frame)."""
    rig = json.loads(assets.read_bytes("rigs/standard/rig.default.json"))
    verts, _, _, _ = mpfb.parse_obj(assets.read_bytes("3dobjs/base.obj").decode("utf-8"))
    groups = mpfb.load_vertex_groups()
    body = mpfb.load_base_mesh().vertices
    # The template is the body in metres with its lowest vertex on y = 0; the helpers move with it.
    v = (verts - [0.0, body[:, 1].min(), 0.0]) * mpfb.DECIMETRE
    out = {}
    for part, bone in JOINT_BONES.items():
        head = rig[bone]["head"]
        if head["strategy"] == "CUBE":
            out[part] = v[groups[head["cube_name"]]].mean(axis=0)
        elif head["strategy"] == "MEAN":
            out[part] = v[head["vertex_indices"]].mean(axis=0)
        else:
            out[part] = v[head["vertex_index"]]
    if not np.allclose(v[: template.n_vertices], template.vertices, atol=1e-6):
        raise assets.AssetError("the base mesh does not match the template; the rig cannot be placed")
    return out


@cache
def load_skeleton() -> Skeleton:
    """The skeleton of the default template (built once per process from the rig)."""
    t = load_template()
    return Skeleton(t, None, mpfb.load_skin_weights())


_OTHERS: dict[int, tuple[Template, Skeleton]] = {}


def skeleton_for(template: Template) -> Skeleton:
    """The skeleton of ``template``: :func:`load_skeleton` for the default one, else built once
    per template object (the rig is placed by the MakeHuman base mesh, so ``template`` must be it)."""
    if template is load_template():
        return load_skeleton()
    if id(template) not in _OTHERS or _OTHERS[id(template)][0] is not template:
        _OTHERS[id(template)] = (template, Skeleton(template, None, mpfb.load_skin_weights()))
    return _OTHERS[id(template)][1]
