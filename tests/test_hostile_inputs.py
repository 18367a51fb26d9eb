# ruff: noqa: E501 - the table reads best as one row per line
"""Hostile and careless inputs across the public API and the command line, as a table.

Each row is an input a user or a bad file could supply, with its expected outcome: a clear
error of a named type whose message names the argument (a regex), or a correct result, or an
honest failure flag. The fixtures are small (the run's 50-body model, one population body, a
sparse simulated scan), so the whole table runs in well under a minute after the fits compile.

The test suite runs with jaxtyping's import hook, which type-checks springjax's annotated
signatures before the function body runs: there a wrong type is rejected as a
``TypeCheckError`` naming the parameter, before springjax's own check (which a user without
the hook gets) can run. A row whose argument is rejected that way names the parameter
(``Raises(arg=...)``) and the test checks that the rejection names it.
"""

import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from jaxtyping import TypeCheckError
from typer.testing import CliRunner

import springjax as sj
from springjax.cli import app
from springjax.errors import DatasetError, InputError, ModelError
from springjax.model import MODEL_FORMAT_VERSION
from springjax.store import npz_bytes, read_npz

runner = CliRunner()


@dataclass(frozen=True)
class Raises:
    """The call raises ``kind`` with a message matching ``pattern`` (case-insensitive)."""

    kind: type[BaseException]
    pattern: str
    arg: str = ""  # the parameter an annotation check may reject first (see the module docstring)


@dataclass(frozen=True)
class Gives:
    """The call returns a value for which ``check`` is true; ``what`` says what that means."""

    check: Callable[[Any], bool]
    what: str


@dataclass(frozen=True)
class Exits:
    """A CLI command exits with code 1 and one line matching ``pattern``, no traceback."""

    pattern: str


class World:
    """What the rows are applied to, built once per module (see the fixture)."""

    def __init__(self, template, model, model_file: Path, folder: Path):
        self.t = template
        self.model = model
        self.model_file = model_file
        self.dir = folder
        self.body = np.asarray(sj.sample_population(1, seed=3).vertices[0], np.float64)
        self.scan = sj.simulate_scan(self.body, seed=1, settings=sj.ScanSettings(n_points=3000, markers=True))
        self.points = np.asarray(self.scan.points, np.float64)
        self.dataset = sj.save_dataset(folder / "d.npz", sj.sample_population(3, seed=0))
        self.body_obj = folder / "body.obj"
        trimesh.Trimesh(self.body, template.faces, process=False).export(self.body_obj)

    def zup(self):
        return self.body[:, [0, 2, 1]] * np.array([1.0, -1.0, 1.0])  # (x, y, z) -> (x, -z, y): Z-up, a proper rotation

    def edited(self, path: Path, *, meta=None, arrays=None) -> Path:
        """A copy of an .npz file with its meta or arrays edited and its recorded hash kept."""
        members = read_npz(path)
        m = json.loads(str(members.pop("meta")))
        if meta:
            meta(m)
        if arrays:
            arrays(members)
        out = self.dir / f"edited-{len(list(self.dir.iterdir()))}.npz"
        out.write_bytes(npz_bytes({"meta": np.array(json.dumps(m)), **members}))
        return out

    def scan_file(self, name: str, *, markers=None, truth: bytes | None = None, faces=None) -> Path:
        """A scan file in its own folder, with a hostile sidecar or face list where asked."""
        folder = self.dir / name
        folder.mkdir()
        path = folder / "s.ply"
        if faces is None:
            sj.write_scan(path, self.scan)
        else:  # by hand: trimesh will not write faces that name missing vertices
            head = f"ply\nformat ascii 1.0\nelement vertex {len(self.points)}\nproperty float x\nproperty float y\n"
            head += f"property float z\nelement face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
            rows = [" ".join(f"{x:.6f}" for x in p) for p in self.points] + [f"3 {a} {b} {c}" for a, b, c in faces]
            path.write_text(head + "\n".join(rows) + "\n")
        if markers is not None:
            (folder / "s.markers.json").write_text(json.dumps(markers))
        if truth is not None:
            (folder / "s.truth.npz").write_bytes(truth)
        return path

    def cli(self, *args: str):
        return runner.invoke(app, [str(a) for a in args])


