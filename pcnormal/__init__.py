"""pcnormal: surface normals for point clouds.

Learned estimation with MambaH-Fit (Ours and Ours-L) and the classical PCA and n-jet estimators,
with orientation as a separate step (viewpoint, up, or a consistent minimum-spanning-tree
propagation with an outward global sign). The CLI ``pcnormal`` is a thin layer over
:func:`pcnormal.estimate` and :mod:`pcnormal.io`.
"""
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("pcnormal")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.1.0+local"

from .errors import InputError, PcnormalError, WeightsError  # noqa: E402
from .estimate import estimate  # noqa: E402
from .tiles import estimate_tiled  # noqa: E402

__all__ = ["estimate", "estimate_tiled", "PcnormalError", "InputError", "WeightsError",
           "__version__"]
