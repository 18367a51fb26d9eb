"""Per-triangle deformation matrices and the Poisson reconstruction of vertices from them.

Encoding (paper §IV-A, SCAPE; Sumner & Popović 2004). For triangle k with template corners
x₀, x₁, x₂ and body corners y₀, y₁, y₂, let

    X_k = [x₁ − x₀, x₂ − x₀, n̂(x)],    Y_k = [y₁ − y₀, y₂ − y₀, n̂(y)],
    n̂(p) = (p₁ − p₀) × (p₂ − p₀) / √‖(p₁ − p₀) × (p₂ − p₀)‖,

and S_k = Y_k X_k⁻¹, so that S_k maps the template's edge vectors onto the body's. The third
column is Sumner–Popović's *fourth vertex*: a normal scaled by the square root of twice the
area, so it has the dimension of a length and scales like the edges. Chosen over a unit
normal because a uniform scaling by s then gives S = s·I exactly (a unit normal would give
diag-like matrices with a 1 in the normal direction, so PCA would see scale as shear).

Decoding (the Poisson-style reconstruction): given matrices S_k, the vertices are

    y* = argmin_y  Σ_k Σ_{(a,b) ∈ edges(k)} w_k ‖S_k (x_b − x_a) − (y_b − y_a)‖²,

over all three edges of every triangle, with w_k = 1 (SCAPE's choice: every triangle counts
the same). Its normal equations are L y = Gᵀ t, with G the (3F × V) signed edge-incidence
matrix and t the stacked targets S_k ê. L = GᵀG depends on the template only, so it is
factored once (:class:`PoissonSolver`); each body then costs one right-hand side and two
triangular solves. L is singular along translations: vertex 0 is eliminated (y₀ = 0) and the
solution is then shifted so its vertex centroid is the template's (or a given ``centroid``).

The factored solve runs on the host (CHOLMOD when scikit-sparse is installed, else SciPy's
SuperLU) through an XLA host callback (the one :func:`jax.pure_callback` uses, without its
operand copies; see ``_host_call``), wrapped in :func:`jax.lax.custom_linear_solve`
with ``symmetric=True``: its JVP is another solve of the tangent right-hand side and its
transpose (for reverse mode) is the same solve, because L is symmetric. So ``solver(S)``
works under ``jit``, ``vmap``, ``grad`` and ``jvp``, on CPU and (through the host) on GPU.
A pure-JAX conjugate-gradient path (``method="cg"``, Jacobi-preconditioned) needs no host
round trip; it is far slower here (see ``benchmarks/poisson.py``), so it is not the default.
"""

from functools import lru_cache
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from jax.interpreters import batching, mlir
from jaxtyping import Array, Float, Int

from ._pytree import pytree_class, set_fields, static
from ._typing import AnyArray
from .template import Template

if TYPE_CHECKING:  # imported where used: jax.experimental.sparse and SciPy's sparse solvers are
    # slow to import, and generating, measuring and fitting never need them
    from jax.experimental import sparse as jsparse

__all__ = [
    "PoissonSolver",
    "check_triangles",
    "collapse_linear",
    "deformation_matrices",
    "evaluate_collapsed",
    "reconstruct",
    "solver_for",
]


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _edge_frame(p0, p1, p2):
    """[p₁ − p₀, p₂ − p₀, n̂] as a (..., 3, 3) matrix of columns (Sumner–Popović fourth vertex)."""
    e1, e2 = p1 - p0, p2 - p0
    c = jnp.cross(e1, e2)
    n = c / jnp.sqrt(jnp.linalg.norm(c, axis=-1, keepdims=True))
    return jnp.stack([e1, e2, n], axis=-1)


