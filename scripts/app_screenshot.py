"""docs/images/app.png: the browser page after a fit and a local edit, its displacement coloured.

Run: python scripts/app_screenshot.py (needs the ``[app]`` extra, Playwright and Debian's
``chromium``). The page is served with the default model; headless Chromium (software WebGL)
types four measurements, presses *Fit*, moves the calf slider to its end (+4 sd) and colours
the displacement of that edit, and takes a 1400 × 900 screenshot with the Measurements panel
open.
"""

import shutil
import sys
import time
from pathlib import Path

from playwright.sync_api import sync_playwright

import springjax as sj
from springjax import app as page_module

ROOT = Path(__file__).resolve().parent.parent
ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--no-first-run", "--enable-unsafe-swiftshader"]  # fmt: skip


def field(page, label):
    return page.locator(".mantine-Flex-root").filter(has=page.get_by_text(label, exact=True)).locator("input").first


def main() -> None:
    chromium = shutil.which("chromium")
    if chromium is None:
        sys.exit("needs Debian's chromium: apt-get install chromium")
    app = page_module.serve(sj.load_default_model(), port=8191)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(app.url)
            for label, value in {"Stature": "178", "Chest / bust": "104", "Natural waist": "92", "Hip": "104"}.items():
                field(page, label).fill(value, timeout=60_000)
                time.sleep(0.3)
            page.get_by_role("button", name="Fit").click()
            page.get_by_text("Fitted every target").or_(page.get_by_text("Fitted, with warnings")).wait_for(
                timeout=300_000
            )
            # A local edit of the fitted body: the calf to +4 sd, its displacement coloured.
            page.get_by_role("tab", name="Reshape").click()
            slider = page.get_by_role("slider").nth(list(app.model.parameter_names).index("calf_circumference"))
            slider.focus()
            page.keyboard.press("End")
            time.sleep(1)
            page.get_by_role("tab", name="View").click()
            field(page, "Colour").click()
            page.get_by_role("option", name="last edit").click()
            time.sleep(1)
            page.get_by_role("tab", name="Measurements").click()
            page.get_by_role("button", name="Fit").scroll_into_view_if_needed()
            time.sleep(2)
            out = ROOT / "docs" / "images" / "app.png"
            page.screenshot(path=str(out))
            print(f"wrote {out}")
            browser.close()
    finally:
        app.stop()


if __name__ == "__main__":
    main()
