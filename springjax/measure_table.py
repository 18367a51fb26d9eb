"""The measurement table: every measurement springjax takes, defined once, by its standard.

A :class:`Measurement` names its quantity, the template parts it reads, the landmarks that place
it and the rule, as fields (:mod:`springjax.measure_plan` turns them into geometry). The tape set
follows the standards' definitions — ISO 8559-1 (body dimensions for clothing) and ISO 7250-1
(basic human body measurements) — in springjax's own words; ``standard`` names the standard's
term. Aliases are other names for the *same* quantity, never a second definition:
:func:`resolve_names` maps each to its one measurement, and :func:`check_one_name_per_quantity`
refuses a request that names one quantity twice.

Kinds:

* ``length``: straight distances along a chain of landmarks (``horizontal``: in the floor plane);
* ``surface``: a tape laid on the skin along a chain of landmarks, bridging hollows
  (:func:`springjax.sections.hull_arc` per link); ``to_floor`` adds the vertical drop from the
  last landmark to the floor; ``closed`` joins the last landmark back to the first;
* ``height``: vertical distance from the floor to a landmark or plane, or between two landmarks;
* ``circumference``, ``breadth``, ``depth``: a plane section's convex-hull perimeter and extents;
  ``extremum`` takes the largest or smallest girth over the ``sweep`` of parallel planes;
* ``weight``: enclosed volume × density.

Sided measurements are taken on the body's left.
"""

import dataclasses
import difflib
from collections.abc import Mapping, Sequence

from .errors import InputError

__all__ = [
    "MEASUREMENTS",
    "PARAMETER_PARTS",
    "SEMANTIC_PARAMETERS",
    "TAPE_MEASURES",
    "ByName",
    "Measurement",
    "check_one_name_per_quantity",
    "measurement_names",
    "resolve_names",
]

KINDS = ("length", "surface", "height", "circumference", "breadth", "depth", "weight")
SECTION_KINDS = ("circumference", "breadth", "depth")
# The side a tape bulges to, per link of a surface path: a body axis (Y up, +Z forward, +X the
# body's left) or "normal" (the surface normals at the link's ends, summed: the plane of the
# chord and the skin's normal, where a tape pulled taut over the skin lies).
BULGES = {
    "up": (0.0, 1.0, 0.0),
    "down": (0.0, -1.0, 0.0),
    "front": (0.0, 0.0, 1.0),
    "back": (0.0, 0.0, -1.0),
    "left": (1.0, 0.0, 0.0),
    "right": (-1.0, 0.0, 0.0),
    "up_back": (0.0, 1.0, -1.0),
    "normal": None,
}