def check_triangles(template: Template, vertices: np.ndarray, *, name: str = "vertices") -> None:
    """Raise ``ValueError`` if ``vertices`` (…, V, 3) has non-finite values, or degenerate or
    flipped triangles.

    Degenerate: area below 1e-6 of the template triangle's area. Flipped: the face normal
    points against the mean normal of its three corners by more than 120° (the surface folds
    over there; the template's sharpest crease, between two fingers, is at 90.3°).
    """
    v = np.asarray(vertices, dtype=np.float64)
    if not np.isfinite(v).all():
        raise ValueError(f"{name} contains NaN or Inf values")
    f = template.faces
    flat = v.reshape(-1, template.n_vertices, 3)
    for i, body in enumerate(flat):
        c = np.cross(body[f[:, 1]] - body[f[:, 0]], body[f[:, 2]] - body[f[:, 0]])
        area = 0.5 * np.linalg.norm(c, axis=1)
        degenerate = area < 1e-6 * template.face_areas
        vn = np.zeros_like(body)
        for k in range(3):
            np.add.at(vn, f[:, k], c)
        nf = c / np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-300)
        around = vn[f].sum(axis=1)
        around /= np.maximum(np.linalg.norm(around, axis=1, keepdims=True), 1e-300)
        flipped = np.einsum("ij,ij->i", nf, around) < -0.5
        where = f" (body {i})" if len(flat) > 1 else ""
        if degenerate.any():
            raise ValueError(
                f"{name}{where} has {int(degenerate.sum())} degenerate triangles "
                f"(first: face {int(np.flatnonzero(degenerate)[0])}); a body in correspondence "
                "with the template has none"
            )
        if flipped.any():
            raise ValueError(
                f"{name}{where} has {int(flipped.sum())} flipped triangles "
                f"(first: face {int(np.flatnonzero(flipped)[0])}): the surface folds over"
            )


def _check_vertices(template: Template, vertices) -> None:
    shape = jnp.shape(vertices)
    if len(shape) < 2 or shape[-2:] != (template.n_vertices, 3):
        raise ValueError(f"vertices must have shape (..., {template.n_vertices}, 3) to match the template, got {shape}")


def deformation_matrices(
    template: Template, vertices: Float[AnyArray, "*batch V 3"], *, check: bool = True
) -> Float[Array, "*batch F 3 3"]:
    """Deformation matrix S_k = Y_k X_k⁻¹ of every template triangle (see the module docstring).

    Args:
        template: the :class:`~springjax.template.Template` the vertices correspond to.
        vertices: (…, V, 3) body vertices in metres, in correspondence with the template.
        check: validate the input (finite, no degenerate or flipped triangles). Done eagerly
            when ``vertices`` is concrete; inside ``jit`` only the finiteness and degeneracy
            checks run (as :func:`equinox.error_if`).

    Returns:
        (…, F, 3, 3) matrices, in the dtype of ``vertices``. The template itself gives identities.
    """
    _check_vertices(template, vertices)
    vertices = jnp.asarray(vertices)
    if not jnp.issubdtype(vertices.dtype, jnp.floating):
        raise ValueError(f"vertices must be floating point, got {vertices.dtype}")
    if check and _is_concrete(vertices):
        check_triangles(template, np.asarray(vertices))
    inv_x = jnp.asarray(_template_inverse_frames(template), dtype=vertices.dtype)
    f = template.faces
    y = _edge_frame(vertices[..., f[:, 0], :], vertices[..., f[:, 1], :], vertices[..., f[:, 2], :])
    s = y @ inv_x
    if check and not _is_concrete(vertices):
        import equinox as eqx  # noqa: PLC0415 (only inside jit; generating and fitting never need it)

        s = eqx.error_if(s, ~jnp.isfinite(s).all(), "deformation_matrices: degenerate triangle or NaN vertices")
    return s


@lru_cache(maxsize=8)
def _template_inverse_frames(template: Template) -> np.ndarray:
    v = np.asarray(template.vertices, dtype=np.float64)
    f = template.faces
    e1, e2 = v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
    c = np.cross(e1, e2)
    n = c / np.sqrt(np.linalg.norm(c, axis=-1, keepdims=True))
    return np.linalg.inv(np.stack([e1, e2, n], axis=-1))  # float64 whatever JAX's precision


