"""Bodies in correspondence from MakeHuman's phenotype space, and a population sampler.

**Phenotype → body.** A body is ``base + Σᵢ wᵢ · targetᵢ`` over MakeHuman's shape targets.
The ``targets/macrodetails`` files are the corners of a multilinear phenotype space; each
file name lists the corner it belongs to (``universal-female-young-maxmuscle-minweight``),
and ``macrodetails/macro.json`` gives each variable's breakpoints. A corner's weight is the
product of one weight per variable, each a piecewise-linear "hat" of the variable's value:

==============  =========================================================================
variable        corner weights (value x in [0, 1])
==============  =========================================================================
gender          female 1 − x, male x
age             baby/child/young/old: hats with breakpoints 0, 0.1875, 0.5, 1 (MakeHuman's
                ages 1, 11, 25 and 90 years; see :func:`age_value`)
muscle, weight  min/average/max: hats with breakpoints 0, 0.5, 1; weight may go past 1 up to
                :data:`WEIGHT_MAX`, extrapolating the average → max segment (below)
height          minheight max(0, 1 − 2x), maxheight max(0, 2x − 1) (average: no target)
proportions     uncommonproportions max(0, 1 − 2x), idealproportions max(0, 2x − 1)
race            african, asian, caucasian: the three blend values divided by their sum
cupsize,        min/average/max hats with breakpoints 0, 0.5, 1 (breast targets exist
firmness        for the female corners only)
==============  =========================================================================

Families of targets and the variables whose weights multiply: ``{race}-{gender}-{age}``;
``universal-{gender}-{age}-{muscle}-{weight}``; ``height/{gender}-{age}-{muscle}-{weight}-{h}``;
``proportions/…-{p}``; ``breast/{gender}-{age}-{muscle}-{weight}-{cup}-{firmness}``. A
corner without a file (MakeHuman omits corners equal to the base) contributes nothing.

**Extrapolated weight.** MakeHuman's heaviest corner stops near BMI 23 (a 25-year-old of
average muscle and height), where real adults reach BMI 40–50. For x > 1 the weight
variable continues the segment from average to max weight linearly,
``w_average = 2 − 2x``, ``w_max = 2x − 1``: the body keeps moving along the direction
MakeHuman's own max-weight targets give it. How far that stays a valid body was measured
with :func:`body_problems` (``benchmarks/population.py``); :data:`WEIGHT_MAX` is the limit.

**Local edits** are MakeHuman's ``measure-*`` and ``*-scale-*`` modifiers of the body (not
the face), each a value in [−1, 1]: v > 0 applies the ``…-incr`` target with weight v, v < 0
the ``…-decr`` target with weight −v. Sided modifiers (arms, legs, feet, hands) have a left
and a right value.

Bodies are returned in metres, standing on the floor (lowest vertex at y = 0).
"""

import dataclasses
import difflib
import hashlib
import itertools
from collections.abc import Sequence
from functools import cache

import numpy as np
import scipy.sparse as sp

from . import assets, mesh, mpfb
from .store import FileCache, sparse_arrays, sparse_matrix
from .template import Template, load_template

__all__ = [
    "ANSUR_II",
    "ANSUR_II_STATURE_WEIGHT_CORRELATION",
    "CALIBRATED",
    "EDIT_GROUPS",
    "HEAVIER",
    "HEAVIER_SHARE",
    "HEAVIER_START",
    "HEAVIER_WEIGHT",
    "PHENOTYPE_NAMES",
    "BodyGenerator",
    "Population",
    "SexBuild",
    "age_value",
    "body_problems",
    "load_generator",
    "phenotype_weights",
    "population_fields",
    "sample_population",
    "sample_training_population",
]

PHENOTYPE_NAMES: tuple[str, ...] = (
    "gender",
    "age",
    "muscle",
    "weight",
    "height",
    "proportions",
    "african",
    "asian",
    "caucasian",
    "cupsize",
    "firmness",
)

# Modifier groups of target.json that shape the body (the face groups are left out).
EDIT_GROUPS = ("arms", "legs", "torso", "hip", "neck", "feet", "hands", "head")

_HAT3 = (0.0, 0.5, 1.0)
_CORNERS = {
    "gender": (("female", "male"), (0.0, 1.0)),
    "age": (("baby", "child", "young", "old"), (0.0, 0.1875, 0.5, 1.0)),
    "muscle": (("minmuscle", "averagemuscle", "maxmuscle"), _HAT3),
    "weight": (("minweight", "averageweight", "maxweight"), _HAT3),
    "cupsize": (("mincup", "averagecup", "maxcup"), _HAT3),
    "firmness": (("minfirmness", "averagefirmness", "maxfirmness"), _HAT3),
}


# How far the weight variable may be extrapolated past MakeHuman's max-weight corner (x = 1).
WEIGHT_MAX = 2.0


