"""Fit a body to tape measurements by gradient-based optimisation (Levenberg–Marquardt).

Unknowns x = [z; b]: whitened semantic parameters z, with f = f̄ + Lz and Σ = LLᵀ the
training population's covariance of f, plus (optionally) K residual PCA coefficients b for
what the 23 parameters cannot express. The body is

    v(x) = generate(f̄ + L z) + b @ B_pca[:K],

and x minimises the sum of squares of the residual vector

    r(x) = [ (measure_t(v(x)) − target_t) / τ_t  for each target t ;   √w · z ;   √w · b / σ_b ],

i.e. the targets weighted by their tolerances τ (1 mm, 0.1 kg for weight, by default) and a
Mahalanobis prior that keeps the unstated measurements plausible (w = ``prior_weight``; σ_b =
``residual_scale`` × the PCA coefficients' training sd). Solved by
:class:`optimistix.LevenbergMarquardt` with the Jacobian by reverse mode (few targets, many
unknowns). The uncertainty of an unstated measurement u is the Gauss–Newton estimate
σ_u = √(g_uᵀ (JᵀJ)⁻¹ g_u), with J = ∂r/∂x and g_u = ∂u/∂x at the solution: the spread of u
over the bodies that fit the targets about as well, under the prior.
"""

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .measurements import MEASUREMENTS, TAPE_MEASURES, measure, resolve_names
from .model import SpringModel

__all__ = ["FitResult", "fit_measurements"]

_LIMITS = {"m": (0.02, 2.6), "kg": (15.0, 350.0)}
# One default solver object: the compiled fit is cached per solver, so a fresh default per
# call would recompile every time.
DEFAULT_SOLVER = optx.LevenbergMarquardt(rtol=1e-5, atol=1e-6)  # float32 resolves ~1e-7 relative


@dataclasses.dataclass(frozen=True)
class FitResult:
    """The outcome of :func:`fit_measurements` (arrays carry the batch dimensions of the targets).

    Attributes:
        vertices: (…, V, 3) the fitted body, metres.
        parameters: (…, L) its semantic parameters (as generated, before re-measuring).
        residual_coefficients: (…, K) the PCA residual coefficients used.
        achieved: ``{target: (…)}`` the fitted body's measurements.
        residuals: ``{target: (…)}`` achieved − target (metres, kg).
        missed: ``{target: (…) bool}`` |residual| > tolerance.
        converged: (…) bool, the solver reported success.
        steps: (…) solver steps taken.
        predicted: ``{unstated measurement: (…)}`` on the fitted body.
        uncertainty: ``{unstated measurement: (…)}`` Gauss–Newton standard deviation.
        prior_distance: (…) Mahalanobis distance ‖z‖ of the fitted parameters from the
            training population (in standard deviations).
        implausible: (…) bool, prior_distance > 5: the targets were met (or nearly) only by
            extrapolating far beyond the bodies the model was trained on.
    """

    vertices: jax.Array
    parameters: jax.Array
    residual_coefficients: jax.Array
    achieved: dict[str, jax.Array]
    residuals: dict[str, jax.Array]
    missed: dict[str, jax.Array]
    converged: jax.Array
    steps: jax.Array
    predicted: dict[str, jax.Array]
    uncertainty: dict[str, jax.Array]
    prior_distance: jax.Array
    implausible: jax.Array

    def table(self, targets: Mapping[str, float], index: int | None = None) -> str:
        """A plain-text table target / achieved / error (one body, or body ``index``)."""
        pick = (lambda a: np.asarray(a)) if index is None else (lambda a: np.asarray(a)[index])
        lines = [f"{'measurement':<34} {'target':>11} {'achieved':>11} {'error':>10}"]
        for name, tval in targets.items():
            canon = resolve_names(name)[0]
            is_kg = MEASUREMENTS[canon].unit == "kg"
            a = float(pick(self.achieved[canon]))
            t = float(np.asarray(tval) if index is None else np.asarray(tval)[index])
            if is_kg:
                lines.append(f"{canon:<34} {t:8.2f} kg {a:8.2f} kg {a - t:+7.3f} kg")
            else:
                lines.append(f"{canon:<34} {100 * t:8.2f} cm {100 * a:8.2f} cm {1000 * (a - t):+7.2f} mm")
        return "\n".join(lines)