class _HostFactor:
    """A prefactored SPD matrix solved on the host: CHOLMOD if available, else SuperLU."""

    def __init__(self, matrix: sp.csc_matrix, backend: str):
        self.n = matrix.shape[0]
        self.backend = backend
        if backend == "cholmod":
            from sksparse.cholmod import cholesky  # noqa: PLC0415 (optional: the [cholmod] extra)

            self._factor = cholesky(matrix)
            self._solve = self._factor
        else:
            from scipy.sparse.linalg import splu  # noqa: PLC0415 (see the imports)

            self._factor = splu(
                matrix, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
            )
            self._solve = self._factor.solve

    def __call__(self, rhs):  # host arrays from the host callback
        """Solve for ``rhs`` of shape (…, n, 3) (any leading batch dimensions)."""
        rhs = np.asarray(rhs)
        lead = rhs.shape[:-2]
        cols = np.moveaxis(rhs.reshape(-1, self.n, 3), 0, 1).reshape(self.n, -1)
        x = self._solve(np.ascontiguousarray(cols, dtype=np.float64))
        x = np.moveaxis(np.asarray(x).reshape(self.n, -1, 3), 1, 0).reshape(*lead, self.n, 3)
        return x.astype(rhs.dtype, copy=False)


def _default_backend() -> str:
    try:
        import sksparse.cholmod  # noqa: F401, PLC0415 (optional: the [cholmod] extra)
    except ImportError:
        return "superlu"
    return "cholmod"


def _corner_coefficients(template: Template) -> np.ndarray:
    """c[k, m]: the rhs coefficient vector of face k at its corner m (float64, (F, 3, 3)).

    With edges (0→1), (1→2), (2→0) and edge vectors ê, the normal equations' right-hand side
    at vertex v is Σ over corners (k, m) at v of S_k c[k, m], where c[k, 0] = ê₂₀ − ê₀₁,
    c[k, 1] = ê₀₁ − ê₁₂, c[k, 2] = ê₁₂ − ê₂₀ (each edge enters +1 at its head, −1 at its tail).
    """
    v = np.asarray(template.vertices, dtype=np.float64)
    f = template.faces
    e01, e12, e20 = v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 1]], v[f[:, 0]] - v[f[:, 2]]
    return np.stack([e20 - e01, e01 - e12, e12 - e20], axis=1)


class _HostPoisson:
    """The primal decode's host part: rhs by one SciPy CSR product, then the prefactored solve.

    ``R`` maps the flattened matrices S[k, i, j] (index 9k + 3i + j) straight to the reduced
    right-hand side in column-major (i, v) order, R[(i, v), (k, i, j)] = c[k, m(v), j], so
    the rhs comes out in the Fortran layout the factor solves fastest, with no transposes.
    """

    def __init__(self, template: Template, factor: _HostFactor):
        f = template.faces
        coeff = _corner_coefficients(template)  # (F, m, j)
        n_f, n = len(f), template.n_vertices - 1
        k, m, i, j = np.meshgrid(np.arange(n_f), np.arange(3), np.arange(3), np.arange(3), indexing="ij")
        vert = f[k, m]
        keep = vert > 0  # vertex 0 is eliminated
        rows = i[keep] * n + (vert[keep] - 1)
        cols = 9 * k[keep] + 3 * i[keep] + j[keep]
        vals = coeff[k[keep], m[keep], j[keep]]
        self.rhs_matrix = sp.csr_matrix((vals, (rows, cols)), shape=(3 * n, 9 * n_f))
        self.rhs_matrix.sum_duplicates()
        self.factor = factor
        self.n = n
        self.n_faces = n_f

    def __call__(self, matrices, centroid):  # host arrays from the host callback
        """Vertices (…, V, 3) in the dtype of ``matrices`` (…, F, 3, 3), centroid at ``centroid`` (…, 3)."""
        m = np.asarray(matrices)
        lead = m.shape[:-3]
        flat = m.reshape(-1, 9 * self.n_faces)
        batch, n = flat.shape[0], self.n
        if batch == 1:  # (3n,) in (i, v) order is a free Fortran (n, 3) view
            rhs = (self.rhs_matrix @ flat[0].astype(np.float64, copy=False)).reshape(3, n).T
        else:  # C-order (B, 3, n) is Fortran (n, 3B): body k's columns are 3k … 3k + 2
            rhs = np.empty((batch, 3, n))
            for k in range(batch):
                rhs[k] = (self.rhs_matrix @ flat[k].astype(np.float64, copy=False)).reshape(3, n)
            rhs = rhs.reshape(3 * batch, n).T
        x = np.asarray(self.factor._solve(rhs)).T.reshape(batch, 3, n)  # a view when the factor gives Fortran
        # y₀ = 0 eliminated, then the centroid moved to the target: offset = target − Σx / V.
        offset = np.broadcast_to(np.asarray(centroid, dtype=np.float64), (*lead, 3)).reshape(batch, 3)
        offset = offset - x.sum(axis=-1) / (n + 1)
        # Vertex-major output written one coordinate at a time: a strided write of a contiguous
        # row is 5× faster here than NumPy's transposing copy of the (3, n) block.
        y = np.empty((batch, 3 * (n + 1)), dtype=m.dtype)
        y[:, :3] = offset
        for k in range(batch):
            for i in range(3):
                np.add(x[k, i], offset[k, i], out=y[k, 3 + i :: 3], casting="unsafe")
        return y.reshape(*lead, n + 1, 3)


