"""Render 12 sampled bodies, the population's extremes, and one simulated scan with its holes.

Writes docs/images/population_12.png, docs/images/population_extremes.png (per sex, the bodies
nearest the 1st and 99th percentile of BMI and of stature among 1,000, front and side) and
docs/images/scan_holes.png.
Run: python scripts/render_population.py
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import springjax as sj
from springjax.population import sample_population
from springjax.render import render_views
from springjax.scans import simulate_scan


def main(folder: Path = Path("docs/images")) -> None:
    t = sj.load_template()
    pop = sample_population(12, seed=0)
    fig, ax = plt.subplots(figsize=(16, 4.8), dpi=100)
    for i, v in enumerate(pop.vertices):
        render_views([ax], v, t.faces, views=("front",), offset_x=0.75 * i)
        h = v[:, 1].max()
        ax.text(0.75 * i, -0.12, f"{pop.sex[i][0].upper()} {pop.age_years[i]:.0f}y\n{h:.2f} m", ha="center", fontsize=8)
    ax.set_ylim(-0.2, 2.1)
    ax.set_title("12 bodies of sample_population(12, seed=0)")
    folder.mkdir(parents=True, exist_ok=True)
    fig.savefig(folder / "population_12.png", bbox_inches="tight")
    plt.close(fig)

    extremes(t, folder)

    scan = simulate_scan(pop.vertices[0], seed=1)
    p = (scan.points - scan.truth.translation) @ scan.truth.rotation  # back to the body's frame
    fig, axes = plt.subplots(1, 3, figsize=(13, 7), dpi=100)
    views = (("front", 0, 2), ("back", 0, 2), ("side", 2, 0))
    near = scan.truth.near_hole
    for ax, (name, u, depth) in zip(axes, views, strict=True):
        sign = {"front": 1, "back": -1, "side": -1}[name]
        uu = sign * p[:, u] if name != "side" else -p[:, 2]
        dd = p[:, depth] if name == "front" else (-p[:, depth] if name == "back" else p[:, 0])
        order = np.argsort(dd)
        ax.scatter(uu[order], p[order, 1], s=0.05, c=dd[order], cmap="Greys_r", rasterized=True)
        ax.scatter(uu[near], p[near, 1], s=0.4, c="tab:red", rasterized=True)
        ax.set_aspect("equal")
        ax.axis("off")
        ax.set_title(name)
    fig.suptitle(
        f"simulate_scan: {len(scan.points):,} points, 1 mm noise; holes (red: samples by a hole's edge) "
        "at armpits, crotch, head top and soles"
    )
    fig.savefig(folder / "scan_holes.png", bbox_inches="tight")
    plt.close(fig)
    print(f"wrote {folder / 'population_12.png'} and {folder / 'scan_holes.png'}")


def extremes(t, folder: Path, n: int = 1000) -> None:
    """Per sex, the bodies at the 1st/99th percentile of BMI and of stature, front and side."""
    pop = sample_population(n, seed=0)
    m = sj.measure(pop.vertices, ["stature", "weight"])
    stature, bmi = np.asarray(m["stature"]), np.asarray(m["weight"]) / np.asarray(m["stature"]) ** 2
    picks = []
    for s in ("female", "male"):
        k = np.flatnonzero(pop.sex == s)
        for label, x in (("BMI", bmi), ("stature", stature)):
            for q in (1, 99):
                target = np.percentile(x[k], q)
                i = k[np.argmin(np.abs(x[k] - target))]
                picks.append((i, f"{s}, {label} p{q}\n{stature[i]:.2f} m, BMI {bmi[i]:.1f}"))
    fig, ax = plt.subplots(figsize=(20, 5.2), dpi=100)
    for j, (i, label) in enumerate(picks):
        render_views([ax], pop.vertices[i], t.faces, views=("front",), offset_x=1.9 * j)
        render_views([ax], pop.vertices[i], t.faces, views=("side",), offset_x=1.9 * j + 0.95)
        ax.text(1.9 * j + 0.45, -0.16, label, ha="center", fontsize=8)
    ax.set_ylim(-0.25, 2.1)
    ax.set_title(f"the default population's extremes (of sample_population({n}, seed=0)): front and side")
    fig.savefig(folder / "population_extremes.png", bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    main()
