"""Datasets and scoring: the PCPNet layout, clouds sampled from meshes, synthetic shapes and scans.

- :mod:`.pcpnet`: the PCPNet layout (``.xyz/.normals/.pidx``, list files): reading, writing;
- :mod:`.meshes`: triangle meshes (PLY, OBJ, OFF) and the training set sampled from them
  (``make_dataset``: noise, density and stretched copies);
- :mod:`.benchmark`: ``make_benchmark``, the dev test set as the lab's builder makes it;
- :mod:`.synthetic`: analytic clouds with exact normals (sphere, torus, box);
- :mod:`.scans`: synthetic single-view scans (camera and LiDAR) with exact normals and sensor;
- :mod:`.scan_data`: PCPNet-layout sets of such scans, for ``make-dataset --scans``;
- :mod:`.evaluate`: angle errors, RMSE, PGP, the benchmark runner and ``paired_difference``
  (numpy only, so any module may score with it).

Nothing is re-exported here: import from the module.
"""
