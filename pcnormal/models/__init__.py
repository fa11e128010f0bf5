"""The MambaH-Fit network (``ours`` and ``ours-l``), its Mamba mixer, and weights files.

- :mod:`.config`: :class:`MambaHFitConfig` (the paper's symbols) and the two presets;
- :mod:`.mamba`: the mixer (mamba_ssm's parameters) and the selective scans (reference, CPU, CUDA);
- :mod:`.mambahfit`: the network, the loss and the paper's parameter count;
- :mod:`.weights`: :func:`build_model`, :func:`save_weights`, :func:`load_weights`.
"""

from .config import PRESETS, VARIANTS, MambaHFitConfig, preset
from .mambahfit import MambaHFit, mambahfit_loss, paper_param_count, param_count
from .weights import build_model, load_weights, read_weights_metadata, save_weights

__all__ = ["MambaHFitConfig", "PRESETS", "VARIANTS", "preset", "MambaHFit", "mambahfit_loss",
           "paper_param_count", "param_count", "build_model", "save_weights", "load_weights",
           "read_weights_metadata"]
