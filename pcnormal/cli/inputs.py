"""What ``pcnormal estimate`` says about, and does with, inputs that are not a plain cloud: an
organised depth frame with empty pixels, a mesh, a cloud with no surface."""
from __future__ import annotations

import click
import numpy as np

from .. import io
from ..errors import InputError


def no_surface_message(input_path, points) -> "str | None":
    """The warning for a cloud with no surface to have normals: fewer than three distinct
    positions, or every point on one line (the covariance's middle eigenvalue vanishing, to
    rounding, beside the largest); None otherwise."""
    if len(points) >= 3:
        # second moments about the first point, a million rows at a time (no copy of a large
        # cloud; far-off coordinates, UTM say, keep their precision)
        origin, total, moments = points[0], np.zeros(3), np.zeros((3, 3))
        for start in range(0, len(points), 1 << 20):
            part = points[start:start + (1 << 20)] - origin
            total += part.sum(axis=0)
            moments += part.T @ part
        mean = total / len(points)
        ev = np.linalg.eigvalsh(moments / len(points) - np.outer(mean, mean))   # ascending
        if ev[1] > 1e-10 * ev[2]:
            return None
    where = "at one position" if len(points) < 2 or not np.ptp(points, axis=0).any() else \
        "on one line"
    return (f"{input_path}: every point lies {where}: there is no surface, and the normals "
            f"written are arbitrary")


#: A mesh input whose estimated normals lie a median more than this many degrees from its own
#: faces' gets told that the faces describe it better. PCA k = 20 at the vertices of the dev
#: meshes: 0.0-4.9 on 7 of 10 (above: the CAD meshes 12.6 and 12.9, the 12-vertex icosahedron
#: 54.6); of the training meshes 27 of 61 at most 5 (above: coarse or uneven meshes, up to 90
#: where the 20 neighbours span several sheets).
MESH_DISAGREES_DEG = 5.0


def mesh_message(input_path, vertices, polygons, normals) -> str:
    """The line for a PLY mesh input: its faces are kept but not used, and how far the
    estimated normals lie from them (:func:`pcnormal.data.meshes.face_agreement`)."""
    from ..data.meshes import face_agreement

    off = face_agreement(vertices, polygons, normals)
    line = (f"{input_path}: a mesh: normals from its {len(vertices):,} vertices as points "
            f"(its {len(polygons):,} faces kept, unused)")
    if len(off) == 0:
        return line
    median = float(np.median(off))
    line += (f", a median {median:.1f} deg off the faces' (90 % within "
             f"{np.percentile(off, 90):.1f})")
    if median > MESH_DISAGREES_DEG:
        line += (": too few or too unevenly spread vertices for a point estimator; the faces' "
                 "own normals describe this mesh better")
    return line


class EmptyPixels:
    """An organised PCD frame with empty pixels (non-finite points, PCL's mark of no return),
    read with ``io.read(keep_frame=True)``: the network and the fits see its finite points
    only. A PCD output keeps the frame's layout, with NaN normals at the empty pixels (as PCL
    writes them); any other format cannot hold the layout, and they are left out, as
    ``--drop-invalid`` would."""

    def __init__(self, frame, finite, query, keep_layout):
        self.frame, self.finite, self.file_query = frame, finite, query
        self.keep_layout = keep_layout
        self.points = frame.take(finite)
        self.query = None
        if query is not None:                   # the file's indices -> the finite points'
            self.query = (np.cumsum(finite) - 1)[query[finite[query]]]

    @classmethod
    def of(cls, cloud, query, input_path, output, output_format, quiet):
        """None unless ``cloud`` is an organised frame with empty pixels; says what happens to
        them on stderr (not with ``quiet``)."""
        finite = io.finite_rows(cloud) if cloud.frame is not None else None
        if finite is None:
            return None
        n_empty = int(len(finite) - np.count_nonzero(finite))
        if n_empty == len(finite):
            raise InputError(f"{input_path}: all {n_empty} points have non-finite coordinates")
        kind = io.FORMATS.get(output_format) if output_format else \
            io.format_from_extension(output)
        keep = kind == "pcd"
        if not quiet:
            w, h = cloud.frame
            rest = f"; normals at the other {len(finite) - n_empty:,}"
            fate = ("get NaN normals where a query index names one" if query is not None else
                    "get NaN normals, the layout kept (as PCL writes them)" + rest if keep else
                    f"are left out of the {str(kind).upper()} output, which cannot keep the "
                    f"layout" + rest)
            click.echo(f"pcnormal: {input_path}: an organised {w} x {h} frame: its {n_empty:,} "
                       f"empty pixels (NaN points) {fate}", err=True)
        return cls(cloud, finite, query, keep)

    def written(self, normals):
        """The cloud to write and its normals, from the normals of the finite (query) points.
        With query indices, every query row is written, in their order (NaN normals at empty
        pixels)."""
        if self.file_query is None and not self.keep_layout:
            return self.points, normals
        rows = self.finite if self.file_query is None else self.finite[self.file_query]
        out = self.frame if self.file_query is None else self.frame.take(self.file_query)
        full = np.full((len(out), 3), np.nan)
        full[rows] = normals
        return out, full
