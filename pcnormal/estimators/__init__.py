"""The normal estimators: classical PCA and n-jet fits, the MambaH-Fit patch pipeline and its runs.

- :mod:`.classical`: ``pca_normals``, ``jet_normals`` (vectorised, on the kd-tree of
  :mod:`pcnormal.neighbours`);
- :mod:`.patches`: the network's patches (N nearest neighbours, centred, scaled, in the PCA frame)
  and the back-rotation;
- :mod:`.inference`: a model over a whole cloud in batches (device, precision, progress);
- :mod:`.wholecloud`: the whole-cloud pipeline behind the default ``estimate`` (network on a
  sample, classical fits calibrated against it, refinement, transfer), a package with one module
  per step;
- :mod:`.netcache`: one cloud's network normals kept in a file and reused;
- :mod:`.rates`: the network's measured patches/s on this machine, for the time warning and
  budget.

Nothing is re-exported here: import from the module (``from pcnormal.estimators.classical import
pca_normals``); :func:`pcnormal.estimate` is the entry point that chooses among them.
"""
