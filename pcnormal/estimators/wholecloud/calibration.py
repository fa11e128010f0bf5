"""The calibration: the classical scale ``k*`` whose PCA normals agree best with the network's at
a fixed set of seeds."""
from __future__ import annotations

import numpy as np

from .multiscale import NOISE_LIMITED_K, SCALES, abs_cos

CALIBRATION = 192      # seeds whose network normals choose k*
#: a calibration seed whose PCA normal is further than this from the network's counts as wrong,
#: however far (a truncated loss): see :func:`choose_scale`
CALIBRATION_CAP_DEG = 20.0
#: k* is the scale below NOISE_LIMITED_K where that one wins the calibration by less than this
#: share of its error (a noisy cube's sampling at 0.3 % that calibrated to 160 by 5 %: +1.03 ->
#: +0.31 against the network at 400 points): see :func:`choose_scale`
SHARP_TIE = 0.1


def choose_scale(pca: np.ndarray, net: np.ndarray) -> int:
    """The index into :data:`SCALES` of k*: the scale whose PCA normals ``pca`` (S, C, 3) agree
    best with the network's ``net`` (C, 3) at the C calibration seeds, by the mean of sin^2
    truncated at :data:`CALIBRATION_CAP_DEG`.

    Untruncated, the mean is decided by the few seeds at creases, where every scale is far off
    and a wider one is a little less far off at more of them: on a clean CAD cloud of 1M points
    it took k = 24 over 12 by 4 %, and the whole-cloud result went from the network's accuracy
    to twice its error (docs/wholecloud.md). Truncated, such a seed counts once, however wrong;
    under noise the small scales are wrong at most seeds, and the wide ones still win.

    Where :data:`NOISE_LIMITED_K` wins by less than :data:`SHARP_TIE` over the scale below it,
    that one is taken: its transfer (the sharp branch) chooses among candidates by fit and keeps
    a noisy edge that the noise-limited one blurs over a neighbourhood, and on a noisy face its
    wide plane within the noise (:data:`.transfer.FLAT_K`) averages as much noise away.
    """
    err = 1.0 - abs_cos(pca, net[None]) ** 2                  # (S, C) sin^2
    err = np.minimum(err, np.sin(np.radians(CALIBRATION_CAP_DEG)) ** 2).mean(axis=1)
    ks = int(np.argmin(err))
    if len(err) == len(SCALES) and SCALES[ks] == NOISE_LIMITED_K and \
            err[ks - 1] <= (1.0 + SHARP_TIE) * err[ks]:
        ks -= 1                                  # about as good: the sharp transfer's scale
    return ks