@dataclasses.dataclass(frozen=True)
class Measurement:
    """One measurement definition (see the module docstring for the kinds).

    Attributes:
        name: canonical name (snake_case).
        kind: one of :data:`KINDS`.
        unit: ``m`` or ``kg``.
        parts: the template parts it reads (sections are cut from these parts only).
        definition: the rule in words (rendered in ``docs/measurements.md``).
        standard: the standard's term it follows (ISO 8559-1 / ISO 7250-1), or ``""``.
        landmarks: the chain (lengths, paths), the plane's anchors (sections), or the level.
        plane: for sections and plane heights: ``("horizontal", frac)`` — at the height
            y(l₀) + frac·(y(l₁) − y(l₀)) (frac 0 with one landmark); ``("axis", frac)`` — normal
            to l₀→l₁ through the point at ``frac`` along it; ``("front_back", frac)`` — through
            the points at ``frac`` along l₀→l₁ (front) and l₂→l₃ (back), level across.
        sweep: (from, to, count) plane fractions of an extremum girth.
        extremum: ``"max"`` or ``"min"`` over the sweep.
        pieces: ``"all"`` of the section, or the ``"largest"`` piece if it is a closed loop (a
            tape round one segment where the part has other pieces in the plane).
        bulges: for ``surface``: the side each link bulges to (keys of :data:`BULGES`).
        bridge: for ``surface``: half-width (m) of the tape across the path: the tape is read
            in the two planes this far either side of the path's plane, so it spans a narrow
            groove along the path (on a surface convex across the path it reads low by about
            bridge²/2R, R the radius across: 0.75 mm for 1.5 cm on a 15 cm back).
        seat: for a bridged ``surface`` tape that passes between the legs, ``(landmark,
            height)``: the tape is wide only over the seat, the faces whose centres lie behind
            the landmark and at least ``height`` above it on the template, where it spans the
            gluteal cleft; elsewhere it reads only the faces within
            :data:`~springjax.measure_plan.MIDLINE_BAND` of the template's mid-sagittal plane,
            in its middle plane (:func:`~springjax.measure_plan.tape_faces`), so between the
            legs it follows the midline. Read on its whole parts, the side planes ran a few
            millimetres inside the legs' part boundary at the crotch, where the torso's faces
            hang below the midline and came and went in the planes as the body changed: the
            total crotch length jumped by up to 10 mm between nearly equal bodies
            (``tests/test_measure_paths.py``).
        taut: for ``surface``: the links (by position) a tape pulled taut slides along: over a
            rounded shoulder the tape does not stay in the plane of its ``bulges`` direction but
            slides to its shortest path, so the link is read in a fan of planes turned about
            its chord by :data:`~springjax.measure_plan.TAUT_TURNS` and takes the shortest
            (:func:`~springjax.measure_plan.shortest`). On the sampler's heaviest body the
            cervicale to acromion plane by its bulge alone read 8.6% over the exact geodesic
            (the side neck point's 2.5%); the fan's shortest is within 1% of it
            (``tests/test_measure_paths.py``, ``benchmarks/measurements.py``).
        to_floor: for ``surface``: add the vertical drop from the last landmark to the floor.
        closed: for ``surface``: the path returns to its first landmark (a girth by landmarks).
        horizontal: for ``length``: measured in the floor plane (y dropped).
        last_fraction: for ``length``: only this fraction of the chain's last link counts.
        band: for sections, how far (m) from its plane on the template an edge may lie and
            still be a candidate: 12 cm by default; 5 cm for the head, forearm, elbow and wrist,
            whose planes crossed template edges at most 1.5 cm from the template's plane over
            300 bodies 4 sd from the population's mean and 40 of its extremes (the torso's and
            legs' up to 8.3 cm). The neck had 5 cm too, until the population recalibrated to
            ANSUR II: on its heaviest bodies the mid-neck plane crosses neck edges farther out,
            and 5 cm lost part of the section (a 638 mm girth for a 674 mm one).
        reach: for a ``front_back`` section, how far (m) from the neck's axis on the template its
            faces may lie: only the faces of its parts whose corners are all within ``reach`` of
            the line along the template plane's normal through the middle of its front and back
            points are read. The neck part reaches over the shoulder tops (11-12 cm from the
            axis); on bodies whose shoulders rise to the mid-neck plane the tape would otherwise
            be read round the shoulders, where a tape round the neck does not go. ``None``: all of
            its parts' faces.
        facing_out: for an ``axis`` section round a limb: only the faces of its parts that face away
            from the line through its two landmarks on the template are read
            (:func:`~springjax.measure_plan.facing_away`). A tape round the arm touches only the
            arm's skin; the upper arm's part also holds the side of the torso under the armpit,
            which faces the arm. Where the arm meets the side (heavier bodies) the mid-arm plane
            crossed the armpit faces that join the two, the arm's closed ring became one open
            piece with the torso's, and the girth took both: on 8 of the continuity benchmark's 20
            lines between bodies (``benchmarks/measurements.py``) it jumped by 12-45 mm between
            nearly equal bodies; with the selection on 3, by 3.4-6.3 mm, where a sliver of skin
            beyond the end of an open section comes or goes (``tests/test_measurements.py``).
        aliases: other names of the same quantity.
        binds: for the paper's semantic parameters, the rigid parts the parameter belongs to
            (its geodesic mask φ, paper §IV-B); ``()`` for the rest.
    """

    name: str
    kind: str
    unit: str
    parts: tuple[str, ...]
    definition: str
    standard: str = ""
    landmarks: tuple[str, ...] = ()
    plane: tuple[str, float] | None = None
    sweep: tuple[float, float, int] | None = None
    extremum: str = "max"
    pieces: str = "all"
    bulges: tuple[str, ...] = ()
    bridge: float = 0.0
    seat: tuple[str, float] | None = None
    taut: tuple[int, ...] = ()
    to_floor: bool = False
    closed: bool = False
    horizontal: bool = False
    last_fraction: float = 1.0
    band: float = 0.12
    reach: float | None = None
    facing_out: bool = False
    aliases: tuple[str, ...] = ()
    binds: tuple[str, ...] = ()

    def __post_init__(self):
        bad = self._problem()
        if bad:
            raise ValueError(f"measurement {self.name!r}: {bad}")

    def _problem(self) -> str:
        if self.kind not in KINDS:
            return f"kind must be one of {KINDS}, not {self.kind!r}"
        if self.pieces not in ("largest", "all"):
            return f"pieces must be 'largest' or 'all', not {self.pieces!r}"
        if self.extremum not in ("max", "min"):
            return f"extremum must be 'max' or 'min', not {self.extremum!r}"
        if self.plane is not None and self.plane[0] not in ("horizontal", "axis", "front_back"):
            return f"a plane is 'horizontal', 'axis' or 'front_back', not {self.plane[0]!r}"
        if self.plane is not None and self.plane[0] == "front_back" and (len(self.landmarks) != 4 or self.sweep):
            return "a front-back plane takes four landmarks (two in front, two at the back), no sweep"
        if self.reach is not None and (self.plane is None or self.plane[0] != "front_back" or self.reach <= 0):
            return "a reach (a positive distance from the neck's axis) is for front-back planes"
        if self.facing_out and (self.plane is None or self.plane[0] != "axis"):
            return "facing_out (faces facing away from a limb's axis) is for axis planes"
        if self.kind in SECTION_KINDS and self.plane is None:
            return "a section measurement needs a plane"
        if self.sweep is not None and len(self.landmarks) < 2:
            return "a sweep needs two landmarks"
        if self.kind == "surface":
            links = len(self.landmarks) - (0 if self.closed else 1)
            if links < 1 or len(self.bulges) != links:
                return f"a surface path of {len(self.landmarks)} landmarks needs {links} bulges"
            unknown = [b for b in self.bulges if b not in BULGES]
            if unknown:
                return f"unknown bulges {unknown}; known: {list(BULGES)}"
            if any(not 0 <= i < links for i in self.taut) or len(set(self.taut)) != len(self.taut):
                return f"taut names links by position (0 to {links - 1}), each once, not {self.taut}"
            if self.seat is not None and not self.bridge:
                return "a seat is where a wide tape spans the cleft: it needs a bridge"
            if self.taut and self.bridge:
                return "a taut link slides to its shortest path: not on a wide (bridged) tape"
        return ""

    @property
    def section_like(self) -> bool:
        """Whether this is a plane section (girth, breadth, depth)."""
        return self.kind in SECTION_KINDS


