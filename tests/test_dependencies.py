"""The internals of JAX and optimistix that springjax relies on are still where it expects them.

Each test names what moved, so an upgrade that breaks one fails here first, with a message,
instead of as a slow path or an AttributeError deep inside a fit. The lower bounds in
``pyproject.toml`` are the oldest versions these tests passed with.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from springjax import deformation
from springjax.fit_solver import FitLevenbergMarquardt, last_jacobian


def test_the_host_call_primitive_is_available():
    # deformation._host_call emits XLA's host callback directly (jax.interpreters.mlir's
    # emit_python_callback, what jax.pure_callback lowers to); without it every Poisson solve
    # falls back to pure_callback's extra copies.
    assert deformation._host_p is not None, "jax.interpreters.mlir.emit_python_callback or jax.extend.core moved"
    x = jnp.arange(6.0).reshape(2, 3)
    compiled = jax.jit(lambda a: deformation._host_call(lambda b: 2 * b, (a,), (1,), (3,)))  # the lowering
    np.testing.assert_array_equal(np.asarray(compiled(x)), 2 * np.asarray(x))
    batched = jax.vmap(lambda a: deformation._host_call(lambda b: 2 * b, (a,), (1,), (3,)))  # the batching rule
    np.testing.assert_array_equal(np.asarray(batched(x)), 2 * np.asarray(x))


def _rosenbrock(x, args):
    return jnp.stack([10 * (x[1] - x[0] ** 2), 1 - x[0]]), x.sum()


def test_the_solver_state_has_what_the_fit_reads():
    # FitLevenbergMarquardt's step-ahead stop and last_jacobian read optimistix's Gauss-Newton
    # state: f_info.jac, f_info.residual, y_eval, search_state.step_size, first_step,
    # num_steps_since_acceptance, terminate and aux.
    solver = FitLevenbergMarquardt(rtol=1e-6, atol=1e-6, ftol=0.0)
    sol = optx.least_squares(_rosenbrock, solver, jnp.zeros(2), has_aux=True, options={"jac": "bwd"}, max_steps=100)
    for field in ("f_info", "y_eval", "search_state", "first_step", "num_steps_since_acceptance", "terminate", "aux"):
        assert hasattr(sol.state, field), f"optimistix's Gauss-Newton state has no {field!r} any more"
    assert hasattr(sol.state.search_state, "step_size"), "optimistix's trust-region state has no step_size"
    np.testing.assert_allclose(np.asarray(sol.value), [1.0, 1.0], atol=1e-5)
    jac = last_jacobian(sol)
    assert jac is not None, "optimistix no longer keeps the last Jacobian as a PyTreeLinearOperator"
    x = sol.value
    np.testing.assert_allclose(np.asarray(jac), [[-20 * float(x[0]), 10.0], [-1.0, 0.0]], rtol=1e-6)
    assert float(sol.aux) == float(x.sum())  # the aux of the returned point
