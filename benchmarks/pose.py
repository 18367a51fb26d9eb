"""Posing bodies, by linear blend skinning and the SCAPE way: their cost against ``generate`` alone,
and what they distort.

Run: python benchmarks/pose.py [--n 1000] [--out benchmarks/results/pose.json] [--picture docs/images/poses_lbs.png]

Timings (float32, warm, this machine's cores): ``generate(f)`` against ``generate(f, pose=θ)``
with each poser (``"lbs"``, ``"scape"``), one body and ``--n`` bodies batched (each with its own
pose), and ``unpose``. Distortion, per poser and example pose
(:data:`springjax.pose.EXAMPLE_POSES`), on the mean body: the volume change
(divergence theorem), the largest edge-length change of the edges whose ends a single part
carries alone (weight 1: there skinning is rigid, so it must be 0), and the mean and largest edge
strain within 10 cm of the left shoulder and the left hip joint, where the blend is.

Pose correctives (SCAPE's Q): learnt by :func:`springjax.pose.learn_pose_correctives` from the
mean body in 40 random poses (0.35 rad per joint) posed by skinning, the only posed bodies in
correspondence springjax can make; reported is the mean vertex error on 10 held-out poses of the
SCAPE poser with Q against without it (R·S·Q against R·S), measured against the skinned bodies.
"""

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from _timing import warm_time

import springjax as sj
from springjax import pose as posing
from springjax.deformation import solver_for
from springjax.render import render_views
from springjax.skeleton import load_skeleton

matplotlib.use("Agg")


def _volume(v, f):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.sum(a * np.cross(b, c)) / 6.0)


def distortion(model, skeleton, poser):
    t = model.template
    f = np.asarray(t.faces)
    rest = np.asarray(model.generate(model.mean_parameters), np.float64)
    e = np.asarray(t.edges)
    w = skeleton.skin_weights
    one = 1 - 1e-6
    rigid = (w[e[:, 0]].max(axis=1) > one) & (w[e[:, 1]].max(axis=1) > one)
    rigid &= w[e[:, 0]].argmax(axis=1) == w[e[:, 1]].argmax(axis=1)
    joints = np.asarray(skeleton.joints(rest))
    near = {
        name: np.linalg.norm(rest[e].mean(axis=1) - joints[t.part_index(part)], axis=1) < 0.10
        for name, part in (("shoulder", "upper_arm_l"), ("hip", "thigh_l"))
    }
    l0 = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
    out = {}
    for name in posing.EXAMPLE_POSES:
        theta = posing.example_pose(name, t.part_names)
        v = np.asarray(model.generate(model.mean_parameters, pose=jnp.asarray(theta, jnp.float32), poser=poser))
        strain = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1) / l0 - 1
        out[name] = {
            "volume_change_pct": 100 * (_volume(v, f) / _volume(rest, f) - 1),
            "rigid_max_strain_pct": 100 * float(np.abs(strain[rigid]).max()),
            **{f"{j}_mean_strain_pct": 100 * float(np.abs(strain[m]).mean()) for j, m in near.items()},
            **{f"{j}_max_strain_pct": 100 * float(np.abs(strain[m]).max()) for j, m in near.items()},
        }
    return out


def speed(model, n):
    rng = np.random.default_rng(0)
    f1 = jnp.asarray(model.mean_parameters)
    p1 = jnp.asarray(posing.example_pose("walk", model.template.part_names), jnp.float32)
    fs = jnp.asarray(model.mean_parameters + 0.01 * rng.normal(size=(n, len(f1))), jnp.float32)
    ps = jnp.asarray(rng.normal(scale=0.3, size=(n, 17, 3)), jnp.float32)
    gen = jax.jit(lambda f: model.generate(f))
    out = {
        "generate_ms": 1000 * warm_time(lambda: gen(f1), 50),
        "generate_batched_ms": 1000 * warm_time(lambda: gen(fs), 3) / n,
    }
    for poser in ("lbs", "scape"):
        posed = jax.jit(lambda f, p, poser=poser: model.generate(f, pose=p, poser=poser))
        out[f"{poser}_ms"] = 1000 * warm_time(lambda posed=posed: posed(f1, p1), 20)
        out[f"{poser}_batched_ms"] = 1000 * warm_time(lambda posed=posed: posed(fs, ps), 2) / n
        out[f"{poser}_ratio_single"] = out[f"{poser}_ms"] / out["generate_ms"]
        out[f"{poser}_ratio_batched"] = out[f"{poser}_batched_ms"] / out["generate_batched_ms"]
    # The code path before the sparse weights, as the baseline: the rest joints by the dense
    # regressor, a product with the dense (V, 16) weights, each vertex's blended motion applied,
    # and a batch posed 4 bodies at a time.
    skeleton = load_skeleton()
    dense_w = jnp.asarray(skeleton.skin_weights, jnp.float32)

    def dense_one(v, p, j):
        a, b = posing.forward_kinematics(skeleton, p, j)
        motion = jnp.concatenate([a, b[..., None]], axis=-1).reshape(16, 12)
        m = jnp.einsum("vk,kc->vc", dense_w, motion).reshape(-1, 3, 4)
        return m[..., 0] * v[..., 0:1] + m[..., 1] * v[..., 1:2] + m[..., 2] * v[..., 2:3] + m[..., 3]

    def dense_lbs(f, p):
        v = model.generate(f)
        j = skeleton.joints(v)
        if v.ndim == 2:
            return dense_one(v, p, j)
        return jax.lax.map(lambda a: dense_one(*a), (v, p, j), batch_size=4)

    dense = jax.jit(dense_lbs)
    out["lbs_dense_ms"] = 1000 * warm_time(lambda: dense(f1, p1), 20)
    out["lbs_dense_batched_ms"] = 1000 * warm_time(lambda: dense(fs, ps), 2) / n
    unpose = jax.jit(lambda v, p: model.unpose(v, p))
    v1 = model.generate(f1, pose=p1)
    out["unpose_ms"] = 1000 * warm_time(lambda: unpose(v1, p1), 10)
    out["n"] = n
    return out


