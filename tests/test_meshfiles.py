"""write_mesh against an independent reader (trimesh) and its input checks."""

import numpy as np
import pytest
import trimesh

from springjax.meshfiles import write_mesh


def _tetra():
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) * 0.123456789
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, f


@pytest.mark.parametrize("suffix", [".obj", ".ply"])
def test_a_written_mesh_reads_back_the_same(tmp_path, suffix):
    v, f = _tetra()
    m = trimesh.load(write_mesh(tmp_path / f"t{suffix}", v, f), process=False, force="mesh")
    np.testing.assert_allclose(m.vertices, v, atol=1e-8 if suffix == ".obj" else 0)
    np.testing.assert_array_equal(m.faces, f)


def test_ply_face_colours_read_back(tmp_path):
    v, f = _tetra()
    colours = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.5, 0.5]])
    m = trimesh.load(write_mesh(tmp_path / "c.ply", v, f, face_colours=colours), process=False)
    np.testing.assert_array_equal(m.visual.face_colors[:, :3], np.round(colours * 255).astype(np.uint8))


def test_bad_input_gets_a_clear_error(tmp_path):
    v, f = _tetra()
    with pytest.raises(ValueError, match="unsupported mesh format"):
        write_mesh(tmp_path / "t.stl", v, f)
    with pytest.raises(ValueError, match="finite"):
        write_mesh(tmp_path / "t.obj", np.full((4, 3), np.nan), f)
    with pytest.raises(ValueError, match=r"index vertices 0\.\.3"):
        write_mesh(tmp_path / "t.obj", v, f + 1)
    with pytest.raises(ValueError, match=r"per-face colours need a \.ply"):
        write_mesh(tmp_path / "t.obj", v, f, face_colours=np.zeros((4, 3)))
    with pytest.raises(ValueError, match="face_colours must be"):
        write_mesh(tmp_path / "t.ply", v, f, face_colours=np.zeros((3, 3)))
    assert not any(tmp_path.iterdir())