TORSO = ("upper_torso", "lower_torso")
HIPS = ("lower_torso", "thigh_l", "thigh_r")
_BOTH = {p: (f"{p}_l", f"{p}_r") for p in ("forearm", "upper_arm", "thigh", "calf", "foot")}
_NATURAL_WAIST = {"landmarks": ("omphalion", "nipple_l"), "plane": ("horizontal", 0.15)}
_ARM = ("acromion_l", "radiale_l", "stylion_l")
# The tapes over the shoulder and down the arm share their links (one computation each).
_ARM_PARTS = ("neck", "upper_torso", "upper_arm_l", "forearm_l")


def _m(name: str, kind: str, parts, definition: str, **fields) -> Measurement:
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
    unit = fields.pop("unit", "kg" if kind == "weight" else "m")
    return Measurement(name, kind, unit, tuple(parts), definition, **fields)


# The paper's Table I, in its order (L = 23). "check circumference" (21) is read as the neck
# circumference. Limb parameters bind both sides: the training bodies are left/right symmetric,
# and a reshaped body should stay so.
_SEMANTIC = [
    _m("forearm_length", "length", ["forearm_l"], "radiale to stylion, straight", landmarks=["radiale_l", "stylion_l"],
       standard="ISO 7250-1 forearm length (radiale-stylion)", binds=_BOTH["forearm"]),
    _m("upper_arm_length", "length", ["upper_arm_l"], "acromion to radiale, straight",
       landmarks=["acromion_l", "radiale_l"], standard="ISO 7250-1 upper arm length (acromion-radiale)",
       binds=_BOTH["upper_arm"]),
    _m("head_height", "height", ["head"], "vertical, chin (menton) to top of head", landmarks=["chin", "top_of_head"],
       binds=["head"]),
    _m("neck_height", "height", ["neck"], "vertical, cervicale to nuchale (back of the neck)",
       landmarks=["cervicale", "nuchale"], binds=["neck"]),
    _m("thigh_length", "length", ["thigh_l"], "trochanter to lateral knee, straight",
       landmarks=["trochanter_l", "knee_lateral_l"], binds=_BOTH["thigh"]),
    _m("calf_length", "length", ["calf_l"], "lateral knee to lateral malleolus, straight",
       landmarks=["knee_lateral_l", "lateral_malleolus_l"], binds=_BOTH["calf"]),
    _m("foot_length", "length", ["foot_l"], "heel to toe tip, in the floor plane", landmarks=["heel_l", "toe_tip_l"],
       horizontal=True, standard="ISO 7250-1 foot length", binds=_BOTH["foot"]),
    _m("head_circumference", "circumference", ["head"], "horizontal, at the glabella (above the brow ridges)",
       landmarks=["glabella"], plane=("horizontal", 0.0), band=0.05, standard="ISO 7250-1 head circumference",
       aliases=["head_girth", "head"], binds=["head"]),
    _m("upper_arm_circumference", "circumference", ["upper_arm_l"],
       "normal to the upper arm, half-way acromion-radiale (mid upper arm)", landmarks=["acromion_l", "radiale_l"],
       plane=("axis", 0.5), pieces="largest", facing_out=True, standard="ISO 8559-1 upper arm girth",
       aliases=["biceps_circumference", "upper_arm_girth", "upper_arm", "arm_circumference"],
       binds=_BOTH["upper_arm"]),
    _m("forearm_circumference", "circumference", ["forearm_l"], "normal to the forearm, 30% of the way radiale-stylion",
       landmarks=["radiale_l", "stylion_l"], plane=("axis", 0.3), band=0.05,
       standard="ISO 7250-1 forearm circumference",
       binds=_BOTH["forearm"]),
    _m("chest_breadth", "breadth", ["upper_torso"], "width of the horizontal section at the bust points",
       landmarks=["nipple_l"], plane=("horizontal", 0.0), standard="ISO 7250-1 chest breadth",
       aliases=["chest_circumference_breadth"], binds=["upper_torso"]),
    _m("chest_thickness", "depth", ["upper_torso"], "depth of the horizontal section at the bust points",
       landmarks=["nipple_l"], plane=("horizontal", 0.0), standard="ISO 7250-1 chest depth",
       aliases=["chest_depth", "chest_circumference_thickness"], binds=["upper_torso"]),
    _m("waist_breadth", "breadth", TORSO, "width of the horizontal section at the natural waist", **_NATURAL_WAIST,
       standard="ISO 7250-1 waist breadth", aliases=["waist_circumference_breadth"], binds=["lower_torso"]),
    _m("waist_thickness", "depth", TORSO, "depth of the horizontal section at the natural waist", **_NATURAL_WAIST,
       standard="ISO 7250-1 waist depth", aliases=["waist_depth", "waist_circumference_thickness"],
       binds=["lower_torso"]),
    _m("hip_breadth", "breadth", HIPS, "width of the horizontal section at the buttock points",
       landmarks=["gluteal_l"], plane=("horizontal", 0.0), standard="ISO 7250-1 hip breadth",
       aliases=["hip_circumference_breadth"], binds=["lower_torso"]),
    _m("hip_thickness", "depth", HIPS, "depth of the horizontal section at the buttock points",
       landmarks=["gluteal_l"], plane=("horizontal", 0.0), aliases=["hip_depth", "hip_circumference_thickness"],
       binds=["lower_torso"]),
    _m("thigh_circumference", "circumference", ["thigh_l"],
       "largest horizontal girth of the left thigh from just below the crotch to 25% of the way to the knee "
       "(below the gluteal fold)", landmarks=["crotch", "knee_lateral_l"], plane=("horizontal", 0.04),
       sweep=(0.04, 0.25, 6), standard="ISO 8559-1 thigh girth", aliases=["max_thigh_circumference", "thigh",
       "thigh_girth"], binds=_BOTH["thigh"]),
    _m("knee_circumference", "circumference", ("thigh_l", "calf_l"), "horizontal, at the lateral knee (mid-knee)",
       landmarks=["knee_lateral_l"], plane=("horizontal", 0.0), standard="ISO 8559-1 knee girth",
       aliases=["knee_girth", "knee"], binds=_BOTH["calf"]),
    _m("calf_circumference", "circumference", ["calf_l"],
       "largest horizontal girth of the calf, 45-75% of the way up from the malleolus to the knee",
       landmarks=["lateral_malleolus_l", "knee_lateral_l"], plane=("horizontal", 0.45), sweep=(0.45, 0.75, 5),
       standard="ISO 8559-1 calf girth", aliases=["calf_girth", "calf"], binds=_BOTH["calf"]),
    _m("ankle_circumference", "circumference", ["calf_l"],
       "smallest horizontal girth of the leg, 10-40% of the way up from the malleolus to the knee",
       landmarks=["lateral_malleolus_l", "knee_lateral_l"], plane=("horizontal", 0.1), sweep=(0.1, 0.4, 5),
       extremum="min", standard="ISO 8559-1 ankle girth (minimum leg girth)", aliases=["ankle_girth", "ankle"],
       binds=_BOTH["calf"]),
    _m("neck_circumference", "circumference", ["neck"],
       "across the mid-neck: half-way suprasternale-chin (front) and cervicale-nuchale (back), level across, "
       "round the neck only, not over the shoulders (the paper's 'check')",
       landmarks=["suprasternale", "chin", "cervicale", "nuchale"],
       plane=("front_back", 0.5), reach=0.07, standard="ISO 8559-1 neck girth (mid-neck)",
       aliases=["check_circumference", "neck_girth", "neck", "neck_girth_tape"], binds=["neck"]),
    _m("shoulder_breadth", "length", ["upper_torso"], "acromion to acromion, straight (biacromial)",
       landmarks=["acromion_l", "acromion_r"], standard="ISO 7250-1 biacromial breadth",
       aliases=["biacromial_breadth"], binds=["upper_torso"]),
    _m("upper_body_height", "height", TORSO, "vertical, crotch to cervicale", landmarks=["crotch", "cervicale"],
       aliases=["torso_height"], binds=TORSO),
]  # fmt: skip

