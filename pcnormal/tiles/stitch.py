"""Orientation across tiles: each tile propagates its own consistent signs over its region
(:func:`pcnormal.tiles.tasks.orient_tile`); this module chooses one sign per tile component
from the overlaps, and the global sign of each part of the whole cloud by the rules of
:mod:`pcnormal.orientation.parts`.

Nodes and overlaps
    A *node* is one connected component of one tile's graph. A halo point of tile A is an own
    point of a neighbouring tile B; both tiles signed it (relative to the same unoriented
    normal), so ``sign_A * sign_B`` says whether node (A, a) and node (B, b) agree there. Summed
    over their shared points, an edge of the node graph carries the agreement ``s`` (its sign:
    flip one node relative to the other or not; its size: how much evidence). Tiles whose
    propagated signs disagree near a boundary only weaken an edge; the spanning tree keeps the
    most certain edges (weight 1 / (1 + |s|)), and the signs propagate along it as points'
    signs do within a tile (:func:`pcnormal.orientation.orient._path_products`).

Parts and rules
    A *part* is a connected set of nodes: what the untiled run sees as one connected component.
    Its rule (closed: outward; open: towards the sensor; terrain: up) is decided from per-node
    counts summed over the part (:func:`pcnormal.orientation.parts.decide_rules`), a guessed sensor
    (:data:`pcnormal.orientation.sensor.GUESSED`) only where the tiles' evidence, summed over the
    cloud, confirms it (:func:`pcnormal.orientation.sensor.confirms`) and it sees every point of
    the cloud's sample (``seen``: :func:`pcnormal.orientation.sensor.sees_all`, decided by the
    caller before the tiles); the outward votes need each
    part's extent along the 26 directions first, then one more pass over the tiles
    (:func:`pcnormal.tiles.tasks.vote_tile`) to sum the normals in each part's hull bands.

Memory
    Two small arrays per point (int8 sign, int32/int64 node), which the caller provides
    (in memory, or memory-mapped files), and per node a few dozen numbers. Overlap records are
    reduced to node-pair sums as soon as both tiles are in (at most :data:`PENDING` records wait).
"""
from __future__ import annotations

from typing import Optional

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import minimum_spanning_tree

from ..orientation.orient import _path_products, tree_parents
from ..orientation.parts import GRAZING_COS, PartReport, decide_rules
from ..orientation.sensor import GUESSED, confirms, first_failing

BAND = 0.02                      # as pcnormal.orientation.orient._outward_votes: 2 % of the extent
PENDING = 4_000_000              # overlap records kept before they are reduced
_SUMS = ("size", "tested", "hits", "vertical")
_SIGNED = ("up", "facing_sum")


