"""The least-squares problem of :mod:`springjax.fitting`, as pure functions of its data.

A fit's unknowns are x = [z; b̂] (whitened semantic parameters and residual PCA directions),
its body the affine v(x) = offset + x @ rows, and its residual

    r(x) = [ a_t (measure_t(v(x)) − target_t) / τ_t  for each row t of the table ;  √w · x ],

with a_t ∈ {0, 1} marking the rows that are targets. The table is every measurement
(:data:`TABLE`), so one compiled solve serves every set of target names: a row that is not a
target is skipped inside the program (not visited by its girth or tape class's loop,
:mod:`springjax.fit_rows`; a ``lax.cond`` for a height, length or weight) and contributes zero
rows to J, which leaves JᵀJ, the solution and R of J = QR as they would be without it.

Everything that depends on the model (the rows, the sub-blocks each measurement reads, the
prior) is an argument of the programs, the :class:`FitData`, and not a constant inside them:
the programs stay small, so they compile, export (:func:`jax.export.export`) and load from
JAX's compilation cache quickly, and the same program serves every mapping, prior weight and
residual scale. What stays inside is the structure: which vertices each measurement reads,
its sections and landmarks (:class:`Evaluators`, from the template).
"""

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import export

from .fit_rows import Loops, looped
from .measurements import DEFAULT_DENSITY, MEASUREMENTS, fit_plan, restricted_evaluator

__all__ = [
    "CONTROLS",
    "TABLE",
    "Evaluators",
    "FitData",
    "Settings",
    "fit_data",
    "solve_fn",
    "solver_controls",
    "solver_structure",
    "spread_fn",
    "unexplained_std",
]

TABLE = tuple(MEASUREMENTS)
"""The rows of the masked residual: every measurement, in the table's order."""


class Settings(NamedTuple):
    """What a fit depends on besides the model and the targets."""

    mapping: str
    n_residual: int
    prior_weight: float
    residual_scale: float
    solver: Any  # an optimistix solver; None: the default, fit_solver.FitLevenbergMarquardt()
    max_steps: int
    dtype: jnp.dtype

    def structure(self) -> tuple:
        """What the compiled programs depend on: the rest is data (:class:`FitData`), the
        default solver's tolerances included (:func:`solver_structure`)."""
        return (self.n_residual, solver_structure(self.solver), self.max_steps, self.dtype)


CONTROLS = ("rtol", "atol", "ftol")
"""The tolerances of :class:`~springjax.fit_solver.FitLevenbergMarquardt` that a fit passes to
its solve as data (:attr:`FitData.controls`), so that fits differing only in them share one
compiled program."""


def solver_structure(solver) -> Any:
    """What a fit's program depends on of its ``solver``: ``None`` for the default; a
    :class:`~springjax.fit_solver.FitLevenbergMarquardt` with its :data:`CONTROLS` set to 0
    (their values are data, :func:`solver_controls`); any other solver whole."""
    if solver is None:
        return None
    # Imported only when a solver is given: a default fit whose solve is stored needs no optimistix.
    from .fit_solver import FitLevenbergMarquardt  # noqa: PLC0415 (see the comment)

    if type(solver) is not FitLevenbergMarquardt:
        return solver
    return _with_controls(solver, [0.0] * len(CONTROLS))


def _with_controls(solver, values) -> Any:
    """``solver`` with its :data:`CONTROLS` set to ``values`` (numbers, or traced scalars in a solve)."""
    import equinox as eqx  # noqa: PLC0415 (as in solver_structure)

    return eqx.tree_at(lambda s: [getattr(s, c) for c in CONTROLS], solver, list(values))


def solver_controls(solver) -> tuple[float, ...]:
    """The :data:`CONTROLS` of a fit's ``solver`` (``None``: the default
    :class:`~springjax.fit_solver.FitLevenbergMarquardt`'s); another solver's program does
    not read them, so it gets the default's."""
    from .fit_solver import FitLevenbergMarquardt  # noqa: PLC0415 (as in solver_structure)

    own = solver if type(solver) is FitLevenbergMarquardt else FitLevenbergMarquardt()
    return tuple(float(getattr(own, c)) for c in CONTROLS)


