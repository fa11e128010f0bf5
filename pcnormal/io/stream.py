"""Chunked (streaming) reading and writing of point files, for clouds larger than memory.

:func:`open_source` checks a file the way :func:`pcnormal.io.read` does and returns a
:class:`Source`; :meth:`Source.chunks` serves its coordinates a piece at a time and
:func:`write_like` writes it back with new normals, a chunk at a time, byte for byte what
``io.write(io.read(path), normals, output)`` writes.

What streams (``Source.streamable``):

- **LAS/LAZ**: ``laspy.open(...)`` read a chunk at a time (``read_points``, what its
  ``chunk_iterator`` does); only the header is read up front.
- **binary PLY** (little- or big-endian): an ``np.memmap`` of the ``vertex`` element, when the
  vertex element has no list properties and every element before it has fixed-size rows (its
  offset is then known from the header alone).

Everything else (XYZ/TXT, PCD, ASCII PLY, a PLY with list properties in or before ``vertex``,
standard input) is read whole once, by ``io.read``, and served from memory.

:func:`write_like` streams LAS/LAZ to LAS/LAZ (either way) and binary PLY to binary PLY. A PLY's
other elements are copied as ``io.write`` writes them (little-endian; those that index vertices
dropped when ``drop_invalid`` dropped a row); an element after the vertices with list
properties is copied in bounded memory when its lists all have the length of its first row's
(triangle faces), else the write falls back. Every other case (another output format, standard
output, a source that does not stream) falls back to ``io.read`` + ``io.write``, which hold the
whole cloud.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Callable, Iterator, Optional

import numpy as np

from ..errors import InputError
from .cloud import PointCloud, _indexes_vertices, _native
from .files import (STDIN_NAME, STDOUT_NAME, PathLike, _atomic_file, _check_target, _display,
                    _is_stdio, _non_finite, _one_line, _open_input)
from .las import _las_errors, _las_output, _las_truncation, _laspy, _no_laz_backend
from .ply import _ply_vertex_array

__all__ = ["Source", "open_source", "write_like"]

#: ``(first file row, xyz (n, 3) float64, keep mask or None)``, as :meth:`Source.chunks` yields.
Chunk = tuple[int, np.ndarray, Optional[np.ndarray]]
NormalsOf = Callable[[int, int], np.ndarray]

_DEFAULT_ROWS = 1_000_000
_BLOCK = 1 << 15                # write_like converts a chunk this many rows at a time
_COPY_BYTES = 16 << 20          # other PLY elements are converted this many bytes at a time


class Source:
    """A point file opened for chunked reading (from :func:`open_source`).

    Attributes
    ----------
    path : str or path
        As given to :func:`open_source`.
    fmt : str
        ``"las"``, ``"laz"``, ``"ply"``, ``"xyz"`` or ``"pcd"``: the format the file was read as
        (from ``fmt`` or its extension).
    n_rows : int
        Point records in the file, before any drop.
    streamable : bool
        True: :meth:`chunks` reads the file piece by piece (LAS/LAZ; binary PLY whose vertex
        offset the header gives). False: the file was read whole once, by ``io.read``, and the
        chunks are served from memory.
    drop_invalid : bool
        Rows with non-finite coordinates are left out (else they are an error).
    meta : dict
        ``PointCloud.meta`` as ``io.read`` gives it for a source read whole (a PCD's viewpoint,
        ...); for a streamed PLY its comments and obj_info; ``{}`` for a streamed LAS/LAZ.
    """

    def __init__(self, path: PathLike, fmt: str, n_rows: int, streamable: bool,
                 drop_invalid: bool, meta: dict, backend) -> None:
        self.path = path
        self.fmt = fmt
        self.n_rows = int(n_rows)
        self.streamable = bool(streamable)
        self.drop_invalid = bool(drop_invalid)
        self.meta = meta
        self._backend = backend
        self._name = backend.name
        self._n_kept: Optional[int] = None     # known once a pass of chunks() has completed

    def __repr__(self) -> str:
        return (f"Source({self.path!r}, fmt={self.fmt!r}, n_rows={self.n_rows}, "
                f"streamable={self.streamable}, drop_invalid={self.drop_invalid})")

    def chunks(self, rows: int = _DEFAULT_ROWS) -> Iterator[Chunk]:
        """The coordinates in file order, ``rows`` file rows at a time.

        Yields ``(start, xyz, keep)``: ``start`` is the chunk's first file row, ``xyz`` a
        C-contiguous ``(n, 3)`` float64 array holding exactly what ``io.read`` gives for those
        rows. ``keep`` is None when every row of the chunk is kept; with ``drop_invalid`` and
        non-finite rows in the chunk it is the chunk's boolean mask of finite rows, and ``xyz``
        holds only those (possibly none). Without ``drop_invalid`` a non-finite row raises
        :class:`InputError` (with ``io.read``'s message; the count is the chunk's), and with it
        a file with no finite row raises once the last chunk is consumed.
        """
        for start, xyz, keep, _ in self._checked(_ranges(self.n_rows, _check_rows(rows))):
            yield start, xyz, keep

    def _checked(self, ranges, payload: bool = False):
        """The backend's chunks over ``ranges`` (consecutive ``(start, stop)`` from row 0 to the
        end) with the finite-coordinates rule of ``io.read`` applied; ``payload`` (for
        writing) is the chunk's raw record, or None."""
        kept = 0
        for start, xyz, raw in self._backend.raw_chunks(ranges, payload):
            finite = np.isfinite(xyz).all(axis=1)
            keep = None
            if not finite.all():
                if not self.drop_invalid:
                    raise _non_finite(self._name, int(len(finite) - np.count_nonzero(finite)),
                                      start + int(np.flatnonzero(~finite)[0]))
                keep = finite
                xyz = np.ascontiguousarray(xyz[finite])
            kept += len(xyz)
            yield start, xyz, keep, raw
            del xyz, keep, raw, finite      # not held while the next chunk is read
        if kept == 0:
            raise InputError(f"{self._name}: all {self.n_rows} points have non-finite coordinates")
        self._n_kept = kept

    def _kept_rows(self, rows: int) -> int:
        """How many rows survive ``drop_invalid`` (a pass over the coordinates, unless an
        earlier pass of :meth:`chunks` has counted them)."""
        if not self.drop_invalid:
            return self.n_rows
        if self._n_kept is None:
            for _ in self._checked(_ranges(self.n_rows, rows)):
                pass
        return self._n_kept

    def _whole(self):
        """The cloud as ``io.read`` gives it and its mask of kept file rows (None: all)."""
        return self._backend.whole(self.drop_invalid)


