"""Calibrate the default population sampler to a survey of adults (``population.ANSUR_II``).

Run: python scripts/calibrate_population.py [--n 600] [--seed 13] [--refine]

Per sex, 13 numbers of :class:`springjax.population.SexBuild` (height mean and sd, weight
mean and sd, the offset and loading of the waist, hip, thigh and bust girth edits, the thigh
edit with no loading, the sd of the other edits, and the weight variable's coupling to
height) are solved for so that the sampled bodies' stature, weight, chest, waist and hip
have the survey's mean and sd, the thigh its mean, and stature and weight the survey's
correlation ρ (12 residuals):

    r = [(mean_k − μ_k) / σ_k,  sd_k / σ_k − 1,  (corr − ρ) / 0.5]

Each residual counts only beyond a band (``BAND``), and a last term prefers the most
local-edit noise (``DIVERSITY · (0.25 − edit_sd)``): ``‖soft(r, BAND)‖² + that² → min``,
with scipy's bounded least squares (finite-difference Jacobian). Every evaluation draws the
same n bodies (same seed, same random streams), so the residuals are smooth in the numbers.
It prints the SexBuild values to paste into ``population.CALIBRATED``; the check against
fresh bodies is ``benchmarks/population.py``.
"""

import argparse
import dataclasses

import numpy as np
from scipy.optimize import least_squares

import springjax as sj
from springjax.population import (
    ANSUR_II,
    ANSUR_II_STATURE_WEIGHT_CORRELATION,
    CALIBRATED,
    SamplerSettings,
    SexBuild,
    load_generator,
    sample_parameters,
)

GIRTH_EDITS = (
    "torso/measure-waist-circ",
    "torso/measure-hips-circ",
    "legs/measure-thigh-circ",
    "torso/measure-bust-circ",
)
LOADED = (0, 1, 3)  # waist, hips, bust carry the build factor; the thigh follows weight
NAMES = tuple(ANSUR_II["female"])


def build_from(theta: np.ndarray) -> SexBuild:
    h_m, h_s, w_m, w_s, *c = theta[:8]
    loads = dict(zip(LOADED, theta[8:11], strict=True))
    edits = tuple((name, float(c[k]), float(loads.get(k, 0.0))) for k, name in enumerate(GIRTH_EDITS))
    return SexBuild(
        height=(float(h_m), float(h_s)),
        weight=(float(w_m), float(w_s)),
        girth_edits=edits,
        edit_sd=float(theta[11]),
        weight_per_height=float(theta[12]),
    )


# Residuals within BAND cost nothing (means 0.1 sd, sd ratios 5%, the correlation 0.05): of
# the builds that fit the survey that well, the one with the most local-edit noise (closest
# to EDIT_SD_PREFERRED, the old sampler's 0.25) wins, so the model still sees local shape
# variation to learn its local mapping from.
BAND = 0.1 * np.ones(12)
BAND[[1, 3, 5, 7, 9]] = 0.05
EDIT_SD_PREFERRED = 0.25
DIVERSITY = 0.5
START = np.array([0.52, 0.04, 1.0, 0.35, 0.3, 0.0, 0.3, 0.1, 0.15, 0.1, 0.15, 0.2, 0.0])


def theta_from(build: SexBuild) -> np.ndarray:
    """The 13 calibrated numbers of a SexBuild (the inverse of build_from)."""
    offsets = {name: (c, lam) for name, c, lam in build.girth_edits}
    c = [offsets[name][0] for name in GIRTH_EDITS]
    loads = [offsets[GIRTH_EDITS[k]][1] for k in LOADED]
    return np.array([*build.height, *build.weight, *c, *loads, build.edit_sd, build.weight_per_height])


def measure(sex: str, theta: np.ndarray, n: int, seed: int) -> dict[str, np.ndarray]:
    gen = load_generator()
    settings = dataclasses.replace(SamplerSettings(sex=sex), **{sex: build_from(theta)})
    ph, ed, _, _ = sample_parameters(np.arange(n), seed, settings, gen.modifiers)
    m = sj.measure(gen.bodies(ph, ed), NAMES)
    return {k: np.asarray(m[k], dtype=np.float64) for k in NAMES}


def residuals(sex: str, theta: np.ndarray, n: int, seed: int, log: list | None = None) -> np.ndarray:
    m = measure(sex, theta, n, seed)
    r = []
    for k, (mu, sd) in ANSUR_II[sex].items():
        scale = sd if sd is not None else ANSUR_II[sex]["hip_circumference"][1]
        r.append((m[k].mean() - mu) / scale)
        if sd is not None:
            r.append(m[k].std(ddof=1) / sd - 1.0)
    corr = np.corrcoef(m["stature"], m["weight"])[0, 1]
    r.append((corr - ANSUR_II_STATURE_WEIGHT_CORRELATION[sex]) / 0.5)
    r = np.array(r)
    r = np.sign(r) * np.maximum(np.abs(r) - BAND, 0.0)  # inside the band costs nothing
    r = np.append(r, DIVERSITY * (EDIT_SD_PREFERRED - theta[11]))
    if log is not None:
        log.append(float(np.sum(r**2)))
        print(f"  {sex} evaluation {len(log)}: |r|^2 = {log[-1]:.4f}", flush=True)
    return r


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=600)
    ap.add_argument("--seed", type=int, default=13)
    ap.add_argument("--iterations", type=int, default=6)
    ap.add_argument("--refine", action="store_true", help="start from population.CALIBRATED, not from scratch")
    args = ap.parse_args()
    lo = np.array([0.0, 0.005, 0.0, 0.05, -0.9, -0.9, -0.9, -0.9, 0.0, 0.0, 0.0, 0.05, -0.4])
    hi = np.array([1.0, 0.2, 1.8, 0.9, 0.9, 0.9, 0.9, 0.9, 0.6, 0.6, 0.6, 0.4, 0.2])
    for sex in ("female", "male"):
        x0 = np.clip(theta_from(CALIBRATED[sex]) if args.refine else START, lo, hi)
        log: list[float] = []
        fit = least_squares(
            lambda th, s=sex, log=log: residuals(s, th, args.n, args.seed, log),
            x0,
            bounds=(lo, hi),
            diff_step=0.005,  # scipy steps by diff_step · max(1, |x|): 0.005 absolute for these numbers
            x_scale=np.r_[0.05, 0.01, 0.2, 0.1, np.full(7, 0.2), 0.05, 0.1],
            max_nfev=args.iterations,  # Gauss-Newton steps; each Jacobian costs 13 more evaluations
        )
        print(sex, "residuals", np.round(fit.fun, 3))
        print(f'    "{sex}": {build_from(fit.x)!r},')


if __name__ == "__main__":
    main()
