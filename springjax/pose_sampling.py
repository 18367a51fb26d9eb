"""Random standing poses, in anatomical angles, for simulated scans and augmentation.

A person in a body scanner stands, but not in the template's A-pose. :func:`sample_standing_poses`
draws poses uniformly within :data:`STANDING_RANGES`, each range an anatomical angle measured
the way a clinician would, not a rotation relative to the template:

* **shoulder abduction** — the upper arm's angle from hanging straight down, in the frontal
  plane (the elbow joint relative to the shoulder joint); 0° at the side, 90° horizontal;
* **elbow flexion** — the angle between the upper arm and the forearm (shoulder→elbow against
  elbow→wrist); 0° straight;
* **hip abduction** — the thigh's angle from vertical in the frontal plane (hip→knee);
* **knee flexion** — the angle between the thigh and the calf (hip→knee against knee→ankle) in
  the sagittal plane, the calf behind the thigh's line positive;
* **torso twist** — the upper torso's turn about the vertical;
* **head** — the head's turn about the vertical.

The template's own angles (its A-pose: shoulders about 40° abducted, elbows about 47° flexed
forward, hips 6.5°, knees 8°) are read from its rest joints (:attr:`Skeleton.template_joints`),
and each drawn angle becomes the rotation that takes the rest angle to it: about the frontal
axis (±Z) for abduction, about the normal of the arm's two segments for the elbow, about the
left–right axis (+X) for the knee, about +Y for the twists. Left and right limbs are drawn
independently. The global rotation and translation stay
0: orientation is the scanner's business (:class:`springjax.scans.ScanSettings`).
"""

import numpy as np

from .pose import N_POSE_ROWS
from .skeleton import Skeleton, load_skeleton

__all__ = ["STANDING_RANGES", "sample_standing_poses", "standing_angles"]

# anatomical angle -> (low, high), degrees
STANDING_RANGES: dict[str, tuple[float, float]] = {
    "shoulder_abduction": (10.0, 80.0),
    "elbow_flexion": (0.0, 40.0),
    "hip_abduction": (0.0, 20.0),
    "knee_flexion": (0.0, 15.0),
    "torso_twist": (-15.0, 15.0),
    "head_turn": (-20.0, 20.0),
}

