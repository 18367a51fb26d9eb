"""PCA of deformations, the global mapping, and the local mapping with geodesic masks (paper §IV).

Notation: n bodies, F faces, s̃ᵢ ∈ R^{9F} the flattened deformation matrices of body i (row-
major 3×3 per face), fᵢ ∈ R^L its semantic parameters, x = [f; 1] ∈ R^{L+1}.

* **PCA (Eq. 1)**: s̃ᵢ ≈ U βᵢ + μ. Computed by a randomized SVD (Halko, Martinsson & Tropp
  2011; two power iterations) of the centred float32 data, so 3,000 bodies × 240,804 values
  (2.9 GB) are never copied to float64 nor squared into a 240k × 240k covariance.
* **Global mapping (Eq. 2)**: p = M x with M (k × (L+1)) the least-squares fit of the PCA
  coefficients β on x.
* **Local mapping (Eq. 3–4)**: for each face i, sᵢ = Nᵢ (φᵢ ⊙ x) with Nᵢ (9 × (L+1)) the
  least-squares fit over the training bodies. With X the (n × (L+1)) design matrix and
  Φᵢ = diag(φᵢ), Nᵢᵀ = (Φᵢ XᵀX Φᵢ + λI)⁻¹ Φᵢ Xᵀ Sᵢ: all faces share XᵀX and one GEMM XᵀS, so
  the per-face work is one (L+1)² solve, vmapped over faces. λ (``ridge``, relative to the
  mean diagonal of XᵀX) is tiny and only keeps the masked system well posed; masked entries
  of Nᵢ come out exactly 0.
* **φ (the masks)**: φᵢ,ₗ = 1 when the exact geodesic distance (libigl) from Vᵢ, the vertex
  nearest face i's centroid, to C_j, the vertex nearest the centroid of part j, is below ε
  for a part j bound to parameter l (:data:`springjax.measure_table.PARAMETER_PARTS`, the table's
  ``binds``); φᵢ,L (the constant) is 1.
  Exact, not the heat method: on the template the heat method is off by up to 9.3 cm
  (mean 1.8 cm) against exact distances, comparable to the ε-scale decisions it would make.
"""

import hashlib
from collections.abc import Callable, Iterable
from functools import cache

import jax
import jax.numpy as jnp
import numpy as np

from . import assets
from .measure_table import PARAMETER_PARTS, SEMANTIC_PARAMETERS
from .store import FileCache
from .template import Template

__all__ = [
    "PARAMETER_PARTS",
    "fit_global",
    "fit_local",
    "fit_local_normal",
    "geodesic_mask",
    "part_centre_distances",
    "randomized_pca",
    "randomized_pca_blocks",
]