class FitData(NamedTuple):
    """The arrays of one model and :class:`Settings`, the programs' first argument.

    ``subs[n] = (sub, base)``: the rows and offset of the vertices measurement ``n`` reads
    (``v_sub = base + x @ sub``); ``form``: weight's cubic form (:func:`volume_form`), a
    (1, 1, 1) zero when weight is not among the names.
    """

    rows: jax.Array  # (n_x, 3V)
    offset: jax.Array  # (3V,)
    fbar: jax.Array  # (L,)
    chol: jax.Array  # (L, L)
    sigma_b: jax.Array  # (K,)
    b_scale: jax.Array  # (K,)
    sqrt_w: jax.Array  # ()
    density: jax.Array  # ()
    form: jax.Array  # (n_x + 1,) * 3
    bank_rows: jax.Array  # (NB, 3, n_x): the body's rows at Loops.bank, vertex-major
    bank_offset: jax.Array  # (NB, 3)
    place_rows: jax.Array  # (n_x, NP, 3): at Loops.place
    place_offset: jax.Array  # (NP, 3)
    controls: jax.Array  # (3,): the solver's CONTROLS (solver_controls)
    subs: dict


# The exported programs take a FitData (compile_cache.exported): its tree must be serializable.
export.register_namedtuple_serialization(FitData, serialized_name="springjax.fit_problem.FitData")


class Evaluators:
    """For each of ``names``: how a fit evaluates it and its gradient. Girths and tapes along
    the skin are the looped classes of :class:`~springjax.fit_rows.Loops`; a height or length
    is its own evaluator on the few vertices it reads
    (:func:`springjax.measurements.restricted_evaluator`); weight is a cubic form of the
    unknowns (:func:`volume_form`).

    ``mode`` is the loops' crossing slots (:func:`springjax.measurements.fit_plan`): ``"fast"``,
    where a section that crosses more edges than its fast slots is NaN, or ``"wide"``.
    """

    def __init__(self, model, names: tuple[str, ...], mode: str = "fast"):
        self.names = names
        self.soles = np.array(model.template.floor_vertices, np.int32)
        self.n_vert = model.template.n_vertices
        self.n_par = len(model.mean_parameters)
        self.index: dict[str, np.ndarray] = {}
        self.one: dict[str, Callable] = {}
        for n in names:
            if n != "weight" and not looped(n):
                self.index[n], self.one[n] = restricted_evaluator([n], model.template, self.soles)
        self.mode = mode
        self.loops = Loops(fit_plan(model.template, mode), names, self.soles)

    def value_and_gradient(self, data: FitData, x, name):
        """A height's, length's or weight's value on the body v(x) and its gradient w.r.t. x
        (one reverse pass)."""
        if name == "weight":

            def weight(y):
                yt = jnp.concatenate([y, jnp.ones((1,), y.dtype)])
                return data.density * jnp.einsum("pqr,p,q,r->", data.form, yt, yt, yt)

            return jax.value_and_grad(weight)(x)
        sub, base = data.subs[name]
        v_sub = base + jnp.tensordot(x, sub, axes=1)
        val, g = jax.value_and_grad(lambda u: self.one[name](u, data.density)[0])(v_sub)
        return val, jnp.tensordot(sub, g, axes=([1, 2], [0, 1]))

    def values_and_jacobian(self, data: FitData, x, which: tuple, active=None):
        """The measurements ``which`` of the body v(x) and their gradients, (N,) and (N, n_x);
        zero where not ``active`` ((N,) booleans, a row skipped by ``lax.cond``; ``None``: all).
        """
        zero = (jnp.zeros((), x.dtype), jnp.zeros((len(x),), x.dtype))
        rows = {n: i for i, n in enumerate(which)}
        if active is None and all(n in rows for n in self.loops.names):
            loop_on = None
        else:
            loop_on = jnp.stack(
                [jnp.asarray(n in rows and (active is None or active[rows[n]])) for n in self.loops.names]
            )
        lv, lj = self.loops(x, data.bank_rows, data.bank_offset, data.place_rows, data.place_offset, loop_on)
        at = {n: k for k, n in enumerate(self.loops.names)}
        pairs = [
            (lv[at[n]], lj[at[n]])
            if n in at
            else _masked(active, i, lambda n=n: self.value_and_gradient(data, x, n), zero)
            for i, n in enumerate(which)
        ]
        return jnp.stack([p[0] for p in pairs]), jnp.stack([p[1] for p in pairs])

    def full_body(self, data: FitData, x):
        """The whole body v(x), standing on y = 0 as :meth:`SpringModel.generate` puts it."""
        v = (data.offset + x @ data.rows).reshape(self.n_vert, 3)
        return v.at[:, 1].add(-jnp.min(v[self.soles, 1]))


