"""Posing a body: pose parameters, forward kinematics over the skeleton, and linear blend skinning.

**Pose parameters** ``pose`` are a (17, 3) array (any leading batch dimensions):

* rows 0–15: one axis-angle rotation per part, in :data:`springjax.template.PART_NAMES` order
  (head, neck, upper_torso, lower_torso, upper_arm_l, forearm_l, hand_l, upper_arm_r, …): the
  vector's direction is the axis, its length the angle in radians (right-handed), expressed in
  the template's frame (Y up, +Z forward, +X the body's left). Row k turns part k, and everything
  hanging from it, about part k's joint (:mod:`springjax.skeleton`), after its parent's turn;
  the root's row (the lower torso, row 3) is the global rotation, about the pelvis centre;
* row 16: a global translation in metres.

Zero is the template's own pose (the MakeHuman A-pose), so ``pose = 0`` returns the rest body.

**Forward kinematics.** With R_k = exp([θ_k]×) (Rodrigues' formula) and joints j_k of the
shaped rest body, each part's rigid motion G_k(x) = A_k x + b_k is

    G_root = T(t) · T(j_root) R_root T(−j_root),    G_k = G_parent(k) · T(j_k) R_k T(−j_k).

**Linear blend skinning** (the ``"lbs"`` poser): v'_i = Σ_k w_ik G_k(v_i), with the rig's
skinning weights w (V, 16); written as one product, the blended motion M_i = Σ_k w_ik [A_k | b_k]
= (W [A | b])_i, applied to each vertex; W is read sparsely (a vertex has at most 4 nonzero
weights), so posing is one pass over the vertices. :func:`unpose` inverts it per vertex,
v_i = M_i⁻¹-applied(v'_i), which is exact where the rest joints are known.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._typing import AnyArray
from .deformation import PoissonSolver, deformation_matrices
from .skeleton import Skeleton
from .template import Template

__all__ = [
    "EXAMPLE_POSES",
    "N_POSE_ROWS",
    "PoseCorrectives",
    "example_pose",
    "forward_kinematics",
    "lbs",
    "learn_pose_correctives",
    "rodrigues",
    "scape",
    "unpose",
]

N_POSE_ROWS = 17  # 16 part rotations and a translation

# A few poses to try (part -> axis-angle, radians). Left is +X, forward +Z: about +Z a left arm
# rises (a right arm with −Z); about −X a thigh swings forward and about +X a calf bends back.
EXAMPLE_POSES: dict[str, dict[str, tuple[float, float, float]]] = {
    "a_pose": {},
    "t_pose": {"upper_arm_l": (0.0, 0.0, 0.75), "upper_arm_r": (0.0, 0.0, -0.75)},
    "arms_down": {"upper_arm_l": (0.0, 0.0, -0.65), "upper_arm_r": (0.0, 0.0, 0.65)},
    "walk": {
        "thigh_l": (-0.45, 0.0, 0.0),
        "thigh_r": (0.3, 0.0, 0.0),
        "calf_r": (0.5, 0.0, 0.0),
        "upper_arm_l": (0.4, 0.0, -0.5),
        "upper_arm_r": (-0.4, 0.0, 0.5),
        "forearm_r": (-0.5, 0.0, 0.0),
    },
    "sit": {
        "thigh_l": (-1.45, 0.0, 0.0),
        "thigh_r": (-1.45, 0.0, 0.0),
        "calf_l": (1.45, 0.0, 0.0),
        "calf_r": (1.45, 0.0, 0.0),
    },
    "wave": {
        "upper_arm_r": (0.0, 0.0, -1.9),
        "forearm_r": (0.0, 0.0, -0.9),
        "neck": (0.0, 0.35, 0.0),
        "upper_torso": (0.0, 0.0, 0.08),
    },
}


def example_pose(name: str, part_names: tuple[str, ...]) -> np.ndarray:
    """The (17, 3) pose array of :data:`EXAMPLE_POSES` ``[name]`` (parts in ``part_names`` order).

    >>> from springjax.template import PART_NAMES
    >>> example_pose("t_pose", PART_NAMES)[PART_NAMES.index("upper_arm_l")]
    array([0.  , 0.  , 0.75])
    """
    if name not in EXAMPLE_POSES:
        raise ValueError(f"unknown pose {name!r}; known: {sorted(EXAMPLE_POSES)}")
    out = np.zeros((N_POSE_ROWS, 3))
    for part, rot in EXAMPLE_POSES[name].items():
        out[part_names.index(part)] = rot
    return out


def rodrigues(theta: Float[AnyArray, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """Rotation matrices (…, 3, 3) of axis-angle vectors (…, 3): R = I + sin φ K + (1 − cos φ) K².

    K is the cross-product matrix of the unit axis θ/φ, φ = ‖θ‖. Written with sin φ/φ and
    (1 − cos φ)/φ² (their Taylor series below φ = 1e-4), so R and its derivative are finite
    and exact at θ = 0.
    """
    theta = jnp.asarray(theta)
    sq = jnp.sum(theta * theta, axis=-1)
    small = sq < 1e-8
    safe = jnp.where(small, 1.0, sq)
    phi = jnp.sqrt(safe)
    a = jnp.where(small, 1.0 - sq / 6.0, jnp.sin(phi) / phi)
    b = jnp.where(small, 0.5 - sq / 24.0, (1.0 - jnp.cos(phi)) / safe)
    x, y, z = theta[..., 0], theta[..., 1], theta[..., 2]
    zero = jnp.zeros_like(x)
    k = jnp.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(*theta.shape[:-1], 3, 3)
    eye = jnp.eye(3, dtype=theta.dtype)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def forward_kinematics(
    skeleton: Skeleton, pose: Float[AnyArray, "*batch 17 3"], joints: Float[AnyArray, "*batch 16 3"]
) -> tuple[Float[Array, "*batch 16 3 3"], Float[Array, "*batch 16 3"]]:
    """Each part's rigid motion ``(A (…, 16, 3, 3), b (…, 16, 3))`` for ``pose`` (…, 17, 3) and
    rest joints (…, 16, 3): x ↦ A_k x + b_k (see the module docstring)."""
    pose = jnp.asarray(pose)
    if pose.shape[-2:] != (N_POSE_ROWS, 3):
        raise ValueError(f"pose must have shape (..., {N_POSE_ROWS}, 3): 16 axis-angle rows and a translation")
    rot = rodrigues(pose[..., :16, :])
    a: list = [None] * 16
    b: list = [None] * 16
    for k in skeleton.order:
        a[k], b[k] = _part_motion(skeleton, k, rot, joints[..., k, :], pose[..., 16, :], a, b)
    return jnp.stack(a, axis=-3), jnp.stack(b, axis=-2)


def _part_motion(skeleton: Skeleton, k: int, rot, joint, translation, a: list, b: list):
    """(A_k, b_k) of part k from its rotation, rest joint and its parent's (A, b) already in ``a``, ``b``."""
    r = rot[..., k, :, :]
    local_b = joint - jnp.einsum("...ij,...j->...i", r, joint)  # T(j) R T(−j): x ↦ R x + (j − R j)
    p = int(skeleton.parents[k])
    if p < 0:
        return r, local_b + translation
    return a[p] @ r, jnp.einsum("...ij,...j->...i", a[p], local_b) + b[p]


