"""The shipped weights: where they are found, and the default method that follows from it.

:func:`shipped_weights` and :func:`resolve_weights` find a variant's weights file;
:func:`default_method` is "mambahfit" where the default model's file is found, else "pca", and
:func:`fallback_notice` says why. :func:`pcnormal.estimate` and the CLI use them, and so does
:mod:`pcnormal.estimators.rates`, which must not import :mod:`pcnormal.estimate`.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

from .errors import WeightsError

# Where the shipped weights are found (weights_dir_candidates):
# 1. $PCNORMAL_WEIGHTS_DIR, when set: only there (it overrides the rest);
# 2. the package folder pcnormal/weights/: a wheel or `pip install .` puts the repository's weights/
#    there (pyproject.toml maps the package pcnormal.weights onto that folder);
# 3. the repository's weights/ beside the package, in a source checkout (a folder with
#    pyproject.toml above pcnormal/): an editable install or a run from the source tree.
# A file is taken from the first of these folders that has it.
_PACKAGE_WEIGHTS = Path(__file__).resolve().parent / "weights"
_REPOSITORY = Path(__file__).resolve().parents[1]
DEFAULT_VARIANT = "ours-l"


def _weights_name(variant: str) -> str:
    return f"mambahfit-{variant}.safetensors"


def weights_dir_candidates() -> list[Path]:
    """The folders searched for the shipped weights, in order (see the rule above)."""
    override = os.environ.get("PCNORMAL_WEIGHTS_DIR")
    if override:
        return [Path(override)]
    folders = [_PACKAGE_WEIGHTS]
    if (_REPOSITORY / "pyproject.toml").is_file():
        folders.append(_REPOSITORY / "weights")
    return folders


def weights_dir() -> Path:
    """The folder the default model's weights come from: the first candidate that has them,
    else the first candidate that exists, else the first candidate."""
    folders = weights_dir_candidates()
    name = _weights_name(DEFAULT_VARIANT)
    for folder in folders:
        if (folder / name).is_file():
            return folder
    return next((f for f in folders if f.is_dir()), folders[0])


# The folder found at import, for callers that read it as a constant; the functions below look
# again on each call (PCNORMAL_WEIGHTS_DIR set later still counts).
WEIGHTS_DIR = weights_dir()


def shipped_weights(variant: str) -> Path:
    """Path of the shipped weights file for ``variant`` ("ours-l" or "ours").

    The file in the first folder of :func:`weights_dir_candidates` that has it: with
    ``PCNORMAL_WEIGHTS_DIR`` set, that folder only; else the installed package's
    ``pcnormal/weights/`` (a wheel or ``pip install .``), then the repository's ``weights/`` (a
    source checkout or editable install). Where none has it, the path in the first folder (which
    does not exist; :func:`resolve_weights` says so).
    """
    folders = weights_dir_candidates()
    for folder in folders:
        path = folder / _weights_name(variant)
        if path.is_file():
            return path
    return folders[0] / _weights_name(variant)


def _searched() -> str:
    return ", ".join(str(f) for f in weights_dir_candidates())


def resolve_weights(variant: str, weights: Optional[str | Path]) -> Path:
    """The weights file to use: the given one, else the shipped one; never random weights."""
    if weights is not None:
        path = Path(weights)
        if not path.is_file():
            raise WeightsError(f"{path}: weights file not found")
        return path
    path = shipped_weights(variant)
    if not path.is_file():
        raise WeightsError(f"the MambaH-Fit {variant} weights {_weights_name(variant)} are not "
                           f"found (looked in {_searched()}); pass --weights FILE (e.g. "
                           f"from `pcnormal train`) or set PCNORMAL_WEIGHTS_DIR")
    return path


def default_method(model: Optional[str] = None, weights: Optional[str | Path] = None) -> str:
    """The method when none is named: "mambahfit" when the shipped Ours-L weights are found
    (:func:`shipped_weights`) or a ``model``/``weights`` file is given, else "pca"
    (:func:`fallback_notice` says why)."""
    if model is not None or weights is not None:
        return "mambahfit"
    return "mambahfit" if shipped_weights(DEFAULT_VARIANT).is_file() else "pca"


def fallback_notice() -> Optional[str]:
    """None when the default model's weights are found; else one line saying that PCA is used
    instead, and why (for stderr: the fallback is never silent)."""
    if shipped_weights(DEFAULT_VARIANT).is_file():
        return None
    return (f"the default model's weights ({_weights_name(DEFAULT_VARIANT)}) are not found "
            f"(looked in {_searched()}), so the method is pca, not mambahfit; "
            f"reinstall pcnormal, set PCNORMAL_WEIGHTS_DIR, or pass --method/--weights")
