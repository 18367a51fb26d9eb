"""The notebooks: stored without outputs, paired with their plain-Python copies, and
executed top to bottom (with a small model, so the run stays short)."""

from pathlib import Path

import pytest

from springjax.model import default_model_name

nbformat = pytest.importorskip("nbformat")
jupytext = pytest.importorskip("jupytext")

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))
SMALL_MODEL_BODIES = "40"


def test_there_are_three_notebooks():
    assert [p.stem for p in NOTEBOOKS] == ["01_explore", "02_paper_experiments", "03_fit_to_measurements"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_stored_without_outputs_and_in_sync_with_the_python_copy(path):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{path.name} has committed outputs"
    py = jupytext.read(path.with_suffix(".py"))
    assert [(c.cell_type, c.source) for c in py.cells] == [(c.cell_type, c.source) for c in nb.cells], (
        f"{path.name} and {path.with_suffix('.py').name} differ: run jupytext --sync {path}"
    )


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_top_to_bottom(path, tmp_path, monkeypatch, own_cache):
    from nbclient import NotebookClient  # noqa: PLC0415 (optional: the [notebooks] extra)

    monkeypatch.setenv("SPRINGJAX_NOTEBOOK_BODIES", SMALL_MODEL_BODIES)
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel draws inline, as in Jupyter
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError (with the traceback) if any cell fails
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    html = "".join(
        str(o.get("data", {}).get("text/html", "")) for c in nb.cells if c.cell_type == "code" for o in c.outputs
    )
    if path.stem == "01_explore":
        assert (tmp_path / "my_body.obj").is_file() and "wrote" in text
    if path.stem == "02_paper_experiments":
        images = sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)
        assert images >= 8  # leakage, six figure rows, small vs large
    else:
        assert "plotly" in html.lower()  # the 3D view was rendered into the output
    # The kernel ran with this test's cache and built the small default model there, not the
    # 3,000-body one (it inherits the environment, so the setting reached it).
    built = sorted(p.name for p in own_cache.glob("model-default-*.npz"))
    assert built == [default_model_name(int(SMALL_MODEL_BODIES), 0)], built