def _blended(skeleton: Skeleton, pose, joints, rows=None):
    """Per-vertex blended motion M (…, V, 3, 4) = W [A | b] (of the vertices ``rows`` only, if given).

    Read from the sparse :attr:`~springjax.skeleton.Skeleton.skin_slots`: M_i = Σ_s w_is
    [A | b]_{p_is} over vertex i's few nonzero weights, gathered, which equals the product with
    the dense (V, 16) weights and fuses with what follows into one pass over the vertices.
    """
    a, b = forward_kinematics(skeleton, pose, joints)
    motion = jnp.concatenate([a, b[..., None]], axis=-1)  # (…, 16, 3, 4)
    parts: AnyArray = skeleton.skin_slots[0]
    weights = jnp.asarray(skeleton.skin_slots[1], dtype=motion.dtype)
    if rows is not None:
        rows = jnp.asarray(rows)  # may be traced
        parts, weights = jnp.asarray(parts)[rows], weights[rows]
    return sum(weights[:, s, None, None] * motion[..., parts[:, s], :, :] for s in range(parts.shape[1]))


def lbs(
    skeleton: Skeleton,
    vertices: Float[AnyArray, "*batch V 3"],
    pose: Float[AnyArray, "*batch 17 3"],
    joints: Float[AnyArray, "*batch 16 3"] | None = None,
    rows: Int[AnyArray, " R"] | None = None,
) -> Float[Array, "*batch V 3"]:
    """Posed vertices (…, V, 3) of rest bodies (…, V, 3) by linear blend skinning.

    Args:
        skeleton: the template's :class:`~springjax.skeleton.Skeleton`.
        vertices: rest bodies in the template's pose.
        pose: (…, 17, 3) pose parameters (module docstring).
        joints: the rest joints; by default ``skeleton.joints(vertices)``.
        rows: pose only these template vertices; ``vertices`` then holds just those rows, in
            this order, and ``joints`` must be given (they need the whole body).

    Example:
        >>> from springjax.skeleton import load_skeleton
        >>> from springjax.template import load_template
        >>> s, t = load_skeleton(), load_template()
        >>> pose = jnp.zeros((17, 3)).at[10].set(jnp.array([-1.0, 0.0, 0.0]))  # left thigh forward
        >>> v = lbs(s, t.vertices, pose)
        >>> knee = t.part_index("calf_l")
        >>> bool(s.joints(v)[knee, 2] > s.template_joints[knee, 2] + 0.2)  # the knee came forward
        True
    """
    v = jnp.asarray(vertices)
    pose = jnp.asarray(pose, dtype=v.dtype)
    if rows is not None and joints is None:
        raise ValueError("lbs(..., rows=...) needs the rest joints: pass joints=skeleton.joints(whole_body)")
    joints = skeleton.joints(v) if joints is None else joints
    m = _blended(skeleton, pose, joints, rows)
    # Elementwise, fused with the gathers into one loop, not a batch of 3 × 3 products.
    return m[..., 0] * v[..., 0:1] + m[..., 1] * v[..., 1:2] + m[..., 2] * v[..., 2:3] + m[..., 3]