# ---- host calls --------------------------------------------------------------------------------
# jax.pure_callback first wraps its NumPy operands back into JAX arrays (device_put, then the
# callback converts them again): for the (F, 3, 3) matrices that costs ~0.3 ms per call, about
# a fifth of the whole solve. The primitive below emits the same XLA host callback
# (``mlir.emit_python_callback``, what pure_callback lowers to) but hands the callback the NumPy
# buffers directly; measured 1.05× the bare host call inside ``jit``, against 1.25–1.55× through
# pure_callback. Falls back to pure_callback on a JAX without that hook.

try:
    from jax.extend.core import Primitive

    _emit = mlir.emit_python_callback
except (ImportError, AttributeError):  # pragma: no cover - older/newer JAX
    _host_p = None
else:
    _host_p = Primitive("springjax_host_call")

    def _host_abstract(*args, fn, core_ndims, out_core):
        lead = args[0].shape[: args[0].ndim - core_ndims[0]]
        return jax.core.ShapedArray((*lead, *out_core), args[0].dtype)

    def _host_impl(*args, fn, core_ndims, out_core):
        return jnp.asarray(fn(*(np.asarray(a) for a in args)))

    def _host_lowering(ctx, *args, fn, core_ndims, out_core):
        def call(*arrays):
            return (fn(*arrays),)

        out, _, _ = _emit(
            ctx, call, None, list(args), ctx.avals_in, ctx.avals_out, has_side_effect=False, returns_token=False
        )
        return out

    def _host_batch(args, dims, *, fn, core_ndims, out_core):
        # Every operand gets the batch axis in front (unbatched ones broadcast): ``fn`` takes
        # any leading dimensions, so the whole batch is one host call.
        size = next(a.shape[d] for a, d in zip(args, dims, strict=True) if d is not None)
        moved = [
            jnp.broadcast_to(a, (size, *a.shape)) if d is None else jnp.moveaxis(a, d, 0)
            for a, d in zip(args, dims, strict=True)
        ]
        return _host_p.bind(*moved, fn=fn, core_ndims=core_ndims, out_core=out_core), 0

    _host_p.def_impl(_host_impl)
    _host_p.def_abstract_eval(_host_abstract)
    mlir.register_lowering(_host_p, _host_lowering)
    batching.primitive_batchers[_host_p] = _host_batch


def _host_call(fn, args: tuple, core_ndims: tuple[int, ...], out_core: tuple[int, ...]):
    """``fn(*numpy args)`` on the host, as a JAX operation (no derivative rule of its own).

    ``fn`` must accept any leading batch dimensions, shared by all ``args`` (``core_ndims[i]``
    trailing dimensions of each are its own), and return an array of shape
    (lead…, *out_core) in the dtype of ``args[0]``.
    """
    if _host_p is None:  # pragma: no cover
        lead = args[0].shape[: args[0].ndim - core_ndims[0]]
        out = jax.ShapeDtypeStruct((*lead, *out_core), args[0].dtype)
        return jax.pure_callback(fn, out, *args, vmap_method="expand_dims")
    return _host_p.bind(*args, fn=fn, core_ndims=tuple(core_ndims), out_core=tuple(out_core))


