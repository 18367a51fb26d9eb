"""The least-squares solver of :mod:`springjax.fitting`: Levenberg–Marquardt, started nearly
undamped, that stops when the step it would take next is negligible.

Each step solves the damped Gauss–Newton system (JᵀJ + λI) δ = −Jᵀr (optimistix's
:class:`~optimistix.DampedNewtonDescent`, by QR) and accepts x + δ by the classical
trust-region ratio test, with λ = 1 / step size.
"""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

__all__ = ["FitLevenbergMarquardt", "last_jacobian"]


class _TrustRegion(optx.ClassicalTrustRegion):
    """optimistix's classical trust region, starting from a larger step (weaker damping).

    optimistix's Levenberg–Marquardt damps with λ = 1/step size and starts at step size 1.
    In the fit λ = 1 equals the prior's curvature (the prior rows are √w·z with w = 1), so
    every early step would go only half-way in the prior-dominated directions. The fitting
    problem is close to linear (girths and lengths change smoothly with the shape), so it
    starts nearly undamped; a step that fails the trust-region test still shrinks it as usual.
    """

    initial_step_size: float = 100.0

    def init(self, y, f_info_struct):
        state = super().init(y, f_info_struct)
        return eqx.tree_at(lambda s: s.step_size, state, jnp.asarray(self.initial_step_size))

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        # At the minimum a float32 loss changes by rounding only (~1e-7 relative), and such an
        # "increase" fails the ratio test: each rejection would shrink the step while the solve
        # idles. A step that leaves the loss the same to rounding is accepted, so the
        # convergence test gets to see it.
        step_size, accept, result, new_state = super().step(first_step, y, y_eval, f_info, f_eval_info, state)
        f, f_eval = f_info.as_min(), f_eval_info.as_min()
        same = jnp.abs(f_eval - f) <= 64 * jnp.finfo(f.dtype).eps * jnp.abs(f)
        return step_size, accept | same, result, new_state


def _quiet(**_):
    return None


