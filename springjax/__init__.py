"""springjax: a differentiable human body shape model in JAX (SPRING, Yang et al. 2014).

The public surface is small; everything listed in ``__all__`` is documented and tested.
"""

from importlib.metadata import PackageNotFoundError, version

from .assets import AssetError as AssetError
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
    "Template",
    "__version__",
    "load_template",
]
