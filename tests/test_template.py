"""Template invariants: counts, orientation, connectivity, parts, landmarks, regions."""

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

import springjax as sj
from springjax import mesh
from springjax.template import _derive

# Landmark -> (allowed parts, plausible height as a fraction of stature). Heights from
# adult anthropometry (ANSUR II / CAESAR ratios), widened to fit the MakeHuman A-pose.
EXPECTED = {
    "top_of_head": ({"head"}, (0.99, 1.0)),
    "glabella": ({"head"}, (0.92, 0.96)),
    "sellion": ({"head"}, (0.91, 0.95)),
    "pronasale": ({"head"}, (0.89, 0.93)),
    "chin": ({"head"}, (0.84, 0.88)),
    "opisthocranion": ({"head"}, (0.92, 0.96)),
    "cervicale": ({"neck", "upper_torso"}, (0.83, 0.87)),
    "suprasternale": ({"neck", "upper_torso"}, (0.80, 0.86)),
    "nuchale": ({"head", "neck"}, (0.86, 0.91)),
    "omphalion": ({"lower_torso", "upper_torso"}, (0.57, 0.63)),
    "crotch": ({"lower_torso"}, (0.43, 0.49)),
    "ear_lateral_{s}": ({"head"}, (0.90, 0.95)),
    "acromion_{s}": ({"upper_arm_{s}", "upper_torso"}, (0.80, 0.85)),
    "axilla_{s}": ({"upper_arm_{s}", "upper_torso"}, (0.72, 0.78)),
    "radiale_{s}": ({"upper_arm_{s}", "forearm_{s}"}, (0.60, 0.75)),
    "medial_epicondyle_{s}": ({"upper_arm_{s}", "forearm_{s}"}, (0.60, 0.75)),
    "stylion_{s}": ({"forearm_{s}", "hand_{s}"}, (0.55, 0.68)),
    "ulnar_stylion_{s}": ({"forearm_{s}", "hand_{s}"}, (0.55, 0.68)),
    "dactylion_{s}": ({"hand_{s}"}, (0.50, 0.62)),
    "nipple_{s}": ({"upper_torso"}, (0.68, 0.74)),
    "iliac_crest_{s}": ({"lower_torso"}, (0.55, 0.62)),
    "trochanter_{s}": ({"thigh_{s}", "lower_torso"}, (0.49, 0.55)),
    "gluteal_{s}": ({"lower_torso", "thigh_{s}"}, (0.47, 0.56)),
    "knee_lateral_{s}": ({"thigh_{s}", "calf_{s}"}, (0.24, 0.30)),
    "knee_medial_{s}": ({"thigh_{s}", "calf_{s}"}, (0.24, 0.30)),
    "lateral_malleolus_{s}": ({"calf_{s}", "foot_{s}"}, (0.035, 0.065)),
    "medial_malleolus_{s}": ({"calf_{s}", "foot_{s}"}, (0.035, 0.065)),
    "heel_{s}": ({"foot_{s}"}, (0.0, 0.03)),
    "toe_tip_{s}": ({"foot_{s}"}, (0.0, 0.03)),
}


def _expand():
    for name, (parts, band) in EXPECTED.items():
        if "{s}" in name:
            for s in "lr":
                yield name.format(s=s), {p.format(s=s) for p in parts}, band
        else:
            yield name, parts, band


def test_counts_and_units(template):
    t = template
    assert t.vertices.shape == (13380, 3) and t.vertices.dtype == np.float64
    assert t.faces.shape == (26756, 3) and t.quads.shape == (13378, 4)
    assert t.vertices[:, 1].min() == 0.0
    assert 1.5 < t.stature < 1.9  # metres, not decimetres
    assert abs(t.vertices[:, 0].mean()) < 1e-3  # mid-sagittal plane at x = 0
    np.testing.assert_array_equal(t.faces[0::2], t.quads[:, [0, 1, 2]])


def test_orientation_is_outward(template):
    t = template
    assert mesh.signed_volume(t.vertices, t.faces) > 0.03  # m³, about 55 kg of body
    m = trimesh.Trimesh(t.vertices, t.faces, process=False)
    assert m.is_watertight and m.is_winding_consistent
    # Outward normals: the top of the head faces up, the nose tip faces forward.
    vn = t.vertex_normals
    assert vn[t.landmarks["top_of_head"], 1] > 0.9
    assert vn[t.landmarks["pronasale"], 2] > 0.5
    assert t.boundary_loops == []


def test_one_component(template):
    comp = mesh.connected_components(template.vertex_adjacency)
    assert comp.max() == 0


def test_parts_connected_and_complete(template):
    t = template
    assert t.part_names == sj.PART_NAMES and len(t.part_names) == 16
    assert set(np.unique(t.vertex_parts)) == set(range(16))
    assert set(np.unique(t.face_parts)) == set(range(16))
    # Faces of a part are connected through shared edges.
    fadj = trimesh.Trimesh(t.vertices, t.faces, process=False).face_adjacency
    for p, name in enumerate(t.part_names):
        comp = mesh.connected_components(t.vertex_adjacency, t.vertex_parts == p)
        assert comp.max() == 0, f"{name} vertices in {comp.max() + 1} pieces"
        inside = (t.face_parts[fadj[:, 0]] == p) & (t.face_parts[fadj[:, 1]] == p)

        sel = fadj[inside]
        g = sp.coo_matrix((np.ones(len(sel)), (sel[:, 0], sel[:, 1])), shape=(t.n_faces,) * 2)
        lab = mesh.connected_components(g.tocsr() + g.T.tocsr(), t.face_parts == p)
        assert lab.max() == 0, f"{name} faces in {lab.max() + 1} pieces"


