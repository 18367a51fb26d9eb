"""springjax.tables: a table of people fitted row by row, bad rows reported, runs resumable."""

import numpy as np
import pyarrow as pa
import pyarrow.csv as pcsv
import pyarrow.parquet as pq
import pytest

from springjax import fit_table, measure
from springjax.errors import InputError
from springjax.fitting import fit_measurements
from springjax.population import sample_population
from springjax.tables import output_columns, read_people

# The target sets and prediction of tests/test_fitting.py, so the suite compiles them once.
OPTIONS = {"uncertainty_for": ("inseam",)}


@pytest.fixture(scope="module")
def people_csv(tmp_path_factory):
    """20 people measured on population bodies, in cm: 12 give stature and chest, 7 stature
    alone, and row 5 has a cell that is not a number."""
    bodies = sample_population(20, seed=321)
    m = measure(bodies.vertices, ["stature", "chest_circumference"])
    stature = [f"{100 * v:.1f}" for v in m["stature"]]
    chest = [f"{100 * v:.1f}" if i < 12 else "" for i, v in enumerate(m["chest_circumference"])]
    chest[5] = "about 90"
    path = tmp_path_factory.mktemp("people") / "people.csv"
    pcsv.write_csv(
        pa.table({"id": [f"p{i:02d}" for i in range(20)], "stature [cm]": stature, "chest (cm)": chest}), path
    )
    return path


def test_a_table_is_fitted_row_by_row_and_a_bad_row_is_reported(small_model, people_csv, tmp_path):
    out = fit_table(small_model, people_csv, tmp_path / "fits.parquet", options=OPTIONS, meshes=tmp_path / "meshes")
    fits = pq.read_table(out)
    assert fits.column_names == [
        "id",
        *output_columns(small_model, ("stature", "chest_circumference"), OPTIONS),
        "mesh",
    ]
    rows = fits.to_pylist()
    assert [r["id"] for r in rows] == [f"p{i:02d}" for i in range(20)] and [r["row"] for r in rows] == list(range(20))
    bad = rows[5]
    assert bad["error"] == "chest (cm): 'about 90' is not a number" and not bad["success"] and bad["mesh"] == ""
    assert np.isnan(bad["stature"]) and np.isnan(bad["prior_distance"])
    good = [r for i, r in enumerate(rows) if i != 5]
    assert all(r["error"] == "" and r["success"] and r["missed"] == "" for r in good)
    for i, r in enumerate(rows):
        if i == 5:
            continue
        assert abs(r["stature.residual"]) < 1e-3 and abs(r["stature"] - r["stature.target"]) < 1e-3
        if i < 12:  # chest given: achieved
            assert abs(r["chest_circumference.residual"]) < 1e-3
        else:  # chest not given: neither target nor residual, and not predicted (not in the set)
            assert np.isnan(r["chest_circumference.target"]) and np.isnan(r["chest_circumference.residual"])
            assert np.isnan(r["chest_circumference"]) and "chest_circumference.sd" not in r
        assert r["inside_leg_length.sd"] > 0 and 0.5 < r["inside_leg_length"] < 1.1
    # The same as fitting the person alone, with the same settings.
    alone = fit_measurements(
        small_model, {"stature": rows[0]["stature.target"], "chest": rows[0]["chest_circumference.target"]}, **OPTIONS
    )
    np.testing.assert_allclose(rows[0]["inside_leg_length"], float(alone.predicted["inseam"]), atol=1e-5)
    # One mesh per fitted person, named by id; the parts folder is gone.
    assert sorted(p.name for p in (tmp_path / "meshes").iterdir()) == [f"p{i:02d}.obj" for i in range(20) if i != 5]
    assert not (tmp_path / "fits.parquet.parts").exists()


