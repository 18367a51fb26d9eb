"""springjax: a differentiable human body shape model in JAX (SPRING, Yang et al. 2014).

The public surface is small; everything listed in ``__all__`` is documented and tested.
"""

from importlib.metadata import PackageNotFoundError, version

from .assets import AssetError as AssetError
from .deformation import PoissonSolver as PoissonSolver
from .deformation import collapse_linear as collapse_linear
from .deformation import deformation_matrices as deformation_matrices
from .deformation import evaluate_collapsed as evaluate_collapsed
from .deformation import reconstruct as reconstruct
from .template import PART_NAMES as PART_NAMES
from .template import Template as Template
from .template import load_template as load_template

try:
    __version__ = version("springjax")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

__all__ = [
    "PART_NAMES",
    "AssetError",
    "PoissonSolver",
    "Template",
    "__version__",
    "collapse_linear",
    "deformation_matrices",
    "evaluate_collapsed",
    "load_template",
    "reconstruct",
]