def _rows() -> list[tuple[str, Callable[[World], Any], Raises | Gives | Exits]]:
    V = 13380
    fit = sj.fit_measurements
    reg = sj.register
    return [
        # ---- measure: bodies in correspondence, names, settings ----
        ("measure: names is a number", lambda w: sj.measure(w.body, 5), Raises(InputError, "names must be a name", arg="names")),
        ("measure: None", lambda w: sj.measure(None), Raises(InputError, r"vertices must have shape \(\.\.\., 13380, 3\)", arg="vertices")),
        ("measure: too few vertices", lambda w: sj.measure(w.body[:100]), Raises(InputError, "13380, 3")),
        ("measure: integer vertices", lambda w: sj.measure(w.body.astype(np.int64)), Raises(InputError, "not floating point", arg="vertices")),
        ("measure: float16 vertices", lambda w: sj.measure(w.body.astype(np.float16)), Raises(InputError, "float16.*float32")),
        ("measure: NaN", lambda w: sj.measure(np.where(np.arange(V)[:, None] == 7, np.nan, w.body)), Raises(InputError, "NaN")),
        ("measure: millimetres", lambda w: sj.measure(w.body * 1000), Raises(InputError, "millimetres")),
        ("measure: centimetres", lambda w: sj.measure(w.body * 100), Raises(InputError, "centimetres")),
        ("measure: Z-up body", lambda w: sj.measure(w.zup()), Raises(InputError, r"stands along \+z.*\[0, 2, 1\]")),
        ("measure: mirrored body", lambda w: sj.measure(w.body * [-1.0, 1.0, 1.0]), Raises(InputError, "mirrored")),
        ("measure: turned to face -z", lambda w: sj.measure(w.body * [-1.0, 1.0, -1.0]), Raises(InputError, "turned 180°")),
        ("measure: lying on its back", lambda w: sj.measure(w.body[:, [0, 2, 1]] * [1.0, -1.0, 1.0]), Raises(InputError, "stands along")),
        ("measure: upside down", lambda w: sj.measure(w.body * [-1.0, -1.0, 1.0]), Raises(InputError, r"stands along -y")),
        ("measure: second of a batch mirrored", lambda w: sj.measure(np.stack([w.body, w.body * [-1.0, 1.0, 1.0]])), Raises(InputError, r"\(body 1\) is mirrored")),
        ("measure: all zeros", lambda w: sj.measure(np.zeros((V, 3))), Raises(InputError, "collapsed")),
        ("measure: unknown name", lambda w: sj.measure(w.body, ["statue"]), Raises(ValueError, "unknown measurement 'statue'.*stature")),
        ("measure: density 1", lambda w: sj.measure(w.body, density=1), Raises(InputError, "density")),
        ("measure: density NaN", lambda w: sj.measure(w.body, density=float("nan")), Raises(InputError, "density")),
        ("measure: density a string", lambda w: sj.measure(w.body, density="1000"), Raises(InputError, "density", arg="density")),
        ("measure: on_undefined unknown", lambda w: sj.measure(w.body, on_undefined="loud"), Raises(InputError, "on_undefined")),
        ("measure: a body, as given", lambda w: float(sj.measure(w.body, "stature")["stature"]), Gives(lambda s: 1.4 < s < 2.1, "a stature in metres")),
        ("measure: float32", lambda w: float(sj.measure(w.body.astype(np.float32), "waist")["waist"]), Gives(lambda s: 0.5 < s < 1.4, "a waist in metres")),
        # ---- fit_measurements: the model, the targets, the settings ----
        ("fit: model None", lambda w: fit(None, {"stature": 1.7}), Raises(InputError, "model must be a SpringModel", arg="model")),
        ("fit: targets None", lambda w: fit(w.model, None), Raises(InputError, "no targets given", arg="targets")),
        ("fit: targets empty", lambda w: fit(w.model, {}), Raises(InputError, "no targets given")),
        ("fit: targets a list", lambda w: fit(w.model, ["stature"]), Raises(InputError, "targets must be a mapping", arg="targets")),
        ("fit: stature in cm", lambda w: fit(w.model, {"stature": 178}), Raises(InputError, "stature.*centimetres")),
        ("fit: weight in grams", lambda w: fit(w.model, {"weight": 72000}), Raises(InputError, "weight.*grams")),
        ("fit: target NaN", lambda w: fit(w.model, {"stature": float("nan")}), Raises(InputError, "stature is not a finite")),
        ("fit: target negative", lambda w: fit(w.model, {"stature": -1.7}), Raises(InputError, "stature must be positive")),
        ("fit: unknown target", lambda w: fit(w.model, {"statue": 1.7}), Raises(ValueError, "statue")),
        ("fit: one quantity twice", lambda w: fit(w.model, {"calf_circumference": 0.37, "calf_girth": 0.37}), Raises(ValueError, "calf")),
        ("fit: an empty batch", lambda w: fit(w.model, {"stature": np.array([])}), Raises(InputError, "empty arrays")),
        ("fit: ragged batch", lambda w: fit(w.model, {"stature": [1.6, 1.7], "waist": [0.8, 0.8, 0.8]}), Raises(InputError, "batch shape")),
        ("fit: prior_weight NaN", lambda w: fit(w.model, {"stature": 1.7}, prior_weight=float("nan")), Raises(InputError, "prior_weight")),
        ("fit: prior_weight Inf", lambda w: fit(w.model, {"stature": 1.7}, prior_weight=float("inf")), Raises(InputError, "prior_weight")),
        ("fit: prior_weight 0", lambda w: fit(w.model, {"stature": 1.7}, prior_weight=0), Raises(InputError, "prior_weight must be a finite number > 0")),
        ("fit: max_steps 0", lambda w: fit(w.model, {"stature": 1.7}, max_steps=0), Raises(InputError, "max_steps")),
        ("fit: max_steps 2.5", lambda w: fit(w.model, {"stature": 1.7}, max_steps=2.5), Raises(InputError, "max_steps must be an integer", arg="max_steps")),
        ("fit: n_residual -1", lambda w: fit(w.model, {"stature": 1.7}, n_residual=-1), Raises(InputError, "n_residual")),
        ("fit: n_residual True", lambda w: fit(w.model, {"stature": 1.7}, n_residual=True), Raises(InputError, "n_residual must be an integer")),
        ("fit: mapping misspelt", lambda w: fit(w.model, {"stature": 1.7}, mapping="locale"), Raises(InputError, "mapping must be one of")),
        ("fit: tolerance for a non-target", lambda w: fit(w.model, {"stature": 1.7}, tolerances={"waist": 0.01}), Raises(InputError, "not a target")),
        ("fit: tolerance 0", lambda w: fit(w.model, {"stature": 1.7}, tolerances={"stature": 0}), Raises(InputError, "tolerance of 'stature'")),
        ("fit: uncertainty_for a number", lambda w: fit(w.model, {"stature": 1.7}, uncertainty_for=5), Raises(InputError, "uncertainty_for", arg="uncertainty_for")),
        ("fit: uncertainty_for one alias", lambda w: sorted(fit(w.model, {"stature": 1.7}, uncertainty_for="waist").predicted), Gives(lambda k: k == ["natural_waist_circumference"], "one prediction, by its canonical name")),
        ("fit: a 2.5 m person", lambda w: fit(w.model, {"stature": 2.5}), Gives(lambda r: bool(r.implausible) and abs(float(r.achieved["stature"]) - 2.5) < 0.01, "met, and flagged implausible")),
        ("fit: a 1.0 m person", lambda w: fit(w.model, {"stature": 1.0}), Gives(lambda r: bool(r.implausible), "flagged implausible")),
        ("fit: an ordinary person", lambda w: fit(w.model, {"stature": 1.70}), Gives(lambda r: not bool(r.implausible) and bool(r.success), "converged, plausible")),
        ("fit: stopped after one step", lambda w: fit(w.model, {"stature": 1.85}, max_steps=1), Gives(lambda r: not bool(r.success) and "did not converge" in r.message, "reports that it was stopped")),
        # ---- register: the scan, the template, the options ----
        ("register: scan None", lambda w: reg(w.t, None), Raises(InputError, "scan must be a Scan")),
        ("register: missing file", lambda w: reg(w.t, w.dir / "nope.ply"), Raises(ValueError, "no scan file")),
        ("register: template a string", lambda w: reg("template", w.points), Raises(InputError, "template must be a Template", arg="template")),
        ("register: model a string", lambda w: reg(w.t, w.points, model="default"), Raises(InputError, "model must be a SpringModel", arg="model")),
        ("register: settings a dict", lambda w: reg(w.t, w.points, settings={"stiffness": (1.0,)}), Raises(InputError, "settings must be a RegistrationSettings", arg="settings")),
        ("register: 100 points", lambda w: reg(w.t, w.points[:100]), Raises(ValueError, "at least 2,000")),
        ("register: (P, 2) points", lambda w: reg(w.t, w.points[:, :2]), Raises(ValueError, r"\(P, 3\)")),
        ("register: millimetre points", lambda w: reg(w.t, w.points * 1000), Raises(ValueError, "millimetres.*units='mm'")),
        ("register: NaN points", lambda w: reg(w.t, np.vstack([w.points, [[np.nan] * 3]])), Raises(ValueError, "NaN")),
        ("register: markers a list", lambda w: reg(w.t, w.points, markers=[[0, 0, 0]]), Raises(InputError, "markers must be a mapping", arg="markers")),
        ("register: unknown marker", lambda w: reg(w.t, w.points, markers={"nose": [0, 0, 0]}), Raises(ValueError, "unknown marker 'nose'")),
        ("register: marker of 2 coordinates", lambda w: reg(w.t, w.points, markers={"crotch": [0, 0]}), Raises(ValueError, "marker 'crotch' must be 3")),
        ("register: fit_pose a string", lambda w: reg(w.t, w.points, fit_pose="yes"), Raises(InputError, "fit_pose", arg="fit_pose")),
        ("register: units furlong", lambda w: reg(w.t, w.points, units="furlong"), Raises(ValueError, "units must be one of")),
        ("register: normals of another shape", lambda w: reg(w.t, w.points, normals=np.zeros((5, 3))), Raises(ValueError, "normals must have the points' shape")),
        ("register: a trimesh Scene", lambda w: reg(w.t, trimesh.Scene()), Raises(ValueError, "Scene")),
        ("register: a sparse scan with markers", lambda w: reg(w.t, w.scan, model=w.model), Gives(lambda r: bool(r.success), "an accurate result is a success")),
        # ---- scan files: sidecars and faces ----
        ("read_scan: markers.json holds a list", lambda w: sj.read_scan(w.scan_file("list", markers=[1, 2, 3])), Raises(ValueError, "markers.json holds a list")),
        ("read_scan: a marker of 2 numbers", lambda w: sj.read_scan(w.scan_file("short", markers={"markers": {"crotch": [0, 1]}})), Raises(ValueError, "marker 'crotch' must be 3 numbers")),
        ("read_scan: an empty truth.npz", lambda w: sj.read_scan(w.scan_file("empty", truth=b"")), Raises(ValueError, "truth.npz is not a readable")),
        ("read_scan: a truncated truth.npz", lambda w: sj.read_scan(w.scan_file("cut", truth=npz_bytes({"x": np.arange(100)})[:50])), Raises(ValueError, "truth.npz is not a readable")),
        ("read_scan: a face past the vertices", lambda w: sj.read_scan(w.scan_file("faces", faces=np.array([[0, 1, 2], [3, 4, 5000]]))), Raises(ValueError, "faces that name vertex 5000")),
        ("read_scan: p.obj beside p.ply", lambda w: _obj_beside_ply(w).markers, Gives(lambda m: m == {}, "p.obj does not read p.ply's markers")),
        ("write_scan: an .obj path", lambda w: sj.write_scan(w.dir / "s.obj", w.scan), Raises(ValueError, "as .ply")),
        # ---- simulate_scan ----
        ("simulate_scan: integer vertices", lambda w: sj.simulate_scan(w.body.astype(np.int64)), Raises(InputError, "not floating point", arg="vertices")),
        ("simulate_scan: seed -1", lambda w: sj.simulate_scan(w.body, seed=-1), Raises(InputError, "seed must be an integer >= 0")),
        ("simulate_scan: a Z-up body", lambda w: sj.simulate_scan(w.zup()), Raises(InputError, "stands along")),
        ("simulate_scan: settings a string", lambda w: sj.simulate_scan(w.body, settings="mesh"), Raises(InputError, "settings must be a ScanSettings", arg="settings")),
        ("simulate_scan: a batch of two", lambda w: sj.simulate_scan(np.stack([w.body, w.body])), Raises(InputError, r"one body \(V, 3\)", arg="vertices")),
        # ---- the model, the deformation layer, the population and the settings ----
        ("reshape: a change in cm", lambda w: w.model.reshape(None, {"calf": 5}), Raises(InputError, "change of 'calf' is 5 m")),
        ("reshape: a change in mm", lambda w: w.model.reshape(None, {"calf": 50}), Raises(InputError, "millimetres")),
        ("reshape: a NaN change", lambda w: w.model.reshape(None, {"calf": float("nan")}), Raises(InputError, "finite number in metres")),
        ("reshape: not a parameter", lambda w: w.model.reshape(None, {"stature": 0.05}), Raises(ValueError, "not one of this model's semantic parameters")),
        ("reshape: an alias", lambda w: np.asarray(w.model.reshape(None, {"calf": 0.02})).shape, Gives(lambda s: s == (13380, 3), "a body")),
        ("generate: NaN parameters", lambda w: w.model.generate(np.full(23, np.nan)), Raises(InputError, "parameters contain NaN")),
        ("generate: 5 parameters", lambda w: w.model.generate(np.zeros(5)), Raises(ValueError, "must end in 23 values")),
        ("generate: mapping misspelt", lambda w: w.model.generate(w.model.mean_parameters, mapping="pca"), Raises(InputError, "mapping must be one of")),
        ("train: Z-up bodies", lambda w: sj.SpringModel.train(np.repeat(w.zup()[None], 12, axis=0)), Raises(InputError, r"\(body 0\) stands along \+z")),
        ("train: 5 bodies", lambda w: sj.SpringModel.train(np.repeat(w.body[None], 5, axis=0)), Raises(ValueError, "at least 10 bodies")),
        ("Measurer: unknown name", lambda w: sj.Measurer(w.t, ["statue"]), Raises(InputError, "Did you mean stature")),
        ("Fitter: a solver that is not one", lambda w: sj.Fitter(w.model, ["stature"], solver=lambda r, y: y), Raises(InputError, "solver must be an optimistix least-squares solver", arg="solver")),
        ("Measurer: names where the template goes", lambda w: sj.Measurer(["stature"]), Raises(InputError, "first argument is the template, not list", arg="template")),
        ("Fitter: called with other targets", lambda w: sj.Fitter(w.model, ["stature"])({"waist": 0.8}), Raises(InputError, "this Fitter fits")),
        ("deformation_matrices: 5 vertices", lambda w: sj.deformation_matrices(w.t, w.body[:5]), Raises(ValueError, "13380, 3")),
        ("reconstruct: NaN matrices", lambda w: sj.reconstruct(w.t, np.full((w.t.n_faces, 3, 3), np.nan)), Raises(ValueError, "NaN")),
        ("sample_population: n 2.5", lambda w: sj.sample_population(2.5), Raises(ValueError, "n must be a positive integer", arg="n")),
        ("sample_standing_poses: n -1", lambda w: sj.sample_standing_poses(-1), Raises(ValueError, "n must be >= 1")),
        ("sample_standing_poses: unknown angle", lambda w: sj.sample_standing_poses(2, ranges={"tail": (0.0, 5.0)}), Raises(ValueError, "unknown angle 'tail'")),
        ("build_dataset: chunk 0", lambda w: sj.build_dataset(w.dir / "b.npz", 3, chunk=0), Raises(ValueError, "chunk must be positive")),
        ("register_many: no folder", lambda w: sj.register_many(w.t, w.dir / "nope", w.dir / "out"), Raises(ValueError, "not a folder of scans")),
        ("register_many: write misspelt", lambda w: sj.register_many(w.t, [w.dir / "a.ply"], w.dir / "out", write="all"), Raises(ValueError, "write must be")),
        ("RegistrationSettings: NaN stiffness", lambda w: sj.RegistrationSettings(stiffness=(float("nan"),)), Raises(InputError, "stiffness value must be a finite number")),
        ("RegistrationSettings: neighbours 0", lambda w: sj.RegistrationSettings(neighbours=0), Raises(InputError, "neighbours must be an integer >= 1")),
        ("ScanSettings: kind misspelt", lambda w: sj.ScanSettings(kind="cloud"), Raises(ValueError, "kind must be")),
        ("SamplerSettings: sex misspelt", lambda w: sj.SamplerSettings(sex="other"), Raises(ValueError, "sex must be")),
        # ---- model and dataset files ----
        ("model: parameter names reordered", lambda w: sj.SpringModel.load(w.edited(w.model_file, meta=lambda m: m["parameter_names"].reverse())), Raises(ModelError, "does not match its recorded hash")),
        ("model: version stored as a string", lambda w: sj.SpringModel.load(w.edited(w.model_file, meta=lambda m: m.update(version=str(m["version"])))), Raises(ModelError, rf"version '{MODEL_FORMAT_VERSION}'; this springjax reads .* version {MODEL_FORMAT_VERSION}")),
        ("model: meta without n_vertices", lambda w: sj.SpringModel.load(w.edited(w.model_file, meta=lambda m: m.pop("n_vertices"))), Raises(ModelError, r"lacks \['n_vertices'\]")),
        ("model: meta a list", lambda w: sj.SpringModel.load(w.edited(w.model_file, meta=lambda m: m.clear())), Raises(ModelError, "springjax-model")),
        ("model: an array edited", lambda w: sj.SpringModel.load(w.edited(w.model_file, arrays=lambda a: a.update(pca_std=a["pca_std"] * 2))), Raises(ModelError, "hash")),
        ("dataset: a member other than vertices edited", lambda w: sj.load_dataset(w.edited(w.dataset, arrays=lambda a: a.update(age_years=a["age_years"] + 1))), Raises(DatasetError, "hash")),
        ("dataset: meta without seed", lambda w: sj.load_dataset(w.edited(w.dataset, meta=lambda m: m.pop("seed"))), Raises(DatasetError, r"lacks \['seed'\]")),
        ("dataset: missing file", lambda w: sj.load_dataset(w.dir / "nope.npz"), Raises(DatasetError, "springjax dataset build")),
        ("population: seed -1", lambda w: sj.sample_population(2, seed=-1), Raises(ValueError, "seed")),
        # ---- the command line: one line, exit code 1, the option named ----
        ("cli: --stature in kg", lambda w: w.cli("fit", "--model", w.model_file, "--stature", "1.8kg", "--out", w.dir / "f.obj"), Exits("--stature is in metres")),
        ("cli: --stature without a unit", lambda w: w.cli("fit", "--model", w.model_file, "--stature", "178", "--out", w.dir / "f.obj"), Exits("--stature needs a number with a unit")),
        ("cli: fit --out .txt, before the fit", lambda w: w.cli("fit", "--model", w.model_file, "--stature", "178cm", "--out", w.dir / "f.txt"), Exits("--out .*f.txt: give a file ending in .obj or .ply")),
        ("cli: --seed -1", lambda w: w.cli("dataset", "build", "--n", "2", "--seed", "-1", "--out", w.dir / "x.npz"), Exits("--seed must be an integer >= 0")),
        ("cli: --asymmetry nan", lambda w: w.cli("dataset", "build", "--n", "2", "--asymmetry", "nan", "--out", w.dir / "x.npz"), Exits("--asymmetry must be a finite number")),
        ("cli: measure a Z-up body", lambda w: w.cli("measure", _zup_obj(w)), Exits("stands along \\+z")),
        ("cli: measure a missing file", lambda w: w.cli("measure", w.dir / "nope.obj"), Exits("nope.obj")),
        ("cli: register a missing scan", lambda w: w.cli("register", w.dir / "nope.ply", "--out", w.dir / "r.obj"), Exits("no scan file or folder")),
        ("cli: reshape --mapping misspelt", lambda w: w.cli("reshape", "--model", w.model_file, "--set", "calf=+1cm", "--mapping", "locale", "--out", w.dir / "r.obj"), Exits("--mapping must be local or global")),
        ("cli: train --components 0", lambda w: w.cli("train", "--dataset", w.dataset, "--components", "0", "--out", w.dir / "m.npz"), Exits("--components must be an integer >= 1")),
        ("cli: a damaged model file", lambda w: w.cli("fit", "--model", w.dataset, "--stature", "178cm", "--out", w.dir / "f.obj"), Exits("springjax-model")),
    ]  # fmt: skip


