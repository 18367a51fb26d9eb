"""springjax: a differentiable human body shape model in JAX (SPRING, Yang et al. 2014).

The public surface is small; everything listed in ``__all__`` is documented and tested.
"""

from importlib.metadata import PackageNotFoundError, version

from .assets import AssetError as AssetError
from .dataset import DatasetError as DatasetError
from .dataset import build_dataset as build_dataset
from .dataset import load_dataset as load_dataset
from .dataset import save_dataset as save_dataset
from .deformation import PoissonSolver as PoissonSolver
from .deformation import collapse_linear as collapse_linear
from .deformation import deformation_matrices as deformation_matrices
from .deformation import evaluate_collapsed as evaluate_collapsed
from .deformation import reconstruct as reconstruct
from .fitting import FitResult as FitResult
from .fitting import fit_measurements as fit_measurements
from .measurements import MEASUREMENTS as MEASUREMENTS
from .measurements import SEMANTIC_PARAMETERS as SEMANTIC_PARAMETERS
from .measurements import TAPE_MEASURES as TAPE_MEASURES
from .measurements import measure as measure
from .model import SpringModel as SpringModel
from .model import load_default_model as load_default_model
from .population import Population as Population
from .population import SamplerSettings as SamplerSettings
from .population import sample_population as sample_population
from .registration import RegistrationResult as RegistrationResult
from .registration import RegistrationSettings as RegistrationSettings
from .registration import register as register
from .registration import register_many as register_many
from .scans import Scan as Scan
from .scans import read_scan as read_scan
from .scans import simulate_scan as simulate_scan
from .scans import write_scan as write_scan
from .template import PART_NAMES as PART_NAMES
from .template import Template as Template
from .template import load_template as load_template

try:
    __version__ = version("springjax")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

__all__ = [
    "MEASUREMENTS",
    "PART_NAMES",
    "SEMANTIC_PARAMETERS",
    "TAPE_MEASURES",
    "AssetError",
    "DatasetError",
    "FitResult",
    "PoissonSolver",
    "Population",
    "RegistrationResult",
    "RegistrationSettings",
    "SamplerSettings",
    "Scan",
    "SpringModel",
    "Template",
    "__version__",
    "build_dataset",
    "collapse_linear",
    "deformation_matrices",
    "evaluate_collapsed",
    "fit_measurements",
    "load_dataset",
    "load_default_model",
    "load_template",
    "measure",
    "read_scan",
    "reconstruct",
    "register",
    "register_many",
    "sample_population",
    "save_dataset",
    "simulate_scan",
    "write_scan",
]
