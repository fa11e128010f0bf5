"""Orientation of unoriented normals: the sensor, the parts of a cloud, and the signs.

- :mod:`.sensor`: where the sensor was (given, the file's viewpoint, or found);
- :mod:`.parts`: the parts of a cloud (boundaries, closed or open) and the rule that signs each;
- :mod:`.orient`: ``orient(points, normals, mode, ...)`` for ``none``, ``viewpoint``, ``up``,
  ``mst`` and ``outward``.

Nothing is re-exported here: import from the module.
"""