def open_source(path: PathLike, fmt: Optional[str] = None, *,
                drop_invalid: bool = False) -> Source:
    """Open a point file for :meth:`Source.chunks` and :func:`write_like`.

    Raises the errors ``io.read`` raises for a missing, unreadable or empty file, an unknown
    format, a file without ``x y z``, ...; for a streamable file only its header is read here
    (a non-finite coordinate is found by :meth:`Source.chunks`), any other file is read whole.
    ``"-"`` (standard input, ``fmt`` required) is read whole.
    """
    from .formats import _resolve_format

    if _is_stdio(path):
        kind = _resolve_format(path, fmt, STDIN_NAME, reading=True)
        return _memory_source(path, fmt, kind, drop_invalid)
    f, name, _ = _open_input(path)      # missing file / directory before the extension
    try:
        kind = _resolve_format(path, fmt, name, reading=True)
        if kind in ("las", "laz"):
            backend = _LasBackend.open(f, path, name, fmt)
        elif kind == "ply":
            backend = _PlyBackend.open(f, path, name, fmt)
        else:
            backend = None
    finally:
        f.close()
    if backend is None:
        return _memory_source(path, fmt, kind, drop_invalid)
    return Source(path, kind, backend.n_rows, True, drop_invalid, backend.meta, backend)


