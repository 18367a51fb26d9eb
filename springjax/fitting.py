"""Fit a body to tape measurements by gradient-based optimisation (Levenberg–Marquardt).

Unknowns x = [z; b]: whitened semantic parameters z, with f = f̄ + Lz and Σ = LLᵀ the
training population's covariance of f, plus (optionally) K residual PCA coefficients b for
what the 23 parameters cannot express. The body is

    v(x) = generate(f̄ + L z) + b @ B_pca[:K],

and x minimises the sum of squares of the residual vector

    r(x) = [ (measure_t(v(x)) − target_t) / τ_t  for each target t ;   √w · z ;   √w · b / σ_b ],

i.e. the targets weighted by their tolerances τ (1 mm, 0.1 kg for weight, by default) and a
Mahalanobis prior that keeps the unstated measurements plausible (w = ``prior_weight``; σ_b =
``residual_scale`` × the PCA coefficients' training sd). Solved by Levenberg–Marquardt
(:class:`FitLevenbergMarquardt`: optimistix's, started nearly undamped) with the Jacobian by
reverse mode (few targets, many unknowns).

v(x) is affine in x (the mappings and the Poisson decoder collapse to one matrix, see
:mod:`springjax.model`), so each measurement is evaluated on just the vertices it reads
(:func:`springjax.measurements.restricted_evaluator`: its section's edges, its landmarks), and
weight, which reads the whole surface, as the cubic form V(x) = Σ T_pqr x̃_p x̃_q x̃_r. The
returned achieved values are those the solver measured at its last accepted point: they
equal :func:`springjax.measure` of the returned body to rounding (0.01 mm at most in float32,
measured on 48 held-out bodies; the same functions, on the vertices they read).

The uncertainty of an unstated measurement u is the Gauss–Newton estimate
σ_u = √(g_uᵀ (JᵀJ)⁻¹ g_u), with J = ∂r/∂x and g_u = ∂u/∂x at the solution: the spread of u
over the bodies that fit the targets about as well, under the prior. For it the residual
directions' prior sd is only the part of each PCA coefficient's sd that the semantic
parameters leave unexplained (the solve's prior counts the shared part twice, which made the
uncertainties 1.3x too wide). Measured on 200 held-out bodies, the share of unstated tape
measures whose error is within 1σ / 2σ (0.68 / 0.95 for a calibrated Gaussian): given
stature + chest + waist + hip, 0.71 / 0.95 (0.79 / 0.98 with the solve's prior); stature +
weight, 0.74 / 0.97 (0.82 / 0.99). Per measurement it ranges from 0.43 (natural waist rise,
overconfident) to 0.85 (upper arm girth).
"""

import collections
import dataclasses
import functools
import gc
from collections.abc import Callable, Mapping
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from ._limits import map_pressure
from ._threads import run_calls
from .measurements import (
    DEFAULT_DENSITY,
    MEASUREMENTS,
    TAPE_MEASURES,
    _measure_fn,
    resolve_names,
    restricted_evaluator,
)
from .model import SpringModel

__all__ = ["FitLevenbergMarquardt", "FitResult", "fit_measurements"]

_LIMITS = {"m": (0.02, 2.6), "kg": (15.0, 350.0)}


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
    vals = [np.asarray(v, dtype=np.float32) for v in targets.values()]
    try:
        stacked = np.stack(np.broadcast_arrays(*vals), axis=-1)
    except ValueError as err:
        raise ValueError(f"target values must share one batch shape: {[v.shape for v in vals]}") from err
    for name, arr in zip(names, vals, strict=True):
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
    return names, jnp.asarray(stacked)


