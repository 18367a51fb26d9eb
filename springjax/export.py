"""Rigged export: a body, its skeleton, skinning weights and pose as a skinned glTF 2.0 file.

The file holds the rest mesh (the bind pose: the template's A-pose, shaped), one node per part
joint in the kinematic tree, a skin whose inverse bind matrices undo each joint's rest position,
each vertex's four largest part weights, and the pose as the joint nodes' rotations. A viewer's
skinning then reproduces :func:`springjax.pose.lbs`: with node transforms
N_k = T(j_k − j_parent) R_k (the root's T(t + j_root) R_root) and inverse bind matrices T(−j_k),
the world matrix of joint k times its inverse bind matrix is exactly the part's motion G_k of
:func:`~springjax.pose.forward_kinematics`. Written with pygltflib (the ``[gltf]`` extra); no
binary layout is written by hand beyond handing it the arrays' bytes.
"""

from pathlib import Path

import numpy as np

from .pose import N_POSE_ROWS
from .skeleton import Skeleton

__all__ = ["INFLUENCES", "write_glb"]

INFLUENCES = 4  # weights per vertex in the file (glTF's JOINTS_0 / WEIGHTS_0)


def _quaternion(theta: np.ndarray) -> list[float]:
    """(x, y, z, w) of the axis-angle rotation ``theta``."""
    phi = float(np.linalg.norm(theta))
    if phi < 1e-12:
        return [0.0, 0.0, 0.0, 1.0]
    axis = theta / phi
    return [*(np.sin(phi / 2) * axis).tolist(), float(np.cos(phi / 2))]


def _top_weights(weights: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Each row's ``k`` largest weights (renormalised) and their columns."""
    idx = np.argsort(-weights, axis=1)[:, :k]
    w = np.take_along_axis(weights, idx, axis=1)
    w = w / w.sum(axis=1, keepdims=True)
    return idx.astype(np.uint16), w.astype(np.float32)


def write_glb(
    path: str | Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    skeleton: Skeleton,
    pose: np.ndarray | None = None,
) -> Path:
    """Write a rest body with its skeleton, weights and ``pose`` as a skinned binary glTF (.glb).

    Args:
        path: the output file (``.glb``).
        vertices: (V, 3) the rest body (template pose), metres.
        faces: (F, 3) triangles, counter-clockwise seen from outside.
        skeleton: the template's :class:`~springjax.skeleton.Skeleton` (its joints are regressed
            from ``vertices``).
        pose: (17, 3) the pose the joint nodes carry (:mod:`springjax.pose`); the rest pose by default.

    Returns:
        The path written.

    Raises:
        ValueError: shapes that do not match the skeleton, or a pose of the wrong shape.
        ImportError: pygltflib is not installed (``pip install "springjax[gltf]"``).
    """
    try:
        import pygltflib as g  # noqa: PLC0415 (optional: the [gltf] extra)
    except ImportError as e:  # pragma: no cover - the extra is part of the test set-up
        raise ImportError('writing glTF needs pygltflib: pip install "springjax[gltf]"') from e
    v = np.asarray(vertices, np.float32)
    f = np.asarray(faces, np.uint32)
    n_parts = len(skeleton.part_names)
    if v.ndim != 2 or v.shape != (skeleton.skin_weights.shape[0], 3):
        raise ValueError(f"vertices must be ({skeleton.skin_weights.shape[0]}, 3) rest positions, got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or (len(f) and f.max() >= len(v)):
        raise ValueError(f"faces must be (F, 3) indices into the vertices, got {f.shape}")
    theta = np.zeros((N_POSE_ROWS, 3)) if pose is None else np.asarray(pose, np.float64)
    if theta.shape != (N_POSE_ROWS, 3):
        raise ValueError(f"pose must have shape ({N_POSE_ROWS}, 3), got {theta.shape}")
    joints = np.asarray(skeleton.joints(np.asarray(vertices, np.float64)), np.float64)
    joint_idx, joint_w = _top_weights(np.asarray(skeleton.skin_weights), INFLUENCES)
    ibm = np.tile(np.eye(4, dtype=np.float32), (n_parts, 1, 1))
    ibm[:, :3, 3] = -joints
    # glTF matrices are column-major: the transpose's rows are the matrix's columns.
    arrays = [
        (v, g.FLOAT, g.VEC3, g.ARRAY_BUFFER),
        (f.reshape(-1), g.UNSIGNED_INT, g.SCALAR, g.ELEMENT_ARRAY_BUFFER),
        (joint_idx, g.UNSIGNED_SHORT, g.VEC4, g.ARRAY_BUFFER),
        (joint_w, g.FLOAT, g.VEC4, g.ARRAY_BUFFER),
        (np.ascontiguousarray(np.transpose(ibm, (0, 2, 1))), g.FLOAT, g.MAT4, None),
    ]
    blob, views, accessors = b"", [], []
    for i, (arr, ctype, atype, target) in enumerate(arrays):
        data = np.ascontiguousarray(arr).tobytes()
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target))
        count = len(arr)
        extra = {"min": v.min(axis=0).tolist(), "max": v.max(axis=0).tolist()} if i == 0 else {}
        accessors.append(g.Accessor(bufferView=i, componentType=ctype, count=count, type=atype, **extra))
        blob += data + b"\0" * (-len(data) % 4)  # each view starts 4-byte aligned
    nodes = []
    for k, name in enumerate(skeleton.part_names):
        p = int(skeleton.parents[k])
        offset = joints[k] - (joints[p] if p >= 0 else -theta[16])
        children = [int(c) for c in np.flatnonzero(skeleton.parents == k)]
        nodes.append(g.Node(name=name, translation=offset.tolist(), rotation=_quaternion(theta[k]), children=children))
    mesh_node = len(nodes)
    nodes.append(g.Node(name="body", mesh=0, skin=0))
    primitive = g.Primitive(attributes=g.Attributes(POSITION=0, JOINTS_0=2, WEIGHTS_0=3), indices=1, mode=g.TRIANGLES)
    gltf = g.GLTF2(
        asset=g.Asset(generator="springjax", version="2.0"),
        scene=0,
        scenes=[g.Scene(nodes=[skeleton.root, mesh_node])],
        nodes=nodes,
        meshes=[g.Mesh(name="body", primitives=[primitive])],
        skins=[g.Skin(name="springjax", joints=list(range(n_parts)), skeleton=skeleton.root, inverseBindMatrices=4)],
        accessors=accessors,
        bufferViews=views,
        buffers=[g.Buffer(byteLength=len(blob))],
    )
    gltf.set_binary_blob(blob)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    gltf.save_binary(str(path))
    return path
