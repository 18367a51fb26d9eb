"""Posing bodies by linear blend skinning: its cost against ``generate`` alone, and what it distorts.

Run: python benchmarks/pose.py [--n 1000] [--out benchmarks/results/pose.json] [--picture docs/images/poses_lbs.png]

Timings (float32, warm, this machine's cores): ``generate(f)`` against ``generate(f, pose=θ)``,
one body and ``--n`` bodies batched (each with its own pose), and ``unpose``. Distortion, per
example pose (:data:`springjax.pose.EXAMPLE_POSES`), on the mean body: the volume change
(divergence theorem), the largest edge-length change of the edges whose ends a single part
carries alone (weight 1: there skinning is rigid, so it must be 0), and the mean and largest edge
strain within 10 cm of the left shoulder and the left hip joint, where the blend is.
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

import springjax as sj
from springjax import pose as posing
from springjax.render import render_views
from springjax.skeleton import load_skeleton

matplotlib.use("Agg")


def _time(fn, reps):
    jax.block_until_ready(fn())
    t0 = time.perf_counter()
    for _ in range(reps):
        jax.block_until_ready(fn())
    return (time.perf_counter() - t0) / reps


def _volume(v, f):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.sum(a * np.cross(b, c)) / 6.0)


def distortion(model, skeleton):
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
        v = np.asarray(posing.lbs(skeleton, jnp.asarray(rest), jnp.asarray(theta)))
        strain = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1) / l0 - 1
        out[name] = {
            "volume_change_pct": 100 * (_volume(v, f) / _volume(rest, f) - 1),
            "rigid_max_strain_pct": 100 * float(np.abs(strain[rigid]).max()),
            **{f"{j}_mean_strain_pct": 100 * float(np.abs(strain[m]).mean()) for j, m in near.items()},
            **{f"{j}_max_strain_pct": 100 * float(np.abs(strain[m]).max()) for j, m in near.items()},
        }
    return out


def speed(model, skeleton, n):
    rng = np.random.default_rng(0)
    f1 = jnp.asarray(model.mean_parameters)
    p1 = jnp.asarray(posing.example_pose("walk", model.template.part_names), jnp.float32)
    fs = jnp.asarray(model.mean_parameters + 0.01 * rng.normal(size=(n, len(f1))), jnp.float32)
    ps = jnp.asarray(rng.normal(scale=0.3, size=(n, 17, 3)), jnp.float32)
    gen = jax.jit(lambda f: model.generate(f))
    posed = jax.jit(lambda f, p: model.generate(f, pose=p))
    unpose = jax.jit(lambda v, p: model.unpose(v, p))
    single = _time(lambda: gen(f1), 50)
    single_posed = _time(lambda: posed(f1, p1), 50)
    many = _time(lambda: gen(fs), 3) / n
    many_posed = _time(lambda: posed(fs, ps), 3) / n
    v1 = posed(f1, p1)
    single_unpose = _time(lambda: unpose(v1, p1), 10)
    return {
        "generate_ms": 1000 * single,
        "generate_posed_ms": 1000 * single_posed,
        "ratio_single": single_posed / single,
        "generate_batched_ms": 1000 * many,
        "generate_posed_batched_ms": 1000 * many_posed,
        "ratio_batched": many_posed / many,
        "unpose_ms": 1000 * single_unpose,
        "n": n,
    }


def picture(model, skeleton, path):
    t = model.template
    rest = jnp.asarray(model.generate(model.mean_parameters))
    fig, axes = plt.subplots(1, len(posing.EXAMPLE_POSES), figsize=(3 * len(posing.EXAMPLE_POSES), 4.2))
    for ax, name in zip(axes, posing.EXAMPLE_POSES, strict=True):
        theta = jnp.asarray(posing.example_pose(name, t.part_names), rest.dtype)
        v = np.asarray(posing.lbs(skeleton, rest, theta))
        render_views([ax], v, np.asarray(t.faces), points=np.asarray(skeleton.joints(v)), views=("front",))
        ax.set_title(name.replace("_", " "))
        ax.autoscale()
        ax.axis("off")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    print(f"wrote {path}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--out", default="benchmarks/results/pose.json")
    ap.add_argument("--picture", default="docs/images/poses_lbs.png")
    args = ap.parse_args()
    model = sj.load_default_model()
    skeleton = load_skeleton()
    out = {"speed": speed(model, skeleton, args.n), "distortion": distortion(model, skeleton)}
    s = out["speed"]
    print(f"linear blend skinning, float32, {jax.device_count()} device(s):")
    print(f"  one body      generate {s['generate_ms']:.3f} ms, posed {s['generate_posed_ms']:.3f} ms: "
          f"{s['ratio_single']:.2f}x [target <= 3x: {'met' if s['ratio_single'] <= 3 else 'MISSED'}]")  # fmt: skip
    met = "met" if s["ratio_batched"] <= 3 else "MISSED"
    print(f"  {args.n} bodies  generate {s['generate_batched_ms']:.3f} ms, posed {s['generate_posed_batched_ms']:.3f} "
          f"ms per body: {s['ratio_batched']:.2f}x [target <= 3x: {met}]")  # fmt: skip
    print(f"  unpose one body {s['unpose_ms']:.2f} ms")
    print("pose        volume %  rigid max strain %  shoulder mean/max %  hip mean/max %")
    for name, d in out["distortion"].items():
        print(f"  {name:10s} {d['volume_change_pct']:+7.2f}  {d['rigid_max_strain_pct']:12.2e}  "
              f"{d['shoulder_mean_strain_pct']:8.2f} / {d['shoulder_max_strain_pct']:6.2f}  "
              f"{d['hip_mean_strain_pct']:6.2f} / {d['hip_max_strain_pct']:6.2f}")  # fmt: skip
    picture(model, skeleton, args.picture)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