def _memory_source(path, fmt, kind, drop_invalid) -> Source:
    backend = _MemoryBackend(path, fmt, drop_invalid)
    return Source(path, kind, backend.n_rows, False, drop_invalid, backend.cloud.meta, backend)


def write_like(source: Source, output: PathLike, fmt: Optional[str], normals_of: NormalsOf, *,
               overwrite: bool = False, rows: int = _DEFAULT_ROWS) -> None:
    """Write ``source`` with new normals to ``output``, as ``io.write`` would, a chunk at a time.

    ``normals_of(start, stop)`` returns the ``(stop - start, 3)`` normals of file rows
    ``[start, stop)`` (rows ``drop_invalid`` leaves out may hold anything); it is called once
    per chunk of ``rows`` file rows, in file order. The bytes written are those of
    ``io.write(io.read(source.path, drop_invalid=source.drop_invalid), normals, output, fmt,
    overwrite=overwrite)``. LAS/LAZ to LAS/LAZ and binary PLY to binary PLY stream: memory is
    bounded by one chunk's normals plus a block of 32768 rows being converted (a
    ``drop_invalid`` PLY needs one extra pass over its coordinates first, to know the vertex
    count its header states, unless a full pass of ``source.chunks()`` has already counted
    them). Any other combination, ``"-"`` (standard
    output), a PLY whose elements after the vertices have lists of varying length, and a
    source that is not streamable fall back to ``io.read`` + ``io.write`` (the whole cloud in
    memory).

    The write is atomic like ``io.write``'s: a temporary file in the target folder is renamed
    over ``output`` when complete and removed on any error (also one raised by
    ``normals_of``). An existing ``output`` is replaced only with ``overwrite``, never the input.
    """
    from .formats import _resolve_format

    rows = _check_rows(rows)
    to_stdout = _is_stdio(output)
    name = STDOUT_NAME if to_stdout else _display(output)
    if fmt is None and to_stdout:
        fmt = "las" if source.fmt in ("las", "laz") else source.fmt
    kind = _resolve_format(output, fmt, name, reading=False)
    backend = source._backend
    if not to_stdout:
        _check_target(output, name, overwrite=overwrite, source=backend.source_path)
        if isinstance(backend, _LasBackend) and kind in ("las", "laz"):
            backend.write(source, output, name, kind == "laz", normals_of, overwrite, rows)
            return
        if isinstance(backend, _PlyBackend) and kind == "ply":
            plan = backend.plan_copy()
            if plan is not None:
                backend.write(source, plan, output, name, normals_of, overwrite, rows)
                return
    _write_whole(source, output, fmt, normals_of, overwrite, rows)


def _write_whole(source: Source, output, fmt, normals_of, overwrite, rows) -> None:
    """The fallback: the whole cloud, its normals gathered chunk by chunk, through io.write."""
    from .formats import write

    cloud, keep = source._whole()
    normals = np.empty((source.n_rows, 3), dtype=np.float64)
    for start in range(0, source.n_rows, rows):
        stop = min(start + rows, source.n_rows)
        normals[start:stop] = _normals_chunk(normals_of, start, stop)
    if keep is not None:
        normals = normals[keep]
    write(cloud, normals, output, fmt, overwrite=overwrite)


def _normals_chunk(normals_of: NormalsOf, start: int, stop: int) -> np.ndarray:
    normals = np.asarray(normals_of(start, stop))
    if normals.shape != (stop - start, 3):
        raise ValueError(f"normals_of({start}, {stop}) must return shape ({stop - start}, 3), "
                         f"got {normals.shape}")
    return normals


def _ranges(n: int, rows: int, block: Optional[int] = None) -> Iterator[tuple[int, int]]:
    """``(start, stop)`` of the chunks of ``rows`` rows, each cut in blocks of ``block``."""
    for start in range(0, n, rows):
        stop = min(start + rows, n)
        for a in range(start, stop, block or rows):
            yield a, min(a + (block or rows), stop)


