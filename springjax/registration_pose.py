"""The markerless start of a registration: which way the scan stands, then its pose and shape.

A scan from a phone, a depth camera or a booth has no markers, stands in its own frame (Y up or
Z up, facing anywhere) and in its own pose. :func:`orient` and :func:`fit_pose_shape` put the
model body on it from the points alone; :func:`springjax.register` then runs its free-form
rounds from there.

**Orientation** (:func:`orient`). A standing body is longest along its vertical and thinnest
front to back, so the principal axes of the points e₁ ≥ e₂ ≥ e₃ (by spread) give the up axis
±e₁ and the facing ±e₃ (with a given ``up``: the thinnest horizontal direction). The four sign
choices are scored by the symmetric trimmed chamfer distance between the turned points and the
model's mean body (the median nearest-point distance each way): upside down puts the head at the
feet, backwards puts the toes at the heels, and both cost centimetres where the right choice
costs millimetres. A given ``up`` or ``forward`` removes its sign from the choice.

**Pose and shape** (:func:`fit_pose_shape`, SCAPE-style pose/shape separation with linear blend
skinning as the poser). The model body with whitened PCA coefficients z, posed with θ (16 joint
rotations, the root's included, and a translation; :mod:`springjax.pose`),

    x(z, θ) = LBS(y(z), θ, J(y(z))),     y(z) = (z σ) B + c,   J = W y  (the joint regressor),

is fitted in ICP iterations, each a Gauss–Newton solve (optimistix) of

    E = 1/n Σ_i w_i [ (n_iᵀ(x_i − c_i))² + λ_pt ‖x_i − c_i‖² ]          model → scan
      + 1/m Σ_j u_j [ (ν_jᵀ(x_{a(j)} − p_j))² + λ_pt ‖x_{a(j)} − p_j‖² ]   scan → model
      + δ/M Σ_k ‖x_{m_k} − q_k‖² + λ_z ‖z‖² + λ_θ Σ_{joints} ‖θ_k‖²,

over a subset of n vertices drawn by area (at least 60 from each part, so the hands and feet,
which the free-form rounds leave to this fit, are seen), c_i, n_i the closest scan point and
normal of vertex i, and p_j, ν_j m scan points with a(j) their nearest model vertex. The second
term is what moves a limb that starts in the wrong place: closest points alone pull an arm onto
the torso it hangs beside, while the scan's arm points, far from any model vertex but their own
limb's, pull the arm out to them. Its cut-off never falls below ``scan_distance``, so a limb
left far from its points is still pulled back late.

Weights are 0 past a cut-off that shrinks from ``max_distance`` to ``final_distance`` over
the iterations (geometrically) and where normals disagree by more than ``max_normal_angle``.
The schedule goes from coarse to fine:

* before any iteration, each arm starts from the best of a few shoulder abductions and elbow
  flexions (:data:`ARM_ABDUCTIONS` × :data:`ELBOW_FLEXIONS`, scored by the symmetric truncated
  chamfer distance of the whole body to the scan): ICP finds an arm within about 30° of where it
  starts, and a person's arm hangs at the side or is raised far more than that from the
  template's 40°;
* the first ``trunk_only`` iterations turn only the trunk and the limbs at the shoulders and
  hips (the other joints held where they started by a stiff prior), and weigh the model → scan term by
  ``model_weight`` (0.1): the scan explains where the limbs are, before a forearm, free too
  early, folds onto whatever points are nearest;
* up to ``pose_only`` iterations the shape stays the mean, and every solve is damped by
  μ ‖θ − θ₀‖² (``early_proximal``) about the iteration's start, so the first large turns
  stay on the side of the body they started on;
* then shape and pose are fitted together.

The hands' and feet's rows have a stiffer prior (``distal_prior``) and every limb a prior on
the turn about its own bone (``twist_prior``, λ_tw (θ_k · d_k)² with d_k the rest bone
direction): a cylinder-like limb's twist is barely seen by closest points, and a free one lets
the hand or foot at its end spin. Markers (q_k at template landmarks m_k), where a scan has
them, enter with weight δ; they only help.
"""

import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from scipy.spatial import cKDTree

from . import mesh
from .pose import N_POSE_ROWS, lbs, rodrigues
from .pose_sampling import standing_angles
from .skeleton import Skeleton
from .template import Template

__all__ = ["PoseFit", "fit_pose_shape", "orient"]