def _check_targets(targets: Mapping[str, object]) -> tuple[tuple[str, ...], jax.Array]:
    if not targets:
        raise ValueError("no targets given: pass at least one measurement, e.g. {'stature': 1.78}")
    names = resolve_names(list(targets))
    if len(names) != len(targets):
        raise ValueError(f"two targets name the same measurement: {list(targets)}")
    vals = [jnp.asarray(v, dtype=jnp.float32) for v in targets.values()]
    try:
        stacked = jnp.stack(jnp.broadcast_arrays(*vals), axis=-1)
    except ValueError as err:
        raise ValueError(f"target values must share one batch shape: {[v.shape for v in vals]}") from err
    for name, v in zip(names, vals, strict=True):
        arr = np.asarray(v)
        unit = MEASUREMENTS[name].unit
        lo, hi = _LIMITS[unit]
        if not np.isfinite(arr).all():
            raise ValueError(f"target {name} is not a finite number")
        if (arr <= 0).any():
            raise ValueError(f"target {name} must be positive, got {arr.min():g}")
        if (arr > hi).any() or (arr < lo).any():
            bad = float(arr.max() if (arr > hi).any() else arr.min())
            hint = ""
            if unit == "m" and bad > hi:
                hint = " It looks like centimetres or millimetres: springjax takes metres (e.g. 1.78)."
            if unit == "kg" and bad > hi:
                hint = " It looks like grams or pounds: springjax takes kilograms."
            raise ValueError(
                f"target {name} = {bad:g} {unit} is outside the plausible range [{lo}, {hi}] {unit}.{hint}"
            )
    return names, stacked


def fit_measurements(
    model: SpringModel,
    targets: Mapping[str, object],
    *,
    tolerances: Mapping[str, float] | None = None,
    prior_weight: float = 1.0,
    n_residual: int = 20,
    residual_scale: float = 0.3,
    mapping: str = "local",
    solver: optx.AbstractLeastSquaresSolver | None = None,
    max_steps: int = 60,
    uncertainty_for: tuple[str, ...] | None = None,
) -> FitResult:
    """Fit a body to any subset of the measurements (see the module docstring for the maths).

    Args:
        model: a :class:`~springjax.SpringModel`.
        targets: ``{name: value}`` in metres / kilograms; names or aliases from
            :data:`springjax.MEASUREMENTS`. Values may be arrays (one fit per person, batched).
        tolerances: ``{name: τ}`` per-target tolerance (defaults: 1 mm, 0.1 kg for weight).
        prior_weight: w, the weight of the population prior.
        n_residual: K, PCA residual directions used beyond the semantic parameters (0: none).
        residual_scale: prior scale of those directions, as a fraction of their training sd.
        mapping: ``"local"`` or ``"global"``.
        solver: an optimistix least-squares solver (LevenbergMarquardt(rtol=1e-5, atol=1e-6) by default).
        max_steps: solver step limit.
        uncertainty_for: unstated measurements to predict with uncertainties (default: the
            tape-measure set, less the targets).

    Returns:
        A :class:`FitResult`. Targets that cannot all be met are met as well as the tolerances
        and prior allow; ``missed`` says which, and ``residuals`` by how much.

    Example:
        >>> fit = fit_measurements(model, {"stature": 1.78, "chest": 1.00, "waist": 0.86})
        >>> print(fit.table({"stature": 1.78, "chest": 1.00, "waist": 0.86}))
    """
    names, target_vec = _check_targets(targets)
    tol = {n: (0.1 if MEASUREMENTS[n].unit == "kg" else 1e-3) for n in names}
    for k, v in (tolerances or {}).items():
        canon = resolve_names(k)[0]
        if canon not in names:
            raise ValueError(f"a tolerance is given for {k!r}, which is not a target")
        if not v > 0:
            raise ValueError(f"tolerance of {k!r} must be > 0, got {v}")
        tol[canon] = float(v)
    if prior_weight <= 0:
        raise ValueError(f"prior_weight must be > 0, got {prior_weight}")
    k_res = int(min(n_residual, model.pca_basis.shape[0]))
    if uncertainty_for is None:
        uncertainty_for = tuple(n for n in TAPE_MEASURES if n not in names)
    unstated = tuple(n for n in resolve_names(list(uncertainty_for)) if n not in names)
    core = _fit_core(
        model,
        names,
        unstated,
        mapping,
        k_res,
        float(prior_weight),
        float(residual_scale),
        solver or DEFAULT_SOLVER,
        int(max_steps),
    )
    tol_vec = jnp.asarray([tol[n] for n in names], jnp.float32)
    lead = target_vec.shape[:-1]
    flat = target_vec.reshape(-1, len(names))
    out = jax.vmap(lambda t: core(t, tol_vec))(flat)
    out = jax.tree_util.tree_map(lambda a: a.reshape(*lead, *a.shape[1:]), out)
    verts, params, b, achieved, ok, steps, pred, sd, dist = out
    ach = {n: achieved[..., i] for i, n in enumerate(names)}
    res = {n: ach[n] - target_vec[..., i].astype(ach[n].dtype) for i, n in enumerate(names)}
    return FitResult(
        vertices=verts,
        parameters=params,
        residual_coefficients=b,
        achieved=ach,
        residuals=res,
        missed={n: jnp.abs(res[n]) > tol[n] for n in names},
        converged=ok,
        steps=steps,
        predicted={n: pred[..., i] for i, n in enumerate(unstated)},
        uncertainty={n: sd[..., i] for i, n in enumerate(unstated)},
        prior_distance=dist,
        implausible=dist > 5.0,
    )