@pytree_class
class PoissonSolver:
    """Vertices from deformation matrices: y* = argmin Σ_k Σ_edges ‖S_k ê − (y_b − y_a)‖².

    Set up once per template (the normal matrix L = GᵀG is factored here); then
    ``solver(S)`` costs one right-hand side and a prefactored solve. See the module
    docstring for the equations, the translation convention and the derivative rules.

    With ``method="direct"`` the value is computed in one host call (SciPy sparse product for
    the right-hand side, then CHOLMOD/SuperLU), in float64; derivatives (``jvp``, ``grad``,
    ``vjp``) go through the same factor by :func:`jax.lax.custom_linear_solve`, with the
    right-hand side's linear map written in JAX so it can be transposed.

    Args:
        template: the template mesh.
        method: ``"direct"`` (prefactored host solve; default) or ``"cg"`` (pure JAX,
            Jacobi-preconditioned conjugate gradients; no host round trip, much slower).
        backend: for ``"direct"``: ``"cholmod"`` (needs scikit-sparse), ``"superlu"``, or
            ``None`` for CHOLMOD when installed, else SuperLU.
        cg_tol: relative residual tolerance of the CG path.

    Example::

        solver = PoissonSolver(t)
        y = solver(deformation_matrices(t, body))      # (V, 3), centroid = template's
        ys = solver(S_batch)                           # (B, V, 3); jax.vmap works too
    """

    corner_index: Int[Array, "V D"]
    corner_coeff: Float[Array, "F 3 3"]
    centroid: Float[Array, " 3"]
    laplacian: "jsparse.BCOO"
    inv_diagonal: Float[Array, " n"]
    n_vertices: int = static()
    n_faces: int = static()
    method: str = static()
    factor: _HostFactor | None = static()
    host: _HostPoisson | None = static()
    cg_tol: float = static()

    def __init__(
        self,
        template: Template,
        *,
        method: str = "direct",
        backend: str | None = None,
        cg_tol: float = 1e-10,
    ):
        if method not in ("direct", "cg"):
            raise ValueError(f"method must be 'direct' or 'cg', got {method!r}")
        f = np.asarray(template.faces)
        v = np.asarray(template.vertices, dtype=np.float64)
        n_v, n_f = template.n_vertices, len(f)
        a = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
        b = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
        e = len(a)
        g = sp.csr_matrix(
            (np.concatenate([np.ones(e), -np.ones(e)]), (np.tile(np.arange(e), 2), np.concatenate([b, a]))),
            shape=(e, n_v),
        )
        lap = (g.T @ g).tocsc()[1:, 1:]  # eliminate vertex 0 (translation)
        # Corner incidence padded to the largest valence; index 3F points at a zero row.
        corner = np.arange(3 * n_f)
        owner = f.reshape(-1)
        order = np.argsort(owner, kind="stable")
        valence = np.bincount(owner, minlength=n_v)
        slot = np.arange(3 * n_f) - np.repeat(np.cumsum(valence) - valence, valence)
        index = np.full((n_v, valence.max()), 3 * n_f, dtype=np.int32)
        index[owner[order], slot] = corner[order]
        from jax.experimental import sparse as jsparse  # noqa: PLC0415 (see the imports)

        factor: _HostFactor | None = None
        host: _HostPoisson | None = None
        if method == "direct":
            backend = backend or _default_backend()
            if backend not in ("cholmod", "superlu"):
                raise ValueError(f"backend must be 'cholmod' or 'superlu', got {backend!r}")
            factor = _HostFactor(lap, backend)
            host = _HostPoisson(template, factor)
        set_fields(
            self,
            corner_index=jnp.asarray(index),
            corner_coeff=jnp.asarray(_corner_coefficients(template)),
            centroid=jnp.asarray(v.mean(axis=0)),
            laplacian=jsparse.BCOO.from_scipy_sparse(lap.tocoo()),
            inv_diagonal=jnp.asarray(1.0 / lap.diagonal()),
            n_vertices=n_v,
            n_faces=n_f,
            method=method,
            factor=factor,
            host=host,
            cg_tol=cg_tol,
        )

    @property
    def backend(self) -> str:
        """Which solve runs: ``"cholmod"``, ``"superlu"`` or ``"cg"``."""
        return self.factor.backend if self.factor is not None else "cg"

    def rhs(self, matrices: Float[Array, "*batch F 3 3"]) -> Float[Array, "*batch n 3"]:
        """Right-hand side Gᵀ t of the reduced normal equations (vertex 0 removed), in JAX."""
        t = jnp.einsum("...fij,fmj->...fmi", matrices, self.corner_coeff.astype(matrices.dtype))
        t = t.reshape(*matrices.shape[:-3], 3 * self.n_faces, 3)
        t = jnp.concatenate([t, jnp.zeros_like(t[..., :1, :])], axis=-2)
        return t[..., self.corner_index[1:], :].sum(axis=-2)

    def _solve_reduced(self, rhs: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
        lap = self.laplacian
        inv_d = self.inv_diagonal

        def matvec(x):
            return (lap.astype(x.dtype) @ x.reshape(-1, 3)).reshape(x.shape)

        if self.method == "direct":
            factor = self.factor

            def solve(_matvec, b):
                return _host_call(factor, (b,), core_ndims=(2,), out_core=b.shape[-2:])

        else:
            from jax.scipy.sparse.linalg import cg  # noqa: PLC0415 (see the imports)

            tol = self.cg_tol

            def solve(_matvec, b):
                precond = inv_d.astype(b.dtype)[:, None]
                x, _ = cg(_matvec, b, tol=tol, maxiter=20_000, M=lambda r: precond * r)
                return x

        return jax.lax.custom_linear_solve(matvec, rhs, solve, symmetric=True)

    def _linear(self, matrices: Float[Array, "*batch F 3 3"]) -> Float[Array, "*batch V 3"]:
        """The linear part S ↦ y − centroid, in JAX (used for tangents, and by ``cg``)."""
        b = self.rhs(matrices)
        solve = self._solve_reduced
        for _ in range(b.ndim - 2):
            solve = jax.vmap(solve)
        x = solve(b)
        y = jnp.concatenate([jnp.zeros_like(x[..., :1, :]), x], axis=-2)
        return y - y.mean(axis=-2, keepdims=True)

    def __call__(
        self,
        matrices: Float[AnyArray, "*batch F 3 3"],
        *,
        centroid: Float[AnyArray, "*#batch 3"] | None = None,
    ) -> Float[Array, "*batch V 3"]:
        """Reconstruct vertices (…, V, 3) from deformation matrices (…, F, 3, 3).

        Args:
            matrices: per-triangle deformation matrices; any leading batch dimensions.
            centroid: the vertex centroid of the result (metres); the template's by default.

        Returns:
            Vertices in the dtype of ``matrices`` (the direct solve itself runs in float64).
        """
        if not isinstance(matrices, (np.ndarray, jax.Array)):
            matrices = jnp.asarray(matrices)
        if matrices.ndim < 3 or matrices.shape[-3:] != (self.n_faces, 3, 3):
            raise ValueError(
                f"matrices must have shape (..., {self.n_faces}, 3, 3) for this template, got {matrices.shape}"
            )
        if not jnp.issubdtype(matrices.dtype, jnp.floating):
            raise ValueError(f"matrices must be floating point, got {matrices.dtype}")
        if self.host is not None and _is_concrete(matrices) and (centroid is None or _is_concrete(centroid)):
            # Eager call: straight to the host (a NumPy input is not copied into JAX first, and
            # there is no callback).
            host_target = np.asarray(self.centroid if centroid is None else centroid)
            if not np.isfinite(host_target).all():
                raise ValueError("centroid contains NaN or Inf values")
            y = self.host(np.asarray(matrices), host_target)
            # Any NaN/Inf in y makes its first vertex (the translation offset, from the sum of all
            # the others) non-finite too: a cheap check next to a full scan.
            if not np.isfinite(y[..., 0, :]).all():
                raise ValueError("matrices contain NaN or Inf values")
            return jnp.asarray(y)
        matrices = jnp.asarray(matrices)
        target = self.centroid if centroid is None else jnp.asarray(centroid)
        target = jnp.broadcast_to(target.astype(matrices.dtype), (*matrices.shape[:-3], 3))
        if self.host is None:
            y = self._linear(matrices) + target[..., None, :]
        else:
            y = _direct_decode(self, matrices, target)
        # Non-finite matrices give non-finite vertices; checking the (V, 3) output is much
        # cheaper than the (F, 3, 3) input and catches the same inputs.
        if _is_concrete(y):
            if not bool(jnp.isfinite(y).all()):
                raise ValueError("matrices (or centroid) contain NaN or Inf values")
            return y
        import equinox as eqx  # noqa: PLC0415 (only inside jit; generating and fitting never need it)

        return eqx.error_if(y, ~jnp.isfinite(y).all(), "PoissonSolver: matrices contain NaN or Inf values")


@jax.custom_jvp
def _direct_decode(solver: PoissonSolver, matrices, target):
    return _host_call(solver.host, (matrices, target), core_ndims=(3, 1), out_core=(solver.n_vertices, 3))


@_direct_decode.defjvp
def _direct_decode_jvp(primals, tangents):
    solver, matrices, target = primals
    _, d_matrices, d_target = tangents
    y = _direct_decode(solver, matrices, target)
    dy = solver._linear(d_matrices) + d_target[..., None, :]
    return y, dy


@lru_cache(maxsize=4)
def _cached_solver(template: Template) -> PoissonSolver:
    # Built with concrete arrays even when first asked for inside a caller's jit (then kept).
    with jax.ensure_compile_time_eval():
        return PoissonSolver(template)


def solver_for(template: Template) -> PoissonSolver:
    """The :class:`PoissonSolver` of ``template``, factored once and kept (a few templates)."""
    return _cached_solver(template)


def reconstruct(template: Template, matrices: Float[AnyArray, "*batch F 3 3"]) -> Float[Array, "*batch V 3"]:
    """One-shot :class:`PoissonSolver` (the factorisation is cached per template)."""
    return _cached_solver(template)(matrices)


def collapse_linear(
    solver: PoissonSolver,
    basis: Float[AnyArray, "P F 3 3"],
    offset: Float[AnyArray, "F 3 3"],
) -> tuple[Float[Array, "P V3"], Float[Array, " V3"]]:
    """Collapse a linear map of parameters to matrices into one vertex-space matrix product.

    For S(f) = offset + Σ_p f_p · basis_p the decoded vertices are exactly
    ``solver(S(f)) = B f + c`` with B[:, p] = solver(basis_p) − centroid and
    c = solver(offset), because the decoder is affine in S. One solve per basis column
    (batched); evaluating a body is then one matrix–vector product (:func:`evaluate_collapsed`).

    Returns:
        ``(Bᵀ, c)``: Bᵀ of shape (P, 3V) and c of shape (3V,), vertex-major (x, y, z of vertex 0
        first). B is returned transposed because a row-major (P, 3V) array makes both
        ``f @ Bᵀ`` (one body) and ``F @ Bᵀ`` (a batch) contiguous GEMV/GEMM calls
        (``benchmarks/poisson.py`` compares the two layouts).
    """
    basis = jnp.asarray(basis)
    if basis.ndim != 4 or basis.shape[1:] != (solver.n_faces, 3, 3):
        raise ValueError(f"basis must have shape (P, {solver.n_faces}, 3, 3), got {basis.shape}")
    cols = solver(basis) - solver.centroid.astype(basis.dtype)
    c = solver(jnp.asarray(offset, dtype=basis.dtype))
    return cols.reshape(basis.shape[0], -1), c.reshape(-1)


def evaluate_collapsed(
    basis_t: Float[AnyArray, "P V3"], offset: Float[AnyArray, " _"], params: Float[AnyArray, "..."]
) -> Float[Array, "*batch V 3"]:
    """Vertices (…, V, 3) = (params @ Bᵀ + c) of a collapsed linear model (:func:`collapse_linear`).

    A batch is evaluated as one product ``[params, 1] @ [Bᵀ; c]``, so the offset is added inside
    the GEMM instead of in a second pass over the (batch × 3V) output.
    """
    basis_t = jnp.asarray(basis_t)
    params = jnp.asarray(params)
    offset = jnp.asarray(offset)
    if params.shape[-1:] != basis_t.shape[:1]:
        raise ValueError(f"params must end in {basis_t.shape[0]} parameters, got shape {params.shape}")
    if offset.shape != basis_t.shape[1:]:
        raise ValueError(f"offset must have shape {basis_t.shape[1:]}, got {offset.shape}")
    if params.ndim == 1:
        out = params @ basis_t + offset
    else:
        lead = params.shape[:-1]
        flat = params.reshape(-1, params.shape[-1])
        ones = jnp.ones_like(flat[:, :1])
        out = jnp.concatenate([flat, ones], axis=1) @ jnp.concatenate([basis_t, offset[None].astype(basis_t.dtype)])
        out = out.reshape(*lead, -1)
    return out.reshape(*params.shape[:-1], -1, 3)