def unpose(
    skeleton: Skeleton,
    vertices: Float[AnyArray, "*batch V 3"],
    pose: Float[AnyArray, "*batch 17 3"],
    joints: Float[AnyArray, "*batch 16 3"] | None = None,
    iterations: int = 4,
) -> Float[Array, "*batch V 3"]:
    """Rest bodies (…, V, 3) of bodies (…, V, 3) posed by :func:`lbs` with ``pose``.

    Each vertex's blended motion is inverted: v = M_A⁻¹ (v' − M_b). The rest joints, unless
    given, are not known. They are the root of F(J) = W·unpose(v', J) − J (the rest body's own
    regressed joints), found by ``iterations`` Newton steps J ← J − (∂F/∂J)⁻¹ F(J) (a 48 × 48
    Jacobian by forward differentiation, on the regressor's vertices only) from the posed
    body's joints carried back through their parents' motions (a joint moves with its parent:
    j'_k = G_parent(k)(j_k)). Newton converges quadratically from that start: the default 4
    steps bring random poses of 0.4 rad per joint back to 1e-6 m (``tests/test_pose.py``).
    """
    v = jnp.asarray(vertices)
    pose = jnp.asarray(pose, dtype=v.dtype)
    if v.ndim > 2 or pose.ndim > 2:  # one solve per body
        lead = jnp.broadcast_shapes(v.shape[:-2], pose.shape[:-2])
        vs = jnp.broadcast_to(v, (*lead, *v.shape[-2:])).reshape(-1, *v.shape[-2:])
        ps = jnp.broadcast_to(pose, (*lead, *pose.shape[-2:])).reshape(-1, *pose.shape[-2:])
        if joints is None:
            out = jax.vmap(lambda x, p: unpose(skeleton, x, p, None, iterations))(vs, ps)
        else:
            js = jnp.broadcast_to(joints, (*lead, 16, 3)).reshape(-1, 16, 3)
            out = jax.vmap(lambda x, p, j: unpose(skeleton, x, p, j, iterations))(vs, ps, js)
        return out.reshape(*lead, *v.shape[-2:])

    def back(j, rows=None):
        m = _blended(skeleton, pose, j, rows)
        x = v if rows is None else v[..., rows, :]
        return jnp.einsum("...vij,...vj->...vi", jnp.linalg.inv(m[..., :3]), x - m[..., 3])

    if joints is not None:
        return back(joints)
    # The joints read only the regressor's vertices, so the fixed point is solved on those.
    support, index, weights = skeleton.support

    def residual(j):
        sub = back(j, support)
        return jnp.sum(jnp.asarray(weights, v.dtype)[..., None] * sub[..., index, :], axis=-2) - j

    def newton(_, j):
        jac = jax.jacfwd(residual)(j).reshape(48, 48)
        return j - jnp.linalg.solve(jac, residual(j).reshape(48)).reshape(16, 3)

    return back(jax.lax.fori_loop(0, iterations, newton, _carried_back(skeleton, skeleton.joints(v), pose)))