class FitLevenbergMarquardt(optx.AbstractGaussNewton):
    """Levenberg–Marquardt for :func:`springjax.fit_measurements`: optimistix's damped Newton
    descent and classical trust region, with the trust region starting nearly undamped.

    Stopping: at each accepted point the next (damped Newton) step δ is already solved for;
    the solve stops when that step would change every unknown by less than
    ``atol + rtol·|x|`` and, by the linearisation, every residual by less than
    ``atol + rtol·|r|``,

        max_i |δ_i| / (atol + rtol |x_i|) < 1   and   max_j |(J δ)_j| / (atol + rtol |r_j|) < 1,

    optimistix's Cauchy test applied to the step ahead instead of the step just taken, which
    saves the evaluation that only confirms convergence. It applies only while the damping is
    weak (λ ≤ 0.1), so that a short step means a small gradient and not a small trust region.
    optimistix's own test on the step taken also stops it. In a fit the target residuals are
    in units of their tolerance (1 mm) and the unknowns in prior standard deviations, so the
    default 0.1 stops once a step would move the targets by under ~0.1 mm, a tenth of their
    tolerance. (3e-2, ~30 µm, bought nothing for its steps: fitting the full tape set, the mean
    steps were 9.94 against 11.04 and 10.66 against 11.32 on two sets of 96 held-out people, and
    13.17 against 13.62 on 48 of the sampler's heaviest, with the same mean target error, share
    within 1 mm and vertex error to 0.01 mm.) In float32 a girth carries about a micrometre of
    rounding (a sum of 180 chain edges), so much tighter tolerances only buy rejected steps.
    ``predicted_stop=False`` gives optimistix's test alone.

    It also stops when a step is accepted that lowered the loss L = ½‖r‖² by less than
    ``ftol`` of it, L_before − L_after < ftol·L_before: a crawl. Where a target is a kink of
    its measurement (a hull vertex, or a point past a tape's end, entering), the trust region
    collapses and the solve goes on in many damped steps that each gain a fraction of a
    percent; over the full tape set such tails held 2.6 more steps per person on average (of
    14.2) for 0.003 mm of the targets' mean error. ``ftol=0`` turns the test off.

    With ``crawl_ahead`` it stops, too, when a step is rejected that the linearisation
    predicted would lower L by less than ``ftol`` of it, L − ½‖r + J δ‖² < ftol·L, and
    returns the last accepted point. The steps tried after a rejection are shorter (the trust
    region shrinks by 4 each time), so the first of them accepted would be a crawl: at a
    kink the solve otherwise spends several more evaluations shrinking towards it. Over 64
    people fitted to the full tape set this took 0.56 steps per person off 11.7 and moved
    the targets' mean error by 0.0002 mm.
    The accuracy and step counts of these settings are measured by ``benchmarks/fitting.py``.

    In a fit ``rtol``, ``atol`` and ``ftol`` are data of the compiled solve
    (:data:`springjax.fit_problem.CONTROLS`), so fits that differ only in them share one program.
    """

    rtol: float = 0.1
    atol: float = 0.1
    norm: Callable = optx.max_norm
    descent: optx.DampedNewtonDescent = optx.DampedNewtonDescent(linear_solver=lx.QR())
    search: optx.ClassicalTrustRegion = _TrustRegion()
    verbose: Callable = _quiet
    predicted_stop: bool = True
    ftol: float = 3e-3
    crawl_ahead: bool = True

    def step(self, fn, y, args, options, state, tags):
        new_y, new_state, _ = super().step(fn, y, args, options, state, tags)
        accepted = (new_state.num_steps_since_acceptance == 0) & ~state.first_step
        if self.predicted_stop:
            # The next step, already solved for from the point just accepted. Only when the
            # damping is weak (λ = 1/step size ≤ 0.1, a tenth of the prior's curvature at
            # w = 1), so that a small step means a small gradient, not a small trust region.
            proposal = new_state.y_eval - new_y
            change = new_state.f_info.jac.mv(proposal)
            small = optx.max_norm(jnp.abs(proposal) / (self.atol + self.rtol * jnp.abs(new_y))) < 1
            small &= optx.max_norm(jnp.abs(change) / (self.atol + self.rtol * jnp.abs(new_state.f_info.residual))) < 1
            weak = new_state.search_state.step_size >= 10.0
            new_state = eqx.tree_at(lambda s: s.terminate, new_state, new_state.terminate | (accepted & weak & small))
        # (ftol may be a traced scalar, program data of a fit: so the test is masked, not skipped.)
        if not isinstance(self.ftol, (int, float)) or self.ftol > 0:
            # A crawl: the step just accepted lowered the loss by under ftol of it.
            before = jnp.sum(state.f_info.residual**2)
            after = jnp.sum(new_state.f_info.residual**2)
            crawl = accepted & (before - after < self.ftol * before)
            if self.crawl_ahead:
                # Or a crawl ahead: the step just rejected was predicted to lower the loss by
                # under ftol of it. The steps tried after it are shorter still (the trust region
                # shrinks), so the first of them accepted would be a crawl.
                rejected = ~accepted & ~state.first_step
                ahead = state.f_info.jac.mv(state.y_eval - y) + state.f_info.residual
                crawl |= rejected & (before - jnp.sum(ahead**2) < self.ftol * before)
            crawl &= jnp.asarray(self.ftol) > 0
            new_state = eqx.tree_at(lambda s: s.terminate, new_state, new_state.terminate | crawl)
        # The aux of the point returned (optimistix's step returns that of the previous one).
        return new_y, new_state, new_state.aux


def last_jacobian(sol: optx.Solution) -> jax.Array | None:
    """The residual Jacobian at ``sol.value``, if the solver kept it (Gauss–Newton family, ``jac="bwd"``).

    optimistix's Gauss–Newton solvers keep the function information of their last accepted
    point (``state.f_info``), where ``jac="bwd"`` materialises the Jacobian; reusing it saves
    a second linearisation of the targets after the solve. This reads optimistix's solver
    state, an internal: ``tests/test_dependencies.py`` fails clearly if it moves.
    """
    jac = getattr(getattr(sol.state, "f_info", None), "jac", None)
    if isinstance(jac, lx.PyTreeLinearOperator):
        return jac.as_matrix()
    return None