def _hats(x: np.ndarray, knots: tuple[float, ...]) -> np.ndarray:
    """Piecewise-linear partition of unity: (n, len(knots)) weights of x over the knots."""
    x = np.clip(np.asarray(x, dtype=np.float64), knots[0], knots[-1])
    out = np.zeros((len(x), len(knots)))
    for k in range(len(knots) - 1):
        lo, hi = knots[k], knots[k + 1]
        inside = (x >= lo) & (x <= hi) if k == len(knots) - 2 else (x >= lo) & (x < hi)
        t = (x - lo) / (hi - lo)
        out[inside, k] += 1 - t[inside]
        out[inside, k + 1] += t[inside]
    return out


def variable_weights(name: str, x: np.ndarray) -> dict[str, np.ndarray]:
    """Weights of each corner of one phenotype variable, ``{corner name: (n,) weights}``."""
    x = np.asarray(x, dtype=np.float64)
    if name == "height":
        return {"minheight": np.maximum(0, 1 - 2 * x), "maxheight": np.maximum(0, 2 * x - 1)}
    if name == "proportions":
        return {"uncommonproportions": np.maximum(0, 1 - 2 * x), "idealproportions": np.maximum(0, 2 * x - 1)}
    names, knots = _CORNERS[name]
    w = _hats(x, knots)
    out = {n: w[:, i] for i, n in enumerate(names)}
    if name == "weight":  # past the max corner: continue the average -> max segment
        over = x > 1.0
        out["averageweight"] = np.where(over, 2.0 - 2.0 * x, out["averageweight"])
        out["maxweight"] = np.where(over, 2.0 * x - 1.0, out["maxweight"])
    return out


def age_value(years) -> np.ndarray:
    """MakeHuman's age value in [0, 1] for an age in years (1 → 0, 11 → 0.1875, 25 → 0.5, 90 → 1)."""
    y = np.asarray(years, dtype=np.float64)
    return np.asarray(np.interp(y, [1.0, 11.0, 25.0, 90.0], [0.0, 0.1875, 0.5, 1.0]))


