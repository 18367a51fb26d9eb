"""springjax: a differentiable human body shape model in JAX (SPRING, Yang et al. 2014).

The public surface is small; everything listed in ``__all__`` is documented and tested. The
names load on first use (PEP 562), so ``import springjax`` is quick and a command that only
measures never imports the scan simulator or the registration.
"""

import importlib

from ._version import __version__ as __version__

# Public name -> the module that defines it.
_EXPORTS = {
    "AssetError": "errors",
    "DatasetError": "errors",
    "InputError": "errors",
    "ModelError": "errors",
    "SolveError": "errors",
    "SpringjaxError": "errors",
    "Dataset": "dataset",
    "build_dataset": "dataset",
    "load_dataset": "dataset",
    "save_dataset": "dataset",
    "PoissonSolver": "deformation",
    "collapse_linear": "deformation",
    "deformation_matrices": "deformation",
    "evaluate_collapsed": "deformation",
    "reconstruct": "deformation",
    "FitResult": "fitting",
    "Fitter": "fitting",
    "fit_measurements": "fitting",
    "MEASUREMENTS": "measurements",
    "SEMANTIC_PARAMETERS": "measurements",
    "TAPE_MEASURES": "measurements",
    "Measurer": "measurements",
    "PostureWarning": "measurements",
    "UndefinedMeasurementWarning": "measurements",
    "measure": "measurements",
    "SpringModel": "model",
    "load_default_model": "model",
    "Population": "population",
    "SamplerSettings": "population",
    "sample_population": "population",
    "RegistrationResult": "registration",
    "RegistrationSettings": "registration",
    "register": "registration",
    "register_many": "batch",
    "RayExecutor": "distributed",
    "fit_table": "tables",
    "sample_standing_poses": "pose_sampling",
    "ScanSettings": "scans",
    "Scan": "scans",
    "read_scan": "scans",
    "simulate_scan": "scans",
    "write_scan": "scans",
    "PART_NAMES": "template",
    "Template": "template",
    "load_template": "template",
}

__all__ = sorted([*_EXPORTS, "__version__"])


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'springjax' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # the next access is a plain lookup
    return value


def __dir__() -> list[str]:
    return __all__
