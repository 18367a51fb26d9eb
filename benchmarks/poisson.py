"""Poisson reconstruction and collapsed linear models: springjax vs prefactored SciPy/CHOLMOD.

Run: python benchmarks/poisson.py [--out benchmarks/results/poisson.json]

Every figure is printed next to its baseline measured in the same run, as a ratio
(springjax / baseline; < 1 is faster). Baselines:
  * CHOLMOD (scikit-sparse, if installed) and SciPy SuperLU, both prefactored; the right-hand
    side computed from new matrices with SciPy sparse products (the faster of two ways);
  * unpreconditioned SciPy CG (one run, for scale);
  * a NumPy float32 (3V x 24) matrix-vector product, single and 1,000 batched, as the floor
    for evaluating a collapsed linear model B f + c.
"""

import argparse
import json
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import cg as scipy_cg
from scipy.sparse.linalg import splu

import springjax as sj
from springjax import deformation as d
from springjax import mpfb


def best_of(fn, *, repeat=30, warmup=2):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def make_body(t):
    tg = mpfb.load_target("macrodetails/universal-male-young-maxmuscle-maxweight")
    keep = tg.indices < t.n_vertices
    v = t.vertices.copy()
    v[tg.indices[keep]] += 0.05 * tg.offsets[keep]
    return v


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="benchmarks/results/poisson.json")
    ap.add_argument("--batch", type=int, default=100)
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)

    t = sj.load_template()
    body = make_body(t)
    s64 = np.asarray(d.deformation_matrices(t, body))
    rng = np.random.default_rng(0)
    batch = (s64[None] + rng.normal(scale=1e-3, size=(args.batch, *s64.shape))).astype(np.float32)
    s32 = s64.astype(np.float32)

    # ---- baselines: prefactored sparse direct solves, rhs from new matrices ----------------
    f = t.faces
    v = t.vertices
    a = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    b = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    face = np.tile(np.arange(len(f)), 3)
    ev = v[b] - v[a]
    e = len(a)
    g = sp.csr_matrix(
        (np.r_[np.ones(e), -np.ones(e)], (np.r_[np.arange(e), np.arange(e)], np.r_[b, a])), shape=(e, t.n_vertices)
    )
    gt = g.T.tocsr()[1:]
    lap = (g.T @ g).tocsc()[1:, 1:]
    host = d.PoissonSolver(t, backend="superlu").host  # its CSR map S -> rhs (a second rhs method)

    def rhs_edges(s):  # classic: targets t = S ê per edge, then G^T t
        return gt @ np.einsum("eij,ej->ei", s[face], ev)

    def rhs_csr(s):  # one CSR product from the flattened matrices
        return (host.rhs_matrix @ s.reshape(-1)).reshape(3, -1).T

    solvers = {}
    lu = splu(lap, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    solvers["superlu"] = lu.solve
    try:
        from sksparse.cholmod import cholesky

        solvers["cholmod"] = cholesky(lap)
    except ImportError:
        pass
    rhs_fns = {"edges": rhs_edges, "csr": rhs_csr}
    base = {}
    for sname, solve in solvers.items():
        for rname, rfn in rhs_fns.items():
            base[f"{sname}+{rname}"] = best_of(lambda solve=solve, rfn=rfn: solve(np.asfortranarray(rfn(s64))))
            bb = batch.astype(np.float64)

            def batched(solve=solve, rfn=rfn, bb=bb):
                rhs = np.concatenate([rfn(x) for x in bb], axis=1)
                solve(np.asfortranarray(rhs))

            base[f"{sname}+{rname} batch/body"] = best_of(batched, repeat=5) / len(bb)
    single_keys = [k for k in base if "batch" not in k]
    batch_keys = [k for k in base if "batch" in k]
    best_single = min(single_keys, key=base.get)
    best_batch = min(batch_keys, key=base.get)
    rhs0 = rhs_edges(s64)
    t0 = time.perf_counter()
    scipy_cg(lap, rhs0[:, 0], rtol=1e-8, maxiter=20000)
    base["scipy cg (unpreconditioned, 1 of 3 columns) x3"] = 3 * (time.perf_counter() - t0)

    # ---- springjax ---------------------------------------------------------------------------
    results = {}
    solver = d.PoissonSolver(t)
    results["solver(S) eager single float64"] = best_of(lambda: solver(s64))
    fn = jax.jit(lambda m: solver(m))
    for dt, s in (("float64", s64), ("float32", s32)):
        x = jnp.asarray(s)
        results[f"solver(S) single {dt}"] = best_of(lambda x=x: fn(x).block_until_ready())
    xb = jnp.asarray(batch)
    results["solver(S) batch/body float32"] = best_of(lambda: fn(xb).block_until_ready(), repeat=5) / len(batch)
    cg_solver = d.PoissonSolver(t, method="cg", cg_tol=1e-8)
    cg_fn = jax.jit(lambda m: cg_solver(m))
    results["solver(S) method=cg single float64"] = best_of(
        lambda: cg_fn(jnp.asarray(s64)).block_until_ready(), repeat=1
    )

    # ---- collapsed linear model --------------------------------------------------------------
    n_par = 24
    basis = jnp.asarray(rng.normal(scale=1e-2, size=(n_par, t.n_faces, 3, 3)))
    t0 = time.perf_counter()
    bmat, cvec = d.collapse_linear(solver, basis, jnp.asarray(s64))
    collapse_time = time.perf_counter() - t0
    bt32 = np.asarray(bmat, dtype=np.float32)  # (P, 3V), i.e. B transposed
    b32 = np.ascontiguousarray(bt32.T)  # the (3V, P) matrix the floor uses
    c32 = np.asarray(cvec, dtype=np.float32)
    f1 = rng.normal(size=n_par).astype(np.float32)
    fb = rng.normal(size=(1000, n_par)).astype(np.float32)
    floor_single = best_of(lambda: b32 @ f1, repeat=200)
    floor_batch = best_of(lambda: fb @ b32.T, repeat=20)
    bj, cj = jnp.asarray(bt32), jnp.asarray(c32)
    ev1 = jax.jit(lambda p: d.evaluate_collapsed(bj, cj, p))
    evb = jax.jit(lambda p: d.evaluate_collapsed(bj, cj, p))
    f1j, fbj = jnp.asarray(f1), jnp.asarray(fb)
    ours_single = best_of(lambda: ev1(f1j).block_until_ready(), repeat=200)
    ours_batch = best_of(lambda: evb(fbj).block_until_ready(), repeat=20)
    err = float(np.abs(np.asarray(ev1(f1j)) - np.asarray(solver(jnp.asarray(s64) + jnp.tensordot(f1, basis, 1)))).max())

    rows = [
        ("solver(S) single float64", results["solver(S) single float64"], best_single, base[best_single], 1.5),
        ("solver(S) single float32", results["solver(S) single float32"], best_single, base[best_single], 1.5),
        (
            "solver(S) eager (no jit) float64",
            results["solver(S) eager single float64"],
            best_single,
            base[best_single],
            1.5,
        ),
        (
            f"solver(S) batch of {len(batch)}, per body",
            results["solver(S) batch/body float32"],
            best_batch,
            base[best_batch],
            1.5,
        ),
        (
            "solver(S) method=cg (pure JAX)",
            results["solver(S) method=cg single float64"],
            best_single,
            base[best_single],
            None,
        ),
        ("B f + c single (float32)", ours_single, "numpy B @ f", floor_single, 2.0),
        ("B f + c batch of 1000 (float32)", ours_batch, "numpy F @ B.T", floor_batch, 2.0),
    ]
    print(
        f"springjax {sj.__version__}, jax {jax.__version__}, default backend {solver.backend}, {platform.processor()}"
    )
    print("\nbaselines (median seconds):")
    for k, val in base.items():
        print(f"  {k:<48} {val * 1e3:9.3f} ms")
    print(f"\n{'figure':<36} {'springjax':>11} {'baseline':>30} {'ratio':>7}  target")
    out_rows = []
    for name, ours, bname, bval, target in rows:
        ratio = ours / bval
        status = "" if target is None else (f"<= {target}x {'met' if ratio <= target else 'MISSED'}")
        print(f"{name:<36} {ours * 1e3:9.3f}ms {bname:>21} {bval * 1e3:7.3f}ms {ratio:6.2f}x  {status}")
        out_rows.append(
            dict(figure=name, springjax_s=ours, baseline=bname, baseline_s=bval, ratio=ratio, target=target)
        )
    print(f"\ncollapse_linear of {n_par} columns: {collapse_time:.2f} s; |B f + c - solver(S(f))| = {err:.2e} m")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {"rows": out_rows, "baselines_s": base, "collapse_s": collapse_time, "collapse_err_m": err}, indent=2
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