class _NormalsByChunk:
    """``normals_of`` called once per chunk of ``rows`` file rows, served block by block."""

    def __init__(self, normals_of: NormalsOf, n: int, rows: int) -> None:
        self.normals_of, self.n, self.rows = normals_of, n, rows
        self.start, self.normals = None, None

    def block(self, a: int, b: int) -> np.ndarray:
        start = a - a % self.rows
        if start != self.start:
            self.normals = None         # let the last chunk's go before asking for the next
            self.normals = _normals_chunk(self.normals_of, start, min(start + self.rows, self.n))
            self.start = start
        return self.normals[a - start:b - start]


def _check_rows(rows) -> int:
    if isinstance(rows, bool) or not isinstance(rows, (int, np.integer)) or rows < 1:
        raise ValueError(f"rows must be a positive integer, got {rows!r}")
    return int(rows)


# --------------------------------------------------------------------------- read whole


class _MemoryBackend:
    """A file read whole once by io.read (the formats and layouts that do not stream)."""

    def __init__(self, path, fmt, drop_invalid: bool) -> None:
        from .formats import _check_finite, _read_unchecked

        raw, self.name = _read_unchecked(path, fmt)
        self.source_path = raw.source
        self.raw = raw
        self.n_rows = len(raw)
        # what io.read returns (its errors: non-finite rows without drop_invalid, all of them)
        self.cloud = _check_finite(raw, self.name, drop_invalid)
        self.keep = None
        if self.cloud is not raw:
            self.keep = np.isfinite(raw.points).all(axis=1)

    def raw_chunks(self, ranges, payload: bool):
        points = self.raw.points
        for start, stop in ranges:
            yield start, np.ascontiguousarray(points[start:stop]), None

    def whole(self, drop_invalid: bool):
        return self.cloud, self.keep


# --------------------------------------------------------------------------- LAS / LAZ