_TAPE = [
    # Heights.
    _m("stature", "height", ["head", "foot_l", "foot_r"], "vertical, floor to top of head", landmarks=["top_of_head"],
       standard="ISO 7250-1 stature (body height)", aliases=["height", "body_height"]),
    _m("cervicale_height", "height", TORSO, "vertical, floor to cervicale", landmarks=["cervicale"],
       standard="ISO 7250-1 cervicale height"),
    _m("waist_height", "height", TORSO, "vertical, floor to the natural waist plane", **_NATURAL_WAIST,
       standard="ISO 8559-1 waist height", aliases=["natural_waist_height"]),
    _m("iliac_crest_height", "height", ["lower_torso"], "vertical, floor to the iliac crest (side waist)",
       landmarks=["iliac_crest_l"], standard="ISO 7250-1 iliac spine height (read at the crest)",
       aliases=["outer_waist_to_floor"]),
    _m("hip_height", "height", HIPS, "vertical, floor to the buttock points (the hip girth's level)",
       landmarks=["gluteal_l"], standard="ISO 8559-1 hip height"),
    _m("crotch_height", "height", ["lower_torso"], "vertical, floor to crotch", landmarks=["crotch"],
       standard="ISO 7250-1 crotch height"),
    _m("knee_height", "height", ("thigh_l", "calf_l"), "vertical, floor to the lateral knee",
       landmarks=["knee_lateral_l"], standard="ISO 8559-1 knee height"),
    # Weight.
    _m("weight", "weight", (), "enclosed volume x density (1000 kg/m³ by default)", standard="ISO 7250-1 body mass",
       aliases=["mass", "body_mass"]),
    # Girths.
    _m("chest_circumference", "circumference", ["upper_torso"], "horizontal, at the bust points (arms excluded)",
       landmarks=["nipple_l"], plane=("horizontal", 0.0), standard="ISO 8559-1 bust girth / chest girth",
       aliases=["bust_circumference", "chest", "bust", "chest_girth", "bust_girth"]),
    _m("underbust_circumference", "circumference", ["upper_torso"], "horizontal, 35% of the way bust point to navel",
       landmarks=["nipple_l", "omphalion"], plane=("horizontal", 0.35), pieces="largest",
       standard="ISO 8559-1 underbust girth", aliases=["underbust", "underbust_girth"]),
    _m("natural_waist_circumference", "circumference", TORSO, "horizontal, 15% of the way navel to bust point",
       **_NATURAL_WAIST, standard="ISO 8559-1 waist girth",
       aliases=["waist_circumference", "waist", "natural_waist", "waist_girth"]),
    _m("belly_button_waist_circumference", "circumference", TORSO, "horizontal, at the navel (omphalion)",
       landmarks=["omphalion"], plane=("horizontal", 0.0), aliases=["omphalion_waist_circumference", "belly_waist"]),
    _m("hip_circumference", "circumference", HIPS,
       "largest horizontal girth over the buttocks, from 40% below to 40% above the buttock point of the "
       "crotch-buttock interval", landmarks=["gluteal_l", "crotch"], plane=("horizontal", 0.0),
       sweep=(-0.4, 0.4, 7), standard="ISO 8559-1 hip girth", aliases=["max_hip_circumference", "hips", "hip",
       "hip_girth"]),
    _m("gluteal_hip_circumference", "circumference", HIPS, "horizontal, at the buttock points",
       landmarks=["gluteal_l"], plane=("horizontal", 0.0), aliases=["seat_circumference"]),
    # The base of the neck is where the neck part meets the torso's: a tape there lies on both.
    # Read level (bulging away from the landmarks' centre) on the neck part alone, its planes
    # ran along the part's edge and crossed a few faces, which came and went: on 6 of the
    # continuity benchmark's 20 lines it jumped by 11-46 mm, and on heavy bodies it read less
    # than the mid-neck girth (527 against 597 mm). Level on both parts, it read over the
    # shoulders (935 mm). Each link in the plane of the skin's normals at its ends, taut (a
    # tape pulled from landmark to landmark): no jumps on those lines; on 32 bodies (20 of the
    # population, 12 of its extremes) every link lay on convex skin and read within 0.45% of
    # the exact geodesic; 2-9 cm over the mid-neck girth on 28. On the template the front links
    # bridge the hollows above the collarbones (71.8 mm, the geodesic 75.7 mm), as a tape does.
    _m("neck_base_circumference", "surface", ("neck", "upper_torso"),
       "a tape round the base of the neck through the front neck point, the side neck points and the cervicale",
       landmarks=["suprasternale", "side_neck_point_l", "cervicale", "side_neck_point_r"],
       bulges=["normal"] * 4, taut=[0, 1, 2, 3], closed=True, standard="ISO 8559-1 neck base girth",
       aliases=["neck_base_girth"]),
    _m("elbow_circumference", "circumference", ("upper_arm_l", "forearm_l"), "normal to the forearm, at the radiale",
       landmarks=["radiale_l", "stylion_l"], plane=("axis", 0.0), band=0.05, standard="ISO 8559-1 elbow girth",
       aliases=["elbow_girth", "elbow"]),
    _m("wrist_circumference", "circumference", ("forearm_l", "hand_l"),
       "normal to the forearm, at the wrist bones (97% of the way radiale-stylion)",
       landmarks=["radiale_l", "stylion_l"], plane=("axis", 0.97), band=0.05, standard="ISO 8559-1 wrist girth",
       aliases=["wrist", "wrist_girth"]),
    _m("mid_thigh_circumference", "circumference", ["thigh_l"], "horizontal, half-way crotch to lateral knee",
       landmarks=["crotch", "knee_lateral_l"], plane=("horizontal", 0.5), standard="ISO 8559-1 middle thigh girth",
       aliases=["mid_thigh_girth", "mid_thigh"]),
    # Lengths along the skin.
    _m("shoulder_length", "surface", _ARM_PARTS, "side neck point to acromion over the shoulder",
       landmarks=["side_neck_point_l", "acromion_l"], bulges=["up"], taut=[0], standard="ISO 8559-1 shoulder length"),
    _m("across_back_width", "surface", ["upper_torso"],
       "over the back between the posterior armpit folds", landmarks=["back_armpit_fold_l", "back_armpit_fold_r"],
       bulges=["back"], standard="ISO 8559-1 back width (across back)", aliases=["across_back", "back_width"]),
    _m("arm_length", "surface", _ARM_PARTS,
       "acromion over the outside of the elbow (radiale) to the wrist (stylion), along the skin", landmarks=_ARM,
       bulges=["normal", "normal"], standard="ISO 8559-1 arm length",
       aliases=["sleeve_length", "sleeve_outseam", "shoulder_elbow_wrist"]),
    _m("side_neck_to_wrist_length", "surface", _ARM_PARTS,
       "side neck point over the acromion and the elbow to the wrist, along the skin",
       landmarks=["side_neck_point_l", *_ARM], bulges=["up", "normal", "normal"], taut=[0],
       standard="ISO 8559-1 neck shoulder elbow wrist length", aliases=["neck_shoulder_elbow_wrist_length"]),
    _m("cervicale_to_wrist_length", "surface", _ARM_PARTS,
       "cervicale over the shoulder (acromion) and the elbow to the wrist, along the skin",
       landmarks=["cervicale", *_ARM], bulges=["up_back", "normal", "normal"], taut=[0],
       standard="ISO 8559-1 cervicale to wrist length", aliases=["back_neck_to_wrist", "spine_to_wrist_length"]),
    _m("shoulder_to_mid_hand", "length", ("upper_arm_l", "forearm_l", "hand_l"),
       "acromion - radiale - stylion, then half-way stylion-dactylion, straight segments",
       landmarks=[*_ARM, "dactylion_l"], last_fraction=0.5),
    _m("back_waist_length", "surface", TORSO, "cervicale down the spine to the natural waist at the back",
       landmarks=["cervicale", "back_waist"], bulges=["back"], bridge=0.015, standard="ISO 8559-1 back waist length"),
    _m("front_waist_length", "surface", TORSO,
       "front neck point (suprasternale) down the centre front to the natural waist, bridging the bust",
       landmarks=["suprasternale", "front_waist"], bulges=["front"], bridge=0.02,
       standard="ISO 8559-1 front waist length (centre front)"),
    _m("neck_to_buttock_length", "surface", TORSO,
       "cervicale down the spine to the waist and on over the buttocks to their level (the buttock points)",
       landmarks=["cervicale", "back_waist", "buttock_back"], bulges=["back", "back"], bridge=0.015,
       aliases=["neck_to_gluteal_hip", "back_length_to_buttocks"]),
    _m("total_crotch_length", "surface", TORSO,
       "centre front waist down the midline through the crotch and up over the seat to the centre back waist",
       landmarks=["front_waist", "back_waist"], bulges=["down"], bridge=0.015, seat=("crotch", 0.05),
       standard="ISO 8559-1 total crotch length", aliases=["crotch_length", "total_rise"]),
    _m("outside_leg_length", "surface", ("lower_torso", "upper_torso", "thigh_l", "calf_l"),
       "side waist over the hip (trochanter) and down the outside of the leg over the knee to the ankle "
       "(lateral malleolus), then to the floor: along the leg, so the legs' spread in the A-pose does not shorten it",
       landmarks=["side_waist_l", "trochanter_l", "knee_lateral_l", "lateral_malleolus_l"],
       bulges=["left", "left", "left"], to_floor=True, standard="ISO 8559-1 outside leg length",
       aliases=["outseam", "outside_leg"]),
    _m("inside_leg_length", "surface", ("thigh_l", "calf_l"),
       "crotch down the inside of the leg over the inner knee to the inner ankle, then to the floor: along the "
       "leg, so the legs' spread in the A-pose does not shorten it", landmarks=["crotch", "knee_medial_l",
       "medial_malleolus_l"], bulges=["right", "right"], to_floor=True, standard="ISO 8559-1 inside leg length",
       aliases=["inseam", "inside_leg"]),
]  # fmt: skip