_CORES: dict = {}


def _fit_core(model, names, unstated, mapping, k_res, prior_weight, residual_scale, solver, max_steps):
    key = (id(model), names, unstated, mapping, k_res, prior_weight, residual_scale, id(solver), max_steps)
    if key in _CORES:
        return _CORES[key][1]
    # The solve runs in JAX's default float dtype (float64 when x64 is enabled): optimistix
    # builds parts of its operators in that dtype, and the residuals must match them.
    dt = jnp.zeros(()).dtype
    n_par = len(model.mean_parameters)
    chol = jnp.linalg.cholesky(model.cov_parameters.astype(dt) + 1e-10 * jnp.eye(n_par, dtype=dt))
    fbar = model.mean_parameters.astype(dt)
    basis_res = model.pca_basis[:k_res].astype(dt)
    sigma_b = model.pca_std[:k_res].astype(dt) * residual_scale
    sqrt_w = jnp.sqrt(jnp.asarray(prior_weight, dt))

    def body(x):
        f = fbar + chol @ x[:n_par]
        v = model.generate(f, mapping=mapping).astype(dt)
        if k_res:
            v = v + (x[n_par:] @ basis_res).reshape(-1, 3)
        return f, v

    def measured(v, which):
        m = measure(v, which, template=model.template)
        return jnp.stack([m[n] for n in which])

    def values_and_gradients(v, which):
        """Each measurement and its gradient w.r.t. the vertices, one reverse pass per
        measurement through that measurement alone: jacrev of all of them together would
        run every row's backward pass through every measurement (measured: the 22
        unstated tape measures' Jacobian took seconds that way)."""
        pairs = [jax.value_and_grad(lambda u, n=n: measure(u, [n], template=model.template)[n])(v) for n in which]
        return jnp.stack([p[0] for p in pairs]), jnp.stack([p[1] for p in pairs])

    # The targets' measurements with a custom VJP: the forward pass of a linearisation
    # computes their Jacobian once (one backward pass per target); the backward rule is then
    # a matrix product. optimistix builds the least-squares Jacobian from one VJP per residual
    # row, and most rows are prior terms: without this, each of them would pay a full
    # backward pass through the sections (measured: 190 ms per LM step for two targets).
    @jax.custom_vjp
    def measured_targets(v):
        return measured(v, names)

    def _fwd(v):
        return values_and_gradients(v, names)

    def _bwd(jac, ct):
        return (jnp.tensordot(ct, jac, axes=1),)

    measured_targets.defvjp(_fwd, _bwd)

    def residual(x, args):
        target, tol = args
        _, v = body(x)
        r_t = (measured_targets(v) - target) / tol
        prior = [x[:n_par] * sqrt_w]
        if k_res:
            prior.append(x[n_par:] / sigma_b * sqrt_w)
        return jnp.concatenate([r_t, *prior])

    @jax.jit
    def core(target, tol):
        x0 = jnp.zeros(n_par + k_res, dt)
        target, tol = target.astype(dt), tol.astype(dt)
        sol = optx.least_squares(
            residual, solver, x0, args=(target, tol), max_steps=max_steps, throw=False, options={"jac": "bwd"}
        )
        x = sol.value
        f, v = body(x)
        achieved = measured(v, names)
        ok = sol.result == optx.RESULTS.successful
        jac = jax.jacrev(residual)(x, (target, tol))
        h = jac.T @ jac
        if unstated:
            # v is linear in x, so ∂u/∂x = (∂u/∂v)(∂v/∂x): per-measurement gradients times the
            # (cheap, forward-mode) Jacobian of the body.
            pred, du_dv = values_and_gradients(v, unstated)
            dv_dx = jax.jacfwd(lambda y: body(y)[1])(x)
            g = jnp.einsum("uvc,vcx->ux", du_dv, dv_dx)
            sd = jnp.sqrt(jnp.maximum(jnp.einsum("ui,ij,uj->u", g, jnp.linalg.pinv(h), g), 0.0))
        else:
            pred = sd = jnp.zeros((0,), dt)
        return v, f, x[n_par:], achieved, ok, sol.stats["num_steps"], pred, sd, jnp.linalg.norm(x[:n_par])

    _CORES[key] = (model, core)  # keep the model alive while its id is a key
    return core