def test_an_interrupted_run_resumes_with_the_chunks_left(small_model, people_csv, tmp_path):
    out = tmp_path / "fits.csv"

    def stop_after_one_chunk(done, n):
        if done >= 8:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit_table(small_model, people_csv, out, options=OPTIONS, chunk=8, on_progress=stop_after_one_chunk)
    assert not out.exists() and len(list((tmp_path / "fits.csv.parts").glob("part-*.parquet"))) == 1
    seen = []
    fit_table(small_model, people_csv, out, options=OPTIONS, chunk=8, on_progress=lambda d, n: seen.append((d, n)))
    assert seen == [(8, 20), (16, 20), (20, 20)]  # the first chunk was kept
    whole = pcsv.read_csv(out)
    assert whole.num_rows == 20 and whole.column("row").to_pylist() == list(range(20))
    # A changed table is a new job: its parts start over.
    with pytest.raises(KeyboardInterrupt):
        fit_table(small_model, people_csv, out, options=OPTIONS, chunk=8, on_progress=stop_after_one_chunk)
    other = tmp_path / "other.csv"
    other.write_text(people_csv.read_text().replace("p00", "q00"))
    # (the parts of fits.csv belong to fits.csv: another output has its own)
    seen.clear()
    fit_table(small_model, other, out, options=OPTIONS, chunk=8, on_progress=lambda d, n: seen.append(d))
    assert seen[0] == 0 and pcsv.read_csv(out).column("id").to_pylist()[0] == "q00"


def test_columns_units_and_cells_are_read_as_a_tailor_writes_them():
    table = pa.table(
        {
            "ID": ["a", "b", "c", "d"],
            "stature_cm": [178.0, 165.0, None, 280.0],
            "Waist (in)": ["34", "", "32in", "-"],
            "weight [lb]": [180.0, None, None, None],
        }
    )
    p = read_people(table, keep=["ID"])
    assert p.names == ("stature", "natural_waist_circumference", "weight")
    np.testing.assert_allclose(p.values[0], [1.78, 34 * 0.0254, 180 * 0.45359237])
    np.testing.assert_allclose(p.values[2, 1], 32 * 0.0254)  # the cell's own unit
    assert p.errors[:3] == ["", "", ""]
    assert p.errors[3] == "stature_cm = 280 cm is outside the plausible range [2, 260] cm."
    assert p.kept.column_names == ["ID"]
    # lengths with no unit in the header take units=
    np.testing.assert_allclose(read_people(pa.table({"stature": [178.0]}), units="cm").values, [[1.78]])


@pytest.mark.parametrize(
    ("table", "kwargs", "match"),
    [
        ({"stature": [178.0, 181.0]}, {}, r"column 'stature' looks like it is in cm or mm \(median 179.5\)"),
        ({"stature": [1.7], "email": ["x@y"]}, {}, r"columns \['email'\] are not measurements.*keep"),
        (
            {"calf": [0.4], "calf_girth": [0.4]},
            {},
            "columns 'calf' and 'calf_girth' are names of one measurement, calf_circumference",
        ),
        ({"stature [furlong]": [1.7]}, {}, "got 'furlong'"),
        ({"stature": [1.7]}, {"units": "feet"}, "units must be one of"),
        ({"stature": [1.7]}, {"keep": ["id"]}, "keep names columns the table does not have"),
        ({"id": ["a"]}, {}, "no measurement columns"),
    ],
)
def test_a_table_that_cannot_be_read_as_measurements_is_refused(table, kwargs, match):
    with pytest.raises(InputError, match=match):
        read_people(pa.table(table), **kwargs)


def test_files_that_are_not_tables_are_refused(small_model, tmp_path):
    with pytest.raises(InputError, match="no table at"):
        fit_table(small_model, tmp_path / "missing.csv", tmp_path / "out.parquet")
    (tmp_path / "people.xlsx").write_text("x")
    with pytest.raises(InputError, match=r"must be \.csv or \.parquet"):
        fit_table(small_model, tmp_path / "people.xlsx", tmp_path / "out.parquet")
    (tmp_path / "people.csv").write_text("stature\n1.7\n")
    with pytest.raises(InputError, match="out must end in"):
        fit_table(small_model, tmp_path / "people.csv", tmp_path / "out.xlsx")
    (tmp_path / "empty.csv").write_text("stature\n")
    with pytest.raises(InputError, match="has no rows"):
        fit_table(small_model, tmp_path / "empty.csv", tmp_path / "out.parquet")
    (tmp_path / "clash.csv").write_text("stature,error\n1.7,x\n")
    with pytest.raises(InputError, match=r"kept columns \['error'\] have the names of output columns"):
        fit_table(small_model, tmp_path / "clash.csv", tmp_path / "out.parquet", keep=["error"])