def unexplained_std(model) -> np.ndarray:
    """(k,) the sd of each PCA coefficient that the semantic parameters leave unexplained.

    The global mapping is the least-squares regression β ≈ M [f; 1] on the training bodies, so
    its residuals are uncorrelated with f and Var(β_k) = (M_f Σ M_fᵀ)_kk + Var(residual_k),
    with Σ the parameters' covariance. Added to generate(f) as independent prior terms, the
    residual directions should carry only the second part: the full sd counts the variance
    they share with f twice.
    """
    m_f = np.asarray(model.global_map, np.float64)[:, :-1]
    explained = np.einsum("kl,lm,km->k", m_f, np.asarray(model.cov_parameters, np.float64), m_f)
    total = np.asarray(model.pca_std, np.float64) ** 2
    return np.sqrt(np.clip(total - explained, 0.0, None))


@jax.jit
def volume_form(rows: jax.Array, offset: jax.Array, faces: jax.Array) -> jax.Array:
    """The enclosed volume of v(x) = offset + x @ rows as a cubic form in x̃ = [x, 1].

    V = (1/6) Σ_f a_f · (b_f × c_f) (divergence theorem), each corner affine in x̃, so
    V(x) = Σ_pqr T_pqr x̃_p x̃_q x̃_r with T_pqr = (1/6) Σ_f ε_ijk A_f[p,i] B_f[q,j] C_f[r,k].
    Built once per model and set of unknowns, 512 faces at a time; evaluating it is then
    (P+1)³ multiply-adds instead of generating and differentiating the whole mesh.

    Args:
        rows: (P, 3V); offset: (3V,); faces: (F, 3) with F a multiple of 512 (pad with
            [0, 0, 0]: a degenerate face adds a·(a×a) = 0).
    """
    n = rows.shape[0] + 1
    m = jnp.concatenate([rows, offset[None]]).reshape(n, -1, 3)

    def chunk(acc, f):
        a, b, c = m[:, f[:, 0]], m[:, f[:, 1]], m[:, f[:, 2]]  # (n, 512, 3)
        cross = jnp.stack(
            [
                b[..., j][:, None] * c[..., k][None] - b[..., k][:, None] * c[..., j][None]
                for j, k in ((1, 2), (2, 0), (0, 1))
            ],
            axis=-1,
        )  # (n, n, 512, 3): b_q × c_r
        return acc + jnp.einsum("pfa,qrfa->pqr", a, cross), None

    form, _ = jax.lax.scan(chunk, jnp.zeros((n, n, n), rows.dtype), faces.reshape(-1, 512, 3))
    return form / 6.0


def padded_faces(faces: np.ndarray) -> jax.Array:
    """``faces`` padded with degenerate faces to a multiple of 512 (:func:`volume_form`)."""
    pad = -len(faces) % 512
    return jnp.asarray(np.concatenate([faces, np.zeros((pad, 3), faces.dtype)]))


