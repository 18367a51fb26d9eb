"""Readers of the MakeHuman files, against hand-checked values."""

import gzip

import numpy as np
import pytest

from springjax import mpfb


def test_parse_target_hand_written():
    text = b"# comment\n12 0.5 -1 .25\n3 0 0 1\n\n"
    t = mpfb.parse_target(gzip.compress(text), "demo")
    np.testing.assert_array_equal(t.indices, [3, 12])  # sorted by vertex
    np.testing.assert_allclose(t.offsets, [[0, 0, 1], [0.5, -1, 0.25]])
    assert mpfb.parse_target(b"").indices.shape == (0,)


def test_parse_target_rejects_bad_rows():
    with pytest.raises(ValueError, match="expected 'index dx dy dz'"):
        mpfb.parse_target(b"1 2 3\n", "bad")
    with pytest.raises(ValueError, match="appears twice"):
        mpfb.parse_target(b"1 0 0 0\n1 0 0 1\n", "dup")
    with pytest.raises(ValueError, match="not a valid gzip"):
        mpfb.parse_target(b"\x1f\x8b\x08garbage", "gz")


def test_real_target_against_hand_checked_rows():
    # Checked by hand with `zcat .../universal-male-young-maxmuscle-maxweight.target.gz`:
    # 8239 rows; "155 .001 0 0" and "738 -.016 -.014 -.009" among them.
    t = mpfb.load_target("macrodetails/universal-male-young-maxmuscle-maxweight")
    assert t.indices.shape == (8239,)
    i155 = np.searchsorted(t.indices, 155)
    i738 = np.searchsorted(t.indices, 738)
    np.testing.assert_allclose(t.offsets[i155], [0.001, 0, 0], atol=1e-7)
    np.testing.assert_allclose(t.offsets[i738], [-0.016, -0.014, -0.009], atol=1e-7)
    # MakeHuman stores corners equal to the base as empty targets.
    empty = mpfb.load_target("macrodetails/universal-female-young-averagemuscle-averageweight")
    assert empty.indices.size == 0


def test_unknown_target_suggests_names():
    with pytest.raises(ValueError, match="Did you mean legs/measure-calf-circ-incr"):
        mpfb.load_target("legs/measure-calf-circ-inc")


def test_catalogue_and_lists():
    names = mpfb.list_targets()
    assert "legs/measure-calf-circ-incr" in names and len(names) > 1000
    cat = mpfb.load_target_catalogue()
    assert "arms" in cat and "legs" in cat


def test_base_mesh_and_groups():
    b = mpfb.load_base_mesh()
    assert b.vertices.shape == (13380, 3) and b.quads.shape == (13378, 4)
    assert b.quads.min() == 0 and b.quads.max() == 13379
    groups = mpfb.load_vertex_groups()
    np.testing.assert_array_equal(groups["body"], np.arange(13380))
    weights = mpfb.load_skin_weights()
    assert "upperarm01.L" in weights and len(weights) == 163


def test_parse_obj_groups():
    text = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\ng quad\nf 1/1 2/1 3/1 4/1\ng tri\nf 1 2 3\n"
    v, groups, uvs, _ = mpfb.parse_obj(text)
    assert v.shape == (4, 3) and uvs.shape == (1, 2)
    np.testing.assert_array_equal(groups["quad"], [[0, 1, 2, 3]])
    np.testing.assert_array_equal(groups["tri"], [[0, 1, 2]])
    with pytest.raises(ValueError, match="needs 3 coordinates"):
        mpfb.parse_obj("v 1 2\n")