SEMANTIC_PARAMETERS: tuple[str, ...] = tuple(m.name for m in _SEMANTIC)
TAPE_MEASURES: tuple[str, ...] = tuple(m.name for m in _TAPE)
MEASUREMENTS: dict[str, Measurement] = {m.name: m for m in (*_SEMANTIC, *_TAPE)}
# The rigid parts each semantic parameter belongs to (paper §IV-B: "forearm length and
# circumference belong to the forearm part"): what the local mapping's masks φ read.
PARAMETER_PARTS: dict[str, tuple[str, ...]] = {m.name: m.binds for m in _SEMANTIC}


def _aliases() -> dict[str, str]:
    out: dict[str, str] = {}
    for m in MEASUREMENTS.values():
        for a in (m.name, *m.aliases):
            if a in out:  # a module invariant: one name, one quantity
                raise RuntimeError(f"{a!r} names both {out[a]} and {m.name}")
            out[a] = m.name
    return out


_ALIASES = _aliases()


def measurement_names(group: str = "all") -> tuple[str, ...]:
    """Canonical names: ``"semantic"`` (the paper's 23, in order), ``"tape"``, or ``"all"``.

    Example:
        >>> measurement_names("semantic")[:2]
        ('forearm_length', 'upper_arm_length')
    """
    if group == "semantic":
        return SEMANTIC_PARAMETERS
    if group == "tape":
        return TAPE_MEASURES
    if group == "all":
        return tuple(MEASUREMENTS)
    raise ValueError(f"group must be 'semantic', 'tape' or 'all', got {group!r}")


