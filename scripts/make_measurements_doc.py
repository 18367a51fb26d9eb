"""Regenerate docs/measurements.md and docs/images/measurements.png from the measurement table.

Run after changing a definition: python scripts/make_measurements_doc.py
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import trimesh
from scipy.spatial import ConvexHull

import springjax as sj
from springjax._reference import reference_section, reference_tape
from springjax.measure_plan import PLANE_OFFSET, links, planes
from springjax.measurements import MEASUREMENTS, SEMANTIC_PARAMETERS, measure
from springjax.render import render_views
from springjax.sections import END_STEEPNESS
from springjax.validate import POSE_LIMIT

KIND_COLOURS = {"circumference": "tab:red", "surface": "tab:blue", "height": "tab:green", "length": "tab:purple"}


def _rule(m) -> str:
    extra = []
    if m.pieces == "largest":
        extra.append("longest closed piece")
    if m.reach is not None:
        extra.append(f"faces within {100 * m.reach:.0f} cm of the neck's axis on the template")
    if m.facing_out:
        extra.append("faces facing away from the limb's axis on the template (not the torso's side)")
    if m.kind == "surface":
        extra.append("bulging " + "/".join(dict.fromkeys(m.bulges)))
        if m.bridge and m.seat:
            extra.append(
                f"tape {200 * m.bridge:.0f} cm wide over the seat (behind the {m.seat[0]}, from "
                f"{100 * m.seat[1]:.0f} cm above it), on the midline elsewhere"
            )
        elif m.bridge:
            extra.append(f"tape {200 * m.bridge:.0f} cm wide")
        if m.taut:
            ends = [f"{a}→{b}" for i, (a, b, _) in enumerate(links(m)) if i in m.taut]
            over = "every link" if len(ends) == len(links(m)) > 1 else ", ".join(ends)
            extra.append(f"taut over {over}: the shortest of a fan of planes")
        if m.closed:
            extra.append("closed")
    return m.definition + (f" ({'; '.join(extra)})" if extra else "")


def _section_polyline(t, v, m):
    """The hull of the plane section the measurement takes (the winning plane of a sweep), in 3-D."""
    faces = t.faces[np.isin(t.face_parts, [t.part_index(p) for p in m.parts])]
    sub = trimesh.Trimesh(v, faces, process=False)
    best, target = None, reference_section(v, m.name, t)[0]
    for origin, normal, ref in planes([v[t.landmarks[n]] for n in m.landmarks], m, np):
        n = normal / np.linalg.norm(normal)
        e1 = ref - (ref @ n) * n
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        pts = trimesh.intersections.mesh_plane(sub, n, origin).reshape(-1, 3) - origin
        if len(pts) < 3:
            continue
        q = np.stack([pts @ e1, pts @ e2], 1)
        hull = ConvexHull(q)
        if best is None or abs(hull.area - target) < best[0]:
            ring = q[np.append(hull.vertices, hull.vertices[0])]
            best = (abs(hull.area - target), origin + ring[:, :1] * e1 + ring[:, 1:] * e2)
    return [best[1]] if best else []


def _lines(t, v, m):
    floor = v[:, 1].min()
    if m.kind == "circumference":
        return _section_polyline(t, v, m)
    if m.kind == "surface":
        return reference_tape(v, m.name, t)[1]
    pts = [v[t.landmarks[n]] for n in m.landmarks]
    if m.kind == "length":
        return [np.stack(pts)]
    if m.kind == "height":
        top = (
            pts[-1]
            if m.plane is None
            else pts[0] * [1, 0, 1] + [0, pts[0][1] + m.plane[1] * (pts[1][1] - pts[0][1]), 0]
        )
        bottom = top * [1, 0, 1] + [0, floor if (len(pts) == 1 or m.plane) else pts[0][1], 0]
        return [np.stack([bottom, top])]
    return []


def draw(t, out: Path) -> None:
    v = np.asarray(t.vertices, np.float64)
    views = ("front", "back", "side")
    fig, axes = plt.subplots(1, 3, figsize=(15, 9), dpi=110)
    render_views(axes, v, t.faces, views=views, face_colours=np.tile([0.95, 0.88, 0.82], (len(t.faces), 1)))
    project = {
        "front": lambda p: (p[:, 0], p[:, 2]),
        "back": lambda p: (-p[:, 0], -p[:, 2]),
        "side": lambda p: (-p[:, 2], p[:, 0]),
    }
    for m in MEASUREMENTS.values():
        colour = KIND_COLOURS.get(m.kind)
        if colour is None:
            continue
        for line in _lines(t, v, m):
            for ax, view in zip(axes, views, strict=True):
                u, depth = project[view](line)
                # Draw what faces the viewer: points in front of the body's middle for this view.
                near = depth >= (-0.02 if view == "side" else np.median(project[view](v)[1]) - 0.02)
                if m.kind == "circumference":
                    u, y = np.where(near, u, np.nan), np.where(near, line[:, 1], np.nan)
                else:
                    y = line[:, 1]
                ax.plot(u, y, color=colour, lw=1.1, zorder=6)
    for ax, view in zip(axes, views, strict=True):
        ax.set_title({"front": "front", "back": "back", "side": "side (from the left)"}[view])
    handles = [plt.Line2D([], [], color=c, label=k) for k, c in KIND_COLOURS.items()]
    fig.legend(handles=handles, loc="lower center", ncol=4, frameon=False)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    print(f"wrote {out}")


def main(out: Path = Path("docs/measurements.md"), image: Path = Path("docs/images/measurements.png")) -> None:
    t = sj.load_template()
    vals = measure(t.vertices)
    steep = np.degrees(np.arctan(1 / END_STEEPNESS))  # how near upright skin past a tape's end is climbed
    lines = [
        "# Measurements",
        "",
        "Generated by `python scripts/make_measurements_doc.py` from `springjax/measure_table.py`.",
        "",
        "The tape set follows the definitions of ISO 8559-1 (body dimensions for clothing) and",
        "ISO 7250-1 (basic human body measurements), in springjax's own words: the *standard* column",
        "names the standard's term each one follows. Sided measurements are taken on the body's left.",
        "",
        "* **circumference**: the perimeter of the convex hull of a plane section of the listed parts",
        "  (what a tape reads); a maximum or minimum girth takes the extreme of a sweep of parallel planes.",
        "* **surface**: a tape laid on the skin along the landmarks, bridging hollows: per link, the",
        "  convex side of the body's section in the plane through both ends that holds the bulge",
        "  direction, between the ends; skin that rises steeply at an end and leans a little past it",
        f"  (within {steep:.0f}° of upright, as the neck's side at the side neck point) is climbed there. A",
        "  wide tape also reads planes either side, so it spans a narrow groove.",
        "* **height**: vertical distance from the floor (the lowest vertex); **length**: straight.",
        f"* horizontal planes sit {1000 * PLANE_OFFSET:.1f} mm above their level (a section has no derivative",
        "  where a vertex lies on its plane).",
        "* **weight** = enclosed volume × 1,000 kg/m³ by default (configurable): lean tissue is about",
        "  1,060-1,100 kg/m³ and fat about 900, and the surface also encloses the air in the lungs, so",
        "  the enclosed volume's density is close to water's.",
        "",
        "The paper's 'check circumference' (Table I, 21) is read as the neck circumference. An alias is",
        "another name of the same quantity; naming one quantity twice in a fit is an error.",
        "",
        "Every measurement is defined on a body standing in the template's pose and frame (Y up,",
        "facing +Z). A body in another frame is refused with the rotation that fixes it; a posed body",
        f"(a limb turned more than {POSE_LIMIT:.0f}° from the template's: seated, walking, arms raised or",
        "hanging) is measured with a `PostureWarning`, since its stature, girths and lengths are not",
        "the standing ones: measure a registered scan's `rest_vertices`.",
        "",
        "![every girth, tape and height on the template](images/measurements.png)",
        "",
        "| # | name | kind | standard | landmarks | rule | parts | aliases | template value |",
        "| ---: | --- | --- | --- | --- | --- | --- | --- | ---: |",
    ]
    for name, m in MEASUREMENTS.items():
        idx = SEMANTIC_PARAMETERS.index(name) + 1 if name in SEMANTIC_PARAMETERS else ""
        v = float(vals[name])
        shown = f"{v:.1f} kg" if m.unit == "kg" else f"{100 * v:.1f} cm"
        lines.append(
            f"| {idx} | {name} | {m.kind} | {m.standard} | {', '.join(m.landmarks)} | {_rule(m)} | "
            f"{', '.join(m.parts) or 'whole body'} | {', '.join(m.aliases)} | {shown} |"
        )
    out.write_text("\n".join(lines) + "\n")
    print(f"wrote {out}")
    draw(t, image)


if __name__ == "__main__":
    main()