def _obj_beside_ply(w: World):
    path = w.scan_file("pair")
    obj = path.with_suffix(".obj")
    trimesh.Trimesh(w.body, w.t.faces, process=False).export(obj)
    return sj.read_scan(obj)


def _zup_obj(w: World) -> Path:
    path = w.dir / "zup.obj"
    trimesh.Trimesh(w.zup(), w.t.faces, process=False).export(path)
    return path


ROWS = _rows()


@pytest.fixture(scope="module")
def world(template, small_model, small_model_file, tmp_path_factory):
    return World(template, small_model, small_model_file, tmp_path_factory.mktemp("hostile"))


def test_the_table_is_large_and_its_names_distinct():
    names = [r[0] for r in ROWS]
    assert len(names) >= 60
    assert len(set(names)) == len(names)


@pytest.mark.parametrize(("call", "expected"), [r[1:] for r in ROWS], ids=[r[0] for r in ROWS])
def test_hostile_input(world, call, expected):
    if isinstance(expected, Raises):
        try:
            call(world)
        except TypeCheckError as err:  # the annotations' check, under the test suite's hook
            assert expected.arg and f"parameter '{expected.arg}'" in str(err), err
        except expected.kind as err:
            assert re.search(expected.pattern, str(err), re.IGNORECASE | re.DOTALL), err
        else:
            pytest.fail(f"no {expected.kind.__name__} was raised")
    elif isinstance(expected, Gives):
        value = call(world)
        assert expected.check(value), f"expected {expected.what}, got {value!r}"
    else:
        res = call(world)
        assert res.exit_code == 1, res.output
        assert "Traceback" not in res.output
        assert re.search(expected.pattern, res.output), res.output