def test_parts_are_left_right_symmetric(template):
    t = template
    for side in ("upper_arm", "forearm", "hand", "thigh", "calf", "foot"):
        left, right = t.part_vertices(f"{side}_l"), t.part_vertices(f"{side}_r")
        assert len(left) == len(right)
        assert t.vertices[left, 0].min() > 0 and t.vertices[right, 0].max() < 0  # left is +x


def test_part_sizes_are_sensible(template):
    t = template
    sizes = {n: len(t.part_vertices(n)) for n in t.part_names}
    assert sum(sizes.values()) == t.n_vertices
    assert all(s > 150 for s in sizes.values()), sizes


def test_unknown_part_is_a_clear_error(template):
    with pytest.raises(ValueError, match="unknown part 'tail'; parts are head"):
        template.part_index("tail")


@pytest.mark.parametrize(("name", "parts", "band"), list(_expand()))
def test_landmark_in_part_and_at_plausible_height(template, name, parts, band):
    t = template
    i = t.landmarks[name]
    assert t.part_names[t.vertex_parts[i]] in parts
    h = t.vertices[i, 1] / t.stature
    assert band[0] <= h <= band[1], f"{name} at {h:.3f} of stature"


def test_landmarks_count_and_mirror_symmetry(template):
    t = template
    assert len(t.landmarks) >= 40
    for name, i in t.landmarks.items():
        if name.endswith("_l"):
            j = t.landmarks[name[:-2] + "_r"]
            np.testing.assert_allclose(t.vertices[j] * [-1, 1, 1], t.vertices[i], atol=1e-6)
            assert t.vertices[i, 0] > 0
        elif not name.endswith("_r"):
            assert abs(t.vertices[i, 0]) < 1e-6, f"{name} is off the mid-sagittal plane"


def test_landmark_geometry(template):
    v = template.vertices
    lm = {k: v[i] for k, i in template.landmarks.items()}
    assert lm["pronasale"][2] > lm["sellion"][2]  # the nose tip is in front of the bridge
    assert lm["heel_l"][2] < lm["toe_tip_l"][2]
    assert lm["acromion_l"][1] > lm["axilla_l"][1]
    assert lm["cervicale"][2] < 0 < lm["suprasternale"][2]
    assert lm["knee_lateral_l"][0] > lm["knee_medial_l"][0]
    assert lm["gluteal_l"][2] < 0


def test_regions(template):
    t = template
    r = t.regions
    for name in ("hands", "soles", "top_of_head", "armpits", "crotch"):
        assert len(r[name]) > 20, name
    assert np.all(t.vertices[r["soles"], 1] < 0.015)
    np.testing.assert_array_equal(np.sort(np.concatenate([r["hand_l"], r["hand_r"]])), r["hands"])
    assert np.all(t.vertices[r["top_of_head"], 1] > t.stature - 0.05)


def test_helpers(template):
    t = template
    assert t.edges.shape == (3 * t.n_faces // 2, 2)  # closed triangle mesh: E = 3F/2
    assert np.all(t.edges[:, 0] < t.edges[:, 1])
    np.testing.assert_allclose(t.face_areas.sum(), trimesh.Trimesh(t.vertices, t.faces).area)
    np.testing.assert_allclose(np.linalg.norm(t.face_normals, axis=1), 1.0)
    deg = np.asarray(t.vertex_adjacency.sum(axis=1)).ravel()
    assert deg.min() >= 3


def test_boundary_loops_of_open_mesh():
    # A square of two triangles has one boundary loop of four vertices.
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    loops = mesh.boundary_loops(faces)
    assert len(loops) == 1 and sorted(loops[0].tolist()) == [0, 1, 2, 3]


def test_template_is_read_only(template):
    with pytest.raises(ValueError, match="read-only"):
        template.vertices[0, 0] = 1.0


def test_docs_list_every_landmark(template):
    doc = (Path(__file__).parents[1] / "docs" / "template.md").read_text()
    for name, i in template.landmarks.items():
        assert f"| {name} | {i} |" in doc, f"docs/template.md is stale for {name}"


def test_the_kept_parts_landmarks_and_regions_equal_a_fresh_derivation(template):
    # load_template reads them from the cache folder; the rules run again must give the same.
    fresh = _derive(np.asarray(template.vertices), np.asarray(template.faces))
    np.testing.assert_array_equal(fresh["vertex_parts"], template.vertex_parts)
    assert tuple(str(b) for b in fresh["vertex_bones"]) == template.vertex_bones
    assert (
        dict(zip(fresh["landmark_names"].tolist(), fresh["landmark_index"].tolist(), strict=True)) == template.landmarks
    )
    regions = {k.removeprefix("region/"): a for k, a in fresh.items() if k.startswith("region/")}
    assert regions.keys() == template.regions.keys()
    for name, r in regions.items():
        np.testing.assert_array_equal(r, template.regions[name], err_msg=name)
