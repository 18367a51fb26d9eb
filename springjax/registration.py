"""Non-rigid registration of the template to a raw scan (paper §III-B, C; Allen et al. 2003).

:func:`register` warps the template onto a scan in three stages, all in the template's frame
(the scan is moved there by the first stage and the result moved back):

1. **Rigid alignment.** Scan markers named like template landmarks, three or more, give the
   least-squares rotation and translation (Umeyama 1991; with scale on the paper's route, no
   model and no pose). Without markers, the scan is oriented from its points: up axis and
   facing from its principal axes, the signs by the trimmed chamfer distance to the model's
   mean body (:func:`springjax.registration_pose.orient`), or as given by ``up=``/``forward=``.
2. **Pose and shape** (beyond the paper). The model body, its whitened PCA coefficients z
   with a pose θ (:mod:`springjax.pose`, linear blend skinning with the joints regressed from
   the shaped body), is fitted in ICP iterations by Gauss–Newton with optimistix, closest
   points in both directions (model → scan and scan → model), trunk first, shape after pose
   (:func:`springjax.registration_pose.fit_pose_shape`). Real scans come in their own pose;
   this is what puts the template's arms where the scan's are before any free-form round.
   Without a model the template's pose and scale are fitted the same way. With
   ``fit_pose=False`` the older shape-only fit runs instead: the PCA collapses to vertices
   y(β) = β B + c (:class:`~springjax.SpringModel`), and ICP rounds solve

       min_{β, ω, t}  Σ_i w_i [ (n_iᵀ(x_i − c_i))² + λ_pt ‖x_i − c_i‖² ] + δ Σ_m ‖x_m − p_m‖²
                      + λ_β ‖β / σ_β‖²,     x_i = R(ω)(y_i(β) − o) + o + t,

   with c_i, n_i the closest scan surface point and normal of vertex i, p_m the markers and
   σ_β the training population's PCA spread. Either way the population says where vertices
   belong, which is what keeps correspondence right where the data cannot (holes, hands,
   sliding along the surface).
3. **Free-form rounds** (Allen et al. 2003 with Sumner–Popović-style terms). Each vertex i
   of the coarse body v⁰ gets an affine transform T_i = [I | 0] + D_i (3 × 4) acting on
   ṽ_i = [v⁰_i − o; 1], x_i = v⁰_i + D_i ṽ_i, and each round minimises

       E = α Σ_{(i,j) ∈ edges} ‖(D_i − D_j) G‖²_F   (E_S, smoothness; G = diag(1, 1, 1, γ))
         + β Σ_i ‖D_i‖²_F                            (E_I, closeness to the coarse body)
         + Σ_i w_i [ (n_iᵀ(x_i − c_i))² + λ_pt ‖x_i − c_i‖² ]   (E_C, closest point)
         + δ Σ_m ‖x_m − p_m‖²                        (E_M, markers)

   for fixed correspondences, with α relaxed round by round (stiff to loose,
   :attr:`RegistrationSettings.stiffness`). Each round is an
   :class:`optimistix.GaussNewton` solve whose linear solves are conjugate gradients on the
   normal equations, matrix-free (Jacobian-vector products of the residual), with the exact
   12 × 12 block-Jacobi preconditioner: 12 unknowns per vertex (160k) are too many for a
   dense solve, and after stage 2 the corrections are small and smooth, so a few dozen CG
   steps per round suffice (``cg_max_steps``). A sparse direct factorisation was not tried.

After stage 3 the body is un-posed (:func:`springjax.pose.unpose`) into the template's pose:
``rest_vertices``, standing on the floor, what trains a shape model from scans taken in
different poses.

**Mesh scans** are welded (coincident vertices merged) before their hole boundaries are read,
faces with a repeated corner are dropped, and a sparse mesh gets points sampled on its faces,
so that an unwelded, degenerate-faced or 12,500-vertex mesh registers like a dense one.

**Data weights** w_i are 0 (the vertex follows E_S and E_I) when the closest scan point is
farther than ``max_distance``, when the normals disagree by more than ``max_normal_angle``,
when the closest scan point lies on a hole boundary (mesh boundary edges; for point clouds,
points whose neighbours leave a wide angular gap), and on the template regions named in
``data_free_regions`` (the hands by default, §III-C). Scan normals are used when the scan
has them and estimated from 16 neighbours otherwise. c_i is the mean of the ``neighbours``
nearest scan points (which averages scanner noise), n_i their mean normal.
"""

import dataclasses
import difflib
import functools
import os
import time
from collections.abc import Callable, Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import trimesh
from jaxtyping import Float
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from . import mesh, validate
from ._typing import AnyArray
from .errors import InputError, SolveError
from .pose import N_POSE_ROWS, rodrigues, unpose
from .registration_pose import _subset, fit_pose_shape, orient, row_dot
from .scans import Scan, read_scan
from .skeleton import skeleton_for
from .template import Template
from .units import length_factor

__all__ = ["RegistrationResult", "RegistrationSettings", "register"]


