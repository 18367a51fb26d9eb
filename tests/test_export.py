"""Rigged glTF export, read back by readers independent of the writer: the GLB container parsed
here by the specification (header, JSON chunk, binary chunk, accessors), and trimesh."""

import json
import struct

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from springjax import pose as P
from springjax.cli import app
from springjax.export import write_glb
from springjax.skeleton import load_skeleton

pytest.importorskip("pygltflib")

COMPONENTS = {5126: np.float32, 5125: np.uint32, 5123: np.uint16}
WIDTH = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _read_glb(path):
    raw = path.read_bytes()
    magic, version, length = struct.unpack("<4sII", raw[:12])
    assert magic == b"glTF" and version == 2 and length == len(raw)
    json_len, json_type = struct.unpack("<I4s", raw[12:20])
    doc = json.loads(raw[20 : 20 + json_len])
    bin_len, bin_type = struct.unpack("<I4s", raw[20 + json_len : 28 + json_len])
    assert (json_type, bin_type) == (b"JSON", b"BIN\0")
    blob = raw[28 + json_len : 28 + json_len + bin_len]

    def accessor(i):
        a = doc["accessors"][i]
        view = doc["bufferViews"][a["bufferView"]]
        n = WIDTH[a["type"]]
        return np.frombuffer(blob, COMPONENTS[a["componentType"]], a["count"] * n, view.get("byteOffset", 0)).reshape(
            a["count"], n
        )

    return doc, accessor


def _quaternion_matrix(q):
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _skinned(doc, accessor):
    """The posed vertices a glTF viewer draws: Σ_k w_k (world(joint_k) · inverse bind_k) v."""
    prim = doc["meshes"][0]["primitives"][0]
    pos = accessor(prim["attributes"]["POSITION"]).astype(np.float64)
    joints_of = accessor(prim["attributes"]["JOINTS_0"]).astype(int)
    weights = accessor(prim["attributes"]["WEIGHTS_0"]).astype(np.float64)
    skin = doc["skins"][0]
    ibm = accessor(skin["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major
    world = {}

    def walk(i, parent):
        node = doc["nodes"][i]
        m = np.eye(4)
        m[:3, :3] = _quaternion_matrix(node.get("rotation", [0, 0, 0, 1]))
        m[:3, 3] = node.get("translation", [0, 0, 0])
        world[i] = parent @ m
        for c in node.get("children", []):
            walk(c, world[i])

    for root in doc["scenes"][doc["scene"]]["nodes"]:
        walk(root, np.eye(4))
    mats = np.stack([world[j] @ ibm[k] for k, j in enumerate(skin["joints"])])
    ph = np.concatenate([pos, np.ones((len(pos), 1))], axis=1)
    return pos, joints_of, weights, np.einsum("vk,vkij,vj->vi", weights, mats[joints_of], ph)[:, :3]


def test_a_rigged_body_reads_back_and_skins_as_springjax_poses_it(template, tmp_path):
    s = load_skeleton()
    theta = P.example_pose("walk", template.part_names)
    theta[16] = [0.1, -0.05, 0.2]
    path = write_glb(tmp_path / "body.glb", template.vertices, template.faces, s, theta)
    doc, accessor = _read_glb(path)
    assert len(doc["skins"][0]["joints"]) == 16
    pos, joints_of, weights, posed = _skinned(doc, accessor)
    np.testing.assert_allclose(pos, template.vertices, atol=1e-6)  # the rest (bind) vertices
    # The file's four weights per vertex are the skeleton's (no vertex has more than four parts).
    full = np.zeros_like(s.skin_weights)
    np.put_along_axis(full, joints_of, weights, axis=1)
    np.testing.assert_allclose(full, s.skin_weights, atol=1e-6)
    expected = np.asarray(P.lbs(s, jnp.asarray(template.vertices), jnp.asarray(theta)))
    np.testing.assert_allclose(posed, expected, atol=1e-5)
    # trimesh reads the same mesh.
    m = trimesh.load(path, force="mesh")
    assert m.vertices.shape == (template.n_vertices, 3) and len(m.faces) == len(template.faces)


def test_bad_export_input_is_refused(template, tmp_path):
    s = load_skeleton()
    with pytest.raises(ValueError, match="rest positions"):
        write_glb(tmp_path / "x.glb", template.vertices[:10], template.faces, s)
    with pytest.raises(ValueError, match="pose"):
        write_glb(tmp_path / "x.glb", template.vertices, template.faces, s, np.zeros((16, 3)))


def test_export_command(tmp_path, small_model_file):
    runner = CliRunner()
    glb, obj = tmp_path / "b.glb", tmp_path / "b.obj"
    args = ["export", "--model", str(small_model_file), "--pose", "sit", "--glb", str(glb), "--mesh", str(obj)]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert glb.is_file() and obj.is_file() and "16 joints" in res.output
    res = runner.invoke(app, ["export", "--model", str(small_model_file), "--pose", "dab", "--glb", str(glb)])
    assert res.exit_code == 1 and "unknown pose" in res.output