def fit_data(
    model, ev: Evaluators, settings: Settings, form: Callable[[jax.Array, jax.Array], jax.Array] | None = None
) -> FitData:
    """The :class:`FitData` of ``model`` for the names of ``ev``.

    Built in NumPy float64, then cast to the solve's dtype (JAX's default float dtype:
    optimistix builds parts of its operators in it, and the residuals must match them).
    The body is affine in the unknowns: v(x) = offset0 + x @ rows, with the whitened
    parameters' rows Lᵀ B and the residual PCA directions' rows σ_b·B_pca (up to the floor
    shift, which no measurement sees: heights are differences, horizontal planes follow
    landmarks). Every unknown is O(1), so one damping and one step tolerance suit all of them.

    Args:
        form: builds weight's cubic form from the rows and offset (default :func:`volume_form`
            on the template's faces); called only when weight is among the names.
    """
    dt = settings.dtype
    k_res = settings.n_residual
    n_par = ev.n_par
    cov = np.asarray(model.cov_parameters, np.float64)
    chol = np.linalg.cholesky(cov + 1e-10 * np.eye(n_par))
    basis, offset = (np.asarray(a, np.float64) for a in model.linear_map(settings.mapping))
    fbar = np.asarray(model.mean_parameters, np.float64)
    sigma_b = np.asarray(model.pca_std[:k_res], np.float64) * settings.residual_scale
    # The uncertainties take the residual directions' prior from what the semantic parameters
    # leave of them (unexplained_std); the solve keeps the wider one, which reaches more
    # targets. In the whitened unknowns that rescales the prior rows of b̂ by σ_b / σ_b'.
    b_scale = sigma_b / np.maximum(unexplained_std(model)[:k_res], 1e-6 * sigma_b)
    rows = np.concatenate([chol.T @ basis, sigma_b[:, None] * np.asarray(model.pca_basis[:k_res], np.float64)])
    offset0 = fbar @ basis + offset
    rows3, offset3 = rows.reshape(len(rows), ev.n_vert, 3), offset0.reshape(ev.n_vert, 3)
    subs = {n: (jnp.asarray(rows3[:, i], dt), jnp.asarray(offset3[i], dt)) for n, i in ev.index.items()}
    rows_j, offset_j = jnp.asarray(rows, dt), jnp.asarray(offset0, dt)
    if "weight" in ev.names:
        weight_form = (form or functools.partial(_template_form, model))(rows_j, offset_j)
    else:
        weight_form = jnp.zeros((1, 1, 1), dt)
    return FitData(
        rows=rows_j,
        offset=offset_j,
        fbar=jnp.asarray(fbar, dt),
        chol=jnp.asarray(chol, dt),
        sigma_b=jnp.asarray(sigma_b, dt),
        b_scale=jnp.asarray(b_scale, dt),
        sqrt_w=jnp.asarray(np.sqrt(settings.prior_weight), dt),
        density=jnp.asarray(DEFAULT_DENSITY, dt),
        form=weight_form,
        bank_rows=jnp.asarray(np.moveaxis(rows3[:, ev.loops.bank], 0, -1), dt),
        bank_offset=jnp.asarray(offset3[ev.loops.bank], dt),
        place_rows=jnp.asarray(rows3[:, ev.loops.place], dt),
        place_offset=jnp.asarray(offset3[ev.loops.place], dt),
        controls=jnp.asarray(solver_controls(settings.solver), dt),
        subs=subs,
    )


def _template_form(model, rows, offset):
    return volume_form(rows, offset, padded_faces(np.asarray(model.template.faces)))


def _masked(active, i, fn, zero):
    """``fn()`` where row ``i`` is active, else ``zero``; skipped, not computed and dropped,
    when ``active`` is traced (``lax.cond``), so a row that is not a target costs nothing."""
    if active is None:
        return fn()
    return jax.lax.cond(active[i], fn, lambda: zero)


def _measured(ev: Evaluators, data: FitData, table: tuple, active):
    """x ↦ the table's values (zero where not ``active``), with a custom VJP: the forward pass
    of a linearisation computes their Jacobian once (one backward pass per target, through
    that measurement alone) and the backward rule is a matrix product. optimistix builds the
    least-squares Jacobian from one VJP per residual row, and most rows are prior terms."""

    def values_and_jacobian(x):
        return ev.values_and_jacobian(data, x, table, active)

    def values(x):
        return values_and_jacobian(x)[0]

    # Jitted, the several traces optimistix makes of the residual (closure conversion, shapes,
    # the loop body) share one jaxpr of the measurements. The primal is traced once more than
    # the forward rule (optimistix's closure conversion traces the residual outside the
    # solve's context), so it is the cheaper values-only trace.
    @jax.custom_vjp
    def measured(x):
        return jax.jit(values)(x)

    measured.defvjp(jax.jit(values_and_jacobian), lambda jac, ct: (ct @ jac,))
    return measured