def fit_measurements(
    model: SpringModel,
    targets: Mapping[str, object],
    *,
    tolerances: Mapping[str, float] | None = None,
    prior_weight: float = 1.0,
    n_residual: int = 40,
    residual_scale: float = 1.0,
    mapping: str = "local",
    solver: optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser | None = None,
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
            The defaults (40, 1.0) were chosen on 100 held-out bodies: with the full tape set
            as targets, every target within tolerance on 98% of them (K = 20, scale 0.3: 15%),
            per-vertex error 8.5 mm (12.0); the unstated predictions of sparse targets are the
            same. The uncertainties do not use this scale (see the module notes).
        mapping: ``"local"`` or ``"global"``.
        solver: an optimistix least-squares solver or minimiser (default: :class:`FitLevenbergMarquardt`).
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
    cores = _fit_core(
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
    # The unstated predictions run after the solve, as programs of their own: inside the
    # solve's program they cost several times their separate cost (stature + chest + waist +
    # hip with 18 predicted, 32 people, interleaved in one process: 23-27 -> 17-20 ms a person).
    *out, x, jac = _in_chunks(cores.one, cores.chunk, (flat,), (tol_vec,))
    pred, sd = _in_chunks(cores.spread_one, cores.spread_chunk, (x, jac)) if unstated else (x[:, :0],) * 2
    return FitResult(**_assemble(tuple(out), pred, sd, target_vec, tol_vec, names, unstated, lead))


@functools.partial(jax.jit, static_argnames=("names", "unstated", "lead"))
def _assemble(out, pred, sd, target_vec, tol_vec, names, unstated, lead) -> dict:
    """The :class:`FitResult` fields from the flat solver outputs, in one program.

    Built eagerly, the per-measurement dictionaries were a hundred small dispatches: about a
    third of a single warm fit (profiled).
    """
    out = jax.tree_util.tree_map(lambda a: a.reshape(*lead, *a.shape[1:]), (*out, pred, sd))
    verts, params, b, achieved, ok, steps, dist, pred, sd = out
    ach = {n: achieved[..., i] for i, n in enumerate(names)}
    res = {n: ach[n] - target_vec[..., i].astype(ach[n].dtype) for i, n in enumerate(names)}
    return dict(
        vertices=verts,
        parameters=params,
        residual_coefficients=b,
        achieved=ach,
        residuals=res,
        missed={n: jnp.abs(res[n]) > tol_vec[i].astype(res[n].dtype) for i, n in enumerate(names)},
        converged=ok,
        steps=steps,
        predicted={n: pred[..., i] for i, n in enumerate(unstated)},
        uncertainty={n: sd[..., i] for i, n in enumerate(unstated)},
        prior_distance=dist,
        implausible=dist > 5.0,
    )


class _TrustRegion(optx.ClassicalTrustRegion):
    """optimistix's classical trust region, starting from a larger step (weaker damping).

    optimistix's Levenberg–Marquardt damps with λ = 1/step size and starts at step size 1.
    Here λ = 1 equals the prior's curvature (the prior rows are √w·z with w = 1), so every
    early step went only half-way in the prior-dominated directions (measured: 7 steps to
    settle where a Gauss–Newton step settles in 2). The fitting problem is close to linear
    (girths and lengths change smoothly with the shape), so it starts nearly undamped; a
    step that fails the trust-region test still shrinks it as usual.
    """

    initial_step_size: float = 100.0

    def init(self, y, f_info_struct):
        state = super().init(y, f_info_struct)
        return eqx.tree_at(lambda s: s.step_size, state, jnp.asarray(self.initial_step_size))

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        # At the minimum, a float32 loss changes by rounding only (~1e-7 relative), and half of
        # those "increases" failed the ratio test: each rejection shrank the step and the solve
        # idled for 10-15 steps before stopping (measured). A step that leaves the loss the
        # same to rounding is accepted, so the convergence test gets to see it.
        step_size, accept, result, new_state = super().step(first_step, y, y_eval, f_info, f_eval_info, state)
        f, f_eval = f_info.as_min(), f_eval_info.as_min()
        same = jnp.abs(f_eval - f) <= 64 * jnp.finfo(f.dtype).eps * jnp.abs(f)
        return step_size, accept | same, result, new_state


def _quiet(**_):
    return None


class FitLevenbergMarquardt(optx.AbstractGaussNewton):
    """Levenberg–Marquardt for :func:`fit_measurements`: optimistix's damped Newton descent
    and classical trust region, with the trust region starting nearly undamped (see
    ``_TrustRegion``).

    Stopping: at each accepted point the next (damped Newton) step is already solved for;
    the solve stops when that step would change every unknown by less than
    ``atol + rtol·|x|`` and, by the linearisation, every residual by less than
    ``atol + rtol·|r|`` (optimistix's Cauchy test, applied to the step ahead instead of the
    step just taken, which saves the evaluation that only confirms convergence; only while
    the damping is weak, λ ≤ 0.1, so that a short step means a small gradient and not a small
    trust region). optimistix's own test on the step taken also stops it. The target
    residuals are in units of their tolerance (1 mm) and the unknowns in prior standard
    deviations, so the default 3e-2 stops once a step would move the targets by under
    ~30 µm. Measured on 48 held-out bodies fitted to the full tape set (bodies 3100-3147),
    against the solve to 1e-3 by the step taken (9.5 steps on average): the step-taken test
    at 1e-2 took 6.5 steps; the step-ahead test 5.3 at 1e-2, 4.5 at 3e-2 and 4.1 at 1e-1, with
    the same share of bodies within tolerance, the same target MAE (0.093 mm), and the bodies
    within 0.05 mm on average (1.2 mm at most) of the tight fits at 3e-2. In float32 the
    girths carry about a micrometre of rounding (a sum of 180 chain edges), so much tighter
    tolerances only buy rejected steps (30 steps at 1e-5 for what 1e-3 reaches in 10).
    ``predicted_stop=False`` gives optimistix's test alone.
    """

    rtol: float = 3e-2
    atol: float = 3e-2
    norm: object = optx.max_norm
    descent: optx.DampedNewtonDescent = optx.DampedNewtonDescent(linear_solver=lx.QR())
    search: optx.ClassicalTrustRegion = _TrustRegion()
    verbose: object = _quiet
    predicted_stop: bool = True

    def step(self, fn, y, args, options, state, tags):
        new_y, new_state, _ = super().step(fn, y, args, options, state, tags)
        if self.predicted_stop:
            # The next step, already solved for from the point just accepted: if it would
            # change every unknown and (by the linearisation) every residual by less than
            # the tolerances, the point is converged and evaluating the step only confirms it.
            # Only when the damping is weak (λ = 1/step size ≤ 0.1, a tenth of the prior's
            # curvature at w = 1), so that a small step means a small gradient, not a small
            # trust region.
            proposal = new_state.y_eval - new_y
            change = new_state.f_info.jac.mv(proposal)
            small = optx.max_norm(jnp.abs(proposal) / (self.atol + self.rtol * jnp.abs(new_y))) < 1
            small &= optx.max_norm(jnp.abs(change) / (self.atol + self.rtol * jnp.abs(new_state.f_info.residual))) < 1
            accepted = (new_state.num_steps_since_acceptance == 0) & ~state.first_step
            weak = new_state.search_state.step_size >= 10.0
            new_state = eqx.tree_at(lambda s: s.terminate, new_state, new_state.terminate | (accepted & weak & small))
        # The aux of the point returned (optimistix's step returns that of the previous one).
        return new_y, new_state, new_state.aux


# One default solver object: the compiled fit is cached per solver, so a fresh default per
# call would recompile every time.
DEFAULT_SOLVER = FitLevenbergMarquardt()
_CHUNK = 16  # people per compiled batch


class _ModelCache:
    """A small LRU of things built for a model, keyed by tuples starting with ``id(model)``.

    Each entry keeps its model alive, so the id in its key cannot be reused by another model.
    """

    def __init__(self, maxsize: int):
        self.maxsize = maxsize
        self.entries: collections.OrderedDict = collections.OrderedDict()

    def get(self, key):
        """The cached value, or ``None``."""
        if key not in self.entries:
            return None
        self.entries.move_to_end(key)
        return self.entries[key][1]

    def put(self, key, model, value):
        self.entries[key] = (model, value)
        while len(self.entries) > self.maxsize:
            self.entries.popitem(last=False)
        return value


# Compiled fits: each holds its model, a few MB of arrays and, once run single and batched,
# about 8,000 memory maps of machine code; 16 of them aborted the process (springjax._limits).
_CORES = _ModelCache(4)
_FORMS = _ModelCache(4)  # weight forms: (P+1)³ floats, 1.1 MB for 64 unknowns


def _unexplained_std(model) -> np.ndarray:
    """(k,) the sd of each PCA coefficient that the semantic parameters leave unexplained.

    The global mapping is the least-squares regression β ≈ M [f; 1] on the training bodies, so
    its residuals are uncorrelated with f and Var(β_k) = (M_f Σ M_fᵀ)_kk + Var(residual_k),
    with Σ the parameters' covariance. Added to generate(f) as independent prior terms, the
    residual directions should carry only the second part: the full sd counts the variance
    they share with f twice (on the default model the first direction keeps 24% of its sd,
    the others 57-94%).
    """
    m_f = np.asarray(model.global_map, np.float64)[:, :-1]
    explained = np.einsum("kl,lm,km->k", m_f, np.asarray(model.cov_parameters, np.float64), m_f)
    total = np.asarray(model.pca_std, np.float64) ** 2
    return np.sqrt(np.clip(total - explained, 0.0, None))


def _make_room() -> None:
    """Before compiling a new fit: while this process holds more than half the memory maps it
    may (:func:`springjax._limits.map_pressure`), drop the measurement programs and the least
    recently used compiled fits."""
    if not map_pressure():
        return
    _measure_fn.cache_clear()
    gc.collect()
    while _CORES.entries and map_pressure():
        _CORES.entries.popitem(last=False)
        gc.collect()


def _in_chunks(one, many, batched: tuple, shared: tuple = ()):
    """A function over the leading axis of the ``batched`` arrays, in compiled chunks of :data:`_CHUNK`.

    ``many`` does a chunk of :data:`_CHUNK` at once and ``one`` a chunk of one; the last
    partial chunk goes one by one, so any number of people compiles two programs. On a CPU
    the chunks run on as many threads as there are cores (:func:`~springjax._threads.run_calls`): one program
    runs its many small operations one after another on one core, and XLA runs programs
    called from different threads side by side (measured on 2 cores, full tape set,
    64 people: 21-22 ms a person in one thread, 11.6 in two).
    """
    n = batched[0].shape[0]
    full = n - n % _CHUNK
    calls = [(many, i, i + _CHUNK) for i in range(0, full, _CHUNK)] + [(one, i, i + 1) for i in range(full, n)]

    def run(call):
        fn, lo, hi = call
        return fn(*(a if n == 1 else a[lo:hi] for a in batched), *shared)

    parts = run_calls(run, calls)
    return parts[0] if len(parts) == 1 else jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *parts)


class _Programs(NamedTuple):
    """The programs of one fit set-up: ``core`` (one person, unbatched), and over a leading
    batch axis ``one`` (a batch of one), ``chunk`` (:data:`_CHUNK` people), and the same pair
    for the predictions of the unstated measurements."""

    core: Callable
    one: Callable
    chunk: Callable
    spread_one: Callable
    spread_chunk: Callable


@jax.jit
def _volume_form(rows: jax.Array, offset: jax.Array, faces: jax.Array) -> jax.Array:
    """The enclosed volume of v(x) = offset + x @ rows as a cubic form in x̃ = [x, 1].

    V = (1/6) Σ_f a_f · (b_f × c_f) (divergence theorem), each corner affine in x̃, so
    V(x) = Σ_pqr T_pqr x̃_p x̃_q x̃_r with T_pqr = (1/6) Σ_f ε_ijk A_f[p,i] B_f[q,j] C_f[r,k].
    Built once per model and set of unknowns, 512 faces at a time (about 0.7 s for 26k faces
    and 64 unknowns; NumPy float64 took 6.5 s); evaluating it is then (P+1)³ multiply-adds
    instead of generating and differentiating the whole mesh (2.5 ms a step, measured).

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


def _padded_faces(faces: np.ndarray) -> jax.Array:
    pad = -len(faces) % 512
    return jnp.asarray(np.concatenate([faces, np.zeros((pad, 3), faces.dtype)]))


def _cached_form(model, settings: tuple, rows: jax.Array, offset: jax.Array) -> jax.Array:
    """The weight form of ``model`` for its unknowns, kept across target sets.

    The form depends on the model, the mapping, the residual directions and the dtype, not on
    which measurements are targets, so trying another target set (or another set of predicted
    measures) that involves weight reuses it instead of rebuilding it (0.7-1 s each time).
    """
    key = (id(model), *settings)
    form = _FORMS.get(key)
    if form is None:
        form = _FORMS.put(key, model, _volume_form(rows, offset, _padded_faces(np.asarray(model.template.faces))))
    return form


def _last_jacobian(sol) -> jax.Array | None:
    """The residual Jacobian at ``sol.value``, if the solver kept it (Gauss–Newton family, ``jac="bwd"``).

    optimistix's Gauss–Newton solvers keep the function information of their last accepted
    point (``state.f_info``), where ``jac="bwd"`` materialises the Jacobian; reusing it saves
    a second linearisation of the targets after the solve.
    """
    jac = getattr(getattr(sol.state, "f_info", None), "jac", None)
    if isinstance(jac, lx.PyTreeLinearOperator):
        return jac.as_matrix()
    return None


def _fit_core(model, names, unstated, mapping, k_res, prior_weight, residual_scale, solver, max_steps):
    # The solve runs in JAX's default float dtype (float64 when x64 is enabled): optimistix
    # builds parts of its operators in that dtype, and the residuals must match them.
    dt = jnp.zeros(()).dtype
    key = (id(model), names, unstated, mapping, k_res, prior_weight, residual_scale, id(solver), max_steps, dt)
    cached = _CORES.get(key)
    if cached is not None:
        return cached
    _make_room()
    n_par = len(model.mean_parameters)
    n_vert = model.template.n_vertices
    cov = np.asarray(model.cov_parameters, np.float64)
    chol = np.linalg.cholesky(cov + 1e-10 * np.eye(n_par))
    basis, offset = (np.asarray(a, np.float64) for a in model._maps(mapping))
    fbar = np.asarray(model.mean_parameters, np.float64)
    # The body is affine in the unknowns: v(x) = offset0 + x @ rows, with the whitened
    # parameters' rows Lᵀ B and the residual PCA directions' rows (up to the floor shift,
    # which no measurement sees: heights are differences, horizontal planes follow landmarks).
    # The residual directions are whitened too (b = σ_b·b̂, rows σ_b·B_pca): every unknown is
    # O(1), so one damping and one step tolerance suit all of them (their σ_b span 1-12).
    sigma_b = np.asarray(model.pca_std[:k_res], np.float64) * residual_scale
    # The uncertainties take the residual directions' prior from what the semantic parameters
    # leave of them (see _unexplained_std); the solve keeps the wider one, which reaches more
    # targets. In the whitened unknowns that rescales the prior rows of b̂ by σ_b / σ_b'.
    b_rows_scale = jnp.asarray(sigma_b / np.maximum(_unexplained_std(model)[:k_res], 1e-6 * sigma_b), dt)
    rows = np.concatenate([chol.T @ basis, sigma_b[:, None] * np.asarray(model.pca_basis[:k_res], np.float64)])
    offset0 = fbar @ basis + offset
    soles = np.asarray(model._sole_columns()) // 3
    sqrt_w = jnp.sqrt(jnp.asarray(prior_weight, dt))
    rows_j = jnp.asarray(rows, dt)
    offset_j = jnp.asarray(offset0, dt)

    # Each measurement reads a few hundred to a few thousand vertices (its section's edges,
    # its landmarks): generate and differentiate only those. Weight reads the whole surface,
    # so it is a cubic form in x instead.
    evaluators = {}
    for n in dict.fromkeys(names + unstated):
        if n == "weight":
            evaluators[n] = ("form", _cached_form(model, (mapping, k_res, residual_scale, dt), rows_j, offset_j))
            continue
        index, one = restricted_evaluator([n], model.template, soles)
        sub = rows.reshape(len(rows), n_vert, 3)[:, index]
        evaluators[n] = ("sub", (jnp.asarray(sub, dt), jnp.asarray(offset0.reshape(n_vert, 3)[index], dt), one))

    def value_of(x, name):
        """A measurement of the body v(x)."""
        kind, data = evaluators[name]
        if kind == "form":
            yt = jnp.concatenate([x, jnp.ones((1,), dt)])
            return DEFAULT_DENSITY * jnp.einsum("pqr,p,q,r->", data, yt, yt, yt)
        sub, base, one = data
        return one(base + jnp.tensordot(x, sub, axes=1), jnp.asarray(DEFAULT_DENSITY, dt))[0]

    def value_and_gradient(x, name):
        """A measurement of the body v(x) and its gradient w.r.t. x (one reverse pass)."""
        kind, data = evaluators[name]
        if kind == "form":
            return jax.value_and_grad(value_of)(x, name)
        sub, base, one = data
        v_sub = base + jnp.tensordot(x, sub, axes=1)
        val, g = jax.value_and_grad(lambda u: one(u, jnp.asarray(DEFAULT_DENSITY, dt))[0])(v_sub)
        return val, jnp.tensordot(sub, g, axes=([1, 2], [0, 1]))

    def values_and_gradients(x, which):
        pairs = [value_and_gradient(x, n) for n in which]
        return jnp.stack([p[0] for p in pairs]), jnp.stack([p[1] for p in pairs])

    # optimistix traces the residual several times (closure conversion, shapes, the loop
    # body): jitted, the traces made in one context share one jaxpr of the measurements
    # (tracing them was most of a warm `springjax demo`'s fit).
    targets_vg = jax.jit(lambda x: values_and_gradients(x, names))

    @jax.jit
    def targets_only(x):
        return jnp.stack([value_of(x, n) for n in names])

    # The targets with a custom VJP: the forward pass of a linearisation computes their
    # Jacobian once (one backward pass per target, through that measurement alone); the
    # backward rule is then a matrix product. optimistix builds the least-squares Jacobian
    # from one VJP per residual row, and most rows are prior terms.
    # The primal is traced once more than the forward rule (optimistix's closure conversion
    # traces the residual outside the solve's context), so it is the cheaper values-only trace.
    @jax.custom_vjp
    def measured_targets(x):
        return targets_only(x)

    def _fwd(x):
        return targets_vg(x)

    def _bwd(jac, ct):
        return (ct @ jac,)

    measured_targets.defvjp(_fwd, _bwd)

    def residual(x, args):
        target, tol = args
        values = measured_targets(x)
        # The measured values ride along as aux: the solution carries them at its x, so the
        # result needs no second evaluation.
        return jnp.concatenate([(values - target) / tol, x * sqrt_w]), values

    def full_body(x):
        v = (offset_j + x @ rows_j).reshape(n_vert, 3)
        return v.at[:, 1].add(-jnp.min(v[soles, 1]))  # standing on y = 0, as generate()

    @jax.jit
    def core(target, tol):
        x0 = jnp.zeros(n_par + k_res, dt)
        target, tol = target.astype(dt), tol.astype(dt)
        sol = optx.least_squares(
            residual,
            solver,
            x0,
            args=(target, tol),
            has_aux=True,
            max_steps=max_steps,
            throw=False,
            options={"jac": "bwd"},
        )
        x = sol.value
        v = full_body(x)
        f = jnp.asarray(fbar, dt) + jnp.asarray(chol, dt) @ x[:n_par]
        # The values the solve measured at x: measure() of the returned body, to rounding
        # (the same functions on the vertices they read; tests/test_fitting.py checks both).
        achieved = sol.aux
        ok = sol.result == optx.RESULTS.successful
        b = x[n_par:] * jnp.asarray(sigma_b, dt)
        jac = _last_jacobian(sol) if unstated else jnp.zeros((0, x.size), dt)
        if jac is None:  # a solver that keeps no Jacobian of its last step
            jac = jax.jacrev(lambda y: residual(y, (target, tol))[0])(x)
        return v, f, b, achieved, ok, sol.stats["num_steps"], jnp.linalg.norm(x[:n_par]), x, jac

    def spread(x, jac):
        # σ_u² = g_uᵀ (JᵀJ)⁻¹ g_u = ‖R⁻ᵀ g_u‖² with J = QR. JᵀJ ⪰ w·I (the prior rows), so
        # it is invertible, but in float32 its condition (~1e5: targets weigh 1/τ = 1000/m)
        # made a pseudo-inverse drop the prior's eigenvalues as noise and report
        # uncertainties 100x too small; R has the square root of that condition.
        pred, g = values_and_gradients(x, unstated)
        jac = jac.at[jac.shape[0] - k_res :].multiply(b_rows_scale[:, None])
        r = jnp.linalg.qr(jac, mode="r")
        sd = jnp.linalg.norm(jax.scipy.linalg.solve_triangular(r, g.T, trans="T", lower=False), axis=0)
        return pred, sd

    # A chunk of people is solved one after another (``lax.map``) on a CPU, and vmapped on an
    # accelerator. A vmapped solve steps until its slowest person has converged: on 2 CPU
    # cores that cost more than it saved (measured on stature + chest + waist + hip, 32
    # people: vmapped 79 ms per person, one after another 36 ms; most converge in 4-7 steps,
    # a few take 15-20). The predictions go one after another on a CPU too: vmapped, each
    # section's lax.cond between slot counts (measurements._fewer_slots_first) runs both branches.
    size = None if jax.default_backend() == "cpu" else _CHUNK

    def batch_of_one(*outs):
        return jax.tree_util.tree_map(lambda y: y[None], outs)

    programs = _Programs(
        core=core,
        one=jax.jit(lambda t, tol: batch_of_one(*core(t[0], tol))),
        chunk=jax.jit(lambda t, tol: jax.lax.map(lambda ti: core(ti, tol), t, batch_size=size)),
        spread_one=jax.jit(lambda x, jac: batch_of_one(*spread(x[0], jac[0]))),
        spread_chunk=jax.jit(lambda x, jac: jax.lax.map(lambda a: spread(*a), (x, jac), batch_size=size)),
    )
    return _CORES.put(key, model, programs)
