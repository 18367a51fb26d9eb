"""springjax's error types, on one base so that ``except springjax.SpringjaxError`` catches
every failure springjax itself diagnoses.

Wrong arguments (shapes, dtypes, names, units, orientation, settings) raise
:class:`InputError`, a ``ValueError``, from :mod:`springjax.validate`; the other types are for
bad data (files and downloads) and for solves that were asked to ``throw``. Each message says
what is wrong and the command that fixes it.
"""

__all__ = ["AssetError", "DatasetError", "InputError", "ModelError", "SolveError", "SpringjaxError"]


class SpringjaxError(Exception):
    """The base of springjax's own error types."""


class InputError(SpringjaxError, ValueError):
    """An argument is wrong (its type, shape, dtype, unit, orientation, range or name); the
    message names the argument, what was expected, and the fix."""


class AssetError(SpringjaxError, RuntimeError):
    """The MakeHuman data could not be found, fetched, verified or parsed; the message says how to fix it."""


class DatasetError(SpringjaxError, ValueError):
    """A dataset file is missing, truncated, from another version, or inconsistent."""


class ModelError(SpringjaxError, ValueError):
    """A model file is missing, damaged, from another version, or for another template."""


class SolveError(SpringjaxError, RuntimeError):
    """A fit or a registration asked to ``throw`` did not succeed; the message says why."""