def _canonical(name) -> str:
    key = str(name).strip().lower().replace("-", "_").replace(" ", "_")
    if key not in _ALIASES:
        close = difflib.get_close_matches(key, list(_ALIASES), n=3, cutoff=0.5)
        hint = f" Did you mean {', '.join(close)}?" if close else ""
        raise InputError(f"unknown measurement {name!r}.{hint} See springjax.measurements.measurement_names().")
    return _ALIASES[key]


def resolve_names(names: str | Sequence[str] | None) -> tuple[str, ...]:
    """Canonical names for ``names`` (aliases accepted), each once; unknown names suggest the nearest.

    Example:
        >>> resolve_names(["waist", "calf_girth"])
        ('natural_waist_circumference', 'calf_circumference')
    """
    if names is None:
        return tuple(MEASUREMENTS)
    if isinstance(names, str):
        names = [names]
    return tuple(dict.fromkeys(_canonical(n) for n in names))


class ByName(dict):
    """A dict keyed by canonical measurement names whose lookups also take aliases (``d["waist"]``)."""

    def __missing__(self, key):
        try:
            canon = _canonical(key)
        except ValueError as err:
            raise KeyError(key) from err
        if canon == key or canon not in self:
            raise KeyError(key)
        return self[canon]


def check_one_name_per_quantity(names: Sequence[str] | Mapping[str, object]) -> None:
    """Raise if two of ``names`` are names of one quantity (``{"calf": a, "calf_girth": b}``).

    Two targets on one quantity contradict each other (or repeat each other); a fit must get one.

    Raises:
        InputError: (a ``ValueError``) naming the clashing names and the quantity they both name.

    Example:
        >>> check_one_name_per_quantity(["calf", "waist"])
        >>> check_one_name_per_quantity(["calf", "calf_girth"])  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        springjax.errors.InputError: 'calf' and 'calf_girth' are names of one measurement, calf_circumference: ...
    """
    seen: dict[str, str] = {}
    for n in names:
        canon = _canonical(n)
        if canon in seen:
            raise InputError(f"{seen[canon]!r} and {n!r} are names of one measurement, {canon}: give one of them")
        seen[canon] = str(n)