def randomized_pca(
    data: np.ndarray, k: int, *, oversample: int = 20, power_iterations: int = 2, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """PCA of the rows of ``data`` (n × d, float32) by a randomized SVD.

    Returns:
        ``(mean (d,), components U (d, k), coefficients β (n, k), singular values (k,))`` with
        data ≈ β Uᵀ + mean and U orthonormal. ``data`` is centred in place (no copy).
    """
    n, d = data.shape
    k = min(k, n - 1)
    mean = data.mean(axis=0, dtype=np.float64).astype(np.float32)
    data -= mean
    rng = np.random.default_rng(seed)
    omega = rng.standard_normal((d, k + oversample)).astype(np.float32)
    y = data @ omega  # (n, k + p)
    for _ in range(power_iterations):
        q, _ = np.linalg.qr(y)
        y = data @ (data.T @ q)
    q, _ = np.linalg.qr(y)
    small = q.T @ data  # (k + p, d)
    u_small, sing, vt = np.linalg.svd(small.astype(np.float64), full_matrices=False)
    comps = vt[:k].T.astype(np.float32)  # (d, k)
    coeffs = (q @ u_small[:, :k] * sing[:k]).astype(np.float32)  # (n, k)
    return mean, comps, coeffs, sing[:k]


def randomized_pca_blocks(
    blocks: Callable[[], Iterable[np.ndarray]],
    n: int,
    mean: np.ndarray,
    k: int,
    *,
    oversample: int = 20,
    power_iterations: int = 2,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`randomized_pca` of data read as blocks of rows, for data larger than memory.

    ``blocks()`` yields the n rows (float32, d columns) in the same order each time it is
    called; ``mean`` is their (d,) mean, subtracted block by block. The products of the
    randomized SVD are taken block by block: Y = (S − μ)Ω stacks each block's rows, and
    (S − μ)ᵀQ = Σ_b (S_b − μ)ᵀ Q_b sums over blocks, so only one block, Ω and a d × (k + p)
    product are in memory at a time. The algorithm, Ω (the same seed) and the float32
    arithmetic are those of :func:`randomized_pca`: the results agree with it to float32
    round-off (the sums run in another order). The data is read 2 · power_iterations + 2 times.

    Returns:
        ``(components U (d, k), coefficients β (n, k), singular values (k,))``.
    """
    mean = np.asarray(mean, np.float32)
    d = mean.shape[0]
    k = min(k, n - 1)
    rng = np.random.default_rng(seed)
    omega = rng.standard_normal((d, k + oversample)).astype(np.float32)

    def times(right: np.ndarray) -> np.ndarray:  # (S − μ) @ right, (n, ·)
        return np.concatenate([(b - mean) @ right for b in blocks()])

    def transpose_times(left: np.ndarray) -> np.ndarray:  # (S − μ)ᵀ @ left, (d, ·)
        total, lo = np.zeros((d, left.shape[1]), np.float32), 0
        for b in blocks():
            total += (b - mean).T @ left[lo : lo + len(b)]
            lo += len(b)
        if lo != n:
            raise ValueError(f"the blocks hold {lo} rows, expected {n}")
        return total

    y = times(omega)  # (n, k + p)
    for _ in range(power_iterations):
        q, _ = np.linalg.qr(y)
        y = times(transpose_times(q))
    q, _ = np.linalg.qr(y)
    small = transpose_times(q).T  # Qᵀ(S − μ), (k + p, d)
    u_small, sing, vt = np.linalg.svd(small.astype(np.float64), full_matrices=False)
    comps = vt[:k].T.astype(np.float32)
    coeffs = (q @ u_small[:, :k] * sing[:k]).astype(np.float32)
    return comps, coeffs, sing[:k]


def design_matrix(params: np.ndarray) -> np.ndarray:
    """x = [f; 1] for each body: (n, L + 1)."""
    p = np.asarray(params, dtype=np.float64)
    return np.concatenate([p, np.ones((len(p), 1))], axis=1)


def fit_global(params: np.ndarray, coeffs: np.ndarray) -> np.ndarray:
    """M (k × (L+1)) minimising Σᵢ ‖M xᵢ − βᵢ‖² (Eq. 2), by least squares."""
    x = design_matrix(params)
    m, *_ = np.linalg.lstsq(x, np.asarray(coeffs, dtype=np.float64), rcond=None)
    return m.T


def fit_local(params: np.ndarray, matrices: np.ndarray, mask: np.ndarray, *, ridge: float = 1e-8) -> np.ndarray:
    """Per-face N (F × 9 × (L+1)) minimising Σᵢ ‖N_f (φ_f ⊙ xᵢ) − s_{i,f}‖² (Eqs. 3-4).

    Args:
        params: (n, L) semantic parameters; matrices: (n, F, 9) float32 deformations.
        mask: (F, L + 1) φ in {0, 1} (the last column, the constant, is 1).
        ridge: λ relative to the mean diagonal of XᵀX (see the module docstring).
    """
    x = design_matrix(params)
    n = matrices.shape[0]
    # Xᵀ S for all faces at once: one (L+1, n) @ (n, 9F) GEMM in float32.
    xts = (x.T.astype(np.float32) @ matrices.reshape(n, -1)).astype(np.float64)
    return fit_local_normal(x.T @ x, xts, mask, ridge=ridge)


def fit_local_normal(xtx: np.ndarray, xts: np.ndarray, mask: np.ndarray, *, ridge: float = 1e-8) -> np.ndarray:
    """:func:`fit_local` from its normal equations: XᵀX ((L+1)²) and XᵀS ((L+1) × 9F), which
    sum over bodies, so that a training that streams its bodies accumulates them block by
    block (Σ_b X_bᵀX_b, Σ_b X_bᵀS_b) and solves once."""
    xtx = np.asarray(xtx, np.float64)
    lam = ridge * np.trace(xtx) / len(xtx)
    f = mask.shape[0]
    xts = np.moveaxis(np.asarray(xts, np.float64).reshape(len(xtx), f, 9), 1, 0)  # (F, L+1, 9)
    phi = np.asarray(mask, dtype=np.float64)
    return np.asarray(_solve_faces(jnp.asarray(phi), jnp.asarray(xtx), jnp.asarray(xts), lam))


@jax.jit
def _solve_faces(phi, xtx, xts, lam):
    """All faces' masked normal equations in one vmapped (L+1)² solve: N_f = (Φ XᵀX Φ + λI)⁻¹ Φ XᵀS_f."""

    def one(phi_f, xts_f):
        a = phi_f[:, None] * xtx * phi_f[None, :] + lam * jnp.eye(len(phi_f), dtype=xtx.dtype)
        return jnp.linalg.solve(a, phi_f[:, None] * xts_f).T  # (9, L+1)

    return jax.vmap(one)(phi, xts)


def _template_key(template: Template) -> str:
    h = hashlib.sha256(np.ascontiguousarray(template.vertices).tobytes())
    h.update(np.ascontiguousarray(template.faces).tobytes())
    return h.hexdigest()[:16]


_GEODESIC_CACHE = FileCache(assets.cache_dir, "geodesics")


@cache
def part_centre_distances(template: Template) -> np.ndarray:
    """(16, V) exact geodesic distances from each part's centre vertex C_j to every vertex.

    C_j is the template vertex nearest the centroid of part j. Computed with libigl's exact
    geodesics and kept in the springjax cache, keyed by the template.
    """

    def build() -> dict[str, np.ndarray]:
        v = np.asarray(template.vertices, dtype=np.float64)
        import igl  # noqa: PLC0415 (here: the distances are cached, so most processes never need libigl)

        f = np.asarray(template.faces, dtype=np.int64)
        rows = []
        for j in range(len(template.part_names)):
            idx = np.flatnonzero(template.vertex_parts == j)
            centre = idx[np.argmin(np.linalg.norm(v[idx] - v[idx].mean(axis=0), axis=1))]
            vt = np.arange(len(v), dtype=np.int64)
            rows.append(igl.exact_geodesic(v, f, VS=np.array([centre], np.int64), VT=vt))
        return {"distances": np.stack(rows)}

    shape = (len(template.part_names), template.n_vertices)
    arrays = _GEODESIC_CACHE.get(_template_key(template), build, valid=lambda a: a["distances"].shape == shape)
    return arrays["distances"]


def geodesic_mask(template: Template, epsilon: float = 0.25, parameters=SEMANTIC_PARAMETERS) -> np.ndarray:
    """φ (F × (L+1)): which parameters may influence each face (module docstring, Eq. 4).

    Args:
        epsilon: the geodesic threshold ε in metres (0.25 m by default: a part's own faces
            and the adjacent ends of its neighbours, e.g. the calf reaches the knee and ankle).
    """
    if epsilon <= 0:
        raise ValueError(f"epsilon must be > 0 metres, got {epsilon}")
    d = part_centre_distances(template)  # (16, V)
    v = np.asarray(template.vertices)
    centroid = v[template.faces].mean(axis=1)
    corner = np.argmin(np.linalg.norm(v[template.faces] - centroid[:, None], axis=2), axis=1)
    vi = template.faces[np.arange(template.n_faces), corner]  # V_i, the corner nearest the centroid
    phi = np.zeros((template.n_faces, len(parameters) + 1))
    for l_idx, name in enumerate(parameters):
        parts = [template.part_index(p) for p in PARAMETER_PARTS[name]]
        phi[:, l_idx] = (d[parts][:, vi].min(axis=0) < epsilon).astype(float)
    phi[:, -1] = 1.0
    return phi
