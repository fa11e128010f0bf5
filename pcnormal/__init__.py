"""pcnormal: surface normals for point clouds.

Learned estimation with MambaH-Fit (Ours and Ours-L) and the classical PCA and n-jet estimators,
with orientation as a separate step (viewpoint, up, or a consistent minimum-spanning-tree
propagation with an outward global sign). The CLI ``pcnormal`` is a thin layer over
:func:`pcnormal.estimate` and :mod:`pcnormal.io`.
"""
from ._version import __version__
from .errors import InputError, PcnormalError, WeightsError
from .estimate import estimate
from .tiles import estimate_tiled

__all__ = ["estimate", "estimate_tiled", "PcnormalError", "InputError", "WeightsError",
           "__version__"]