@dataclasses.dataclass(frozen=True)
class RegistrationSettings:
    """Weights and schedule of :func:`register` (the symbols of the module docstring).

    Attributes:
        stiffness: α of each free-form round, stiff to loose; ``()`` skips stage 3.
        identity_weight: β, closeness of each transform to the identity.
        translation_weight: γ, weight of the translation column in E_S.
        point_weight: λ_pt, point-to-point relative to point-to-plane in E_C.
        marker_weight: δ, per marker in stage 3.
        coarse_marker_weight: δ in stage 2 (which starts from the markers alone).
        prior_weight: λ_β, the shape-model prior in stage 2 without the pose.
        pose_iterations: ICP iterations of stage 2 with the pose
            (:func:`springjax.registration_pose.fit_pose_shape`).
        pose_shape_prior, pose_prior: λ_z and λ_θ of that fit (its data terms are means, so
            these are per squared metre of mean residual).
        coarse_iterations: ICP iterations of stage 2 (after one fit to the markers alone).
            Stage 2 uses data everywhere, hands included: the model is global, and the
            robust cut-off drops what a scan lacks.
        coarse_vertices: template vertices (drawn by area, plus the landmarks) whose
            closest points enter stage 2: 66 unknowns need far fewer than 13,380.
        max_distance: robust cut-off of E_C, metres (per stage-3 round it shrinks to
            ``final_max_distance``).
        final_max_distance: the cut-off in the last round.
        max_normal_angle: normal compatibility, degrees.
        neighbours: scan points averaged into each closest point.
        data_free_regions: template regions with data weight 0.
        cg_max_steps, cg_rtol: the conjugate-gradient solves of stage 3.
        boundary_threshold: point-cloud hole-boundary test: the widest angular gap
            between a point's 15 neighbours in its tangent plane, degrees.
    """

    stiffness: tuple[float, ...] = (10.0, 3.0, 1.0)
    identity_weight: float = 1e-4
    translation_weight: float = 1.0
    point_weight: float = 0.05
    marker_weight: float = 0.05
    coarse_marker_weight: float = 1.0
    prior_weight: float = 1e-6
    pose_iterations: int = 20
    pose_shape_prior: float = 1e-7
    pose_prior: float = 1e-6
    coarse_iterations: int = 6
    coarse_vertices: int = 6000
    max_distance: float = 0.05
    final_max_distance: float = 0.01
    max_normal_angle: float = 60.0
    neighbours: int = 6
    data_free_regions: tuple[str, ...] = ("hands",)
    cg_max_steps: int = 50
    cg_rtol: float = 1e-3
    boundary_threshold: float = 150.0

    @classmethod
    def without_model(cls, **changes) -> "RegistrationSettings":
        """The schedule :func:`register` uses when no shape model is given: the free-form rounds
        must then travel from the template to the body, so they start stiffer, reach farther
        and run longer CG solves."""
        base = {"stiffness": (100.0, 50.0, 20.0, 10.0, 5.0, 2.0, 1.0), "cg_max_steps": 400, "max_distance": 0.1}
        return cls(**{**base, **changes})

    def __post_init__(self):
        for name in ("identity_weight", "point_weight", "marker_weight", "prior_weight", "translation_weight",
                     "pose_shape_prior", "pose_prior", "coarse_marker_weight"):  # fmt: skip
            validate.number(getattr(self, name), name, low=0)
        for a in self.stiffness:
            validate.number(a, "each stiffness value", low=0, low_open=True)
        validate.number(self.max_distance, "max_distance", low=0, low_open=True)
        validate.number(self.final_max_distance, "final_max_distance", low=0, low_open=True, high=self.max_distance)
        validate.number(self.neighbours, "neighbours", low=1, integer=True)


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "vertices",
        "residuals",
        "data_driven",
        "coarse_vertices",
        "rotation",
        "translation",
        "pose",
        "rest_vertices",
    ],
    meta_fields=["scale", "success", "message", "stats", "seconds"],
)
@dataclasses.dataclass(frozen=True)
class RegistrationResult:
    """The outcome of :func:`register` (NumPy arrays, metres, in the scan's frame and units).

    A pytree (its arrays are the leaves), like :class:`springjax.FitResult`.

    Attributes:
        vertices: (V, 3) the registered template.
        residuals: (V,) distance from each vertex to the scan surface near it: |nᵀ(x − c)|
            with c, n the mean position and normal of its ``neighbours`` nearest scan points
            (meaningful where ``data_driven``; in a hole it measures to the rim's plane).
        data_driven: (V,) the vertex had data weight > 0 in the last round (else it followed
            the smoothness and identity terms: holes, hands, far or incompatible points).
        coarse_vertices: (V, 3) the body after stages 1–2.
        rotation, translation, scale: stage 1: template frame → scan frame is
            ``scale * x @ rotation.T + translation``.
        pose: (17, 3) the body's pose in the scan's frame (:mod:`springjax.pose`; the root's
            rotation and the translation include stage 1's motion), metres; the joints' rows
            are zero when the pose was not fitted.
        rest_vertices: (V, 3) the registered body un-posed into the template's pose and frame
            (metres): ``lbs(skeleton, rest_vertices, pose)`` is ``vertices`` (in metres). This
            is what trains a shape model from scans taken in different poses.
        success: the registration found the scan's surface for most of the body.
        message: why ``success`` is false (empty when it is true).
        stats: per stage and round: data fraction, mean residual, solver steps, seconds.
        seconds: wall time.
    """

    vertices: np.ndarray
    residuals: np.ndarray
    data_driven: np.ndarray
    coarse_vertices: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    pose: np.ndarray
    rest_vertices: np.ndarray
    scale: float
    success: bool
    message: str
    stats: list[dict]
    seconds: float


# ---- the scan side ------------------------------------------------------------------------


@dataclasses.dataclass
class _PreparedScan:
    points: np.ndarray  # (P, 3) float64, template frame after stage 1
    normals: np.ndarray  # (P, 3)
    boundary: np.ndarray  # (P,) bool
    tree: cKDTree


