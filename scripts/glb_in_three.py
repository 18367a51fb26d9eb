"""docs/images/glb_three.png: a skinned GLB written by springjax, opened in an independent viewer.

Run: python scripts/glb_in_three.py [--pose walk] (needs the ``[app]`` and ``[gltf]`` extras,
Playwright and Debian's ``chromium``).

The mean body is written by :func:`springjax.export.write_glb` with an example pose on its
joint nodes (rest mesh, skeleton, inverse bind matrices, weights) and loaded by three.js's
``GLTFLoader`` in viser's page (``scene.add_glb``), which skins it itself; headless Chromium
(software WebGL) takes a front view. Beside it, springjax's own :func:`springjax.pose.lbs` of
the same body and pose, drawn by :func:`springjax.render.render_views`. If three.js read the
skin, joints or weights differently the two would differ (an unskinned load shows the A-pose).
"""

import argparse
import io
import shutil
import sys
import tempfile
import time
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import viser
from PIL import Image
from playwright.sync_api import sync_playwright

import springjax as sj
from springjax import pose as posing
from springjax.export import write_glb
from springjax.render import render_views
from springjax.skeleton import load_skeleton

matplotlib.use("Agg")
ROOT = Path(__file__).resolve().parent.parent
ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--no-first-run", "--enable-unsafe-swiftshader"]  # fmt: skip


def three_js_view(glb: bytes, port: int) -> np.ndarray:
    """A front screenshot (RGB array) of ``glb`` loaded by viser's three.js client in Chromium."""
    chromium = shutil.which("chromium")
    if chromium is None:
        sys.exit("needs Debian's chromium: apt-get install chromium")
    server = viser.ViserServer(port=port, verbose=False)
    try:
        server.gui.configure_theme(control_layout="collapsed", show_logo=False)
        server.scene.set_up_direction("+y")
        server.scene.add_glb("/body", glb)

        @server.on_client_connect
        def _(client: viser.ClientHandle) -> None:
            client.camera.position = (0.0, 0.9, 3.6)
            client.camera.look_at = (0.0, 0.85, 0.0)
            client.camera.fov = 0.6

        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=ARGS)
            page = browser.new_page(viewport={"width": 700, "height": 900})
            page.goto(f"http://localhost:{port}")
            page.locator("canvas").first.wait_for(timeout=60_000)
            time.sleep(8)  # the GLB arrives and is parsed after the page
            for close in page.locator(".mantine-Notification-closeButton").all():  # "software WebGL"
                close.click()
            time.sleep(1)
            shot = page.locator("canvas").first.screenshot()
            browser.close()
    finally:
        server.stop()
    return np.asarray(Image.open(io.BytesIO(shot)).convert("RGB"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pose", default="walk", choices=sorted(posing.EXAMPLE_POSES))
    ap.add_argument("--port", type=int, default=8195)
    ap.add_argument("--out", default=str(ROOT / "docs" / "images" / "glb_three.png"))
    args = ap.parse_args()
    model = sj.load_default_model()
    skeleton = load_skeleton()
    faces = np.asarray(model.template.faces)
    rest = np.asarray(model.generate(model.mean_parameters), np.float64)
    theta = posing.example_pose(args.pose, model.template.part_names)
    with tempfile.TemporaryDirectory() as tmp:
        glb = write_glb(Path(tmp) / "body.glb", rest, faces, skeleton, theta).read_bytes()
    shot = three_js_view(glb, args.port)
    posed = np.asarray(posing.lbs(skeleton, rest, theta))
    fig, axes = plt.subplots(1, 2, figsize=(9, 6))
    axes[0].imshow(shot)
    axes[0].set_title(f"GLB ({len(glb) / 1e6:.1f} MB) in three.js (viser, Chromium)")
    render_views([axes[1]], posed, faces, views=("front",))
    axes[1].set_title("springjax.pose.lbs, same pose")
    for ax in axes:
        ax.axis("off")
    fig.suptitle(f"the mean body, pose {args.pose!r}: skinned by the viewer and by springjax")
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