def _carried_back(skeleton: Skeleton, posed, pose):
    """A first guess of the rest joints: the posed body's joints, each carried back through its
    parent's motion (a joint moves with its parent part: j'_k = G_parent(k)(j_k))."""
    rot = rodrigues(pose[..., :16, :])
    rest: list = [None] * 16
    a: list = [None] * 16
    b: list = [None] * 16
    for k in skeleton.order:
        p = int(skeleton.parents[k])
        if p < 0:
            rest[k] = posed[..., k, :] - pose[..., 16, :]
        else:
            rest[k] = jnp.linalg.solve(a[p], (posed[..., k, :] - b[p])[..., None])[..., 0]
        a[k], b[k] = _part_motion(skeleton, k, rot, rest[k], pose[..., 16, :], a, b)
    return jnp.stack(rest, axis=-2)


def _nearest_rotation(m, steps: int = 6):
    """The rotation nearest each (…, 3, 3) matrix, by Newton's polar iteration M ← (M + M⁻ᵀ)/2.

    Smooth and differentiable (unlike an SVD, whose derivative is undefined where singular
    values repeat, as they do for a blend of rotations); a blend of rotations less than 180°
    apart converges in a few steps.
    """
    for _ in range(steps):
        m = 0.5 * (m + jnp.swapaxes(jnp.linalg.inv(m), -1, -2))
    return m


