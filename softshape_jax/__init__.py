"""softshape-jax: 3-D shape of a soft continuum arm from one camera image, in JAX."""

import jax

jax.config.update("jax_enable_x64", True)

from ._arm import BR2, STRAIN_NAMES, Arm  # noqa: E402
from ._bases import Basis, basis, load_basis, save_basis  # noqa: E402
from ._errors import InputError  # noqa: E402
from ._forward import Projection, ShapeModel, forward, make_model  # noqa: E402

__all__ = [
    "BR2",
    "STRAIN_NAMES",
    "Arm",
    "Basis",
    "InputError",
    "Projection",
    "ShapeModel",
    "basis",
    "forward",
    "load_basis",
    "make_model",
    "save_basis",
]
__version__ = "0.1.0"