_SIDES = {"l": 1.0, "r": -1.0}  # +X is the body's left


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _angle(a, b) -> np.ndarray:
    """Angle in degrees between direction vectors a and b (…, 3)."""
    cos = np.sum(_unit(a) * _unit(b), axis=-1)
    return np.asarray(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def standing_angles(skeleton: Skeleton, joints: np.ndarray) -> dict[str, np.ndarray]:
    """The anatomical angles (degrees) of bodies with joints (…, 16, 3) in the template's frame,
    per side for the limbs (``"shoulder_abduction_l"``, …): the quantities :data:`STANDING_RANGES`
    bounds. The twists are not read back (they need a reference the joints alone lack).

    >>> from springjax.skeleton import load_skeleton
    >>> s = load_skeleton()
    >>> round(float(standing_angles(s, s.template_joints)["shoulder_abduction_l"]))  # the A-pose
    40
    """
    j = np.asarray(joints, dtype=np.float64)
    names = skeleton.part_names
    p = {n: j[..., names.index(n), :] for n in names}
    down = np.array([0.0, -1.0, 0.0])
    out = {}
    for side in _SIDES:
        upper = p[f"forearm_{side}"] - p[f"upper_arm_{side}"]
        fore = p[f"hand_{side}"] - p[f"forearm_{side}"]
        thigh = p[f"calf_{side}"] - p[f"thigh_{side}"]
        calf = p[f"foot_{side}"] - p[f"calf_{side}"]
        out[f"shoulder_abduction_{side}"] = _angle(upper * [1, 1, 0], down)
        out[f"elbow_flexion_{side}"] = _angle(upper, fore)
        out[f"hip_abduction_{side}"] = _angle(thigh * [1, 1, 0], down)
        sagittal = np.degrees(np.arctan2(thigh[..., 2], -thigh[..., 1]) - np.arctan2(calf[..., 2], -calf[..., 1]))
        out[f"knee_flexion_{side}"] = np.asarray(sagittal)
    return out


def _axis_angle(axis, degrees) -> np.ndarray:
    return _unit(np.asarray(axis, dtype=np.float64)) * np.deg2rad(degrees)[..., None]


def sample_standing_poses(
    n: int,
    *,
    seed: int = 0,
    ranges: dict[str, tuple[float, float]] | None = None,
    skeleton: Skeleton | None = None,
) -> np.ndarray:
    """``n`` random standing poses (n, 17, 3), each angle uniform in its range (module docstring).

    Args:
        n: how many poses.
        seed: the random stream.
        ranges: anatomical angle -> (low, high) degrees, overriding :data:`STANDING_RANGES` for
            the names given.
        skeleton: the :class:`~springjax.skeleton.Skeleton` whose rest angles the poses start
            from (the default template's).

    Example:
        >>> poses = sample_standing_poses(3, seed=0, ranges={"shoulder_abduction": (80.0, 80.0)})
        >>> poses.shape  # 16 joint rotations and a translation each
        (3, 17, 3)
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    r = dict(STANDING_RANGES)
    for name, (lo, hi) in (ranges or {}).items():
        if name not in STANDING_RANGES:
            raise ValueError(f"unknown angle {name!r}; known: {', '.join(STANDING_RANGES)}")
        if not lo <= hi:
            raise ValueError(f"range of {name!r} must have low <= high, got ({lo}, {hi})")
        r[name] = (float(lo), float(hi))
    skeleton = skeleton or load_skeleton()
    rng = np.random.default_rng(seed)
    limbs = ("shoulder_abduction", "elbow_flexion", "hip_abduction", "knee_flexion")
    sides = {name: rng.uniform(*r[name], size=(2, n)) for name in limbs}  # left, right
    draw = {name: rng.uniform(*r[name], size=n) for name in ("torso_twist", "head_turn")}
    j = np.asarray(skeleton.template_joints, dtype=np.float64)
    rest = standing_angles(skeleton, j)
    names = skeleton.part_names
    idx = names.index
    pose = np.zeros((n, N_POSE_ROWS, 3))
    for s, (side, sign) in enumerate(_SIDES.items()):
        upper = j[idx(f"forearm_{side}")] - j[idx(f"upper_arm_{side}")]
        fore = j[idx(f"hand_{side}")] - j[idx(f"forearm_{side}")]
        # Abduction: about +Z a left limb rises (a right one about −Z).
        abd = sides["shoulder_abduction"][s] - rest[f"shoulder_abduction_{side}"]
        pose[:, idx(f"upper_arm_{side}")] = _axis_angle([0.0, 0.0, sign], abd)
        hip = sides["hip_abduction"][s] - rest[f"hip_abduction_{side}"]
        pose[:, idx(f"thigh_{side}")] = _axis_angle([0.0, 0.0, sign], hip)
        # Flexion: about the normal of the two segments' plane, which turns the second toward the first.
        elbow = sides["elbow_flexion"][s] - rest[f"elbow_flexion_{side}"]
        pose[:, idx(f"forearm_{side}")] = _axis_angle(np.cross(upper, fore), elbow)
        # About +X a calf bends back.
        knee = sides["knee_flexion"][s] - rest[f"knee_flexion_{side}"]
        pose[:, idx(f"calf_{side}")] = _axis_angle([1.0, 0.0, 0.0], knee)
    pose[:, idx("upper_torso")] = _axis_angle([0.0, 1.0, 0.0], draw["torso_twist"])
    pose[:, idx("head")] = _axis_angle([0.0, 1.0, 0.0], draw["head_turn"])
    return pose