def scape(
    skeleton: Skeleton,
    template: Template,
    solver: PoissonSolver,
    vertices: Float[AnyArray, "V 3"],
    pose: Float[AnyArray, "17 3"],
    joints: Float[AnyArray, "16 3"] | None = None,
    correctives: "PoseCorrectives | None" = None,
) -> Float[Array, "V 3"]:
    """A rest body posed the SCAPE way: rotated deformation matrices glued by the Poisson solve.

    SCAPE writes a posed triangle as v = R S Q ê (paper §IV-A): the shape deformation S_k of
    triangle k (:func:`~springjax.deformation.deformation_matrices` of the rest body), turned by
    its part's rotation R, after the pose-dependent deformation Q_k(θ) of ``correctives``
    (:func:`learn_pose_correctives`; Q = I without them). Near a joint R_k is the
    rotation nearest the blend Σ_p w̄_kp A_p of the parts' world rotations (w̄: the skinning
    weights averaged over the triangle's corners), so the solve glues the parts smoothly instead
    of tearing them. The prefactored :class:`~springjax.deformation.PoissonSolver` then finds
    the vertices, y* = argmin Σ_k Σ_edges ‖R_k S_k ê − (y_b − y_a)‖², with no refactorisation
    per pose (its derivative rules make the pose differentiable), and the body is placed so its
    root part's vertices have the centroid the root's rigid motion gives them.

    Args:
        skeleton, template, solver: of the template.
        vertices: (V, 3) one rest body; pose: (17, 3); joints: its rest joints (regressed by default).
        correctives: learnt :class:`PoseCorrectives`, or ``None`` (Q = I).
    """
    v = jnp.asarray(vertices)
    pose = jnp.asarray(pose, dtype=v.dtype)
    joints = skeleton.joints(v) if joints is None else joints
    a, b = forward_kinematics(skeleton, pose, joints)
    s = deformation_matrices(template, v, check=False)
    if correctives is not None:
        s = s @ correctives(pose)
    y = solver(_rotations(skeleton, template, pose, joints) @ s)
    root = np.flatnonzero(np.asarray(template.vertex_parts) == skeleton.root)
    placed = jnp.mean(v[root], axis=0) @ a[skeleton.root].T + b[skeleton.root]
    return y + (placed - jnp.mean(y[root], axis=0))


MAX_ADJACENT = 4  # pose rows one part's correctives read: its own joint and its children's


def _adjacent_rows(skeleton: Skeleton) -> np.ndarray:
    """(16, MAX_ADJACENT) per part, the pose rows of the joints at its ends (its own, its
    children's), padded with −1. The root's own row is the global rotation, which deforms
    nothing, so it is left out."""
    out = np.full((16, MAX_ADJACENT), -1, np.int32)
    for k in range(16):
        rows = ([] if k == skeleton.root else [k]) + [int(c) for c in np.flatnonzero(skeleton.parents == k)]
        out[k, : len(rows)] = rows[:MAX_ADJACENT]
    return out


@dataclasses.dataclass(frozen=True)
class PoseCorrectives:
    """SCAPE's pose-dependent deformations Q_k(θ), linear in the rotations of the part's joints.

    vec(Q_k) = vec(I) + A_k φ_k(θ), with φ_k the axis-angle rows of the joints at the ends of
    triangle k's part (:func:`_adjacent_rows`) and a constant 1: (F, 9, 3·MAX_ADJACENT + 1)
    coefficients A. All-zero coefficients give Q = I (no correctives).

    Attributes:
        coefficients: (F, 9, 3·MAX_ADJACENT + 1) A.
        rows: (F, MAX_ADJACENT) the pose rows each triangle reads (−1: none).
    """

    coefficients: np.ndarray
    rows: np.ndarray

    def features(self, pose):
        """(…, F, 3·MAX_ADJACENT + 1) φ(θ): the adjacent rows (0 where none) and a 1."""
        pose = jnp.asarray(pose)
        rows = jnp.asarray(np.maximum(self.rows, 0))
        picked = jnp.where(jnp.asarray(self.rows >= 0)[..., None], pose[..., rows, :], 0.0)
        flat = picked.reshape(*picked.shape[:-2], -1)
        return jnp.concatenate([flat, jnp.ones((*flat.shape[:-1], 1), flat.dtype)], axis=-1)

    def __call__(self, pose):
        """Q (…, F, 3, 3) for ``pose`` (…, 17, 3)."""
        phi = self.features(pose)
        a = jnp.asarray(self.coefficients, phi.dtype)
        q = jnp.einsum("fcr,...fr->...fc", a, phi).reshape(*phi.shape[:-1], 3, 3)
        return q + jnp.eye(3, dtype=phi.dtype)


