"""The command line, run as a user would."""

import json
import os
import subprocess
import sys

import numpy as np
import trimesh
from typer.testing import CliRunner

from springjax import store
from springjax.cli import app
from springjax.compile_cache import prune as _prune_compile_cache
from springjax.population import sample_population
from springjax.pose import example_pose, lbs
from springjax.scans import ScanSettings, simulate_scan, write_scan
from springjax.skeleton import skeleton_for

runner = CliRunner()


def test_help():
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0
    assert "info" in res.output and "template" in res.output


def test_info(template):
    res = runner.invoke(app, ["info"])
    assert res.exit_code == 0, res.output
    assert "13380 vertices" in res.output and "26756 triangles" in res.output
    assert "upper_torso" in res.output


def test_template_export_obj_and_ply(tmp_path, template):
    for suffix in (".obj", ".ply"):
        out = tmp_path / f"t{suffix}"
        res = runner.invoke(app, ["template", "--out", str(out)])
        assert res.exit_code == 0, res.output
        m = trimesh.load(out, process=False)
        assert m.vertices.shape == (13380, 3)
        np.testing.assert_allclose(m.vertices, template.vertices, atol=1e-5)
    ply = trimesh.load(tmp_path / "t.ply", process=False)
    assert len(np.unique(ply.visual.face_colors[:, :3], axis=0)) == 16


def test_template_bad_suffix(tmp_path):
    res = runner.invoke(app, ["template", "--out", str(tmp_path / "t.stl")])
    assert res.exit_code == 1
    assert "give a file ending in .obj or .ply" in res.output