class Stitcher:
    """Collects the tiles' orientation results and chooses every point's final sign.

    ``sign``: (P,) int8 and ``node``: (P,) int64 arrays (writable; in memory or memory-mapped),
    filled at each tile's own points by :meth:`add`. ``seen``: whether a guessed ``sensor``
    sees every point it returns and why not (:func:`pcnormal.orientation.sensor.sees_all`, on
    the cloud's sample), checked after the tiles' summed evidence; None: not checked.
    """

    def __init__(self, sign: np.ndarray, node: np.ndarray, sensor=None, rules: str = "parts",
                 seen: Optional[tuple] = None):
        self.sign, self.node = sign, node
        self.node[:] = -1
        self.sensor = sensor
        self.seen = seen
        self.rules = rules
        self.part_rules: Optional[np.ndarray] = None   # (n_parts,) str: each part's rule
        self.n_nodes = 0
        self.stats: dict = {k: [] for k in _SUMS + _SIGNED + ("facing", "proj_hi", "proj_lo")}
        self.evidence = np.zeros(4)  # orientation.sensor.sensor_evidence, summed over the tiles
        self._pending: list = []
        self._n_pending = 0
        self._edges = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0))

    def add(self, ids: np.ndarray, n_own: int, result: dict) -> None:
        """Take one tile's :func:`~pcnormal.tiles.tasks.orient_tile` result; ``ids``: its region's
        cloud ids (own first)."""
        base = self.n_nodes
        self.n_nodes += result["n_comp"]
        own = ids[:n_own]
        self.sign[own] = result["sign"][:n_own]
        self.node[own] = base + result["label"][:n_own]
        for key in self.stats:
            if key in result:
                self.stats[key].append(np.asarray(result[key], dtype=np.float64))
            else:                           # facing, facing_sum: no sensor
                self.stats[key].append(np.zeros(result["n_comp"]))
        if "evidence" in result:
            self.evidence = self.evidence + np.asarray(result["evidence"], dtype=np.float64)
        halo = ids[n_own:]
        if len(halo):
            self._pending.append((halo, result["sign"][n_own:].astype(np.int8),
                                  base + result["label"][n_own:].astype(np.int64)))
            self._n_pending += len(halo)
            if self._n_pending > PENDING:
                self._reduce()

    def _reduce(self) -> None:
        """Overlap records whose owners are in -> node-pair sums."""
        keep, us, vs, ss = [], [self._edges[0]], [self._edges[1]], [self._edges[2]]
        cs = [self._edges[3]]
        for halo, s, a in self._pending:
            b = self.node[halo]
            ready = b >= 0
            if not ready.all():
                keep.append((halo[~ready], s[~ready], a[~ready]))
            if ready.any():
                u, v = np.minimum(a[ready], b[ready]), np.maximum(a[ready], b[ready])
                agree = s[ready].astype(np.float64) * self.sign[halo[ready]]
                us.append(u), vs.append(v), ss.append(agree), cs.append(np.ones(len(u)))
        u, v, s, c = (np.concatenate(x) for x in (us, vs, ss, cs))
        key = u * max(self.n_nodes, 1) + v
        uniq, inv = np.unique(key, return_inverse=True)
        n = max(self.n_nodes, 1)
        self._edges = (uniq // n, uniq % n, np.bincount(inv, weights=s),
                       np.bincount(inv, weights=c))
        self._pending = keep
        self._n_pending = sum(len(h) for h, _, _ in keep)

    def solve(self) -> np.ndarray:
        """Choose each node's sign and part; returns the (26, n_parts) band thresholds of the
        parts for the vote pass (a point of part p is in p's band along direction d when its
        centred projection on d is at least ``thresholds[d, p]``)."""
        self._reduce()
        N = self.n_nodes
        u, v, s, _ = self._edges
        pair = u != v                                    # a tile's own component: no edge
        u, v, s = u[pair], v[pair], s[pair]
        graph = csr_matrix((1.0 / (1.0 + np.abs(s)), (u, v)), shape=(N, N))
        tree = minimum_spanning_tree(graph).tocoo()
        part, n_parts, parent = tree_parents(tree, N)
        is_root = parent == np.arange(N)
        sign_of = {}
        for a, b, x in zip(u.tolist(), v.tolist(), s.tolist()):
            sign_of[(a, b)] = -1.0 if x < 0 else 1.0
        rel = np.ones(N)
        child = np.nonzero(~is_root)[0]
        for i, p in zip(child.tolist(), parent[child].tolist()):
            rel[i] = sign_of[(min(i, p), max(i, p))]
        self.sigma = _path_products(parent, rel)
        self.part, self.n_parts = part, n_parts
        st = {k: np.concatenate(self.stats[k]) if self.stats[k] else np.zeros(0)
              for k in _SUMS + _SIGNED + ("facing",)}
        self.sums = {k: np.bincount(part, weights=st[k], minlength=n_parts) for k in _SUMS}
        for k in _SIGNED:
            self.sums[k] = np.bincount(part, weights=self.sigma * st[k], minlength=n_parts)
        facing = np.where(self.sigma > 0, st["facing"], st["size"] - st["facing"])
        self.sums["facing"] = np.bincount(part, weights=facing, minlength=n_parts)
        hi = np.full((26, n_parts), -np.inf)
        lo = np.full((26, n_parts), np.inf)
        node_hi = np.concatenate(self.stats["proj_hi"], axis=1)
        node_lo = np.concatenate(self.stats["proj_lo"], axis=1)
        for d in range(26):
            np.maximum.at(hi[d], part, node_hi[d])
            np.minimum.at(lo[d], part, node_lo[d])
        self.num = np.zeros((26, n_parts))
        self.den = np.zeros((26, n_parts))
        return hi - BAND * (hi - lo)

    def part_signs(self, ids: np.ndarray):
        """(sign of each point as stitched, before the parts' rules; each point's part)."""
        nd = self.node[ids]
        return self.sign[ids] * self.sigma[nd], self.part[nd]

    def add_votes(self, parts: np.ndarray, num: np.ndarray, den: np.ndarray) -> None:
        """Add one tile's :func:`~pcnormal.tiles.tasks.vote_tile` sums for its ``parts``."""
        self.num[:, parts] += num
        self.den[:, parts] += den

    def decide(self, report: Optional[PartReport] = None) -> None:
        """Each part's rule and global sign, from the summed counts and votes."""
        votes = np.divide(self.num, self.den, out=np.zeros_like(self.num), where=self.den > 0)
        outward = votes.sum(axis=0)
        n = self.n_parts
        self.face = np.zeros(n, dtype=bool)
        if self.rules == "outward":
            vote = outward
        else:
            agreement = np.divide(np.abs(outward), np.abs(votes).sum(axis=0),
                                  out=np.zeros(n), where=outward != 0)
            sensor = self.sensor
            facing = (self.sums["facing"] if sensor is not None
                      and sensor.source not in GUESSED else None)
            verdict = None
            if sensor is not None and sensor.source in GUESSED:   # as orientation.orient
                verdict = first_failing(confirms(self.evidence), self.seen)
            part = np.array(decide_rules(self.sums["size"], self.sums["tested"],
                                         self.sums["hits"], agreement, self.sums["vertical"],
                                         facing, sensor, report, self.evidence, verdict))
            self.part_rules = part
            vote = outward.copy()
            towards = np.isin(part, ("inward", "sensor"))
            vote[towards] = self.sums["facing_sum"][towards]
            up = part == "up"
            vote[up] = self.sums["up"][up]
            self.face = part == "sensor"
        self.flip = np.where(vote < 0, -1, 1).astype(np.int8)

    def orient(self, ids: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """The final normals of the points ``ids`` (``points``, unoriented ``normals``)."""
        s, p = self.part_signs(ids)
        out = np.asarray(normals, dtype=np.float64) * (s * self.flip[p])[:, None]
        face = self.face[p]
        if face.any():
            # open parts seen from the sensor (as pcnormal.orientation.orient.orient_mst)
            pos = np.asarray(self.sensor.position, dtype=np.float64)
            v = pos - points[face]
            n = out[face]
            norm = np.maximum(np.linalg.norm(v, axis=1) * np.linalg.norm(n, axis=1), 1e-300)
            c = np.einsum("ij,ij->i", n, v) / norm
            sel = np.nonzero(face)[0][(np.abs(c) > GRAZING_COS) & (c < 0)]
            out[sel] *= -1.0
        return out