def correctives(model, skeleton, n_train=40, n_test=10):
    t = model.template
    rest = jnp.asarray(model.generate(model.mean_parameters))
    rng = np.random.default_rng(1)
    poses = np.zeros((n_train + n_test, 17, 3), np.float32)
    poses[:, :16] = rng.normal(scale=0.35, size=(len(poses), 16, 3))
    poses[:, skeleton.root] = 0  # the global rotation deforms nothing
    poses = jnp.asarray(poses)
    meshes = jax.jit(jax.vmap(lambda p: posing.lbs(skeleton, rest, p)))(poses)
    t0 = time.perf_counter()
    q = posing.learn_pose_correctives(skeleton, t, rest, meshes[:n_train], poses[:n_train])
    seconds = time.perf_counter() - t0
    solver = solver_for(t)
    plain = jax.jit(lambda p: posing.scape(skeleton, t, solver, rest, p))
    with_q = jax.jit(lambda p: posing.scape(skeleton, t, solver, rest, p, correctives=q))

    def err(fn):
        return float(np.mean([np.linalg.norm(np.asarray(fn(p) - y), axis=1).mean() for p, y in
                              zip(poses[n_train:], meshes[n_train:], strict=True)]))  # fmt: skip

    return {"train_poses": n_train, "test_poses": n_test, "learn_s": seconds,
            "rs_mm": 1000 * err(plain), "rsq_mm": 1000 * err(with_q)}  # fmt: skip


def picture(model, skeleton, path):
    t = model.template
    names = list(posing.EXAMPLE_POSES)
    fig, axes = plt.subplots(2, len(names), figsize=(3 * len(names), 8.4))
    for row, poser in enumerate(("lbs", "scape")):
        for ax, name in zip(axes[row], names, strict=True):
            theta = jnp.asarray(posing.example_pose(name, t.part_names), jnp.float32)
            v = np.asarray(model.generate(model.mean_parameters, pose=theta, poser=poser))
            render_views([ax], v, np.asarray(t.faces), points=np.asarray(skeleton.joints(v)), views=("front",))
            ax.set_title(f"{name.replace('_', ' ')} ({poser})")
            ax.autoscale()
            ax.axis("off")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    print(f"wrote {path}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--out", default="benchmarks/results/pose.json")
    ap.add_argument("--picture", default="docs/images/poses_lbs.png")
    args = ap.parse_args()
    model = sj.load_default_model()
    skeleton = load_skeleton()
    out = {"speed": speed(model, args.n), **{p: distortion(model, skeleton, p) for p in ("lbs", "scape")}}
    out["correctives"] = c = correctives(model, skeleton)
    print(f"pose correctives Q from {c['train_poses']} skinned poses ({c['learn_s']:.1f} s): held-out mean vertex "
          f"error {c['rs_mm']:.2f} mm with R·S alone, {c['rsq_mm']:.2f} mm with R·S·Q")  # fmt: skip
    s = out["speed"]
    print(f"posing, float32, {jax.device_count()} device(s); generate alone: one body {s['generate_ms']:.3f} ms, "
          f"{args.n} bodies {s['generate_batched_ms']:.3f} ms per body")  # fmt: skip
    for poser in ("lbs", "scape"):
        for kind, ms, ratio in (
            ("one body", "ms", "ratio_single"),
            (f"{args.n} bodies", "batched_ms", "ratio_batched"),
        ):
            r = s[f"{poser}_{ratio}"]
            print(f"  {poser:5s} {kind:12s} {s[f'{poser}_{ms}']:8.3f} ms per body: {r:6.2f}x generate "
                  f"[target <= 3x: {'met' if r <= 3 else 'MISSED'}]")  # fmt: skip
    single, batched = s["lbs_dense_ms"] / s["lbs_ms"], s["lbs_dense_batched_ms"] / s["lbs_batched_ms"]
    print(f"  baseline: dense-weight skinning (the code path before the sparse weights): one body "
          f"{s['lbs_dense_ms']:.3f} ms ({single:.2f}x the sparse lbs), {args.n} bodies "
          f"{s['lbs_dense_batched_ms']:.3f} ms per body ({batched:.2f}x)")  # fmt: skip
    print(f"  unpose (lbs) one body {s['unpose_ms']:.2f} ms")
    for poser in ("lbs", "scape"):
        print(f"{poser}: pose   volume %  rigid max strain %  shoulder mean/max %  hip mean/max %")
        for name, d in out[poser].items():
            print(f"  {name:10s} {d['volume_change_pct']:+7.2f}  {d['rigid_max_strain_pct']:12.2e}  "
                  f"{d['shoulder_mean_strain_pct']:8.2f} / {d['shoulder_max_strain_pct']:6.2f}  "
                  f"{d['hip_mean_strain_pct']:6.2f} / {d['hip_max_strain_pct']:6.2f}")  # fmt: skip
    picture(model, skeleton, args.picture)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
