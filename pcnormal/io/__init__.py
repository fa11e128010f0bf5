"""Reading and writing point clouds: PLY, XYZ/TXT, PCD, LAS/LAZ, and ``-`` for stdin/stdout.

Formats (chosen from the file extension, case-insensitive; an explicit ``fmt`` overrides it):

- **PLY** (``.ply``): ASCII, binary little-endian and binary big-endian, through plyfile. The
  ``vertex`` element needs scalar ``x y z`` properties of any numeric type; normals are read from
  ``nx ny nz`` (or ``normal_x normal_y normal_z``). Every vertex property (colours, intensity,
  labels, list properties), every other element (``face``, ``edge``, ...), comments and obj_info
  are kept and written back.
- **XYZ/TXT/CSV/ASC/PTS** (``.xyz``, ``.txt``, ``.xyzn``, ``.csv``, ``.asc``, ``.pts``): one
  point per line, separated by whitespace (or by commas, when the first data line has one):
  ``x y z`` and any other columns, named by a header line (CloudCompare's ``//X,Y,Z,...``) or,
  without one, ``x y z`` first and the normals the first three later columns of unit length on
  every row (:mod:`pcnormal.io.xyz`); a PTS count line is skipped. ``#`` starts a comment; blank
  lines are skipped. Every data line must have the same number of columns. Writing gives
  ``x y z nx ny nz`` (``x y z`` without normals), or for a text source with a header or more
  columns every column back in its place with its header; other formats' properties are not
  written to text.
- **PCD** (``.pcd``): PCL's format, ``DATA ascii``, ``binary`` and ``binary_compressed`` (LZF,
  decompressed by liblzf through python-neo-lzf; fields stored column by column). Normals are
  read from ``normal_x normal_y normal_z``; padding fields ``_`` are dropped. Writing gives binary
  PCD by default (ASCII with ``binary=False``), with PCL's ``normal_x normal_y normal_z`` fields.
- **LAS/LAZ** (``.las``, ``.laz``; needs the ``las`` extra: laspy, and lazrs for LAZ): any version
  and point format laspy reads. Coordinates are the scaled ones (``X·scale + offset``, float64).
  Normals are read from extra-bytes dimensions ``NormalX NormalY NormalZ`` (PDAL's names; also
  ``nx ny nz`` or ``normal_x normal_y normal_z``, any case) and written as float32 extra bytes
  ``NormalX NormalY NormalZ``, three separate dimensions as the LAS working group advises. A
  LAS/LAZ source is written back with its header, VLRs and every point dimension unchanged;
  ``.laz`` output is compressed. A LAS 1.0–1.3 source keeps its version: its points grow by the
  12 bytes of the normals, described by an extra-bytes VLR, which the LAS 1.4 specification
  defines and laspy writes and reads in the older versions too. From other formats, LAS output
  is version 1.4, point format 6 (7 with colour), per axis the finest power-of-ten scale at
  which the cloud's extent fits in int32 and that float64 still resolves at the cloud's
  coordinates (1e-9 for a unit cloud at the origin, 1e-6 at UTM northings), and the other numeric
  properties as extra bytes (those named like a standard dimension go there when their values
  fit its type).

Conventions:

- ``PointCloud.points`` is ``(P, 3)`` float64 holding exactly the values in the file (float32
  files widen exactly; text is parsed straight to float64), so LiDAR coordinates of 1e6–1e7 m lose
  nothing. Text output writes coordinates with Python's shortest round-trip ``repr``, so
  float64 survives a write/read cycle bit for bit. When a cloud has no typed source (XYZ, or built
  from arrays), PLY and PCD output store ``x y z`` as float64; otherwise the source type is kept.
- Normals are written as float32 (``%.9g`` in text), which is far finer than any estimator.
- Written PLY/PCD files keep every per-point property the source had. Across formats, PLY colours
  ``red green blue [alpha]`` (uchar) and PCD's packed ``rgb``/``rgba`` convert into each other,
  PCD fields with ``COUNT > 1`` become ``name_0, name_1, ...`` PLY properties, and PLY list
  properties (which PCD cannot hold) are dropped with a warning.
- Every problem with a file raises :class:`~pcnormal.errors.InputError` with a one-line message
  that starts with the file name. Non-finite coordinates are an error unless ``drop_invalid=True``,
  which removes those points with all their properties, or ``keep_frame=True`` for an organised
  PCD frame, whose empty pixels (NaN points, PCL's convention) are then kept. Duplicate points
  and degenerate geometry are not I/O errors.
- Writes are atomic: the data goes to a temporary file in the target folder, which is renamed
  over the target only once it is complete and is removed on any error. An existing file is only
  replaced with ``overwrite=True``, and never the file the cloud was read from
  (``PointCloud.source``; :func:`check_not_same` lets a caller check this before any work).
- Subsetting a cloud (:meth:`PointCloud.take`, ``drop_invalid``) drops PLY elements that index
  vertices (``face``, ``edge``, ...), as their indices would no longer be valid, and makes an
  organised PCD cloud unorganised (``HEIGHT 1``).
"""

from __future__ import annotations

from .cloud import PointCloud
from .files import check_not_same
from .files import _umask  # noqa: F401 - models.weights imports it from here
from .formats import (FORMATS, default_output_path, finite_rows, format_from_extension, read,
                      write)
from .indices import read_indices
from .pcd import lzf_decompress
from .ply import ply_faces
from .stream import Source, open_source, write_like

__all__ = [
    "PointCloud",
    "read",
    "write",
    "default_output_path",
    "format_from_extension",
    "finite_rows",
    "check_not_same",
    "read_indices",
    "lzf_decompress",
    "ply_faces",
    "open_source",
    "Source",
    "write_like",
    "FORMATS",
]
