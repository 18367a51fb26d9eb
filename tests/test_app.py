"""The browser page: its session logic directly, and the page itself in headless Chromium.

The browser test drives the real page (viser's client in Debian's Chromium, by Playwright):
it types four measurements, presses *Fit*, moves a slider, and checks the table's values, that
the 3D canvas drew a body, and that a download is a mesh. It skips, saying how to install
them, where Chromium or Playwright is missing; ``.ci/run`` installs both.
"""

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest
import trimesh
from PIL import Image
from typer.testing import CliRunner

from springjax import app as page_module
from springjax.app_session import TAPE_ERRORS, FieldError, Session, parse_field
from springjax.cli import app as cli_app
from springjax.errors import InputError

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
INSTALL = "apt-get install chromium && pip install playwright (or pip install -e '.[dev]')"


@pytest.fixture(scope="module")
def session(small_model):
    return Session(small_model)


@pytest.mark.parametrize(
    ("name", "text", "unit", "expected"),
    [
        ("stature", "178", "cm", 1.78),
        ("stature", "70", "in", 1.778),
        ("stature", "1.78m", "cm", 1.78),
        ("weight", "160", "lb", 72.57477920),
        ("waist", "  ", "cm", None),
    ],
)
def test_a_field_is_read_in_its_unit(name, text, unit, expected):
    got = parse_field(name, text, unit)
    assert got == pytest.approx(expected) if expected is not None else got is None


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("abc", "not a number"),
        ("-5", "positive"),
        ("300", "not a plausible"),
        ("72kg", "is a mass"),
        ("nan", "positive"),
    ],
)
def test_a_bad_field_gets_a_message_naming_the_field(text, says):
    with pytest.raises(FieldError, match=says) as err:
        parse_field("stature", text, "cm")
    assert err.value.field == "stature"


def test_fields_far_beyond_the_population_and_two_names_for_one_quantity_are_refused(session):
    with pytest.raises(FieldError, match="far outside the bodies") as err:
        session.read_fields({"stature": "240"}, "cm", "kg")
    assert err.value.field == "stature"
    with pytest.raises(InputError, match="calf"):
        session.read_fields({"calf": "38", "calf_girth": "39"}, "cm", "kg")
    with pytest.raises(InputError, match="at least one"):
        session.read_fields({"stature": "", "waist": ""}, "cm", "kg")


def test_a_fit_is_shown_target_by_target_and_moves_the_sliders(session):
    targets = session.read_fields({"stature": "172", "waist": "82"}, "cm", "kg")
    view = session.fit(targets)
    rows = {r[0]: r for r in view.rows}
    assert set(rows) == {"stature", "natural_waist_circumference"}
    for _, target, achieved, error, missed in view.rows:
        assert achieved - target == pytest.approx(error, abs=1e-6)
        assert abs(error) < 2e-3 and not missed
    assert view.predicted and all(sd > 0 for _, _, sd in view.predicted)
    # The sliders show the fitted body's own semantic parameters.
    assert session.parameters == pytest.approx(np.asarray(session.model.measure(session.vertices)), abs=1e-5)
    # Tapes taken by hand: each target may be off by the chosen error, and is not marked missed within it.
    by_hand = session.fit(targets, TAPE_ERRORS["by hand (5 mm)"])
    for _, _, _, error, missed in by_hand.rows:
        assert abs(error) < 5e-3 and not missed
    # Tapes that make no plausible body, taken as exact: the warnings suggest a tape error.
    odd = {"stature": 1.50, "waist": 1.40}
    exact = session.fit(odd)
    assert not exact.ok and "choose their Tape error" in exact.warnings[-1]
    assert not any("Tape error" in w for w in session.fit(odd, TAPE_ERRORS["by hand (5 mm)"]).warnings)
    session.reset()


def test_an_edit_is_local_and_the_colour_map_shows_where(session):
    session.reset()
    start = session.vertices
    lo, hi = session.ranges["calf_circumference"]
    # A slider's drag is one edit: the body before its first step stays the reference.
    session.set_parameter("calf_circumference", (lo + 3 * hi) / 4)
    session.set_parameter("calf_circumference", hi)  # +4 sd
    assert session.before is start
    colours = session.colours("last edit").astype(float)
    parts = np.asarray(session.model.template.vertex_parts)
    names = session.model.template.part_names
    redness = {n: (colours[parts == k, 0] - colours[parts == k, 2]).mean() for k, n in enumerate(names)}
    assert min(redness["calf_l"], redness["calf_r"]) > redness["head"] + 60  # moved: towards red
    assert redness["head"] < -100 and redness["hand_l"] < -100  # still: blue
    assert (session.colours("none") == session.colours("none")[0]).all()
    with pytest.raises(InputError, match="±4 sd"):
        session.set_parameter("calf_circumference", 5.0)
    session.reset()


@pytest.mark.parametrize("kind", ["obj", "ply", "glb"])
def test_every_download_is_a_mesh_of_the_shown_body(session, kind):
    session.set_pose("T-pose")
    name, data = session.download(kind)
    assert name == f"body.{kind}"
    loaded = trimesh.load(io.BytesIO(data), file_type=kind, force="mesh", process=False)
    n = session.model.template.n_vertices
    if kind != "glb":  # the GLB holds the rest body and its rig; the others the posed body
        assert loaded.vertices.shape == (n, 3)
        np.testing.assert_allclose(loaded.vertices, session.vertices, atol=1e-5)
    else:
        assert len(loaded.vertices) == n
    session.set_pose("A-pose")


