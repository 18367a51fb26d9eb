"""docs/images/notebook_01.png: notebook 01 executed, exported to HTML, opened in headless Chromium.

How it is made (run: python scripts/notebook_screenshot.py; needs nbconvert and a Chromium,
e.g. ``pip install nbconvert`` and ``apt-get install chromium``):

1. ``notebooks/01_explore.ipynb`` is executed by nbclient with the default model, in a
   temporary folder (so its "Save mesh" writes there);
2. nbconvert's HTMLExporter writes the static HTML export (``--no-input``: the text and the
   outputs), plotly.js embedded in the outputs;
3. headless Chromium (software WebGL via SwiftShader, no network) opens the file and takes a
   1280 × 1500 screenshot of the top of the page.

The sliders are ipywidgets: a static export shows them only with the widget manager from a
CDN, so offline they appear as their text placeholder; the 3D views and tables are plain
outputs and render.
"""

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import matplotlib.image as mpimg
import nbformat
from nbclient import NotebookClient
from nbconvert import HTMLExporter

ROOT = Path(__file__).resolve().parent.parent


def main(out: Path = ROOT / "docs/images/notebook_01.png") -> None:
    chromium = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if chromium is None:
        sys.exit("no Chromium found (apt-get install chromium)")
    with tempfile.TemporaryDirectory() as tmp:
        nb = nbformat.read(ROOT / "notebooks/01_explore.ipynb", as_version=4)
        NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": tmp}}).execute()
        html, _ = HTMLExporter(exclude_input=True).from_notebook_node(nb)  # outputs and text only
        page = Path(tmp) / "01_explore.html"
        page.write_text(html)
        shot = Path(tmp) / "page.png"
        subprocess.run(
            [chromium, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             "--hide-scrollbars", "--window-size=1280,1500", "--virtual-time-budget=20000",
             f"--screenshot={shot}", page.as_uri()],
            check=True, capture_output=True, timeout=300,
        )  # fmt: skip
        image = mpimg.imread(shot)
        out.parent.mkdir(parents=True, exist_ok=True)
        mpimg.imsave(out, image)
        print(f"wrote {out} ({image.shape[1]}x{image.shape[0]}) from {page.name}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "docs/images/notebook_01.png")
