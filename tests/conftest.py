"""Shared test set-up: float64 JAX, strict dtype promotion, the data wheel, helpers."""

import os
from pathlib import Path

import jax
import numpy as np
import pytest

import springjax as sj
from springjax.population import SexBuild

jax.config.update("jax_enable_x64", True)
# Fits compile a program per target set here, as a one-off process would: the shared program
# over the whole table compiles for minutes in each of the suite's dozen fit settings, and
# test_fitting tests it on its own (test_shared_programs_…). The notebooks and the commands
# the suite starts inherit this.
os.environ.setdefault("SPRINGJAX_FIT_PROGRAMS", "per_target_set")
jax.config.update("jax_numpy_dtype_promotion", "strict")

# Named tolerances used across the suite.
TOL_F64 = 1e-9
TOL_F32 = 1e-4


@pytest.fixture(scope="session")
def template():
    return sj.load_template()


@pytest.fixture(scope="session")
def small_population():
    """The bodies of the run's one small model: 50 population bodies (seed 0).

    Drawn as the sampler drew them before its calibration to a survey (every local edit
    independent, N(0, 0.25); weight variable 0.62 ± 0.22; no build factor): in 50 bodies of
    the calibrated population the girths, breadths and depths move together with the build
    factor, too much alike for a 50-body local mapping to tell them apart (a 1-sd chest-breadth
    edit re-measures as 4.7 sd). These tests check the model's mechanics; ``benchmarks/``
    measure the default model, trained on 3,000 calibrated bodies.
    """
    independent = SexBuild(height=(0.52, 0.045), weight=(0.62, 0.22))
    return sj.sample_population(50, seed=0, settings=sj.SamplerSettings(female=independent, male=independent))


@pytest.fixture(scope="session")
def small_model(small_population):
    """The run's one small model (trained once, shared): 50 bodies, 20 PCA components."""
    return sj.SpringModel.train(small_population, n_components=20)


@pytest.fixture(scope="session")
def small_model_file(small_model, tmp_path_factory) -> Path:
    """:func:`small_model` saved as a model file, for the command line."""
    return small_model.save(tmp_path_factory.mktemp("model") / "small.npz")


@pytest.fixture(scope="session")
def wheel_file(data_files) -> Path:
    """The verified MakeHuman wheel (fetched into the user cache on first use)."""
    if data_files["wheel"] is None:
        pytest.skip("the data comes from an extracted folder; no wheel to test extraction with")
    return data_files["wheel"]


def assert_tree_allclose(a, b, *, rtol=1e-7, atol=0.0):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)