def test_the_measurements_download_is_json_with_every_tape_measure(session):
    name, data = session.download("json")
    doc = json.loads(data)
    assert name == "measurements.json"
    assert set(doc["semantic_parameters"]) == set(session.names)
    assert 1.0 < doc["measurements"]["stature"] < 2.2


# -- the page in a real browser -------------------------------------------------------------


def _field(page, label):
    """The input of the row labelled ``label`` (viser's labels do not point at their inputs)."""
    return page.locator(".mantine-Flex-root").filter(has=page.get_by_text(label, exact=True)).locator("input").first


def test_the_page_fits_reshapes_draws_and_downloads_in_chromium(small_model, tmp_path):
    if CHROMIUM is None:
        pytest.skip(f"Chromium is not installed: {INSTALL}")
    sync_api = pytest.importorskip("playwright.sync_api", reason=f"Playwright is not installed: {INSTALL}")
    app = page_module.serve(small_model, port=8190)
    try:
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=CHROMIUM,
                args=[
                    "--no-sandbox",
                    "--disable-background-networking",
                    "--disable-component-update",
                    "--disable-sync",
                    "--no-first-run",
                    "--enable-unsafe-swiftshader",
                ],
            )
            page = browser.new_page(viewport={"width": 1400, "height": 900}, accept_downloads=True)
            page.goto(app.url)
            # Bad input gets a message next to its field, and the page goes on.
            _field(page, "Stature").fill("abc", timeout=60_000)
            time.sleep(0.3)
            page.get_by_role("button", name="Fit").click()
            page.get_by_text("is not a number").wait_for(timeout=20_000)
            # Four measurements (viser sends a field's edit with a short delay: type like a person).
            targets = {"Stature": 170.0, "Chest / bust": 95.0, "Natural waist": 80.0, "Hip": 98.0}
            for label, value in targets.items():
                _field(page, label).fill(f"{value:g}")
                time.sleep(0.3)
            page.get_by_role("button", name="Fit").click()
            page.get_by_text("Fitted every target").or_(page.get_by_text("Fitted, with warnings")).wait_for(
                timeout=300_000
            )
            table = page.locator("table").first.inner_text()
            rows = {line.split("\t")[0]: line.split("\t") for line in table.splitlines()[1:]}
            canon = {"Stature": "stature", "Chest / bust": "chest_circumference",
                     "Natural waist": "natural_waist_circumference", "Hip": "hip_circumference"}  # fmt: skip
            assert set(rows) == set(canon.values()), table
            for label, value in targets.items():
                _, target, achieved, _error, status = rows[canon[label]]
                assert float(target.split()[0]) == pytest.approx(value)
                assert float(achieved.split()[0]) == pytest.approx(value, abs=0.3), table
                assert status in ("ok", "missed")
            # The canvas drew the body: many pixels differ from the background.
            img = np.asarray(Image.open(io.BytesIO(page.locator("canvas").first.screenshot())).convert("RGB"))
            background = np.median(img.reshape(-1, 3), axis=0)
            drawn = (np.abs(img.astype(int) - background).sum(axis=-1) > 60).mean()
            assert drawn > 0.01, f"only {drawn:.2%} of the canvas differs from its background"
            # A slider moves the body on the server.
            session = app.pages[-1].session
            i = session.names.index("calf_circumference")
            before = float(session.parameters[i])
            page.get_by_role("tab", name="Reshape").click()
            slider = page.get_by_role("slider").nth(i)
            slider.focus()
            for _ in range(5):
                page.keyboard.press("ArrowRight")
                time.sleep(0.1)
            deadline = time.time() + 20
            while abs(float(session.parameters[i]) - before) < 1e-4 and time.time() < deadline:
                time.sleep(0.2)
            assert float(session.parameters[i]) > before + 1e-4
            # A download is a parseable mesh of the template's vertex count.
            page.get_by_role("tab", name="View").click()
            with page.expect_download(timeout=60_000) as download:
                page.get_by_role("button", name="Download OBJ").click()
            path = download.value.path()
            mesh = trimesh.load(path, file_type="obj", process=False)
            assert mesh.vertices.shape == (small_model.template.n_vertices, 3)
            if os.environ.get("SPRINGJAX_SCREENSHOT"):
                page.screenshot(path=os.environ["SPRINGJAX_SCREENSHOT"])
            browser.close()
    finally:
        app.stop()


def test_the_command_serves_the_page_until_stopped(small_model_file):
    proc = subprocess.Popen(
        [sys.executable, "-m", "springjax", "app", "--port", "8193", "--model", str(small_model_file)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        url, deadline = None, time.time() + 180
        while url is None and time.time() < deadline and proc.poll() is None:
            line = proc.stdout.readline()
            if "springjax app: open " in line:
                url = line.split("open ")[1].split()[0]
        assert url is not None, f"no address printed (exit code {proc.poll()})"
        with urllib.request.urlopen(url, timeout=30) as response:
            assert b"<html" in response.read().lower()
        proc.send_signal(signal.SIGINT)  # Ctrl-C stops it cleanly
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()


def test_the_command_refuses_a_bad_port():
    res = CliRunner().invoke(cli_app, ["app", "--port", "0"])
    assert res.exit_code == 1 and "--port" in res.output
