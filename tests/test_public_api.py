"""The public surface is small and pinned: a change to it is a deliberate, reviewed change."""

import pytest

import springjax as sj

EXPECTED = {
    "MEASUREMENTS",
    "PART_NAMES",
    "SEMANTIC_PARAMETERS",
    "TAPE_MEASURES",
    "AssetError",
    "Dataset",
    "DatasetError",
    "InputError",
    "FitResult",
    "Fitter",
    "Measurer",
    "ModelError",
    "PoissonSolver",
    "PostureWarning",
    "RayExecutor",
    "Population",
    "RegistrationResult",
    "RegistrationSettings",
    "SamplerSettings",
    "Scan",
    "ScanSettings",
    "SolveError",
    "SpringModel",
    "SpringjaxError",
    "Template",
    "UndefinedMeasurementWarning",
    "__version__",
    "build_dataset",
    "collapse_linear",
    "deformation_matrices",
    "evaluate_collapsed",
    "fit_measurements",
    "fit_table",
    "load_dataset",
    "load_default_model",
    "load_template",
    "measure",
    "read_scan",
    "reconstruct",
    "register",
    "register_many",
    "sample_population",
    "sample_standing_poses",
    "save_dataset",
    "simulate_scan",
    "write_scan",
}


def test_all_is_pinned():
    assert set(sj.__all__) == EXPECTED


def test_every_public_name_is_documented():
    for name in sj.__all__:
        obj = getattr(sj, name)
        if callable(obj):
            assert obj.__doc__ and len(obj.__doc__.strip()) > 20, name


def test_version():
    assert sj.__version__.count(".") >= 2


def test_errors_share_one_base():
    for name in ("AssetError", "DatasetError", "InputError", "ModelError", "SolveError"):
        assert issubclass(getattr(sj, name), sj.SpringjaxError), name


def test_unknown_names_fail_like_a_module():
    with pytest.raises(AttributeError, match="no attribute 'Nonsense'"):
        sj.Nonsense  # noqa: B018
    assert set(dir(sj)) == EXPECTED