class _LasBackend:
    """LAS/LAZ through laspy's reader, a chunk at a time; the header is read once, at open."""

    def __init__(self, path, name: str, fmt: Optional[str], n_rows: int) -> None:
        self.path, self.name, self.fmt, self.n_rows = path, name, fmt, n_rows
        self.source_path = Path(path)
        self.meta: dict = {}

    @classmethod
    def open(cls, f, path, name: str, fmt: Optional[str]) -> "_LasBackend":
        laspy = _laspy(name)
        try:
            header = laspy.LasHeader.read_from(f)
        except Exception as err:  # noqa: BLE001 - laspy raises many kinds for a bad file
            raise InputError(f"{name}: not a readable LAS/LAZ file ({_one_line(err)})") from None
        n = int(header.point_count)
        if n == 0:
            raise InputError(f"{name}: the file has no points")
        if header.are_points_compressed and not laspy.LazBackend.detect_available():
            raise InputError(f"{name}: LAZ needs a decompressor (pip install lazrs)")
        if not header.are_points_compressed:
            f.seek(0)
            short = _las_truncation(laspy, f)
            if short:
                raise InputError(f"{name}: truncated LAS/LAZ file ({short})")
        return cls(path, name, fmt, n)

    def _reader_chunks(self, ranges):
        """``(start, record, reader)`` from laspy, its errors as one-line InputErrors."""
        laspy = _laspy(self.name)
        f, _, _ = _open_input(self.path)
        try:
            try:
                reader = laspy.open(f, closefd=False)
            except Exception as err:  # noqa: BLE001
                raise InputError(f"{self.name}: not a readable LAS/LAZ file "
                                 f"({_one_line(err)})") from None
            start = 0
            for a, b in ranges:
                try:       # what reader.chunk_iterator() does, in chunks of our own sizes
                    record = reader.read_points(b - a)
                except Exception as err:  # noqa: BLE001 - a corrupt or truncated LAZ
                    text = _one_line(err)
                    if _no_laz_backend(text):
                        raise InputError(f"{self.name}: LAZ needs a decompressor "
                                         "(pip install lazrs)") from None
                    short = _las_truncation(laspy, f)       # as io.read words it
                    if short:
                        raise InputError(f"{self.name}: truncated LAS/LAZ file "
                                         f"({short})") from None
                    raise InputError(f"{self.name}: not a readable LAS/LAZ file "
                                     f"({text})") from None
                if len(record) < b - a:
                    start += len(record)
                    break
                yield start, record, reader
                start += len(record)
            if start != self.n_rows:
                raise InputError(f"{self.name}: truncated LAS/LAZ file (its header declares "
                                 f"{self.n_rows} points; {start} could be read)")
        finally:
            f.close()

    def raw_chunks(self, ranges, payload: bool):
        for start, record, reader in self._reader_chunks(ranges):
            # as io.read computes them: the scaled coordinates of the record, as float64
            xyz = np.empty((len(record), 3), dtype=np.float64)
            xyz[:, 0] = np.asarray(record.x, dtype=np.float64)
            xyz[:, 1] = np.asarray(record.y, dtype=np.float64)
            xyz[:, 2] = np.asarray(record.z, dtype=np.float64)
            yield start, xyz, ((record, reader) if payload else None)
            del xyz, record

    def whole(self, drop_invalid: bool):
        return _read_whole(self.path, self.fmt, drop_invalid, self.name)

    def write(self, source: Source, output, name: str, compress: bool, normals_of: NormalsOf,
              overwrite: bool, rows: int) -> None:
        """io.write's LAS path (``_las_output`` then laspy's writer) one chunk at a time: the
        source's header, VLRs, EVLRs and every dimension, normals as extra bytes."""
        laspy = _laspy(name)
        with _atomic_file(output, name, overwrite=overwrite, source=self.source_path) as f:
            writer, template, first, ranges = None, None, None, _ExtraBytesRanges()
            by_chunk = _NormalsByChunk(normals_of, self.n_rows, rows)
            blocks = _ranges(self.n_rows, rows, _BLOCK)
            for start, xyz, keep, (record, reader) in source._checked(blocks, payload=True):
                normals = by_chunk.block(start, start + len(record))
                if keep is not None:
                    idx = np.flatnonzero(keep)
                    record, normals = record[idx], normals[idx]
                if len(record) == 0:
                    continue
                if template is None:
                    template = copy.deepcopy(reader.header)    # LasData below updates it
                las = laspy.LasData(template, points=record)
                out = _las_output(PointCloud(xyz, fmt="las", meta={"las": las}), normals, name)
                with _las_errors(name, compress):
                    if writer is None:
                        first = out.header
                        writer = laspy.LasWriter(f, first, do_compress=compress, closefd=False)
                    writer.write_points(out.points)
                ranges.add(out.points, writer.header)
                del xyz, record, normals, las, out
            with _las_errors(name, compress):
                ranges.apply(writer.header)
                if first.version.minor >= 4 and first.evlrs is not None:
                    writer.write_evlrs(first.evlrs)
                writer.close()