def _check_points(points: np.ndarray, units: str | None) -> tuple[np.ndarray, float]:
    """The scan's points in metres (float64), and the factor that converted them."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"scan points must have shape (P, 3), got {points.shape}")
    if len(points) < 2000:
        raise ValueError(f"the scan has {len(points)} points; a body scan needs at least 2,000")
    if not np.isfinite(points).all():
        bad = int((~np.isfinite(points).all(axis=1)).sum())
        raise ValueError(f"the scan has {bad} points with NaN or Inf coordinates; remove them first")
    extent = float(np.ptp(points, axis=0).max())
    if units is None:
        if extent > 10.0:
            raise ValueError(
                f"the scan is {extent:.0f} units across: it looks like millimetres (or centimetres), "
                "not metres; pass units='mm' (or 'cm') to convert it"
            )
        scale = 1.0
    else:
        scale = length_factor(units)
    points = points.astype(np.float64) * scale
    extent *= scale
    if not 0.5 < extent < 3.0:
        raise ValueError(f"the scan is {extent:.2f} m across; a standing body is 0.5–3 m (wrong units?)")
    return points, scale


def _estimate_normals(points: np.ndarray, idx: np.ndarray) -> np.ndarray:
    nb = points[idx]  # (P, k, 3)
    centred = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("pki,pkj->pij", centred, centred)
    _, vecs = np.linalg.eigh(cov)
    return vecs[:, :, 0]


def _boundary_points(points, normals, idx, threshold) -> np.ndarray:
    """Point-cloud scan points on a hole's edge: those whose neighbours, seen in the tangent
    plane, leave an angular gap wider than ``threshold``° (a mesh's are read from its faces,
    :func:`_densify`)."""
    nb = points[idx[:, 1:]] - points[:, None, :]
    helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    a = np.cross(normals, helper)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(normals, a)
    ang = np.sort(np.arctan2(np.einsum("pkj,pj->pk", nb, b), np.einsum("pkj,pj->pk", nb, a)), axis=1)
    gaps = np.diff(np.concatenate([ang, ang[:, :1] + 2 * np.pi], axis=1), axis=1).max(axis=1)
    return gaps > np.deg2rad(threshold)


def _umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> tuple[float, np.ndarray, np.ndarray]:
    """s, R, t minimising Σ‖s R src + t − dst‖² (Umeyama 1991)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, sig, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.ones(3)
    d[2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    r = u @ np.diag(d) @ vt
    s = float((sig * d).sum() / (a**2).sum(axis=1).mean()) if with_scale else 1.0
    return s, r, md - s * r @ ms


# ---- correspondences ------------------------------------------------------------------------


def _correspond(x, normals_x, scan: _PreparedScan, settings, eligible, max_distance):
    """Closest scan surface point, its normal and the data weight of each vertex."""
    k = settings.neighbours
    dist, idx = scan.tree.query(x, k=k, workers=-1)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    c = scan.points[idx].mean(axis=1)
    n = scan.normals[idx].sum(axis=1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    cos = np.einsum("ij,ij->i", n, normals_x)
    ok = eligible & (dist[:, 0] < max_distance) & ~scan.boundary[idx[:, 0]]
    ok &= cos > np.cos(np.deg2rad(settings.max_normal_angle))
    return c, n, ok.astype(np.float64), dist[:, 0]


# ---- stage 2: the shape model ---------------------------------------------------------------


def _rotation(omega):
    """Rodrigues' rotation by the vector ω, by its Taylor series (exact to float32 for the
    few degrees left after the marker alignment, and smooth at ω = 0, unlike sin θ / θ)."""
    k = jnp.array(
        [[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]], [-omega[1], omega[0], 0.0]], dtype=omega.dtype
    )
    t2 = jnp.sum(omega * omega)
    a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
    b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    return jnp.eye(3, dtype=omega.dtype) + a * k + b * (k @ k)


class _CoarseTerms(eqx.Module):
    """The data of one stage-2 solve (weights are arrays, so new values do not recompile)."""

    basis: jax.Array  # (k, 3n) PCA basis columns of the subset vertices
    offset: jax.Array  # (3n,)
    std: jax.Array  # (k,)
    origin: jax.Array  # (3,) centre of rotation
    closest: jax.Array  # (n, 3) c_i
    normals: jax.Array  # (n, 3) n_i
    weights: jax.Array  # (n,) w_i
    marker_idx: jax.Array  # (M,) rows of the subset
    marker_pos: jax.Array  # (M, 3)
    point_weight: jax.Array
    marker_weight: jax.Array
    prior_weight: jax.Array


def _coarse_vertices(unknowns, basis, offset, std, origin):
    z, omega, t = unknowns
    y = ((z * std) @ basis + offset).reshape(-1, 3)
    return (y - origin) @ _rotation(omega).T + origin + t


def _coarse_residuals(unknowns, a: _CoarseTerms):
    x = _coarse_vertices(unknowns, a.basis, a.offset, a.std, a.origin)
    d = x - a.closest
    sw = jnp.sqrt(a.weights)
    return (
        sw * row_dot(a.normals, d),  # not jnp.sum(…, axis=1): see row_dot
        jnp.sqrt(a.point_weight) * sw[:, None] * d,
        jnp.sqrt(a.marker_weight) * (x[a.marker_idx] - a.marker_pos),
        jnp.sqrt(a.prior_weight) * unknowns[0],
    )


@eqx.filter_jit
def _coarse_solve(unknowns, terms: _CoarseTerms, full_basis, full_offset):
    solver: optx.AbstractLeastSquaresSolver = optx.GaussNewton(
        rtol=1e-3, atol=1e-6, linear_solver=lx.Normal(lx.Cholesky())
    )
    sol: optx.Solution = optx.least_squares(_coarse_residuals, solver, unknowns, args=terms, max_steps=3, throw=False)
    x = _coarse_vertices(sol.value, full_basis, full_offset, terms.std, terms.origin)
    return sol.value, x, sol.stats["num_steps"]


# ---- stage 3: free-form affine transforms ---------------------------------------------------


class _FreeTerms(eqx.Module):
    """The data of one stage-3 round (weights are arrays, so new values do not recompile)."""

    base: jax.Array  # (V, 3) v⁰
    vt: jax.Array  # (V, 4) ṽ = [v⁰ − o; 1]
    e0: jax.Array  # (E,) edges
    e1: jax.Array
    g: jax.Array  # (4,) G's diagonal
    stiffness: jax.Array  # α
    identity: jax.Array  # β
    closest: jax.Array  # (V, 3) c_i
    normals: jax.Array  # (V, 3) n_i
    weights: jax.Array  # (V,) w_i
    point_weight: jax.Array
    marker_idx: jax.Array
    marker_pos: jax.Array
    marker_weight: jax.Array

    def vertices(self, d):
        return self.base + jnp.einsum("vij,vj->vi", d, self.vt)


def _free_residuals(d, a: _FreeTerms):
    x = a.vertices(d)
    r = x - a.closest
    sw = jnp.sqrt(a.weights)
    return (
        jnp.sqrt(a.stiffness) * (d[a.e0] - d[a.e1]) * a.g,
        jnp.sqrt(a.identity) * d,
        sw * row_dot(a.normals, r),
        jnp.sqrt(a.point_weight) * sw[:, None] * r,
        jnp.sqrt(a.marker_weight) * (x[a.marker_idx] - a.marker_pos),
    )


class _BlockJacobiNormalCG(lx.AbstractLinearSolver):
    """Preconditioned CG on the normal equations JᵀJ δ = Jᵀr of the free-form energy.

    JᵀJ is applied matrix-free through the Jacobian operator optimistix hands over (a JVP,
    then its transpose; a hand-written gather-based JᵀJ was slower). The preconditioner is the exact inverse of
    JᵀJ's 12 × 12 diagonal blocks, built from the energy's terms:

        H_i = (α deg_i G² + β) I + (s_i I₃ + w_i n_i n_iᵀ) ⊗ ṽ_i ṽ_iᵀ,

    with s_i the point-to-point and marker weight of vertex i (index 4a + b is D_ab).
    Stops when ‖r‖ ≤ max(rtol ‖b‖, atol) or after ``max_steps``. (``lineax.CG`` stops on
    elementwise tolerances, which this problem's many near-zero right-hand-side entries
    never meet in float32; and its breakdown test misfires with a good preconditioner for
    n = 160k, so the loop is written here.)
    """

    degree: jax.Array  # (V,)
    smooth: jax.Array  # (12,) α G² per entry
    vt: jax.Array  # (V, 4) ṽ
    point: jax.Array  # (V,) point-to-point + marker weight per vertex
    plane: jax.Array  # (V,) point-to-plane weight
    normals: jax.Array  # (V, 3)
    identity: jax.Array
    rtol: float
    atol: float
    max_steps: int

    def block_inverse(self) -> jax.Array:
        """(V, 12, 12) inverses of JᵀJ's diagonal blocks H_i."""
        outer = self.vt[:, :, None] * self.vt[:, None, :]
        eye3 = jnp.eye(3, dtype=self.vt.dtype)
        a = (
            self.point[:, None, None] * eye3
            + self.plane[:, None, None] * self.normals[:, :, None] * self.normals[:, None, :]
        )
        blocks = (a[:, :, None, :, None] * outer[:, None, :, None, :]).reshape(-1, 12, 12)
        diag = self.degree[:, None] * self.smooth + self.identity
        return jnp.linalg.inv(blocks + jax.vmap(jnp.diag)(diag))

    def init(self, operator, options):
        lin = lx.linearise(operator)
        return lin.transpose() @ lin, lin.transpose()

    def compute(self, state, vector, options):
        normal, lin_t = state
        b = lin_t.mv(vector)
        inv = self.block_inverse()
        precond = lambda r: jnp.einsum("vij,vj->vi", inv, r.reshape(-1, 12)).reshape(r.shape)  # noqa: E731
        stop = jnp.maximum(self.rtol * jnp.linalg.norm(b), self.atol)

        def cond(carry):
            _, r, _, _, k = carry
            return (jnp.linalg.norm(r) > stop) & (k < self.max_steps)

        def body(carry):
            y, r, p, rz, k = carry
            ap = normal.mv(p)
            step = rz / jnp.sum(p * ap)
            y, r = y + step * p, r - step * ap
            z = precond(r)
            rz_new = jnp.sum(r * z)
            return y, r, z + (rz_new / rz) * p, rz_new, k + 1

        z0 = precond(b)
        y, _, _, _, k = jax.lax.while_loop(cond, body, (jnp.zeros_like(b), b, z0, jnp.sum(b * z0), 0))
        ok = jnp.isfinite(y).all()
        result = lx.RESULTS.where(ok, lx.RESULTS.successful, lx.RESULTS.singular)
        return y, result, {"num_steps": k, "max_steps": self.max_steps}

    def transpose(self, state, options):
        raise NotImplementedError("the registration solve is not differentiated")

    def conj(self, state, options):
        return state, options

    def assume_full_rank(self):
        return True


@eqx.filter_jit
def _free_solve(d, a: _FreeTerms, degree, rtol, max_steps):
    point = a.weights * a.point_weight + jnp.zeros_like(a.weights).at[a.marker_idx].add(a.marker_weight)
    linear = _BlockJacobiNormalCG(
        degree,
        a.stiffness * jnp.tile(a.g * a.g, 3),
        a.vt,
        point,
        a.weights,
        a.normals,
        a.identity,
        rtol=rtol,
        atol=1e-10,
        max_steps=max_steps,
    )
    solver: optx.AbstractLeastSquaresSolver = optx.GaussNewton(rtol=1e-3, atol=1e-7, linear_solver=linear)
    sol: optx.Solution = optx.least_squares(_free_residuals, solver, d, args=a, max_steps=2, throw=False)
    return sol.value, a.vertices(sol.value), sol.stats["num_steps"]


# ---- the driver ------------------------------------------------------------------------------


def _as_scan(scan, normals=None) -> Scan:
    """A :class:`Scan` from what a user has: a Scan, a file path, a ``trimesh.Trimesh`` or
    ``trimesh.PointCloud``, or (P, 3) points (with ``normals`` (P, 3) if known)."""
    if scan is None:
        raise InputError(
            "scan must be a Scan, a file path, a trimesh.Trimesh or PointCloud, or (P, 3) points; got None"
        )
    if isinstance(scan, Scan):
        out = scan
    elif isinstance(scan, str | os.PathLike):
        out = read_scan(scan)
    elif isinstance(scan, trimesh.Trimesh):
        v = np.asarray(scan.vertices, dtype=np.float32)
        faces = np.asarray(scan.faces, dtype=np.int32) if len(scan.faces) else None
        n = np.asarray(scan.vertex_normals, dtype=np.float32) if faces is not None else np.zeros_like(v)
        out = Scan(points=v, normals=n, faces=faces, markers={})
    elif isinstance(scan, trimesh.PointCloud):
        v = np.asarray(scan.vertices, dtype=np.float32)
        out = Scan(points=v, normals=np.zeros_like(v), faces=None, markers={})
    elif isinstance(scan, trimesh.Scene):
        raise ValueError("the scan is a trimesh.Scene of several geometries; pass one mesh (scene.to_geometry())")
    else:
        try:
            points = np.asarray(scan, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(
                f"cannot read a scan from a {type(scan).__name__}: pass a Scan, a file path, a trimesh.Trimesh "
                "or PointCloud, or (P, 3) points"
            ) from err
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"scan points must have shape (P, 3), got {points.shape} from a {type(scan).__name__}")
        out = Scan(points=points, normals=np.zeros_like(points, dtype=np.float32), faces=None, markers={})
    if normals is not None:
        n = np.asarray(normals, dtype=np.float32)
        if n.shape != np.shape(out.points):
            raise ValueError(f"normals must have the points' shape {np.shape(out.points)}, got {n.shape}")
        out = dataclasses.replace(out, normals=n)
    return out


def _check_markers(template: Template, markers: Mapping[str, object]) -> dict[str, np.ndarray]:
    out = {}
    for name, pos in markers.items():
        if name not in template.landmarks:
            near = difflib.get_close_matches(name, list(template.landmarks), n=3)
            hint = f"; did you mean {', '.join(near)}?" if near else f"; known: {', '.join(sorted(template.landmarks))}"
            raise ValueError(f"unknown marker {name!r}{hint}")
        p = np.asarray(pos, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise ValueError(f"marker {name!r} must be 3 finite coordinates, got {pos!r}")
        out[name] = p
    return out


def register(
    template: Template,
    scan,
    *,
    markers: Mapping[str, object] | None = None,
    model=None,
    settings: RegistrationSettings | None = None,
    units: str | None = None,
    up=None,
    forward=None,
    normals: Float[AnyArray, "P 3"] | None = None,
    fit_pose: bool | None = None,
    on_progress: Callable[[str], None] | None = None,
    throw: bool = False,
) -> RegistrationResult:
    """Warp ``template`` onto ``scan`` (see the module docstring for the energy and stages).

    Args:
        template: the template (:func:`springjax.load_template`).
        scan: a :class:`~springjax.Scan`, a scan file (PLY/OBJ, with sidecars), a
            ``trimesh.Trimesh`` or ``trimesh.PointCloud``, or (P, 3) points.
        markers: landmark name -> scan position; defaults to the scan's own markers. Three or
            more place the template by them; with fewer the scan is oriented from its points
            (:func:`springjax.registration_pose.orient`).
        model: a :class:`~springjax.SpringModel` for the coarse shape fit (stage 2); without
            one the template's pose and scale are fitted, then the free-form rounds.
        settings: :class:`RegistrationSettings` (default: ``RegistrationSettings()`` with a
            model, :meth:`RegistrationSettings.without_model` without).
        units: the scan's units when not metres (``"mm"``, ``"cm"``); a scan that looks like
            millimetres is an error unless this is given.
        up, forward: the scan's up axis and the body's facing, if known (``"z"``, ``"-y"`` or a
            3-vector in the scan's frame); found from the points otherwise. Used without markers.
        normals: (P, 3) normals of ``scan`` given as points (estimated when absent).
        fit_pose: fit the pose with the shape (stage 2); ``False`` keeps the template's pose
            (the shape-only coarse fit, for scans known to stand in it). By default: with a
            model and three or more markers, the shape-only fit runs first and the pose is
            fitted only if that leaves more than 3% of the scan over 3 cm from the body; with
            a model and no markers, always; on the paper's route (no model, with markers),
            never: the free-form rounds go from the marker-aligned template.
        on_progress: called with a short message per stage and round.
        throw: raise :class:`springjax.SolveError` when the registration does not succeed, as
            optimistix's ``throw=True`` does. By default the result says so instead
            (``success`` and ``message``).

    Returns:
        A :class:`RegistrationResult` in the scan's frame (metres), with the pose and the
        un-posed body.

    Raises:
        ValueError: on input that is not a body scan in a way that can be told before fitting:
            bad shapes, NaN, too few points, wrong units, unknown markers, a scan with no
            dominant axis to stand on.

    Example::

        res = register(load_template(), simulate_scan(body), model=load_default_model())
        res.success, float(np.mean(res.residuals)) < 0.002  # (True, True)
    """
    t0 = time.perf_counter()
    if not isinstance(template, Template):
        raise InputError(f"template must be a Template (springjax.load_template()), got {type(template).__name__}")
    if model is not None and not (hasattr(model, "pca_basis") and hasattr(model, "local_basis")):
        raise InputError(f"model must be a SpringModel or None, got {type(model).__name__}")
    if settings is not None and not isinstance(settings, RegistrationSettings):
        raise InputError(f"settings must be a RegistrationSettings or None, got {type(settings).__name__}")
    if markers is not None and not isinstance(markers, Mapping):
        raise InputError(f"markers must be a mapping {{landmark: (3,) position}}, got {type(markers).__name__}")
    if fit_pose is not None and not isinstance(fit_pose, bool):
        raise InputError(f"fit_pose must be True, False or None (decide from the scan), got {fit_pose!r}")
    if settings is None:
        settings = RegistrationSettings() if model is not None else RegistrationSettings.without_model()
    say = on_progress or (lambda msg: None)
    scan = _as_scan(scan, normals)
    points, unit_scale = _check_points(np.asarray(scan.points), units)
    placed = _check_markers(template, scan.markers if markers is None else markers)
    placed = {k: p * unit_scale for k, p in placed.items()}
    for region in settings.data_free_regions:
        if region not in template.regions:
            raise ValueError(f"unknown template region {region!r}; known: {', '.join(sorted(template.regions))}")
    eligible = np.ones(template.n_vertices, dtype=bool)
    for region in settings.data_free_regions:
        eligible[template.regions[region]] = False
    skeleton = skeleton_for(template)
    space = _shape_space(template, model)
    auto_pose = fit_pose is None
    if fit_pose is None:
        fit_pose = model is not None or len(placed) < 3

    # Stage 1: rigid (or similarity) alignment, template frame -> scan frame.
    stats: list[dict] = []
    if len(placed) >= 3:
        s, r, tr = _align(template, points, placed, with_scale=model is None and not fit_pose)
    else:
        placed = {}  # one or two markers cannot place a body; the points can
        to = time.perf_counter()
        rot, shift, info = orient(points, space[1].reshape(-1, 3)[::3], up=up, forward=forward)
        s, r, tr = 1.0, rot.T, -rot.T @ shift
        stats.append({"stage": "orient", **info, "seconds": time.perf_counter() - to})
    inv = lambda p: ((p - tr) @ r) / s  # noqa: E731 - scan frame -> template frame
    local, scan_stats = _prepare_scan(template, inv(points), scan, r, settings)
    stats.insert(0, scan_stats)
    marker_names = sorted(placed)
    marker_idx = np.array([template.landmarks[k] for k in marker_names], dtype=np.int32)
    marker_pos = np.stack([inv(placed[k]) for k in marker_names]) if placed else np.zeros((0, 3))
    say("aligned")

    # Stage 2: pose and shape (or shape alone) of the model, or the template's pose and scale.
    pose = np.zeros((N_POSE_ROWS, 3))
    if auto_pose and model is not None and len(placed) >= 3:
        # Markers place a body standing in the template's pose so well that the shape alone
        # fits it; the pose is fitted only when that leaves part of the scan unexplained.
        base, coarse_stats = _coarse_fit(template, model, local, marker_idx, marker_pos, settings)
        coarse_stats["unexplained"] = _unexplained(local, base)
        stats.append(coarse_stats)
        fit_pose = coarse_stats["unexplained"] > POSE_NEEDED_SHARE
    if fit_pose:
        signed = not scan_stats["estimated_normals"]
        fit = fit_pose_shape(
            template, skeleton, *space, local.points, local.normals, local.tree, marker_idx=marker_idx,
            marker_pos=marker_pos, shape_prior=settings.pose_shape_prior if model is not None else 0.0,
            pose_prior=settings.pose_prior, iterations=settings.pose_iterations,
            max_normal_angle=settings.max_normal_angle, point_weight=settings.point_weight, signed_normals=signed,
        )  # fmt: skip
        base, pose = fit.vertices, fit.pose
        stats.append(fit.stats)
        if not signed:  # estimated normals were oriented by the rest template; now by the posed body
            _, near = cKDTree(base).query(local.points, workers=-1)
            flip = np.einsum("ij,ij->i", local.normals, mesh.vertex_normals(base, template.faces)[near]) < 0
            local.normals[flip] *= -1
        say("pose and shape fitted")
    elif model is not None:
        if not auto_pose:
            base, coarse_stats = _coarse_fit(template, model, local, marker_idx, marker_pos, settings)
            stats.append(coarse_stats)
        say("shape model fitted")
    elif placed:
        base = template.vertices.astype(np.float64)
    else:
        base = _rigid_icp(template, local, settings, eligible)

    # Stage 3: free-form rounds.
    x, free_stats = _free_form(template, base, local, marker_idx, marker_pos, settings, eligible, say)
    stats += free_stats

    residuals, data, message = _diagnose(template, x, local, settings, eligible, s)
    if throw and message:
        raise SolveError(message)
    tu = time.perf_counter()
    rest = np.asarray(_unpose(skeleton, jnp.asarray(x, jnp.float32), jnp.asarray(pose, jnp.float32)), np.float64)
    stats.append({"stage": "unpose", "seconds": time.perf_counter() - tu})
    # Where a rest body stands is a convention (the pose's translation can carry it anywhere):
    # on the floor (lowest vertex at y = 0), centred left to right, as the population's bodies.
    shift = np.array([-rest[:, 0].mean(), -rest[:, 1].min(), 0.0])
    rest, pose = rest + shift, pose - np.concatenate([np.zeros((16, 3)), shift[None]])
    to_scan = lambda p: s * p @ r.T + tr  # noqa: E731
    return RegistrationResult(
        vertices=to_scan(x) / unit_scale,
        residuals=residuals / unit_scale,
        data_driven=data,
        coarse_vertices=to_scan(base) / unit_scale,
        rotation=r,
        translation=tr / unit_scale,
        pose=_pose_in_scan_frame(skeleton, pose, rest, s, r, tr),
        rest_vertices=s * rest,
        scale=s,
        success=not message,
        message=message,
        stats=stats,
        seconds=time.perf_counter() - t0,
    )


_unpose = jax.jit(unpose, static_argnums=0)


def _shape_space(template: Template, model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(basis (k, 3V), offset (3V,), std (k,)) of stage 2's bodies y(z) = (z σ) B + c: the
    model's PCA, or without a model the template itself as one column, so z is its scale − 1."""
    if model is not None:
        return np.asarray(model.pca_basis), np.asarray(model.pca_offset), np.asarray(model.pca_std)
    v = template.vertices.astype(np.float64).reshape(1, -1)
    return v, v[0], np.ones(1)


def _pose_in_scan_frame(skeleton, pose, rest, s, r, tr) -> np.ndarray:
    """The template-frame ``pose`` of ``rest`` composed with stage 1's x ↦ s R x + t, so that it
    poses ``s · rest`` straight into the scan's frame: the root turns by R R₀ and the translation
    becomes R (j + s t₀) + t − j with j the scaled body's root joint (forward kinematics)."""
    out = np.array(pose, dtype=np.float64)
    root = skeleton.root
    j = s * np.asarray(skeleton.joints(jnp.asarray(rest, jnp.float32)), np.float64)[root]
    r0 = np.asarray(rodrigues(jnp.asarray(pose[root], jnp.float32)), np.float64)
    out[root] = Rotation.from_matrix(r @ r0).as_rotvec()
    out[16] = r @ (j + s * pose[16]) + tr - j
    return out


def _align(
    template: Template, points: np.ndarray, markers: Mapping[str, np.ndarray], *, with_scale: bool
) -> tuple[float, np.ndarray, np.ndarray]:
    """Stage 1: (s, R, t) with template frame → scan frame x ↦ s x Rᵀ + t, from the markers by
    Umeyama's method when there are three or more; else centroids and heights matched (the scan
    taken upright, Y up), scaled only where ``with_scale``."""
    tv = template.vertices.astype(np.float64)
    if len(markers) >= 3:
        names = sorted(markers)
        src = tv[[template.landmarks[k] for k in names]]
        dst = np.stack([markers[k] for k in names])
        return _umeyama(src, dst, with_scale=with_scale)
    s = float(np.ptp(points[:, 1]) / np.ptp(tv[:, 1])) if with_scale else 1.0
    return s, np.eye(3), points.mean(0) - s * tv.mean(0)


def _prepare_scan(
    template: Template, local_points: np.ndarray, scan: Scan, r: np.ndarray, settings: RegistrationSettings
) -> tuple["_PreparedScan", dict]:
    """The scan in the template frame: its spatial index, normals (the file's, rotated, or
    estimated from 16 neighbours and oriented like the nearest template normal) and hole
    boundaries; and the stage's statistics. A mesh is welded first (vertices at one position
    are one vertex, so an unwelded mesh's every edge is not a hole's rim), faces with a repeated
    corner are dropped, and a sparse mesh gets points sampled on its faces (:func:`_densify`)."""
    ts = time.perf_counter()
    normals = np.asarray(scan.normals, dtype=np.float64)
    norm = np.linalg.norm(normals, axis=1)
    estimated = not (np.isfinite(norm).all() and (norm > 0.5).all())
    if not estimated:
        normals = (normals / norm[:, None]) @ r
    faces = scan.faces if scan.faces is not None and len(scan.faces) else None
    added = 0
    if faces is not None:
        local_points, normals, boundary, added = _densify(local_points, None if estimated else normals, faces)
        estimated = normals is None
    tree = cKDTree(local_points)
    knn = None
    if estimated or faces is None:
        _, knn = tree.query(local_points, k=16, workers=-1)
    if estimated:
        assert knn is not None  # queried above whenever the normals are estimated
        normals = _estimate_normals(local_points, knn)
        _, near = cKDTree(template.vertices).query(local_points, workers=-1)
        normals[np.einsum("ij,ij->i", normals, template.vertex_normals[near]) < 0] *= -1
    if faces is None:
        boundary = _boundary_points(local_points, normals, knn, settings.boundary_threshold)
    stats = {
        "stage": "scan",
        "points": len(local_points),
        "points_sampled_on_faces": added,
        "boundary_points": int(boundary.sum()),
        "estimated_normals": bool(estimated),
        "seconds": time.perf_counter() - ts,
    }
    return _PreparedScan(local_points, normals, boundary, tree), stats


DENSE_SPACING = 0.005  # metres: a mesh whose median edge is longer gets points sampled on its faces


def _densify(points: np.ndarray, normals: np.ndarray | None, faces: np.ndarray):
    """A mesh scan as points for the closest-point terms: (points, normals or ``None``, hole
    boundary flags, how many points were added).

    Welding merges vertices that coincide (to 10 µm); the hole boundary is then the vertices on
    edges with one face. Faces with a repeated corner after welding are dropped; faces of zero
    area but three corners stay (they close the surface's topology). Where the median edge is
    longer than :data:`DENSE_SPACING`, points are drawn on the faces by area, one per
    ``DENSE_SPACING``², with normals interpolated from the corners' (when known), so that the
    nearest scan point of a template vertex lies on the surface, not a centimetre away at a
    vertex; a sample on a face touching the boundary is a boundary point."""
    faces = np.asarray(faces, dtype=np.int64)
    if faces.min() < 0 or faces.max() >= len(points):
        raise ValueError(f"the scan's faces index vertices 0..{faces.max()}, but it has {len(points)}")
    _, weld = np.unique(np.round(points / 1e-5).astype(np.int64), axis=0, return_inverse=True)
    weld = weld.ravel()
    fw = weld[faces]
    proper = (fw[:, 0] != fw[:, 1]) & (fw[:, 1] != fw[:, 2]) & (fw[:, 0] != fw[:, 2])
    fw, faces = fw[proper], faces[proper]
    on_rim = np.zeros(weld.max() + 1, dtype=bool)
    for loop in mesh.boundary_loops(fw):
        on_rim[loop] = True
    boundary = on_rim[weld]
    if not len(faces):
        return points, normals, boundary, 0
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    if np.median(np.linalg.norm(b - a, axis=1)) <= DENSE_SPACING:
        return points, normals, boundary, 0
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    n = int(min(area.sum() / DENSE_SPACING**2, 400_000))
    if n == 0 or area.sum() <= 0:
        return points, normals, boundary, 0
    rng = np.random.default_rng(0)
    face = rng.choice(len(faces), size=n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
    new = np.einsum("pk,pkj->pj", bary, points[faces[face]])
    new_normals = None
    if normals is not None:
        new_normals = np.einsum("pk,pkj->pj", bary, normals[faces[face]])
        new_normals /= np.maximum(np.linalg.norm(new_normals, axis=1, keepdims=True), 1e-12)
        new_normals = np.concatenate([normals, new_normals])
    rim = boundary[faces[face]].any(axis=1)
    return np.concatenate([points, new]), new_normals, np.concatenate([boundary, rim]), n


def _rigid_icp(
    template: Template, local: "_PreparedScan", settings: RegistrationSettings, eligible: np.ndarray
) -> np.ndarray:
    """Without markers: the template after a few rigid ICP steps onto the scan."""
    x = template.vertices.astype(np.float64)
    for _ in range(5):
        c, _n, w, _ = _correspond(x, template.vertex_normals, local, settings, eligible, 0.1)
        if w.sum() < 3:
            break
        _s, r1, t1 = _umeyama(x[w > 0], c[w > 0], with_scale=False)
        x = x @ r1.T + t1
    return x


def _coarse_fit(
    template: Template,
    model,
    local: "_PreparedScan",
    marker_idx: np.ndarray,
    marker_pos: np.ndarray,
    settings: RegistrationSettings,
) -> tuple[np.ndarray, dict]:
    """Stage 2: the shape model's whitened PCA coefficients and a rigid motion fitted by
    Gauss–Newton, first to the markers alone, then in ICP iterations with a shrinking cut-off;
    the fitted body and the stage's statistics."""
    ts = time.perf_counter()
    f32 = jnp.float32
    faces = template.faces
    sub = _subset(template, settings.coarse_vertices, marker_idx, per_part=0)
    cols = (3 * sub[:, None] + np.arange(3)).ravel()
    full_basis = jnp.asarray(model.pca_basis, dtype=f32)
    full_offset = jnp.asarray(model.pca_offset, dtype=f32)
    basis, offset = full_basis[:, cols], full_offset[cols]
    std = jnp.asarray(model.pca_std, dtype=f32)
    origin = jnp.asarray(template.vertices.mean(0), dtype=f32)
    sub_markers = jnp.asarray(np.searchsorted(sub, marker_idx).astype(np.int32))
    # Unknowns: whitened PCA coefficients, rotation vector, translation (the PCA offset is
    # the mean training body, standing in the template's frame).
    unknowns = (jnp.zeros(basis.shape[0], f32), jnp.zeros(3, f32), jnp.zeros(3, f32))
    x = np.asarray(full_offset.reshape(-1, 3), dtype=np.float64)
    steps = 0
    everywhere = np.ones(template.n_vertices, dtype=bool)
    n_it = settings.coarse_iterations
    w = np.zeros(template.n_vertices)
    for it in range(n_it + 1):
        if it == 0:  # markers only: stature, limb lengths and pose before any closest point
            c, n, w = x, mesh.vertex_normals(x, faces), np.zeros(template.n_vertices)
        else:
            frac = (it - 1) / max(n_it - 1, 1)
            cut = settings.max_distance * (1 - frac) + settings.final_max_distance * frac
            c, n, w, _ = _correspond(x, mesh.vertex_normals(x, faces), local, settings, everywhere, cut)
        terms = _CoarseTerms(
            basis, offset, std, origin, jnp.asarray(c[sub], f32), jnp.asarray(n[sub], f32),
            jnp.asarray(w[sub], f32), sub_markers, jnp.asarray(marker_pos, f32), _scalar(settings.point_weight),
            _scalar(settings.coarse_marker_weight), _scalar(settings.prior_weight),
        )  # fmt: skip
        unknowns, xj, k = _coarse_solve(unknowns, terms, full_basis, full_offset)
        x = np.asarray(xj, dtype=np.float64)
        steps += int(k)
    stats = {
        "stage": "coarse",
        "iterations": settings.coarse_iterations,
        "gauss_newton_steps": steps,
        "data_fraction": float(w.mean()),
        "seconds": time.perf_counter() - ts,
    }
    return x, stats


def _free_form(
    template: Template,
    base: np.ndarray,
    local: "_PreparedScan",
    marker_idx: np.ndarray,
    marker_pos: np.ndarray,
    settings: RegistrationSettings,
    eligible: np.ndarray,
    say: Callable[[str], None],
) -> tuple[np.ndarray, list[dict]]:
    """Stage 3: Allen-style per-vertex affine rounds from ``base``, stiff to loose (one
    Gauss–Newton solve each, closest points recomputed per round); the body and the rounds'
    statistics."""
    f32 = jnp.float32
    faces = template.faces
    e = mesh.edges(faces)
    degree = jnp.asarray(np.bincount(e.ravel(), minlength=template.n_vertices), f32)
    vt = np.concatenate([base - base.mean(0), np.ones((len(base), 1))], axis=1)
    d = jnp.zeros((template.n_vertices, 3, 4), f32)
    g = jnp.asarray([1.0, 1.0, 1.0, settings.translation_weight], f32)
    base_j, vt_j = jnp.asarray(base, f32), jnp.asarray(vt, f32)
    e0, e1 = jnp.asarray(e[:, 0]), jnp.asarray(e[:, 1])
    marker_idx_j = jnp.asarray(marker_idx)
    x = base
    n_rounds = len(settings.stiffness)
    stats = []
    for k, alpha in enumerate(settings.stiffness):
        ts = time.perf_counter()
        frac = k / max(n_rounds - 1, 1)
        cut = settings.max_distance * (1 - frac) + settings.final_max_distance * frac
        c, n, w, _ = _correspond(x, mesh.vertex_normals(x, faces), local, settings, eligible, cut)
        free_terms = _FreeTerms(
            base_j, vt_j, e0, e1, g, _scalar(alpha), _scalar(settings.identity_weight), jnp.asarray(c, f32),
            jnp.asarray(n, f32), jnp.asarray(w, f32), _scalar(settings.point_weight), marker_idx_j,
            jnp.asarray(marker_pos, f32), _scalar(settings.marker_weight),
        )  # fmt: skip
        d, xj, steps = _free_solve(d, free_terms, degree, settings.cg_rtol, settings.cg_max_steps)
        x = np.asarray(xj, dtype=np.float64)
        stats.append(
            {
                "stage": "free",
                "round": k,
                "stiffness": float(alpha),
                "cut_off": cut,
                "data_fraction": float(w.mean()),
                "gauss_newton_steps": int(steps),
                "seconds": time.perf_counter() - ts,
            }
        )
        say(f"free-form round {k + 1}/{n_rounds}")
    return x, stats


UNEXPLAINED_DISTANCE = 0.03  # metres from the nearest registered vertex (they are about 1 cm apart)
UNEXPLAINED_SHARE = 0.02  # of the scan's points, past which a registration is no success
POSE_NEEDED_SHARE = 0.03  # of the scan's points left unexplained by the shape-only fit to markers


def _unexplained(local: "_PreparedScan", x: np.ndarray) -> float:
    """The share of the scan's points (up to 20,000 of them, evenly) farther than
    :data:`UNEXPLAINED_DISTANCE` from every vertex of ``x``."""
    sample = local.points[:: max(1, len(local.points) // 20_000)]
    return float((cKDTree(x).query(sample, workers=-1)[0] > UNEXPLAINED_DISTANCE).mean())


def _diagnose(
    template: Template,
    x: np.ndarray,
    local: "_PreparedScan",
    settings: RegistrationSettings,
    eligible: np.ndarray,
    scale: float,
) -> tuple[np.ndarray, np.ndarray, str]:
    """Does this look like a registered body? Each vertex's residual |nᵀ(x − c)| (scan units
    × ``scale``), which vertices had data in the last round, and a message when too few found
    scan surface (< 60%, within the final correspondence distance or twice the scan's point
    spacing, whichever is larger), the median residual is over 5 mm, or more than 2% of the scan is
    over 3 cm from every registered vertex ("" otherwise)."""
    # A sparse scan's nearest point to a vertex may lie a point spacing away, however well
    # the surface fits: the coverage window is at least twice the scan's point spacing.
    probe = local.points[:: max(1, len(local.points) // 5000)]
    spacing = float(np.median(local.tree.query(probe, k=2, workers=-1)[0][:, 1]))
    window = max(settings.final_max_distance, 2.0 * spacing)
    c, n, w, _ = _correspond(x, mesh.vertex_normals(x, template.faces), local, settings, eligible, window)
    residuals = scale * np.abs(np.einsum("ij,ij->i", n, x - c))
    data = w > 0
    frac = float(data[eligible].mean())
    med = float(np.median(residuals[eligible]))
    # The other direction: scan left unexplained (a limb put elsewhere leaves its points far).
    far = _unexplained(local, x)
    message = ""
    if frac < 0.6:
        message = (
            f"only {frac:.0%} of the template found scan surface within "
            f"{window * 100:.1f} cm: is this a body scan, in metres, with markers that match?"
        )
    elif med > 0.005:
        message = f"the median vertex is {med * 1000:.1f} mm from the scan: the registration did not converge"
    elif far > UNEXPLAINED_SHARE:
        message = (
            f"{far:.0%} of the scan lies more than {UNEXPLAINED_DISTANCE * 100:.0f} cm from the registered body: "
            "a limb was put elsewhere, or the scan holds more than one body (floor, clutter: crop it first)"
        )
    return residuals, data, message


def _scalar(value) -> jax.Array:
    return jnp.asarray(value, jnp.float32)