def _check_phenotypes(phenotypes: np.ndarray) -> np.ndarray:
    p = np.asarray(phenotypes, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != len(PHENOTYPE_NAMES):
        raise ValueError(f"phenotypes must have shape (n, {len(PHENOTYPE_NAMES)}) ({', '.join(PHENOTYPE_NAMES)})")
    if not np.isfinite(p).all():
        raise ValueError("phenotypes contain NaN or Inf")
    upper = np.ones(p.shape[1])
    upper[PHENOTYPE_NAMES.index("weight")] = WEIGHT_MAX
    bad = (p < 0) | (p > upper)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ValueError(
            f"phenotype {PHENOTYPE_NAMES[j]!r} of body {i} is {p[i, j]:g}; values must lie in [0, {upper[j]:g}]"
        )
    if (p[:, 6:9].sum(axis=1) <= 0).any():
        raise ValueError("the race blend (african, asian, caucasian) must not be all zero")
    return p


def phenotype_weights(phenotypes: np.ndarray) -> dict[str, np.ndarray]:
    """Weight of every macro corner target for each body: ``{target name: (n,) weights}``.

    Args:
        phenotypes: (n, 11) values in [0, 1] in the order of :data:`PHENOTYPE_NAMES` (weight
            up to :data:`WEIGHT_MAX`).
    """
    p = _check_phenotypes(phenotypes)
    col = {n: p[:, i] for i, n in enumerate(PHENOTYPE_NAMES)}
    gw = {v: variable_weights(v, col[v]) for v in ("gender", "age", "muscle", "weight", "height", "proportions")}
    race = p[:, 6:9] / p[:, 6:9].sum(axis=1, keepdims=True)
    races = dict(zip(("african", "asian", "caucasian"), race.T, strict=True))
    cup, firm = variable_weights("cupsize", col["cupsize"]), variable_weights("firmness", col["firmness"])
    out: dict[str, np.ndarray] = {}
    for g, a in itertools.product(gw["gender"], gw["age"]):
        ga = gw["gender"][g] * gw["age"][a]
        for r, rw in races.items():
            out[f"macrodetails/{r}-{g}-{a}"] = rw * ga
        for m, w in itertools.product(gw["muscle"], gw["weight"]):
            gamw = ga * gw["muscle"][m] * gw["weight"][w]
            stem = f"{g}-{a}-{m}-{w}"
            out[f"macrodetails/universal-{stem}"] = gamw
            for h, hw in gw["height"].items():
                out[f"macrodetails/height/{stem}-{h}"] = gamw * hw
            for q, qw in gw["proportions"].items():
                out[f"macrodetails/proportions/{stem}-{q}"] = gamw * qw
            for c, f in itertools.product(cup, firm):
                out[f"breast/{stem}-{c}-{f}"] = gamw * cup[c] * firm[f]
    return out


@dataclasses.dataclass(frozen=True)
class Modifier:
    """One local edit: ``value > 0`` applies ``positive`` with weight value, ``< 0`` ``negative``."""

    name: str
    positive: str
    negative: str


@cache
def edit_modifiers() -> tuple[Modifier, ...]:
    """The body-shape modifiers of ``targets/target.json`` (groups :data:`EDIT_GROUPS`)."""
    cat = mpfb.load_target_catalogue()
    names = set(mpfb.list_targets())
    mods = []
    for group in EDIT_GROUPS:
        for c in cat[group]["categories"]:
            if "measure" not in c["name"] and "scale" not in c["name"]:
                continue
            base = c["name"].removesuffix("-decr-incr")
            opp = c["opposites"]
            sides = (("l", "left"), ("r", "right")) if c["has_left_and_right"] else (("", "unsided"),)
            for short, side in sides:
                pos, neg = f"{group}/{opp[f'positive-{side}']}", f"{group}/{opp[f'negative-{side}']}"
                if pos in names and neg in names:
                    mods.append(Modifier(f"{group}/{base}" + (f"-{short}" if short else ""), pos, neg))
    return tuple(mods)


class BodyGenerator:
    """Turns phenotypes and local edits into vertices: ``base + W @ T`` (see the module docstring).

    The targets are held as one sparse CSR matrix T (targets × 3V, float32, metres). The
    product with the weights is done in chunks as a dense GEMM over the targets actually
    used, because the macro corners touch 99% of the vertices: densifying those rows costs
    ~100 MB and is many times faster than the sparse product (``benchmarks/population.py``).
    """

    def __init__(self, template: Template | None = None):
        self.template = template or load_template()
        n_v = self.template.n_vertices
        available = set(mpfb.list_targets())
        probe = phenotype_weights(np.full((1, len(PHENOTYPE_NAMES)), 0.5))
        macro = [n for n in probe if n in available]
        self.modifiers = edit_modifiers()
        edit_targets = [t for m in self.modifiers for t in (m.positive, m.negative)]
        self.target_names: tuple[str, ...] = tuple(macro + edit_targets)
        self._index = {n: i for i, n in enumerate(self.target_names)}
        self.targets = _cached_target_matrix(self.target_names, n_v)
        self.base = np.asarray(self.template.vertices, dtype=np.float64).reshape(-1)
        self._dense: np.ndarray | None = None

    @property
    def edit_names(self) -> tuple[str, ...]:
        """Names of the local edits, in the column order of ``edits`` arrays."""
        return tuple(m.name for m in self.modifiers)

    def weights(self, phenotypes: np.ndarray, edits: np.ndarray | None = None) -> np.ndarray:
        """(n, n_targets) weight matrix W for phenotypes (n, 11) and edits (n, n_edits) in [−1, 1]."""
        p = _check_phenotypes(phenotypes)
        n = len(p)
        w = np.zeros((n, len(self.target_names)))
        for name, val in phenotype_weights(p).items():
            j = self._index.get(name)
            if j is not None:
                w[:, j] = val
        if edits is not None:
            e = np.asarray(edits, dtype=np.float64)
            if e.shape != (n, len(self.modifiers)):
                raise ValueError(f"edits must have shape ({n}, {len(self.modifiers)}), got {e.shape}")
            if not np.isfinite(e).all() or (np.abs(e) > 1).any():
                raise ValueError("edit values must be finite and lie in [-1, 1]")
            for k, m in enumerate(self.modifiers):
                w[:, self._index[m.positive]] = np.maximum(e[:, k], 0)
                w[:, self._index[m.negative]] = np.maximum(-e[:, k], 0)
        return w

    def edits_from_dict(self, values: dict[str, float], n: int = 1) -> np.ndarray:
        """An (n, n_edits) edit array from ``{edit name: value}`` (unknown names are an error)."""
        e = np.zeros((n, len(self.modifiers)))
        names = self.edit_names
        for k, v in values.items():
            if k not in names:
                close = difflib.get_close_matches(k, names, n=3)
                hint = f" Did you mean {', '.join(close)}?" if close else ""
                raise ValueError(f"unknown edit {k!r}.{hint}")
            e[:, names.index(k)] = v
        return e

    def bodies(self, phenotypes: np.ndarray, edits: np.ndarray | None = None, *, chunk: int = 100) -> np.ndarray:
        """Vertices (n, V, 3) float32 in metres, each body standing on y = 0."""
        return self.bodies_from_weights(self.weights(phenotypes, edits), chunk=chunk)

    def bodies_from_weights(self, weights: np.ndarray, *, chunk: int = 100) -> np.ndarray:
        """``base + W @ T`` for a (n, n_targets) weight matrix W (:meth:`weights`), on y = 0.

        Takes any weights, also those no phenotype in range gives (an extrapolation study).
        """
        w = np.asarray(weights, dtype=np.float32)
        if w.ndim != 2 or w.shape[1] != len(self.target_names):
            raise ValueError(f"weights must have shape (n, {len(self.target_names)}), got {w.shape}")
        if self._dense is None:
            self._dense = self.targets.toarray()
        out = np.empty((len(w), self.template.n_vertices, 3), dtype=np.float32)
        base = self.base.astype(np.float32)
        for s in range(0, len(w), chunk):
            wc = w[s : s + chunk]
            # Each body by itself (its own targets, in a fixed order): a body's vertices are then
            # the same bits whichever batch it is drawn in; a batched product is not (BLAS sums
            # in an order that depends on the batch's shape and on the targets any body uses).
            flat = np.empty((len(wc), base.size), dtype=np.float32)
            for i, row in enumerate(wc):
                used = np.flatnonzero(row)
                flat[i] = row[used] @ self._dense[used] + base
            v = flat.reshape(len(wc), -1, 3)
            v[..., 1] -= v[..., 1].min(axis=1, keepdims=True)
            out[s : s + chunk] = v
        return out


_TARGET_CACHE_VERSION = 1


def _build_target_matrix(names: tuple[str, ...], n_vertices: int) -> sp.csr_matrix:
    rows, cols, vals = [], [], []
    for i, name in enumerate(names):
        t = mpfb.load_target(name)
        keep = t.indices < n_vertices
        idx = t.indices[keep]
        rows.append(np.full(3 * len(idx), i))
        cols.append((3 * idx[:, None] + np.arange(3)).reshape(-1))
        vals.append((t.offsets[keep] * mpfb.DECIMETRE).reshape(-1))
    return sp.csr_matrix(
        (np.concatenate(vals).astype(np.float32), (np.concatenate(rows), np.concatenate(cols))),
        shape=(len(names), 3 * n_vertices),
    )


_TARGET_CACHE = FileCache(assets.cache_dir, "targets")


def _cached_target_matrix(names: tuple[str, ...], n_vertices: int) -> sp.csr_matrix:
    """The targets as CSR, read from (or written to) the springjax cache.

    Parsing the ~700 gzip text files is slow; the cached matrix loads in well under a second.
    The cache file is keyed by the data wheel's hash and the list of target names, and rebuilt
    when it does not load or does not match (:class:`springjax.store.FileCache`).
    """
    key = hashlib.sha256(
        "\n".join([assets.WHEEL_SHA256, str(_TARGET_CACHE_VERSION), str(n_vertices), *names]).encode()
    ).hexdigest()[:16]

    def build() -> dict[str, np.ndarray]:
        return sparse_arrays(_build_target_matrix(names, n_vertices))

    a = _TARGET_CACHE.get(key, build, valid=lambda a: tuple(a["shape"]) == (len(names), 3 * n_vertices))
    return sparse_matrix(a)


@cache
def load_generator() -> BodyGenerator:
    """The :class:`BodyGenerator` of the default template (built once per process)."""
    return BodyGenerator()


@dataclasses.dataclass(frozen=True)
class Population:
    """Bodies in correspondence with the template, and the values that made each one.

    Attributes:
        vertices: (n, V, 3) float32, metres, each body standing on y = 0.
        phenotypes: (n, 11) values in [0, 1], columns :data:`PHENOTYPE_NAMES`.
        edits: (n, n_edits) local-edit values in [−1, 1], columns ``edit_names``.
        sex: (n,) ``"female"`` / ``"male"``.
        age_years: (n,) the sampled age in years.
        edit_names: names of the edit columns.
        seed: the sampler seed; body i depends only on (seed, i).
        indices: (n,) the body index i of each row (rows are ``range(start, start + n)``).
        resampled: (n,) how many draws of body i failed :func:`body_problems` before the
            one kept (0 for almost every body).
    """

    vertices: np.ndarray
    phenotypes: np.ndarray
    edits: np.ndarray
    sex: np.ndarray
    age_years: np.ndarray
    edit_names: tuple[str, ...]
    seed: int
    indices: np.ndarray
    resampled: np.ndarray

    def __len__(self) -> int:
        return len(self.vertices)


# ANSUR II, the 2012 US Army anthropometric survey, public release: Gordon C.C. et al. (2014),
# "2012 Anthropometric Survey of U.S. Army Personnel: Methods and Summary Statistics",
# NATICK/TR-15/007, and its public data files (1,986 women, 4,082 men). Mean and standard
# deviation per sex, metres and kilograms. Survey names: stature, weightkg, chestcircumference
# (at the bust point / nipple), waistcircumference (at the omphalion), buttockcircumference
# (at the buttocks' greatest protrusion) and thighcircumference (just below the gluteal fold).
# The thigh's standard deviation is not typed in: we had no copy of it we could check.
ANSUR_II: dict[str, dict[str, tuple[float, float | None]]] = {
    "female": {
        "stature": (1.6285, 0.0642),
        "weight": (67.76, 10.98),
        "chest_circumference": (0.9469, 0.0827),
        "belly_button_waist_circumference": (0.8609, 0.1000),
        "hip_circumference": (1.0212, 0.0759),
        "thigh_circumference": (0.6161, None),
    },
    "male": {
        "stature": (1.7562, 0.0686),
        "weight": (85.52, 14.22),
        "chest_circumference": (1.0587, 0.0874),
        "belly_button_waist_circumference": (0.9406, 0.1117),
        "hip_circumference": (1.0195, 0.0767),
        "thigh_circumference": (0.6251, None),
    },
}
"""Survey statistics the default sampler is calibrated to: ``{sex: {measurement: (mean, sd)}}``.

Each key is the springjax measurement taken as the survey defines it: ``belly_button_waist_circumference``
is the survey's waist (at the omphalion), ``hip_circumference`` its buttock circumference.
"""

# The stature-weight correlation per sex, from the same public files (the survey's regression
# of weight on stature, slope b: r = b · sd_stature / sd_weight).
ANSUR_II_STATURE_WEIGHT_CORRELATION = {"female": 0.53, "male": 0.47}


@dataclasses.dataclass(frozen=True)
class SexBuild:
    """How one sex's bodies are drawn: stature and build, calibrated to :data:`ANSUR_II`.

    Each body draws one *build* factor b ~ N(0, 1). The weight variable is
    ``clip(weight[0] + weight[1] · b + weight_per_height · z_h, 0, WEIGHT_MAX)`` (z_h: the
    height draw in sds), and each girth edit of
    ``girth_edits`` ``(edit name, offset, loading)`` is ``offset + loading · b`` plus its own
    noise N(0, ``girth_edit_sd``). One factor moves the weight and every girth together, as
    body fat does, so the girths stay correlated with each other and with weight; the
    independent noise of every other edit is N(0, ``edit_sd``).

    Attributes:
        height: (mean, sd) of the height variable (a truncated normal on [0, 1]).
        weight: (mean, sd) of the weight variable, in units of MakeHuman's weight scale.
        muscle: (mean, sd) of the muscle variable.
        girth_edits: ``(edit name, offset, loading on b)`` per girth edit.
        edit_sd: sd of the other local edits (the vertical ones use
            ``SamplerSettings.vertical_edit_sd``).
        girth_edit_sd: sd of the girth edits' own noise.
        weight_per_height: added to the weight variable per sd of the body's height draw
            (negative: taller bodies are less heavy than a scaled-up copy, since MakeHuman's
            height targets grow every girth with stature; it sets the stature-weight correlation).
    """

    height: tuple[float, float]
    weight: tuple[float, float]
    muscle: tuple[float, float] = (0.5, 0.2)
    girth_edits: tuple[tuple[str, float, float], ...] = ()
    edit_sd: float = 0.25
    girth_edit_sd: float = 0.1
    weight_per_height: float = 0.0


# Calibrated by `python scripts/calibrate_population.py --n 600 --seed 13 --refine` against
# ANSUR_II (see there); `python benchmarks/population.py` checks them on 3,000 fresh bodies.
CALIBRATED: dict[str, SexBuild] = {
    "female": SexBuild(
        height=(0.5318, 0.0268),
        weight=(0.9547, 0.2127),
        girth_edits=(
            ("torso/measure-waist-circ", 0.7184, 0.0),
            ("torso/measure-hips-circ", -0.1566, 0.1324),
            ("legs/measure-thigh-circ", 0.5998, 0.0),
            ("torso/measure-bust-circ", 0.1881, 0.1299),
        ),
        edit_sd=0.1356,
        weight_per_height=-0.0059,
    ),
    "male": SexBuild(
        height=(0.5365, 0.0249),
        weight=(0.9880, 0.2010),
        girth_edits=(
            ("torso/measure-waist-circ", 0.2729, 0.1238),
            ("torso/measure-hips-circ", -0.2182, 0.0016),
            ("legs/measure-thigh-circ", 0.3808, 0.0),
            ("torso/measure-bust-circ", 0.1177, 0.1230),
        ),
        edit_sd=0.0694,
        weight_per_height=-0.0027,
    ),
}


@dataclasses.dataclass(frozen=True)
class SamplerSettings:
    """Distributions of :func:`sample_population` (every value is a documented default).

    Per sex, stature, weight, muscle and the girth edits follow :class:`SexBuild`
    (``female``/``male``, calibrated to a survey of adults, :data:`ANSUR_II`). ``height``,
    ``weight`` or ``muscle`` given here override both sexes' values (``weight`` keeps the
    build factor: ``mean + sd · b``). The other phenotype values are drawn per body from
    truncated normals on [0, 1] (``(mean, sd)``); ages uniformly in years; the race blend from
    a flat Dirichlet; each local edit from N(0, edit sd) (the sex's ``SexBuild.edit_sd``,
    or ``edit_sd`` here if given) clipped to [−1, 1], left and
    right equal unless ``asymmetry_sd`` > 0 adds an independent N(0, asymmetry_sd) per side.
    Edits that change lengths along the body's axis (``*-height``, ``*-scale-vert``,
    ``*-dist`` along the spine) use the smaller ``vertical_edit_sd``: at 0.25 they alone
    spread stature by ±8 cm (sd), twice the spread the height variable is meant to set.
    Every body is checked with :func:`body_problems` and drawn again (from the stream
    ``(seed, i, attempt)``) if it fails, at most ``max_attempts`` times.
    """

    sex: str = "both"
    age_range: tuple[float, float] = (18.0, 80.0)
    female: SexBuild = CALIBRATED["female"]
    male: SexBuild = CALIBRATED["male"]
    height: tuple[float, float] | None = None
    weight: tuple[float, float] | None = None
    muscle: tuple[float, float] | None = None
    proportions: tuple[float, float] = (0.6, 0.2)
    cupsize: tuple[float, float] = (0.5, 0.2)
    firmness: tuple[float, float] = (0.5, 0.2)
    gender_spread: float = 0.05
    edit_sd: float | None = None
    vertical_edit_sd: float = 0.1
    asymmetry_sd: float = 0.0
    max_attempts: int = 20

    def __post_init__(self):
        if self.sex not in ("both", "female", "male"):
            raise ValueError(f"sex must be 'both', 'female' or 'male', got {self.sex!r}")
        lo, hi = self.age_range
        if not 18 <= lo <= hi <= 90:
            raise ValueError(f"age_range must lie within 18..90 years, got {self.age_range}")
        if min(self.edit_sd or 0.0, self.vertical_edit_sd, self.asymmetry_sd) < 0:
            raise ValueError("edit_sd, vertical_edit_sd and asymmetry_sd must be >= 0")
        if self.max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {self.max_attempts}")

    def build(self, sex: str) -> SexBuild:
        """The :class:`SexBuild` of ``sex`` with this object's overrides applied."""
        b = self.female if sex == "female" else self.male
        over = {k: getattr(self, k) for k in ("height", "weight", "muscle", "edit_sd") if getattr(self, k) is not None}
        return dataclasses.replace(b, **over) if over else b


_VERTICAL = (
    "measure-lowerleg-height",
    "measure-upperleg-height",
    "measure-neck-height",
    "measure-napetowaist-dist",
    "measure-waisttohip-dist",
)


def _truncnorm(rng: np.random.Generator, mean: float, sd: float) -> float:
    for _ in range(100):
        x = rng.normal(mean, sd)
        if 0.0 <= x <= 1.0:
            return float(x)
    return float(np.clip(mean, 0.0, 1.0))


def sample_parameters(
    indices: np.ndarray,
    seed: int,
    settings: SamplerSettings,
    modifiers: tuple[Modifier, ...],
    attempts: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Phenotypes, edits, sex and age of bodies ``indices``.

    Body i's first draw uses only the random stream (seed, i); its redraw number a > 0
    (``attempts[row]``, after a body that failed :func:`body_problems`) uses (seed, i, a).
    """
    n = len(indices)
    attempts = np.zeros(n, dtype=np.int64) if attempts is None else np.asarray(attempts)
    ph = np.zeros((n, len(PHENOTYPE_NAMES)))
    ed = np.zeros((n, len(modifiers)))
    sex = np.empty(n, dtype="<U6")
    ages = np.zeros(n)
    vertical = np.array([m.name.split("/")[1].startswith(_VERTICAL) or "-scale-vert" in m.name for m in modifiers])
    column = {m.name: k for k, m in enumerate(modifiers)}
    sided: dict[str, list[int]] = {}
    for k, m in enumerate(modifiers):
        if m.name.endswith(("-l", "-r")):
            sided.setdefault(m.name[:-2], []).append(k)
    builds = {s: settings.build(s) for s in ("female", "male")}
    sd_per_edit = {}
    for s, build in builds.items():
        sd_per_edit[s] = np.where(vertical, settings.vertical_edit_sd, build.edit_sd)
        for name, _, _ in build.girth_edits:
            sd_per_edit[s][column[name]] = build.girth_edit_sd
    for row, i in enumerate(indices):
        a = int(attempts[row])
        rng = np.random.default_rng([seed, int(i)] if a == 0 else [seed, int(i), a])
        s = settings.sex if settings.sex != "both" else ("female" if rng.random() < 0.5 else "male")
        build = builds[s]
        g = abs(rng.normal(0, settings.gender_spread))
        gender = min(g, 1.0) if s == "female" else max(1.0 - g, 0.0)
        years = rng.uniform(*settings.age_range)
        race = rng.dirichlet(np.ones(3))
        b = rng.normal()
        muscle = _truncnorm(rng, *build.muscle)
        height = _truncnorm(rng, *build.height)
        z_height = (height - build.height[0]) / build.height[1] if build.height[1] > 0 else 0.0
        ph[row] = [
            gender,
            float(age_value(years)),
            muscle,
            float(np.clip(build.weight[0] + build.weight[1] * b + build.weight_per_height * z_height, 0.0, WEIGHT_MAX)),
            height,
            _truncnorm(rng, *settings.proportions),
            *race,
            _truncnorm(rng, *settings.cupsize),
            _truncnorm(rng, *settings.firmness),
        ]
        e = rng.normal(0, 1, len(modifiers)) * sd_per_edit[s]
        for name, offset, loading in build.girth_edits:
            e[column[name]] += offset + loading * b
        for ks in sided.values():  # symmetric by default: right = left (+ asymmetry)
            e[ks] = e[ks[0]] + (rng.normal(0, settings.asymmetry_sd, len(ks)) if settings.asymmetry_sd else 0)
        ed[row] = np.clip(e, -1, 1)
        sex[row] = s
        ages[row] = years
    return ph, ed, sex, ages


# Validity bounds of body_problems. The stock MakeHuman corners (weight ≤ 1, |edits| ≤ 1)
# give edge lengths 0.026–6.3× the template's and up to 34 faces turned by more than 120°
# (hands, toes, folds under the breasts; 400 bodies of the old default sampler): the bounds
# sit beyond those, so they catch a body that broke, not one that is merely unusual.
EDGE_RATIO_BOUNDS = (0.015, 10.0)
MAX_TURNED_FACES = 60


def body_problems(vertices: np.ndarray, template: Template | None = None) -> list[str]:
    """What is wrong with each body, ``""`` where nothing is: the sampler's validity check.

    Three cheap tests per body, each against the template in correspondence:

    * its enclosed volume ``Σ_f (a_f × b_f) · c_f / 6`` is positive (it is not inside out);
    * every edge's length over the template's lies within :data:`EDGE_RATIO_BOUNDS`
      (no edge collapsed or torn out);
    * at most :data:`MAX_TURNED_FACES` faces have a normal turned by more than 120° from the
      template's (``n · n₀ < −0.5``: faces folded over or inverted).

    Args:
        vertices: (n, V, 3) or (V, 3) bodies in correspondence with the template.
        template: the template (default: the MakeHuman template).

    Returns:
        One string per body: ``""`` if it passed, otherwise the failed tests.
    """
    t = template or load_template()
    v = np.asarray(vertices, dtype=np.float64)
    v = v[None] if v.ndim == 2 else v
    faces = t.faces
    e = mesh.edges(faces)
    v0 = np.asarray(t.vertices, dtype=np.float64)
    len0 = np.linalg.norm(v0[e[:, 0]] - v0[e[:, 1]], axis=1)
    n0 = mesh.face_normals(v0, faces)
    out = []
    for body in v:
        problems = []
        volume = mesh.signed_volume(body, faces)
        if not volume > 0:
            problems.append(f"volume {volume:.3g} m³ is not positive")
        ratio = np.linalg.norm(body[e[:, 0]] - body[e[:, 1]], axis=1) / len0
        lo, hi = EDGE_RATIO_BOUNDS
        if not (ratio.min() >= lo and ratio.max() <= hi):
            problems.append(f"edge lengths {ratio.min():.3g}–{ratio.max():.3g}× the template's (bounds {lo}–{hi})")
        turned = int(((mesh.face_normals(body, faces) * n0).sum(axis=1) < -0.5).sum())
        if turned > MAX_TURNED_FACES:
            problems.append(f"{turned} faces turned over (at most {MAX_TURNED_FACES})")
        out.append("; ".join(problems))
    return out


def sample_population(
    n: int,
    *,
    seed: int = 0,
    start: int = 0,
    settings: SamplerSettings | None = None,
) -> Population:
    """Sample ``n`` adult bodies in correspondence with the template.

    Each body is an independent draw from its own random stream ``(seed, i)``, so body i is
    the same whether it is drawn in a population of 114 or 3,000, and a build can be split
    into chunks (``start``) and resumed. A body that fails :func:`body_problems` is drawn
    again from ``(seed, i, 1)``, ``(seed, i, 2)``, …; ``Population.resampled`` counts those.

    Args:
        n: number of bodies (> 0).
        seed: the population's seed.
        start: index of the first body (the rows are bodies ``start … start + n − 1``).
        settings: a :class:`SamplerSettings` (default: ``SamplerSettings()``), e.g.
            ``SamplerSettings(sex="female", asymmetry_sd=0.1)``.

    Returns:
        A :class:`Population` (vertices (n, 13380, 3) float32, metres).

    Raises:
        RuntimeError: a body failed the check ``settings.max_attempts`` times (settings far
            outside what the phenotype space can build).

    Example:
        >>> pop = sample_population(12, seed=0)
        >>> pop.vertices.shape
        (12, 13380, 3)
    """
    if not isinstance(n, int | np.integer) or n <= 0:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if start < 0:
        raise ValueError(f"start must be >= 0, got {start}")
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    settings = settings or SamplerSettings()
    gen = load_generator()
    idx = np.arange(start, start + n)
    attempts = np.zeros(n, dtype=np.int64)
    ph, ed, sex, ages = sample_parameters(idx, seed, settings, gen.modifiers)
    vertices = gen.bodies(ph, ed)
    todo = np.arange(n)
    while True:
        problems = body_problems(vertices[todo], gen.template)
        failed = [p for p in problems if p]
        todo = todo[[bool(p) for p in problems]]
        if not len(todo):
            break
        attempts[todo] += 1
        if attempts[todo].max() >= settings.max_attempts:
            k = int(np.argmax(attempts[todo]))
            raise RuntimeError(
                f"body {idx[todo[k]]} failed the validity check {settings.max_attempts} times "
                f"(last: {failed[k]}); the sampler settings ask for bodies the phenotype space cannot build"
            )
        p2, e2, s2, a2 = sample_parameters(idx[todo], seed, settings, gen.modifiers, attempts[todo])
        ph[todo], ed[todo], sex[todo], ages[todo] = p2, e2, s2, a2
        vertices[todo] = gen.bodies(p2, e2)
    return Population(
        vertices=vertices,
        phenotypes=ph.astype(np.float32),
        edits=ed.astype(np.float32),
        sex=sex,
        age_years=ages.astype(np.float32),
        edit_names=gen.edit_names,
        seed=int(seed),
        indices=idx,
        resampled=attempts,
    )


# The default model's training bodies. The calibrated sampler follows ANSUR II, a survey of
# soldiers (13% of its bodies have a BMI of 30 or more, 3% of 35 or more); the people whose
# tape measurements are fitted are broader and heavier, and a model trained on the calibrated
# bodies alone cannot take their shape (README, "Who the default model is for").
HEAVIER_SHARE = 0.2
HEAVIER_WEIGHT = (1.4, 0.3)  # the heavier bodies' weight variable, (mean, sd), both sexes
HEAVIER = SamplerSettings(weight=HEAVIER_WEIGHT)
HEAVIER_START = 1_000_000  # the heavier bodies' indices in the stream: never a calibrated body's


def sample_training_population(n: int, *, seed: int = 0) -> Population:
    """The default model's training bodies: the calibrated population, a share of it heavier.

    Rows 0 … n − m − 1 are ``sample_population(n − m, seed=seed)`` (bodies 0 … n − m − 1 of
    the calibrated stream); the last m = round(:data:`HEAVIER_SHARE` · n) rows are bodies
    :data:`HEAVIER_START` … of the same seed drawn with :data:`HEAVIER`, whose weight variable
    is N(1.4, 0.3) (the calibrated sexes': N(0.95, 0.21) and N(0.99, 0.20)). The calibrated
    stream from body n − m on is never trained on: the held-out bodies of the benchmarks
    (``start=3000``) stay unseen. ``Population.indices`` says which body each row is.

    Example:
        >>> pop = sample_training_population(5, seed=0)
        >>> pop.indices.tolist()
        [0, 1, 2, 3, 1000000]
    """
    if not isinstance(n, int | np.integer) or n <= 0:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    m = round(HEAVIER_SHARE * n)
    calibrated = sample_population(n - m, seed=seed)
    if m == 0:
        return calibrated
    heavier = sample_population(m, seed=seed, start=HEAVIER_START, settings=HEAVIER)
    return Population(**population_fields([calibrated, heavier], calibrated.seed))


def population_fields(parts: Sequence[Population], seed: int) -> dict:
    """The fields of one :class:`Population` made of ``parts``, their rows in order, with ``seed``
    (chunks of a dataset, or the training population's calibrated and heavier bodies)."""
    return dict(
        vertices=np.concatenate([p.vertices for p in parts]),
        phenotypes=np.concatenate([p.phenotypes for p in parts]),
        edits=np.concatenate([p.edits for p in parts]),
        sex=np.concatenate([p.sex for p in parts]),
        age_years=np.concatenate([p.age_years for p in parts]),
        edit_names=parts[0].edit_names,
        seed=seed,
        indices=np.concatenate([p.indices for p in parts]),
        resampled=np.concatenate([p.resampled for p in parts]),
    )