class _ExtraBytesRanges:
    """The extra-bytes VLR's min/max as one ``write_points`` of the whole cloud leaves them.

    laspy's writer grows them point batch by point batch, and what one batch gives is not
    always what the whole gives (laspy 2.7 records a one-number dimension's value at the
    batch's first point as both min and max). So the rows that can decide them are kept: the
    first row written and, per extra-bytes value, the rows of its smallest and largest raw
    value (over every row and over those that are not its no_data value). Growing the VLR by
    those few rows once, at the end, gives what growing it by every row at once gives,
    whether laspy takes the first point's value or the true minimum and maximum.
    """

    def __init__(self) -> None:
        self.rows: Optional[np.ndarray] = None

    @staticmethod
    def _structs(header):
        vlrs = header.vlrs.get("ExtraBytesVlr")
        if not vlrs:
            return None, []
        return vlrs[0], [s for s in vlrs[0].extra_bytes_structs
                         if s.data_type != 0 and (s.min_is_relevant() or s.max_is_relevant())]

    def add(self, record, header) -> None:
        import laspy

        vlr, structs = self._structs(header)
        if vlr is None:
            return
        new = record.array[self._pick(record, structs, first=self.rows is None)]
        self.rows = new if self.rows is None else np.concatenate([self.rows, new])
        if len(self.rows) > 4096:     # many small chunks: keep the deciding rows only
            kept = laspy.ScaleAwarePointRecord(self.rows, header.point_format, header.scales,
                                               header.offsets)
            self.rows = self.rows[self._pick(kept, structs, first=True)]

    @staticmethod
    def _pick(record, structs, first: bool) -> np.ndarray:
        """Row 0 (if ``first``) and the rows of each value's extremes, in that order."""
        arr = record.array
        pick = [0] if first else []
        for struct in structs:
            try:
                col = np.asarray(arr[struct.format_name()])
            except (KeyError, ValueError):
                continue
            col = col.reshape(len(col), -1)
            no_data = struct.no_data
            for i in range(col.shape[1]):
                c = col[:, i]
                subsets = [np.arange(len(c))]
                if no_data is not None:
                    scaled = np.asarray(record[struct.format_name()]).reshape(len(c), -1)[:, i]
                    subsets += [np.flatnonzero(c != no_data[i]),
                                np.flatnonzero(scaled != no_data[i])]
                for rows in subsets:
                    if len(rows):
                        pick += [int(rows[np.argmin(c[rows])]), int(rows[np.argmax(c[rows])])]
        return np.asarray(pick, dtype=np.int64)

    def apply(self, header) -> None:
        import laspy

        vlr, _ = self._structs(header)
        if vlr is None or self.rows is None:
            return
        vlr.partial_reset()
        vlr.grow(laspy.ScaleAwarePointRecord(self.rows, header.point_format, header.scales,
                                             header.offsets))


def _read_whole(path, fmt: Optional[str], drop_invalid: bool, name: str):
    """io.read of a streamable file, and the mask of the rows it kept (None: all)."""
    from .formats import _check_finite, _read_unchecked

    raw, _ = _read_unchecked(path, fmt)
    cloud = _check_finite(raw, name, drop_invalid)
    keep = None if cloud is raw else np.isfinite(raw.points).all(axis=1)
    return cloud, keep


# --------------------------------------------------------------------------- binary PLY