def triangular_factor(data: FitData, jac, n_residual: int):
    """R of J = QR, with the residual directions' prior rows rescaled to the uncertainties'
    prior (:func:`unexplained_std`): (n_x, n_x) whatever the targets, so the predictions that
    use it (:func:`spread_fn`) are one program for every target set.

    JᵀJ ⪰ w·I (the prior rows), so it is invertible, but in float32 its condition (~1e5:
    targets weigh 1/τ = 1000/m) makes a pseudo-inverse drop the prior's eigenvalues as
    noise; R has the square root of that condition.
    """
    jac = jac.at[jac.shape[0] - n_residual :].multiply(data.b_scale[:, None])
    return jnp.linalg.qr(jac, mode="r")


def solve_fn(ev: Evaluators, table: tuple, settings: Settings, *, masked: bool) -> Callable:
    """One person's fit, ``solve(data, tol, active, target)`` →
    (vertices, f, b, achieved, success, steps, ‖z‖, x, R).

    ``target``, ``tol`` and ``active`` are over ``table``; with ``masked=False`` every row is
    a target (``active`` is ignored) and no row is skipped. ``achieved`` is what the solve
    measured at x: :func:`springjax.measure` of the returned body to rounding.
    """
    k_res = settings.n_residual

    def solve(data: FitData, tol, active, target):
        # Imported when a solve is traced: a stored one is loaded and run without optimistix.
        import optimistix as optx  # noqa: PLC0415 (see the comment)

        from .fit_solver import FitLevenbergMarquardt, last_jacobian  # noqa: PLC0415 (the same)

        solver = FitLevenbergMarquardt() if settings.solver is None else settings.solver
        if type(solver) is FitLevenbergMarquardt:  # its tolerances are data: one program serves all
            solver = _with_controls(solver, data.controls)
        dt = settings.dtype
        measured = _measured(ev, data, table, active if masked else None)
        weight = active.astype(dt) if masked else jnp.ones(len(table), dt)
        target, tol = target.astype(dt), tol.astype(dt)

        def residual(x, args):
            target, tol = args
            values = measured(x)
            return jnp.concatenate([weight * (values - target) / tol, x * data.sqrt_w]), values

        x0 = jnp.zeros(ev.n_par + k_res, dt)
        sol: optx.Solution = optx.least_squares(
            residual,
            solver,
            x0,
            args=(target, tol),
            has_aux=True,
            max_steps=settings.max_steps,
            throw=False,
            options={"jac": "bwd"},
        )
        x = sol.value
        f = data.fbar + data.chol @ x[: ev.n_par]
        jac = last_jacobian(sol)
        if jac is None:  # a solver that keeps no Jacobian of its last step
            jac = jax.jacrev(lambda y: residual(y, (target, tol))[0])(x)
        r = triangular_factor(data, jac, k_res)
        ok = sol.result == optx.RESULTS.successful
        b = x[ev.n_par :] * data.sigma_b
        return ev.full_body(data, x), f, b, sol.aux, ok, sol.stats["num_steps"], jnp.linalg.norm(x[: ev.n_par]), x, r

    return solve


def spread_fn(ev: Evaluators, spread: tuple) -> Callable:
    """The predictions of ``spread`` at a solution x and their Gauss–Newton sd
    σ_u = ‖R⁻ᵀ g_u‖, with R from :func:`triangular_factor` and g_u = ∂u/∂x:
    ``spread(data, x, r)`` → (values, sd).

    They depend on the model, the affine body v(x) and ``spread`` only, not on the targets:
    every target set shares one program (the targets' own entries are computed and dropped).
    """

    def one_person(data: FitData, x, r):
        pred, g = ev.values_and_jacobian(data, x, spread)
        sd = jnp.linalg.norm(jax.scipy.linalg.solve_triangular(r, g.T, trans="T", lower=False), axis=0)
        return pred, sd

    return one_person