_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def _direction(value, name: str) -> np.ndarray | None:
    """A unit 3-vector from ``"y"``, ``"-z"``, … or three numbers (``None`` stays ``None``)."""
    if value is None:
        return None
    if isinstance(value, str):
        key = value.strip().lower()
        sign = -1.0 if key.startswith("-") else 1.0
        key = key[1:] if key[:1] in ("+", "-") else key
        if key not in _AXES:
            raise ValueError(f"{name} must be 'x', 'y', 'z' (optionally signed, '-z') or 3 numbers, got {value!r}")
        return sign * np.array(_AXES[key])
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.isfinite(v).all() or np.linalg.norm(v) < 1e-9:
        raise ValueError(f"{name} must be a non-zero finite 3-vector, got {value!r}")
    return v / np.linalg.norm(v)


def _frame(up: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """R (3, 3) turning scan directions into the template's: up → +Y, forward → +Z, left → +X."""
    y = up / np.linalg.norm(up)
    z = forward - (forward @ y) * y
    z /= np.linalg.norm(z)
    return np.stack([np.cross(y, z), y, z])


def _trimmed_chamfer(a: np.ndarray, tree_a: cKDTree, b: np.ndarray, tree_b: cKDTree) -> float:
    return float(np.median(tree_b.query(a, workers=-1)[0]) + np.median(tree_a.query(b, workers=-1)[0]))


def orient(
    points: np.ndarray,
    reference: np.ndarray,
    *,
    up=None,
    forward=None,
    sample: int = 20_000,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """The rotation R and translation t taking scan points into the template's frame,
    ``p ↦ R p + t`` (Y up, facing +Z, centred like ``reference``), by principal axes and the
    sign choice of least trimmed chamfer distance (module docstring).

    Args:
        points: (P, 3) the scan, metres.
        reference: (N, 3) a body in the template's frame and pose (the model's mean body),
            evenly spread over its surface.
        up, forward: the scan's up and facing directions if known: ``"z"``, ``"-y"``, … or a
            3-vector. Known ones are used as given.
        sample: points used (drawn at random) for the axes and the scores.

    Returns:
        ``(R, t, info)``; ``info`` has each candidate's score (metres) and the margin of the
        chosen one over the next.

    Raises:
        ValueError: when the points have no dominant axis (a ball or a cube is no standing
            body) and ``up`` is not given.
    """
    up_v, fwd_v = _direction(up, "up"), _direction(forward, "forward")
    if up_v is not None and fwd_v is not None and abs(up_v @ fwd_v) > 0.99:
        raise ValueError("up and forward must not be parallel")
    rng = np.random.default_rng(seed)
    p = points if len(points) <= sample else points[rng.choice(len(points), sample, replace=False)]
    c = p.mean(0)
    q = p - c
    spread, axes = np.linalg.eigh(q.T @ q / len(q))  # ascending
    sd = np.sqrt(np.maximum(spread, 0.0))
    if up_v is None:
        if sd[2] < 1.3 * sd[1]:
            raise ValueError(
                f"cannot tell which way this scan stands: its longest extent is only {sd[2] / sd[1]:.2f}× its "
                "next (a standing body's is about 2×); is it a body scan? Pass up= (e.g. up='z') if it is"
            )
        ups = [axes[:, 2], -axes[:, 2]]
    else:
        ups = [up_v]
    cands = []
    for u in ups:
        if fwd_v is not None:
            fwds = [fwd_v]
        else:
            basis = np.linalg.svd(np.eye(3) - np.outer(u, u))[0][:, :2]  # the horizontal plane
            h = q @ basis
            _, hv = np.linalg.eigh(h.T @ h)
            f = basis @ hv[:, 0]  # the thinnest horizontal direction
            fwds = [f, -f]
        cands += [_frame(u, f) for f in fwds]
    ref = np.asarray(reference, dtype=np.float64)
    ref_tree = cKDTree(ref)
    scores = []
    for r in cands:
        turned = q @ r.T + ref.mean(0)
        scores.append(_trimmed_chamfer(turned, cKDTree(turned), ref, ref_tree))
    order = np.argsort(scores)
    best = cands[order[0]]
    info = {
        "scores": [float(s) for s in scores],
        "margin": float(scores[order[1]] - scores[order[0]]) if len(scores) > 1 else float("inf"),
        "axis_sd": [float(x) for x in sd[::-1]],
    }
    return best, ref.mean(0) - best @ c, info


# ---- pose and shape ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PoseFit:
    """The outcome of :func:`fit_pose_shape` (template frame, metres).

    Attributes:
        vertices: (V, 3) the posed model body.
        rest_vertices: (V, 3) the same body in the template's pose, y(z).
        pose: (17, 3) its pose parameters (:mod:`springjax.pose`).
        coefficients: (k,) the whitened PCA coefficients z.
        stats: iterations, Gauss–Newton steps, final data fractions, seconds.
    """

    vertices: np.ndarray
    rest_vertices: np.ndarray
    pose: np.ndarray
    coefficients: np.ndarray
    stats: dict


class _PoseTerms(eqx.Module):
    """The data of one ICP iteration's solve (all arrays, so new values do not recompile)."""

    basis: jax.Array  # (k, 3n) the shape basis at the subset vertices
    offset: jax.Array  # (3n,)
    joint_basis: jax.Array  # (k, 48) W B: the joints are linear in z too
    joint_offset: jax.Array  # (48,) W c
    std: jax.Array  # (k,)
    closest: jax.Array  # (n, 3) c_i of the subset vertices
    normals: jax.Array  # (n, 3) n_i
    weights: jax.Array  # (n,) w_i / n
    scan_points: jax.Array  # (m, 3) p_j
    scan_normals: jax.Array  # (m, 3) ν_j
    scan_vertex: jax.Array  # (m,) a(j), rows of the subset
    scan_weights: jax.Array  # (m,) u_j / m
    marker_idx: jax.Array  # (M,) rows of the subset
    marker_pos: jax.Array  # (M, 3)
    point_weight: jax.Array
    marker_weight: jax.Array  # δ / M
    shape_prior: jax.Array  # λ_z (a large value freezes the shape)
    pose_prior: jax.Array  # (16, 1) λ_θ per row (0 for the root)
    pose_ref: jax.Array  # (16, 3) what the pose prior pulls toward (the rest pose, or the start)
    twist_axes: jax.Array  # (16, 3) √λ_tw × each limb's unit bone direction (0 elsewhere)
    anchor: tuple  # the unknowns at the iteration's start
    proximal: jax.Array  # μ


def _posed(unknowns, basis, offset, joint_basis, joint_offset, std, skeleton: Skeleton, rows):
    """The posed body at ``rows`` (all vertices for ``None``) and its rest body there."""
    z, theta, t = unknowns
    y = ((z * std) @ basis + offset).reshape(-1, 3)
    joints = ((z * std) @ joint_basis + joint_offset).reshape(16, 3)
    pose = jnp.concatenate([theta, t[None]], axis=0)
    return lbs(skeleton, y, pose, joints, rows=rows), y


def row_dot(a, b):
    """⟨a_i, b_i⟩ per row of two (…, 3) arrays, written out as a₀b₀ + a₁b₁ + a₂b₂.

    Not ``jnp.sum(a * b, axis=-1)``: jax/jaxlib 0.10.2's XLA:CPU miscompiles that reduction
    when a factor is broadcast along a batch axis and an elementwise op follows, which is what
    ``jacfwd`` makes of these residuals (its tangents are the batch): the Jacobian came out
    wrong (entries off by up to their own size) and the Gauss–Newton steps with it.
    ``tests/test_registration_pose.py`` compares the solves' Jacobians with JVPs column by column.
    """
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _plane_and_point(d, n, w, lam):
    """√w M d with M = √λ I + (√(1 + λ) − √λ) n nᵀ, so ‖√w M d‖² = w [(nᵀd)² + λ‖d‖²] in three
    residuals per point, not four."""
    rl = jnp.sqrt(lam)
    along = (jnp.sqrt(1.0 + lam) - rl) * row_dot(n, d)[:, None]
    return jnp.sqrt(w)[:, None] * (rl * d + along * n)


def _residuals(unknowns, a: _PoseTerms, skeleton: Skeleton, rows):
    x, _ = _posed(unknowns, a.basis, a.offset, a.joint_basis, a.joint_offset, a.std, skeleton, rows)
    return (
        _plane_and_point(x - a.closest, a.normals, a.weights, a.point_weight),
        _plane_and_point(x[a.scan_vertex] - a.scan_points, a.scan_normals, a.scan_weights, a.point_weight),
        jnp.sqrt(a.marker_weight) * (x[a.marker_idx] - a.marker_pos),
        jnp.sqrt(a.shape_prior) * unknowns[0],
        jnp.sqrt(a.pose_prior) * (unknowns[1] - a.pose_ref),
        row_dot(a.twist_axes, unknowns[1]),
        *(jnp.sqrt(a.proximal) * (u - u0) for u, u0 in zip(unknowns[1:], a.anchor[1:], strict=True)),
    )


@eqx.filter_jit
def _solve(unknowns, terms: _PoseTerms, skeleton: Skeleton, rows, steps: int):
    solver: optx.AbstractLeastSquaresSolver = optx.GaussNewton(
        rtol=1e-4, atol=1e-7, linear_solver=lx.Normal(lx.Cholesky())
    )
    fn = lambda u, a: _residuals(u, a, skeleton, rows)  # noqa: E731
    sol: optx.Solution = optx.least_squares(fn, solver, unknowns, args=terms, max_steps=steps, throw=False)
    return sol.value, sol.stats["num_steps"]


@eqx.filter_jit
def _whole(unknowns, basis, offset, joint_basis, joint_offset, std, skeleton: Skeleton):
    return _posed(unknowns, basis, offset, joint_basis, joint_offset, std, skeleton, None)


def _subset(template: Template, n: int, keep: np.ndarray, seed: int = 0, per_part: int = 60) -> np.ndarray:
    """``n`` vertices drawn by area (so the dense head and hands do not dominate), at least
    ``per_part`` from every part (so the small hands and feet, which stage 3 leaves to this fit,
    are seen), plus ``keep``."""
    if n >= template.n_vertices:
        return np.arange(template.n_vertices)
    area = np.zeros(template.n_vertices)
    np.add.at(area, template.faces.ravel(), np.repeat(template.face_areas / 3.0, 3))
    rng = np.random.default_rng(seed)
    pick = [rng.choice(template.n_vertices, size=n, replace=False, p=area / area.sum())]
    parts = np.asarray(template.vertex_parts)
    for k in range(len(template.part_names)):
        mine = np.flatnonzero(parts == k)
        pick.append(rng.choice(mine, size=min(per_part, len(mine)), replace=False))
    return np.union1d(np.concatenate(pick), keep)


ARM_ABDUCTIONS = (10.0, 30.0, 50.0, 70.0, 90.0)  # degrees: the starts the arm search tries
ELBOW_FLEXIONS = (10.0, 45.0)


def _search_arms(skeleton: Skeleton, body: np.ndarray, rows: np.ndarray, points: np.ndarray, tree: cKDTree):
    """Each arm's starting pose: the shoulder abduction and elbow flexion, among a few, whose
    body (the other arm at rest) has the least symmetric truncated chamfer distance to the scan.

    ICP from the rest pose finds an arm within about 30° of its start; hanging at the side or
    raised to the horizontal, a person's arm is often farther than that from the template's
    40°, and then the nearest points it starts from belong to the torso. Candidates are rigid
    turns of the arm's vertices (by their main part) about the shoulder and elbow joints,
    scored on ``rows`` of ``body`` (already placed on the scan). Returns pose rows ``{part: θ}``.
    """
    j = np.asarray(skeleton.joints(jnp.asarray(body, jnp.float32)), np.float64)
    idx = skeleton.part_names.index
    main = np.argmax(skeleton.skin_weights[rows], axis=1)
    x0 = body[rows]
    rest = standing_angles(skeleton, j)
    cap = 0.15
    d_scan = np.minimum(tree.query(x0, workers=-1)[0], cap)
    out: dict[int, np.ndarray] = {}
    for side, sign in (("l", 1.0), ("r", -1.0)):
        ua, fa, hand = idx(f"upper_arm_{side}"), idx(f"forearm_{side}"), idx(f"hand_{side}")
        arm, lower = np.isin(main, [ua, fa, hand]), np.isin(main, [fa, hand])
        shoulder, elbow = j[ua], j[fa]
        flex_axis = np.cross(j[fa] - j[ua], j[hand] - j[fa])
        best: tuple[float, dict[int, np.ndarray]] = (np.inf, {})
        for abd in ARM_ABDUCTIONS:
            for flex in ELBOW_FLEXIONS:
                th_u = sign * np.array([0.0, 0.0, 1.0]) * np.deg2rad(abd - rest[f"shoulder_abduction_{side}"])
                th_f = flex_axis / np.linalg.norm(flex_axis) * np.deg2rad(flex - rest[f"elbow_flexion_{side}"])
                ru, rf = (np.asarray(rodrigues(jnp.asarray(t, jnp.float32)), np.float64) for t in (th_u, th_f))
                x = x0.copy()
                x[lower] = (x[lower] - elbow) @ rf.T + elbow
                x[arm] = (x[arm] - shoulder) @ ru.T + shoulder
                to_scan = d_scan.copy()
                to_scan[arm] = np.minimum(tree.query(x[arm], workers=-1)[0], cap)
                to_body = np.minimum(cKDTree(x).query(points, workers=-1)[0], cap)
                score = float(to_scan.mean() + to_body.mean())
                if score < best[0]:
                    best = (score, {ua: th_u, fa: th_f})
        out.update(best[1])
    return out


def _twist_axes(skeleton: Skeleton) -> np.ndarray:
    """(16, 3) each limb part's unit bone direction at rest (its joint to its child's), zero for
    parts with no single child: the axis a cylinder-like limb turns about unseen."""
    j = np.asarray(skeleton.template_joints, np.float64)
    out = np.zeros((16, 3))
    for k in range(16):
        children = np.flatnonzero(skeleton.parents == k)
        if len(children) == 1 and k != skeleton.root:
            d = j[children[0]] - j[k]
            out[k] = d / np.linalg.norm(d)
    return out


def fit_pose_shape(
    template: Template,
    skeleton: Skeleton,
    basis: np.ndarray,
    offset: np.ndarray,
    std: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    tree: cKDTree,
    *,
    marker_idx: np.ndarray | None = None,
    marker_pos: np.ndarray | None = None,
    iterations: int = 20,
    pose_only: int = 4,
    trunk_only: int = 2,
    vertices: int = 2000,
    scan_points: int = 2000,
    max_distance: float = 0.3,
    final_distance: float = 0.015,
    scan_distance: float = 0.1,
    max_normal_angle: float = 60.0,
    point_weight: float = 0.05,
    marker_weight: float = 1.0,
    shape_prior: float = 1e-7,
    pose_prior: float = 1e-6,
    distal_prior: float = 1e-4,
    twist_prior: float = 1e-4,
    proximal: float = 0.0,
    early_proximal: float = 1e-3,
    model_weight: float = 0.1,
    steps: int = 2,
    signed_normals: bool = True,
    search_arms: bool = True,
    seed: int = 0,
) -> PoseFit:
    """Fit pose and shape of the model body to scan points in the template's frame (module docstring).

    Args:
        template, skeleton: the template and its skeleton.
        basis, offset, std: the shape space y(z) = (z σ) B + c, (k, 3V), (3V,), (k,). A model's
            PCA (``pca_basis``, ``pca_offset``, ``pca_std``); without a model, the template
            itself as a one-column basis makes z its scale.
        points, normals, tree: the scan in the template's frame (oriented by :func:`orient`),
            unit normals facing out, and a ``cKDTree`` of the points.
        marker_idx, marker_pos: template landmark vertices and their scan positions, if any.
        iterations: ICP iterations (each a ``steps``-step Gauss–Newton solve); pose_only: how
            many of the first fit pose alone; trunk_only: how many of those turn only the
            trunk, the shoulders and the hips.
        vertices, scan_points: the sizes n and m of the two data terms' samples.
        max_distance, final_distance: the cut-off's first and last value, metres.
        scan_distance: the scan → model term's cut-off never falls below this: a limb left
            far from its scan points is pulled back, however late.
        max_normal_angle: normal compatibility, degrees.
        point_weight, marker_weight, shape_prior, pose_prior: λ_pt, δ, λ_z, λ_θ.
        signed_normals: the scan's normals face out; ``False`` (normals estimated, their sign
            unknown) compares normals up to sign.
        search_arms: start each arm from the best of a few shoulder and elbow angles
            (:func:`_search_arms`), not from the rest pose.

    Returns:
        A :class:`PoseFit`.
    """
    ts = time.perf_counter()
    f32 = jnp.float32
    marker_idx = np.zeros(0, np.int32) if marker_idx is None else np.asarray(marker_idx, np.int32)
    marker_pos = np.zeros((0, 3)) if marker_pos is None else np.asarray(marker_pos, np.float64)
    sub = _subset(template, vertices, marker_idx, seed)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(points), size=min(scan_points, len(points)), replace=False)
    sp, sn = points[pick], normals[pick]
    cos_min = np.cos(np.deg2rad(max_normal_angle))
    agree = (lambda c: c) if signed_normals else np.abs
    rows = jnp.asarray(sub.astype(np.int32))
    k = basis.shape[0]
    prior = np.full((16, 1), pose_prior)
    prior[skeleton.root] = 0.0  # the global rotation is free
    for name in ("hand_l", "hand_r", "foot_l", "foot_r"):
        prior[skeleton.part_names.index(name)] = distal_prior
    twist = _twist_axes(skeleton) * np.sqrt(twist_prior)
    # The first iterations turn the trunk and the limbs at the shoulders and hips only: a
    # forearm free before its upper arm is placed folds onto whatever scan points are nearest.
    proximal_parts = ("lower_torso", "upper_torso", "neck", "upper_arm_l", "upper_arm_r", "thigh_l", "thigh_r")
    free = np.isin(np.arange(16), [skeleton.part_names.index(p) for p in proximal_parts])[:, None]
    trunk_prior = np.where(free, prior, 1.0)
    mean_body = np.asarray(offset, np.float64).reshape(-1, 3)
    t0 = points.mean(0) - mean_body[sub].mean(0)
    theta0 = np.zeros((16, 3))
    if search_arms:
        for row, th in _search_arms(skeleton, mean_body + t0, sub, sp, tree).items():
            theta0[row] = th
    unknowns = (jnp.zeros(k, f32), jnp.asarray(theta0, f32), jnp.asarray(t0, f32))
    basis_j, offset_j, std_j = jnp.asarray(basis, f32), jnp.asarray(offset, f32), jnp.asarray(std, f32)
    cols = (3 * sub[:, None] + np.arange(3)).ravel()
    basis_sub, offset_sub = basis_j[:, cols], offset_j[cols]
    w_reg = skeleton.regressor
    k_rows = np.asarray(basis, np.float64).reshape(k, -1, 3)
    joint_basis = jnp.asarray(np.stack([w_reg @ b for b in k_rows]).reshape(k, 48), f32)
    joint_offset = jnp.asarray((w_reg @ mean_body).reshape(48), f32)
    full = (basis_j, offset_j, joint_basis, joint_offset, std_j, skeleton)
    sub_markers = jnp.asarray(np.searchsorted(sub, marker_idx).astype(np.int32))
    faces = template.faces
    x_full = mean_body
    steps_taken = 0
    w = u = np.zeros(0)
    for it in range(iterations):
        frac = it / max(iterations - 1, 1)
        cut = max_distance * (final_distance / max_distance) ** frac
        nx = mesh.vertex_normals(x_full, faces)[sub]
        x = x_full[sub]
        # model -> scan
        dist, idx = tree.query(x, workers=-1)
        c, n = points[idx], normals[idx]
        w = ((dist < cut) & (agree(np.einsum("ij,ij->i", n, nx)) > cos_min)).astype(np.float64)
        # scan -> model
        d2, a = cKDTree(x).query(sp, workers=-1)
        u = ((d2 < max(cut, scan_distance)) & (agree(np.einsum("ij,ij->i", sn, nx[a])) > cos_min)).astype(np.float64)
        shape_w = shape_prior if it >= pose_only else 1e6
        prior_it = trunk_prior if it < trunk_only else prior
        early = it < trunk_only
        terms = _PoseTerms(
            basis_sub, offset_sub, joint_basis, joint_offset, std_j, jnp.asarray(c, f32), jnp.asarray(n, f32),
            jnp.asarray(w * (model_weight if early else 1.0) / len(w), f32), jnp.asarray(sp, f32),
            jnp.asarray(sn, f32), jnp.asarray(a.astype(np.int32)), jnp.asarray(u / len(u), f32), sub_markers,
            jnp.asarray(marker_pos, f32), jnp.asarray(point_weight, f32),
            jnp.asarray(marker_weight / max(len(marker_idx), 1), f32), jnp.asarray(shape_w, f32),
            jnp.asarray(prior_it, f32), jnp.asarray(theta0 if early else np.zeros((16, 3)), f32),
            jnp.asarray(twist, f32), unknowns,
            jnp.asarray(proximal if it >= pose_only else early_proximal, f32),
        )  # fmt: skip
        unknowns, nsteps = _solve(unknowns, terms, skeleton, rows, steps)
        steps_taken += int(nsteps)
        x_full = np.asarray(_whole(unknowns, *full)[0], np.float64)
    xf, yf = _whole(unknowns, *full)
    z, theta, t = (np.asarray(v, np.float64) for v in unknowns)
    pose = np.zeros((N_POSE_ROWS, 3))
    pose[:16], pose[16] = theta, t
    stats = {
        "stage": "pose",
        "iterations": iterations,
        "gauss_newton_steps": steps_taken,
        "data_fraction": float(w.mean()),
        "scan_data_fraction": float(u.mean()),
        "seconds": time.perf_counter() - ts,
    }
    return PoseFit(np.asarray(xf, np.float64), np.asarray(yf, np.float64), pose, z, stats)