class _PlyBackend:
    """A binary PLY's vertex element as a memory map; the header is parsed once, at open."""

    def __init__(self, path, name: str, fmt: Optional[str], ply, data_start: int,
                 size: int) -> None:
        self.path, self.name, self.fmt, self.ply = path, name, fmt, ply
        self.source_path = Path(path)
        self.size = size
        self.order = ply.byte_order
        self.vertex_index = [e.name for e in ply.elements].index("vertex")
        self.vertex = ply.elements[self.vertex_index]
        self.n_rows = int(self.vertex.count)
        self.dtype = self.vertex.dtype(self.order)
        offset = data_start
        self.before = []                 # (element, offset, dtype) of the elements before it
        for element in ply.elements[:self.vertex_index]:
            dt = element.dtype(self.order)
            self.before.append((element, offset, dt))
            offset += int(element.count) * dt.itemsize
        self.offset = offset
        self.end = offset + self.n_rows * self.dtype.itemsize
        self.meta = {"ply_comments": list(ply.comments), "ply_obj_info": list(ply.obj_info),
                     "ply_vertex_comments": list(self.vertex.comments), "ply_text": False}

    @classmethod
    def open(cls, f, path, name: str, fmt: Optional[str]) -> Optional["_PlyBackend"]:
        """The backend, or None when the file does not stream (it is then read whole)."""
        import plyfile

        try:
            ply = plyfile.PlyData._parse_header(f)
            data_start = f.tell()
            size = os.fstat(f.fileno()).st_size
        except plyfile.PlyParseError as e:
            if getattr(e, "message", "") == "early end-of-file":
                raise InputError(f"{name}: truncated PLY data ({_one_line(e)})") from None
            raise InputError(f"{name}: not a valid PLY file ({_one_line(e)})") from None
        except (ValueError, TypeError, KeyError, IndexError, UnicodeError, EOFError,
                OSError) as e:
            raise InputError(f"{name}: not a valid PLY file ({_one_line(e)})") from None
        names = [e.name for e in ply.elements]
        if ply.text or "vertex" not in names:
            return None                   # read whole: io.read's own errors
        k = names.index("vertex")
        if any(_has_list(e) for e in ply.elements[:k + 1]):
            return None
        vertex = ply.elements[k]
        if vertex.count == 0:
            raise InputError(f"{name}: header declares no points (element vertex 0)")
        missing = [c for c in "xyz" if c not in vertex]
        if missing:
            raise InputError(f"{name}: PLY vertex element has no {'/'.join(missing)} property")
        backend = cls(path, name, fmt, ply, data_start, size)
        if backend.end > size:
            rows = max(size - backend.offset, 0) // backend.dtype.itemsize
            raise InputError(f"{name}: truncated PLY data (element 'vertex': row {rows}: "
                             "early end-of-file)")
        return backend

    def _memmap(self, offset: int, dtype, start: int, stop: int):
        """Rows ``[start, stop)`` of the rows of ``dtype`` from byte ``offset``, as a memory
        map of those rows only: mapped per chunk and let go after it, the file's pages do not
        pile up in the process's resident memory (which a Dask worker's memory limit
        counts)."""
        if stop <= start:
            return np.empty(0, dtype=dtype)
        return np.memmap(self.path, dtype=dtype, mode="r", offset=offset + start * dtype.itemsize,
                         shape=(stop - start,))

    def raw_chunks(self, ranges, payload: bool):
        for start, stop in ranges:
            part = self._memmap(self.offset, self.dtype, start, stop)
            if payload:
                part = _native(part)      # as io.read holds the vertex properties
            xyz = np.empty((len(part), 3), dtype=np.float64)
            for i, c in enumerate("xyz"):
                xyz[:, i] = part[c]
            if not payload:
                part = None
            yield start, xyz, part
            del xyz, part

    def whole(self, drop_invalid: bool):
        return _read_whole(self.path, self.fmt, drop_invalid, self.name)

    def plan_copy(self):
        """How to copy the elements after the vertices: ``[(element, offset, dtype)]`` with
        the on-disk row dtype (a list of constant length as a ``len`` field and a subarray),
        or None when one has lists of varying length (the write then falls back)."""
        plan, offset = [], self.end
        for element in self.ply.elements[self.vertex_index + 1:]:
            dt = element.dtype(self.order) if not _has_list(element) else \
                self._constant_list_dtype(element, offset)
            if dt is None:
                return None
            if offset + int(element.count) * dt.itemsize > self.size:
                rows = max(self.size - offset, 0) // max(dt.itemsize, 1)
                raise InputError(f"{self.name}: truncated PLY data (element {element.name!r}: "
                                 f"row {rows}: early end-of-file)")
            plan.append((element, offset, dt))
            offset += int(element.count) * dt.itemsize
        return plan

    def _constant_list_dtype(self, element, offset: int):
        """The row dtype of ``element`` if every row's lists have the lengths of its first
        row's (checked over the whole element, a chunk at a time), else None."""
        import plyfile

        if element.count == 0:
            return np.dtype([])
        fields, at, lens = [], offset, {}
        with open(self.path, "rb") as f:
            for prop in element.properties:
                if isinstance(prop, plyfile.PlyListProperty):
                    len_t, val_t = (np.dtype(t) for t in prop.list_dtype(self.order))
                    f.seek(at)
                    raw = f.read(len_t.itemsize)
                    if len(raw) < len_t.itemsize:
                        return None
                    n = int(np.frombuffer(raw, len_t)[0])
                    fields += [(prop.name + "\nlen", len_t), (prop.name, val_t, (n,))]
                    lens[prop.name + "\nlen"] = n
                    at += len_t.itemsize + n * val_t.itemsize
                else:
                    dt = np.dtype(prop.dtype(self.order))
                    fields.append((prop.name, dt))
                    at += dt.itemsize
        dtype = np.dtype(fields)
        count = int(element.count)
        if offset + count * dtype.itemsize > self.size:
            return None
        rows = max(_COPY_BYTES // dtype.itemsize, 1)
        for start in range(0, count, rows):
            part = self._memmap(offset, dtype, start, min(start + rows, count))
            if any(not (part[f] == n).all() for f, n in lens.items()):
                return None
        return dtype

    def write(self, source: Source, plan, output, name: str, normals_of: NormalsOf,
              overwrite: bool, rows: int) -> None:
        """io.write's binary PLY: plyfile's header, the elements before the vertices, the
        vertex rows chunk by chunk (through ``_ply_vertex_array``), the elements after."""
        import plyfile

        n_kept = source._kept_rows(rows)
        dropped = n_kept < self.n_rows          # io.read's take(): no vertex-indexing elements
        empty = _native(np.empty(0, dtype=self.dtype))
        probe, _ = _ply_vertex_array(
            PointCloud(np.empty((0, 3)), None, empty, "ply", None, {"ply_list_types": {}}),
            np.empty((0, 3)))
        described = plyfile.PlyElement.describe(probe, "vertex")
        vertex = plyfile.PlyElement("vertex", described.properties, n_kept,
                                    self.vertex.comments)
        out_dtype = vertex.dtype("<")

        def kept(entries):
            return [e for e in entries if not (dropped and _indexes_vertices(e[0]))]

        before, after = kept(self.before), kept(plan)
        elements = [e for e, _, _ in before] + [vertex] + [e for e, _, _ in after]
        header = plyfile.PlyData(elements, text=False, byte_order="<",
                                 comments=self.ply.comments, obj_info=self.ply.obj_info).header
        with _atomic_file(output, name, overwrite=overwrite, source=self.source_path) as f:
            f.write(header.encode("ascii") + b"\n")
            for element, offset, dt in before:
                self._copy(f, offset, dt, int(element.count))
            written = 0
            by_chunk = _NormalsByChunk(normals_of, self.n_rows, rows)
            blocks = _ranges(self.n_rows, rows, _BLOCK)
            for start, xyz, keep, props in source._checked(blocks, payload=True):
                normals = by_chunk.block(start, start + len(props))
                if keep is not None:
                    props, normals = props[keep], normals[keep]
                chunk = PointCloud(xyz, None, props, "ply", None, {"ply_list_types": {}})
                data, _ = _ply_vertex_array(chunk, normals)
                f.write(data.astype(out_dtype, copy=False).data)    # as plyfile writes it
                written += len(data)
                del xyz, props, normals, chunk, data
            if written != n_kept:     # the file changed under us since the count
                raise InputError(f"{self.name}: changed while being read")
            for element, offset, dt in after:
                self._copy(f, offset, dt, int(element.count))

    def _copy(self, f, offset: int, dtype, count: int) -> None:
        """An element's rows converted as plyfile writes them (little-endian, no padding)."""
        if count == 0 or dtype.itemsize == 0:
            return
        little = _little_endian(dtype)
        step = max(_COPY_BYTES // dtype.itemsize, 1)
        for start in range(0, count, step):
            part = self._memmap(offset, dtype, start, min(start + step, count))
            f.write(part.astype(little).data)
            del part


def _has_list(element) -> bool:
    import plyfile

    return any(isinstance(p, plyfile.PlyListProperty) for p in element.properties)


def _little_endian(dtype: np.dtype) -> np.dtype:
    """``dtype`` with every field little-endian (shapes and order kept)."""
    fields = []
    for fname in dtype.names:
        sub = dtype.fields[fname][0]
        base, shape = (sub.subdtype if sub.subdtype is not None else (sub, ()))
        fields.append((fname, base.newbyteorder("<"), shape) if shape else
                      (fname, base.newbyteorder("<")))
    return np.dtype(fields)