def _rotations(skeleton: Skeleton, template: Template, pose, joints):
    """R_k (F, 3, 3): the rotation nearest the skin-weight blend of the parts' world rotations."""
    a, _ = forward_kinematics(skeleton, pose, joints)
    wf = jnp.asarray(skeleton.skin_weights[np.asarray(template.faces)].mean(axis=1), dtype=a.dtype)
    return _nearest_rotation(jnp.einsum("fk,...kij->...fij", wf, a))


def learn_pose_correctives(
    skeleton: Skeleton,
    template: Template,
    rest: Float[AnyArray, "V 3"],
    meshes: Float[AnyArray, "N V 3"],
    poses: Float[AnyArray, "M 17 3"],  # M = N, checked below with a clear message
    ridge: float = 1e-3,
) -> PoseCorrectives:
    """Fit SCAPE's pose correctives Q from one body seen in several poses (meshes in correspondence).

    For posed mesh i, triangle k's deformation matrix D_k⁽ⁱ⁾ (relative to the template) is
    modelled as R_k⁽ⁱ⁾ S_k Q_k⁽ⁱ⁾ (paper §IV-A), with S_k the rest body's and R_k⁽ⁱ⁾ the
    blended part rotation of :func:`scape`; so the observed Q_k⁽ⁱ⁾ = S_k⁻¹ R_k⁽ⁱ⁾ᵀ D_k⁽ⁱ⁾, and
    per triangle A_k solves the ridge least squares

        min_A Σ_i ‖vec(Q_k⁽ⁱ⁾) − vec(I) − A φ_k(θ⁽ⁱ⁾)‖² + ridge·‖A‖².

    **What it needs:** the same person in many poses, registered to the template (SCAPE used
    about 70 poses of one person). No free dataset has that; from posed bodies springjax makes
    itself, the learner recovers the pose-dependent part of that poser (see
    ``benchmarks/pose.py``). With none given, use ``None`` for the correctives: Q = I.

    Args:
        skeleton, template: of the template. rest: (V, 3) the body in the template's pose.
        meshes: (N, V, 3) the same body posed; poses: (N, 17, 3) their poses.
        ridge: the penalty on the coefficients (features are radians).
    """
    rest = jnp.asarray(rest)
    meshes = jnp.asarray(meshes, rest.dtype)
    poses = jnp.asarray(poses, rest.dtype)
    if meshes.ndim != 3 or poses.shape != (meshes.shape[0], N_POSE_ROWS, 3):
        raise ValueError(
            f"meshes (N, V, 3) and poses (N, {N_POSE_ROWS}, 3) must match, got {meshes.shape}, {poses.shape}"
        )
    joints = skeleton.joints(rest)
    s_inv = jnp.linalg.inv(deformation_matrices(template, rest, check=False))
    d = deformation_matrices(template, meshes, check=False)  # (N, F, 3, 3)
    r = jax.vmap(lambda p: _rotations(skeleton, template, p, joints))(poses)
    q = s_inv @ jnp.swapaxes(r, -1, -2) @ d - jnp.eye(3, dtype=rest.dtype)  # (N, F, 3, 3)
    rows = _adjacent_rows(skeleton)[np.asarray(template.face_parts)]
    zero = PoseCorrectives(np.zeros((len(rows), 9, 3 * MAX_ADJACENT + 1)), rows)
    phi = zero.features(poses)  # (N, F, R)
    gram = jnp.einsum("nfr,nfs->frs", phi, phi) + ridge * jnp.eye(phi.shape[-1], dtype=phi.dtype)
    rhs = jnp.einsum("nfr,nfc->frc", phi, q.reshape(*q.shape[:-2], 9))
    coef = jnp.linalg.solve(gram, rhs)  # (F, R, 9)
    return PoseCorrectives(np.asarray(jnp.swapaxes(coef, -1, -2)), rows)
