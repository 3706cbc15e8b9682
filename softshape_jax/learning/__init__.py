"""Stage: learning. A strain basis learned by gradient descent (optax) through the reconstruction.

:func:`learn_basis` fits ``k`` functions per active strain, as weights over the trainable basis type's smooth
dictionary (orthonormalised, roughness-penalised: ``_layout``), to one of the outer losses of ``_objectives``:
the solved reprojection cost (``bilevel``, through the implicit adjoint), the same cost with free coefficients
(``joint``), the tip error against a tracker (``tracker``), or simulator strains (``supervised``, and ``pca`` as
its closed-form baseline). :func:`save_learned` writes a ``softshape-basis/1`` file that ``reconstruct`` reads.
"""

from .. import _float64  # noqa: F401  (before any JAX array: float64 throughout)
from ._layout import COUPLINGS, BasisLayout, dictionary_gram, initial_raw, learned_basis, orthonormal_weights, roughness
from ._learn import LearnConfig, Learned, learn_basis, pca_raw, save_learned
from ._objectives import METHODS, Chunk, Truth, projection_residuals, solved_loss, solved_loss_and_gradient

__all__ = ["COUPLINGS", "METHODS", "BasisLayout", "Chunk", "LearnConfig", "Learned", "Truth", "dictionary_gram",
           "initial_raw", "learn_basis", "learned_basis", "orthonormal_weights", "pca_raw", "projection_residuals",
           "roughness", "save_learned", "solved_loss", "solved_loss_and_gradient"]