def test_console_script_entry_point():
    res = subprocess.run([sys.executable, "-m", "springjax", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "template" in res.stdout


def test_the_quick_exit_keeps_what_a_normal_exit_does(tmp_path):
    # cli.main leaves with os._exit: it must still join non-daemon threads, run atexit handlers
    # (in that order), flush the output and pass the exit code on.
    code = f"""
import atexit, sys, threading, time
from pathlib import Path
from springjax.cli import main
out = Path({str(tmp_path)!r})
def late():
    time.sleep(0.3)
    (out / "thread").write_text("done")
threading.Thread(target=late).start()
atexit.register(lambda: (out / "atexit").write_text(str((out / "thread").exists())))
sys.argv = ["springjax", *sys.argv[1:]]
main()
"""
    res = subprocess.run([sys.executable, "-c", code, "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "template" in res.stdout
    assert (tmp_path / "thread").read_text() == "done" and (tmp_path / "atexit").read_text() == "True"
    res = subprocess.run([sys.executable, "-c", code, "nosuch"], capture_output=True, text=True)
    assert res.returncode == 2 and "No such command" in res.stderr


def test_the_fit_command_loads_no_heavy_module_it_does_not_use():
    # What `springjax fit` imports before it runs a stored solve: no optimistix or lineax (only a
    # solve that is traced needs them), no trimesh, matplotlib or libigl.
    code = (
        "import sys; import springjax.cli, springjax.fitting, springjax.model, springjax.meshfiles; "
        "print(sorted(m for m in ('optimistix', 'lineax', 'trimesh', 'matplotlib', 'igl') if m in sys.modules))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "[]"


def test_written_files_have_normal_permissions(tmp_path):
    umask = os.umask(0)
    os.umask(umask)
    out = store.atomic_write_bytes(tmp_path / "x.bin", b"abc")
    assert out.read_bytes() == b"abc"
    assert (out.stat().st_mode & 0o777) == (0o666 & ~umask)
    assert [p.name for p in tmp_path.iterdir()] == ["x.bin"]  # no temp file left behind


def test_dataset_and_scan_commands(tmp_path):
    data = tmp_path / "d.npz"
    res = runner.invoke(app, ["dataset", "build", "--n", "6", "--chunk", "3", "--out", str(data)])
    assert res.exit_code == 0, res.output
    assert "6 bodies" in res.output and data.is_file()
    res = runner.invoke(app, ["dataset", "info", str(data)])
    assert res.exit_code == 0 and '"n": 6' in res.output
    out = tmp_path / "s.ply"
    res = runner.invoke(app, ["scan", "simulate", "--dataset", str(data), "--index", "2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.is_file() and (tmp_path / "s.markers.json").is_file() and (tmp_path / "s.truth.npz").is_file()
    res = runner.invoke(app, ["scan", "simulate", "--dataset", str(data), "--index", "9", "--out", str(out)])
    assert res.exit_code == 1 and "out of range" in res.output
    res = runner.invoke(app, ["dataset", "info", str(tmp_path / "nope.npz")])
    assert res.exit_code == 1 and "no dataset file" in res.output


def test_measure_command(tmp_path, template):
    res = runner.invoke(app, ["template", "--out", str(tmp_path / "t.obj")])
    assert res.exit_code == 0
    res = runner.invoke(app, ["measure", str(tmp_path / "t.obj"), "--names", "stature", "--names", "waist", "--json"])
    assert res.exit_code == 0, res.output
    values = json.loads(res.output)["values"]
    assert abs(values["stature"] - 100 * template.stature) < 0.01
    res = runner.invoke(app, ["measure", str(tmp_path / "t.obj"), "--names", "statue"])
    assert res.exit_code == 1 and "Did you mean stature" in res.output
    # A posed body is measured, with one line that says so.
    sit = lbs(skeleton_for(template), template.vertices, example_pose("sit", template.part_names))
    trimesh.Trimesh(np.asarray(sit), template.faces, process=False).export(tmp_path / "sit.obj")
    res = runner.invoke(app, ["measure", str(tmp_path / "sit.obj"), "--names", "stature", "--json"])
    assert res.exit_code == 0, res.output
    assert [line for line in res.output.splitlines() if line.startswith("warning: ")] == [
        next(line for line in res.output.splitlines() if "the body is posed: its" in line and "thigh" in line)
    ]


def test_train_and_reshape_commands(tmp_path):
    data = tmp_path / "d.npz"
    assert runner.invoke(app, ["dataset", "build", "--n", "12", "--out", str(data)]).exit_code == 0
    model = tmp_path / "m.npz"
    res = runner.invoke(app, ["train", "--dataset", str(data), "--out", str(model), "--components", "5"])
    assert res.exit_code == 0, res.output
    out = tmp_path / "r.obj"
    args = ["reshape", "--model", str(model), "--set", "calf_circumference=+5cm", "--out", str(out)]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert out.is_file() and "calf_circumference" in res.output
    res = runner.invoke(app, ["reshape", "--model", str(model), "--set", "calf_circumference=5", "--out", str(out)])
    assert res.exit_code == 1 and "give a unit" in res.output


def test_fit_and_demo_commands(tmp_path, small_model_file):
    model = small_model_file
    out = tmp_path / "me.obj"
    res = runner.invoke(app, ["fit", "--model", str(model), "--stature", "172cm", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "stature" in res.output and out.is_file() and not out.with_suffix(".png").exists()
    res = runner.invoke(app, ["fit", "--model", str(model), "--stature", "172cm", "--png", "--out", str(out)])
    assert res.exit_code == 0 and out.with_suffix(".png").is_file(), res.output
    res = runner.invoke(app, ["fit", "--model", str(model), "--stature", "172", "--out", str(out)])
    assert res.exit_code == 1 and "needs a number with a unit" in res.output
    # Tapes taken by hand: a tolerance of their error, as a length.
    res = runner.invoke(
        app, ["fit", "--model", str(model), "--stature", "172cm", "--tolerance", "5mm", "--out", str(out)]
    )
    assert res.exit_code == 0 and "stature" in res.output, res.output
    for bad in ("5", "5kg", "2m"):
        res = runner.invoke(
            app, ["fit", "--model", str(model), "--stature", "172cm", "--tolerance", bad, "--out", str(out)]
        )
        assert res.exit_code == 1 and "--tolerance" in res.output, (bad, res.output)
    res = runner.invoke(app, ["demo", "--model", str(model), "--out", str(tmp_path / "demo")])
    assert res.exit_code == 0, res.output
    names = {p.name for p in (tmp_path / "demo").iterdir()}
    assert {"demo.png", "fitted_body.obj", "mean_body.obj", "fit_table.txt"} <= names


def test_register_command(tmp_path, small_model_file):
    model = small_model_file
    scans = tmp_path / "scans"
    scans.mkdir()
    body = np.asarray(sample_population(1, seed=99).vertices[0])
    write_scan(scans / "a.ply", simulate_scan(body, seed=1, settings=ScanSettings(n_points=30_000)))
    out = tmp_path / "a.obj"
    res = runner.invoke(app, ["register", str(scans / "a.ply"), "--model", str(model), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "of the vertices on data" in res.output and len(trimesh.load(out, process=False).vertices) == 13380
    assert "--write both" in res.output  # the posed body is written: how to get one to measure
    res = runner.invoke(app, ["register", str(scans), "--model", str(model), "--out", str(tmp_path / "many")])
    assert res.exit_code == 0, res.output
    assert "1 meshes" in res.output and (tmp_path / "many" / "a.registration.json").is_file()
    res = runner.invoke(app, ["register", str(tmp_path / "none.ply"), "--no-model", "--out", str(out)])
    assert res.exit_code == 1 and "no scan file" in res.output


def test_compile_cache_is_trimmed_oldest_first(tmp_path):
    for i in range(5):  # five 1000-byte programs, used one after the other
        path = tmp_path / f"prog{i}"
        path.write_bytes(b"x" * 1000)
        os.utime(path, (1_000_000 + i, 1_000_000 + i))
    deleted = _prune_compile_cache(tmp_path, 2500)
    assert sorted(p.name for p in deleted) == ["prog0", "prog1", "prog2"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["prog3", "prog4"]
    assert _prune_compile_cache(tmp_path, 2500) == []  # already within the budget
    assert _prune_compile_cache(tmp_path / "missing", 2500) == []


def test_user_errors_are_one_line_not_a_traceback(tmp_path, template):
    # Data that cannot be found (an AssetError from deep inside), in a fresh process.
    body = tmp_path / "body.obj"
    template.to_trimesh().export(body)
    env = {**os.environ, "SPRINGJAX_DATA": str(tmp_path / "nope")}
    proc = subprocess.run(
        [sys.executable, "-m", "springjax", "measure", str(body)], env=env, capture_output=True, text=True
    )
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()] and "SPRINGJAX_DATA" in proc.stderr
    # An unknown name: one line; --debug shows where it came from.
    res = runner.invoke(app, ["measure", str(body), "--names", "statue"])
    assert res.exit_code == 1 and "Did you mean stature" in res.output and "--debug shows where" in res.output
    res = runner.invoke(app, ["--debug", "measure", str(body), "--names", "statue"])
    assert res.exit_code == 1 and isinstance(res.exception, ValueError)
    # A file that holds several meshes is not a body.
    scene = tmp_path / "two.glb"
    trimesh.Scene([trimesh.creation.box(), trimesh.creation.icosphere()]).export(scene)
    res = runner.invoke(app, ["measure", str(scene)])
    assert res.exit_code == 1 and "holds a Scene, not one body mesh" in res.output


def test_fit_table_register_workers_and_chunked_datasets_check_their_options(tmp_path):
    people = tmp_path / "people.csv"
    people.write_text("stature [cm]\n178\n")
    cases = [
        (["fit-table", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "o.parquet")], "no table at"),
        (
            ["fit-table", str(people), "--out", str(tmp_path / "o.xlsx")],
            "give a file ending in .parquet or .pq or .csv",
        ),
        (["fit-table", str(people), "--out", str(tmp_path / "o.csv"), "--chunk", "0"], "--chunk"),
        (["register", str(people), "--out", str(tmp_path / "o.obj"), "--workers", "2"], "for a folder of scans"),
        (["dataset", "build", "--out", str(people), "--n", "10"], "is a file: give a .npz file, or a folder"),
    ]
    for args, message in cases:
        res = runner.invoke(app, args)
        assert res.exit_code == 1 and message in res.output, (args, res.output)


def test_dataset_build_and_info_of_a_chunked_folder(tmp_path):
    folder = tmp_path / "bodies"
    res = runner.invoke(app, ["dataset", "build", "--out", str(folder), "--n", "12", "--chunk", "5"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in folder.iterdir()) == [
        "chunk-0000000.npz", "chunk-0000005.npz", "chunk-0000010.npz", "dataset.json", "manifest.json",
    ]  # fmt: skip
    res = runner.invoke(app, ["dataset", "info", str(folder)])
    assert res.exit_code == 0 and '"format": "springjax-chunked-dataset"' in res.output, res.output
    assert "bodies, stature" in res.output
