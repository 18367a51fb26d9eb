"""Array type used in public signatures: JAX or NumPy arrays (jaxtyping checks their shapes)."""

import jax
import numpy as np

AnyArray = jax.Array | np.ndarray
