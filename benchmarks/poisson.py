"""Poisson reconstruction and collapsed linear models: springjax vs prefactored SciPy/CHOLMOD.

Run: python benchmarks/poisson.py [--out benchmarks/results/poisson.json]

Every figure is printed next to its baseline measured in the same run, as a ratio
(springjax / baseline; < 1 is faster). Each group of candidates is timed *interleaved*
(round after round, every candidate once per round) and the minimum over rounds is kept,
so a burst of load on this shared machine hits all candidates alike. Baselines:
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


def interleaved(fns: dict, *, rounds: int, warmup: int = 2) -> dict:
    """Minimum wall time of each callable over ``rounds`` interleaved rounds (seconds)."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(rounds):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


def make_body(t):
    tg = mpfb.load_target("macrodetails/universal-male-young-maxmuscle-maxweight")
    keep = tg.indices < t.n_vertices
    v = t.vertices.copy()
    v[tg.indices[keep]] += 0.05 * tg.offsets[keep]
    return v


def baseline_solvers(t, host):
    """Prefactored sparse direct solves of the reduced normal matrix, and two rhs methods."""
    f, v = t.faces, t.vertices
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

    def rhs_edges(s):  # classic: targets t = S ê per edge, then G^T t
        return gt @ np.einsum("eij,ej->ei", s[face], ev)

    def rhs_csr(s):  # one CSR product from the flattened matrices (springjax's host map)
        return (host.rhs_matrix @ s.reshape(-1)).reshape(3, -1).T

    solvers = {
        "superlu": splu(lap, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}).solve
    }
    try:
        from sksparse.cholmod import cholesky  # noqa: PLC0415 (optional: the [cholmod] extra)

        solvers["cholmod"] = cholesky(lap)
    except ImportError:
        pass
    return solvers, {"edges": rhs_edges, "csr": rhs_csr}, lap


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="benchmarks/results/poisson.json")
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=30)
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)

    t = sj.load_template()
    s64 = np.asarray(d.deformation_matrices(t, make_body(t)))
    s32 = s64.astype(np.float32)
    rng = np.random.default_rng(0)
    batch32 = (s64[None] + rng.normal(scale=1e-3, size=(args.batch, *s64.shape))).astype(np.float32)
    batch64 = batch32.astype(np.float64)
    solver = d.PoissonSolver(t)
    solvers, rhs_fns, lap = baseline_solvers(t, solver.host)
    fn = jax.jit(lambda m: solver(m))
    x64, x32, xb = jnp.asarray(s64), jnp.asarray(s32), jnp.asarray(batch32)

    # ---- single body --------------------------------------------------------------------------
    single = {
        f"{sn}+{rn}": (lambda solve=solve, rfn=rfn: solve(np.asfortranarray(rfn(s64))))
        for sn, solve in solvers.items()
        for rn, rfn in rhs_fns.items()
    }
    single |= {
        "springjax jit float64": lambda: fn(x64).block_until_ready(),
        "springjax jit float32": lambda: fn(x32).block_until_ready(),
        "springjax eager float64": lambda: solver(s64),
    }
    t_single = interleaved(single, rounds=args.rounds)

    # ---- batch ----------------------------------------------------------------------------------
    def batched(solve, rfn):
        return lambda: solve(np.asfortranarray(np.concatenate([rfn(x) for x in batch64], axis=1)))

    many = {f"{sn}+{rn}": batched(solve, rfn) for sn, solve in solvers.items() for rn, rfn in rhs_fns.items()}
    many |= {
        "springjax jit float32": lambda: fn(xb).block_until_ready(),
        "springjax eager float32": lambda: solver(batch32),
    }
    t_batch = {k: v / args.batch for k, v in interleaved(many, rounds=max(3, args.rounds // 6), warmup=1).items()}

    cg_solver = d.PoissonSolver(t, method="cg", cg_tol=1e-8)
    cg_fn = jax.jit(lambda m: cg_solver(m))
    t_cg = interleaved({"cg": lambda: cg_fn(x64).block_until_ready()}, rounds=1, warmup=1)["cg"]
    t0 = time.perf_counter()
    scipy_cg(lap, rhs_fns["edges"](s64)[:, 0], rtol=1e-8, maxiter=20000)
    t_scipy_cg = 3 * (time.perf_counter() - t0)

    # ---- collapsed linear model -----------------------------------------------------------------
    n_par = 24
    basis = jnp.asarray(rng.normal(scale=1e-2, size=(n_par, t.n_faces, 3, 3)))
    t0 = time.perf_counter()
    bmat, cvec = d.collapse_linear(solver, basis, x64)
    collapse_time = time.perf_counter() - t0
    bt32 = np.asarray(bmat, dtype=np.float32)  # (P, 3V), i.e. B transposed
    b32 = np.ascontiguousarray(bt32.T)  # the (3V, P) matrix of the floor
    c32 = np.asarray(cvec, dtype=np.float32)
    f1 = rng.normal(size=n_par).astype(np.float32)
    fb = rng.normal(size=(1000, n_par)).astype(np.float32)
    bj, cj = jnp.asarray(bt32), jnp.asarray(c32)
    ev = jax.jit(lambda p: d.evaluate_collapsed(bj, cj, p))
    f1j, fbj = jnp.asarray(f1), jnp.asarray(fb)
    t_lin1 = interleaved({"numpy": lambda: b32 @ f1, "springjax": lambda: ev(f1j).block_until_ready()}, rounds=300)
    t_linb = interleaved({"numpy": lambda: fb @ b32.T, "springjax": lambda: ev(fbj).block_until_ready()}, rounds=20)
    err = float(np.abs(np.asarray(ev(f1j)) - np.asarray(solver(x64 + jnp.tensordot(f1, basis, 1)))).max())

    # ---- report ---------------------------------------------------------------------------------
    base_single = {k: v for k, v in t_single.items() if not k.startswith("springjax")}
    base_batch = {k: v for k, v in t_batch.items() if not k.startswith("springjax")}
    bs = min(base_single, key=base_single.get)
    bb = min(base_batch, key=base_batch.get)
    rows = [
        ("solver(S) jit, float64", t_single["springjax jit float64"], bs, base_single[bs], 1.5),
        ("solver(S) jit, float32", t_single["springjax jit float32"], bs, base_single[bs], 1.5),
        ("solver(S) eager, float64", t_single["springjax eager float64"], bs, base_single[bs], 1.5),
        (f"solver(S) jit, batch {args.batch}, /body", t_batch["springjax jit float32"], bb, base_batch[bb], 1.5),
        (f"solver(S) eager, batch {args.batch}, /body", t_batch["springjax eager float32"], bb, base_batch[bb], 1.5),
        ("solver(S) method=cg (pure JAX)", t_cg, bs, base_single[bs], None),
        ("B f + c, one body (float32)", t_lin1["springjax"], "numpy B @ f", t_lin1["numpy"], 2.0),
        ("B f + c, 1000 bodies (float32)", t_linb["springjax"], "numpy F @ B.T", t_linb["numpy"], 2.0),
    ]
    print(f"springjax {sj.__version__}, jax {jax.__version__}, backend {solver.backend}, {platform.machine()}")
    print(f"\nbaselines, single body (min of {args.rounds} interleaved rounds):")
    for k, v in base_single.items():
        print(f"  {k:<20} {v * 1e3:8.3f} ms")
    print(f"baselines, batch of {args.batch}, per body:")
    for k, v in base_batch.items():
        print(f"  {k:<20} {v * 1e3:8.3f} ms")
    print(f"  scipy cg, unpreconditioned, 3 columns: {t_scipy_cg * 1e3:.1f} ms")
    print(f"\n{'figure':<34} {'springjax':>10} {'baseline':>16} {'':>9} {'ratio':>6}  target")
    out_rows = []
    for name, ours, bname, bval, target in rows:
        ratio = ours / bval
        status = "" if target is None else f"<= {target}x {'met' if ratio <= target else 'MISSED'}"
        print(f"{name:<34} {ours * 1e3:8.3f}ms {bname:>16} {bval * 1e3:7.3f}ms {ratio:6.2f}x  {status}")
        out_rows.append(
            dict(figure=name, springjax_s=ours, baseline=bname, baseline_s=bval, ratio=ratio, target=target)
        )
    print(f"\ncollapse_linear, {n_par} columns: {collapse_time:.2f} s; max |B f + c - solver(S(f))| = {err:.2e} m")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    report = {
        "rows": out_rows,
        "single_s": t_single,
        "batch_per_body_s": t_batch,
        "scipy_cg_s": t_scipy_cg,
        "collapse_s": collapse_time,
        "collapse_err_m": err,
    }
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
