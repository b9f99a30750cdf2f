"""Exact, vectorised versions of the shapely predicates NAVSIM's scorer relies on, for many points and boxes at once.

NAVSIM's PDMScorer (navsim/planning/simulation/planner/pdm_planner/scoring/pdm_scorer.py) asks shapely, point by
point and polygon by polygon: is a box corner strictly inside a map polygon (`contains`, for the ego areas, DAC, DDC,
LK), do two boxes meet (`intersects`, NC and TTC), does the ego box meet a red-light polygon (TLC), how far is the box
centre from the centerline (`distance`, LK) and where does it project onto it (`project`, EP). Here each predicate is
a few numpy passes over all K x 41 ego states: polygons carry a grid of cells known inside / outside (only points near
an edge get the exact crossing test), points are bucketed by x, and centerline segments are hashed into cells.
Boundary semantics follow shapely's (strict interior for `contains`; touching counts for `intersects`); results can
differ from shapely only for points within rounding of a boundary. tests/test_scorer.py and tests/test_scorer_v2.py
check every function against shapely. This file imports only numpy.
"""
import math

import numpy as np


def ring_edges(rings):
    """Edges (E, 4) x1, y1, x2, y2 of closed rings (exterior and holes together: the crossing parity handles holes)."""
    out = []
    for r in rings:
        r = np.asarray(r, np.float64)
        if np.array_equal(r[0], r[-1]):
            r = r[:-1]
        out.append(np.concatenate([r, np.roll(r, -1, axis=0)], axis=1))
    return np.concatenate(out)


def bbox(edges):
    """(4,) x_min, y_min, x_max, y_max of edges (E, 4)."""
    x, y = edges[:, 0], edges[:, 1]                                              # every vertex starts an edge
    return np.array([x.min(), y.min(), x.max(), y.max()])


def crossing_inside(qx, qy, edges):
    """Crossing-number point-in-polygon, strict interior (points on an edge are outside, as shapely `contains`).
    qx, qy: (n,) -> (n,) bool; edges: (E, 4) x1, y1, x2, y2 of all rings (holes flip the parity). The ray to +x
    crosses an edge that spans the point's y half-open when the point lies left of the upward edge (cross > 0)."""
    odd, on_edge = np.zeros(qx.shape, bool), np.zeros(qx.shape, bool)
    if len(qx) == 0:
        return odd
    span = (np.minimum(edges[:, 1], edges[:, 3]) <= qy.max()) & (np.maximum(edges[:, 1], edges[:, 3]) >= qy.min())
    for x1, y1, x2, y2 in edges[span]:                                       # edges that can matter
        cross = (x2 - x1) * (qy - y1) - (y2 - y1) * (qx - x1)                # > 0: left of the edge direction
        if y1 < y2:
            odd ^= (y1 <= qy) & (qy < y2) & (cross > 0)
        elif y2 < y1:
            odd ^= (y2 <= qy) & (qy < y1) & (cross < 0)
        zero = np.flatnonzero(cross == 0)                                    # on the edge's line: on the edge?
        if len(zero):
            zx, zy = qx[zero], qy[zero]
            on_edge[zero] |= ((zx >= min(x1, x2)) & (zx <= max(x1, x2)) & (zy >= min(y1, y2)) & (zy <= max(y1, y2)))
    return odd & ~on_edge


class Polygon:
    """A map polygon (exterior ring + holes) prepared for strict point-in-polygon tests of many points: its edges,
    bounding box, and (built on the first query of >= 256 points) a grid of square cells over the box, each known to
    lie strictly inside (1) or outside (0), or to come near the boundary (2): only points in those get the exact
    crossing test. A cell is 'near' if it is in the 3 x 3 neighbourhood of a point sampled every h / 2 along an
    edge, so every other cell keeps >= h / 4 from the boundary and the status of its centre (scanline parity) is
    that of all its points: the grid changes the cost, never the answer."""

    def __init__(self, rings, max_cells=4096, min_cell=0.25):
        self.edges = ring_edges(rings)
        self.bbox = x0, y0, x1, y1 = bbox(self.edges)
        self.h = max(min_cell, math.sqrt((x1 - x0) * (y1 - y0) / max_cells))
        self.inv_h = 1.0 / self.h                                               # (rounding at a cell border is safe)
        self.grid = None

    def _build_grid(self):
        e, (x0, y0, x1, y1), h = self.edges, self.bbox, self.h
        nx, ny = int((x1 - x0) / h) + 2, int((y1 - y0) / h) + 2                # a spare row and column
        # near cells: the neighbourhoods of samples every h / 2 along every edge (endpoints included)
        n_samples = np.ceil(np.hypot(e[:, 2] - e[:, 0], e[:, 3] - e[:, 1]) / (h / 2)).astype(np.int64) + 1
        edge = np.repeat(np.arange(len(e)), n_samples)
        frac = (np.arange(n_samples.sum()) - np.repeat(np.cumsum(n_samples) - n_samples, n_samples)) / \
            np.repeat(np.maximum(n_samples - 1, 1), n_samples)
        sx, sy = e[edge, 0] + frac * (e[edge, 2] - e[edge, 0]), e[edge, 1] + frac * (e[edge, 3] - e[edge, 1])
        ix = np.clip(np.floor((sx - x0) / h).astype(np.int64) + 1, 0, nx + 1)    # +1: a padding cell on each side
        iy = np.clip(np.floor((sy - y0) / h).astype(np.int64) + 1, 0, ny + 1)
        sampled = np.zeros((ny + 2, nx + 2), bool)
        sampled[iy, ix] = True
        near = np.zeros((ny, nx), bool)
        for dy in range(3):
            for dx in range(3):
                near |= sampled[dy:dy + ny, dx:dx + nx]
        # the other cells: inside iff the centre is, by the parity of the edges that the row's centre line crosses
        xc, yc = x0 + (np.arange(nx) + 0.5) * h, y0 + (np.arange(ny) + 0.5) * h
        row, ei = np.nonzero((e[None, :, 1] > yc[:, None]) != (e[None, :, 3] > yc[:, None]))   # (row, edge) pairs
        xi = e[ei, 0] + (yc[row] - e[ei, 1]) * (e[ei, 2] - e[ei, 0]) / (e[ei, 3] - e[ei, 1])
        stride = (x1 - x0) / h + 3.0                                          # > any x offset in cells: row keys
        keys = np.sort(row * stride + (xi - x0) / h + 1.0)
        cell = np.arange(ny)[:, None] * stride + (xc[None, :] - x0) / h + 1.0
        right = np.searchsorted(keys, (np.arange(ny)[:, None] + 1) * stride) - np.searchsorted(keys, cell, "right")
        self.grid = np.where(near, 2, right % 2).astype(np.int8)              # (ny, nx)

    def inside(self, x, y):
        """(m,) bool: points (strictly within the bounding box) strictly inside the polygon."""
        if self.grid is None:
            if len(x) < 256:                                                     # few points: the exact test alone
                return crossing_inside(x, y, self.edges)
            self._build_grid()
        row = ((y - self.bbox[1]) * self.inv_h).astype(np.intp)
        col = ((x - self.bbox[0]) * self.inv_h).astype(np.intp)
        code = self.grid.take(row * self.grid.shape[1] + col)
        out = code == 1
        unsure = np.flatnonzero(code == 2)
        if len(unsure):
            out[unsure] = crossing_inside(x[unsure], y[unsure], self.edges)
        return out


class Points:
    """Points (N, 2) bucketed once by x (radix sort of 1 m bins): each polygon visits only those of its x-range."""

    def __init__(self, flat):
        x, y = np.ascontiguousarray(flat[:, 0]), np.ascontiguousarray(flat[:, 1])
        self.hull = np.array([np.fmin.reduce(x), np.fmin.reduce(y), np.fmax.reduce(x), np.fmax.reduce(y)])  # NaN-safe
        self.x0 = self.hull[0] if np.isfinite(self.hull[0]) else 0.0
        if np.isfinite(x).all() and np.isfinite(self.hull).all():               # x - x0 >= 0
            key = np.minimum(x - self.x0, 65535.0).astype(np.uint16)
        else:                                                                    # NaN / inf rows: last bin
            key = np.nan_to_num(x - self.x0, nan=65535.0, posinf=65535.0, neginf=0.0)
            key = np.clip(key, 0, 65535).astype(np.uint16)
        self.order = np.argsort(key, kind="stable")                              # radix sort for uint16
        self.key, self.sx, self.sy = key[self.order], x[self.order], y[self.order]

    def _bin(self, x):
        """The bin of one coordinate (as the keys: x - x0 clipped to 0..65535, truncated)."""
        return int(min(max(x - self.x0, 0.0), 65535.0))

    def inside(self, poly: Polygon):
        """(N,) bool in the original order: strictly inside the polygon."""
        bbox, out = poly.bbox, np.zeros(self.sx.shape, bool)
        hull = self.hull
        if not (bbox[0] < hull[2] and bbox[2] > hull[0] and bbox[1] < hull[3] and bbox[3] > hull[1]):
            return out                                                           # no point can be inside
        lo = np.searchsorted(self.key, self._bin(bbox[0]), "left")
        hi = np.searchsorted(self.key, self._bin(bbox[2]), "right")
        sx, sy = self.sx[lo:hi], self.sy[lo:hi]
        idx = np.flatnonzero((sx > bbox[0]) & (sx < bbox[2]) & (sy > bbox[1]) & (sy < bbox[3]))
        if len(idx):
            out[self.order[idx + lo]] = poly.inside(sx[idx], sy[idx])
        return out


def boxes_overlap(d, ca, sa, la, wa, cb, sb, lb, wb):
    """Separating-axis test of oriented rectangles A, B (touching counts, as shapely `intersects`); a half width or
    length of 0 makes a box a segment. d: (n, 2) centre offset B - A; c*, s*: heading cos/sin; l*, w*: half
    length/width; all (n,) or scalars."""
    c, s = np.abs(ca * cb + sa * sb), np.abs(ca * sb - sa * cb)                  # |u_a . u_b|, |u_a . v_b|
    dua, dva = np.abs(d[:, 0] * ca + d[:, 1] * sa), np.abs(-d[:, 0] * sa + d[:, 1] * ca)
    dub, dvb = np.abs(d[:, 0] * cb + d[:, 1] * sb), np.abs(-d[:, 0] * sb + d[:, 1] * cb)
    return ((dua <= la + lb * c + wb * s) & (dva <= wa + lb * s + wb * c) &
            (dub <= lb + la * c + wa * s) & (dvb <= wb + la * s + wa * c))


def box_meets_polygon(center, cos, sin, hl, hw, corners, edges):
    """(n,) bool: oriented boxes meet a polygon (touching counts, as shapely `intersects`): a box corner strictly
    inside it, or a polygon edge (a box of half width 0) meeting the box. center (n, 2), cos / sin (n,), corners
    (n, 4, 2), edges (E, 4) of all rings."""
    inside = crossing_inside(corners[..., 0].ravel(), corners[..., 1].ravel(), edges)       # (4n,) corner flags
    hit = inside.view(np.uint32) != 0                                           # 4 flags = one word per box
    a, b = edges[:, :2], edges[:, 2:]
    length = np.hypot(*(b - a).T)
    ux, uy = np.where(length > 0, (b - a).T / np.maximum(length, 1e-300), [[1.0], [0.0]])
    mid, reach = (a + b) / 2, math.hypot(hl, hw) + length / 2
    for e in range(len(edges)):                                                  # edges near a box not yet hit
        d = mid[e] - center
        todo = np.flatnonzero(~hit & ((d * d).sum(1) <= reach[e] ** 2))
        hit[todo] = boxes_overlap(d[todo], cos[todo], sin[todo], hl, hw, ux[e], uy[e], length[e] / 2, 0.0)
    return hit


class SegmentGrid:
    """Segments a -> b (S, 2) listed in every square cell (side `cell`) of a dense grid that a segment's bounding box
    grown by `grow` touches; `pairs(q, reach)` gives the (point, segment) pairs of the cells within `reach` cells of
    each point's cell (points off the grid have none)."""

    def __init__(self, a, b, cell, grow=0.0):
        self.cell = cell
        self.origin = np.minimum(a, b).min(0) - grow - cell                      # one spare cell on every side
        lo = np.floor((np.minimum(a, b) - grow - self.origin) / cell).astype(np.int64)   # (S, 2) cell ranges
        hi = np.floor((np.maximum(a, b) + grow - self.origin) / cell).astype(np.int64)
        self.nx, self.ny = int(hi[:, 0].max()) + 2, int(hi[:, 1].max()) + 2
        cells, segs = [], []
        for dx in range(int((hi - lo)[:, 0].max()) + 1):
            for dy in range(int((hi - lo)[:, 1].max()) + 1):
                ok = (lo[:, 0] + dx <= hi[:, 0]) & (lo[:, 1] + dy <= hi[:, 1])
                cells.append((lo[ok, 1] + dy) * self.nx + lo[ok, 0] + dx)
                segs.append(np.flatnonzero(ok))
        cells, segs = np.concatenate(cells), np.concatenate(segs)
        order = np.lexsort((segs, cells))                                        # by cell, then segment index
        self.segs = segs[order]
        self.start = np.concatenate([[0], np.cumsum(np.bincount(cells, minlength=self.nx * self.ny))])

    def pairs(self, q, reach=0):
        """(point, segment) index pairs for points q (n, 2)."""
        ij = np.floor((np.nan_to_num(q, nan=-1e18) - self.origin) / self.cell)
        ix, iy = np.clip(ij[:, 0], -1, self.nx).astype(np.int64), np.clip(ij[:, 1], -1, self.ny).astype(np.int64)
        points, segs = [], []
        for dy in range(-reach, reach + 1):
            for dx in range(-reach, reach + 1):
                cx, cy = ix + dx, iy + dy
                on = (cx >= 0) & (cx < self.nx) & (cy >= 0) & (cy < self.ny)
                cell = np.where(on, cy * self.nx + cx, 0)
                lo, count = self.start[cell], np.where(on, self.start[cell + 1] - self.start[cell], 0)
                points.append(np.repeat(np.arange(len(q)), count))
                segs.append(self.segs[np.repeat(lo - np.cumsum(count) + count, count) + np.arange(count.sum())])
        return np.concatenate(points), np.concatenate(segs)


class Polyline:
    """The route centerline (C, 2) for many point queries. project(): shapely LineString.project, the arc length of
    the nearest point (first segment on ties); within(): Euclidean distance <= r (shapely Point.distance). Both look
    only at the segments listed in a grid around each point (see SegmentGrid), with proofs of completeness below."""

    def __init__(self, pts, r):
        a, d = pts[:-1], np.diff(pts, axis=0)                                    # (S, 2) segments a -> a + d
        self.ax, self.ay, self.dx, self.dy, self.r = a[:, 0].copy(), a[:, 1].copy(), d[:, 0].copy(), d[:, 1].copy(), r
        len2 = (d ** 2).sum(-1)
        self.seg_len = np.sqrt(len2)
        self.inv_len2 = np.divide(1.0, len2, out=np.zeros_like(len2), where=len2 > 0)
        self.seg_start = np.concatenate([[0.0], np.cumsum(self.seg_len)[:-1]])
        longest = max(float(self.seg_len.max()), 1e-3)
        # within r: every segment within r of a point is listed in the point's own cell (bounding boxes grown by r)
        self.near = SegmentGrid(pts[:-1], pts[1:], 2 * r + longest, grow=r)
        # projection: a nearest point found within one cell side lies in the 3 x 3 cells around the point's cell
        self.around = SegmentGrid(pts[:-1], pts[1:], max(4.0, 2 * longest))

    def _foot(self, qx, qy, seg):
        """Squared distance and segment fraction of the nearest point of segment seg to (qx, qy) (pairs)."""
        rx, ry = qx - self.ax[seg], qy - self.ay[seg]
        dx, dy = self.dx[seg], self.dy[seg]
        frac = np.clip((rx * dx + ry * dy) * self.inv_len2[seg], 0.0, 1.0)
        ex, ey = rx - frac * dx, ry - frac * dy
        return ex * ex + ey * ey, frac

    def project(self, q):
        """(n, 2) points -> (n,) arc length of the nearest point on the polyline."""
        n, qx, qy = len(q), q[:, 0].copy(), q[:, 1].copy()
        point, seg = self.around.pairs(q, reach=1)
        d2, _ = self._foot(qx[point], qy[point], seg)
        best_d2, best = np.full(n, np.inf), np.full(n, len(self.ax))
        np.minimum.at(best_d2, point, d2)
        tie = d2 == best_d2[point]                                               # the nearest, then the first
        np.minimum.at(best, point[tie], seg[tie])
        far = np.flatnonzero(~(best_d2 <= self.around.cell ** 2))                # not proven nearest: all segments
        if len(far):
            s_all = np.arange(len(self.ax))
            d2, _ = self._foot(np.repeat(qx[far], len(s_all)), np.repeat(qy[far], len(s_all)), np.tile(s_all, len(far)))
            best[far] = np.argmin(np.nan_to_num(d2, nan=np.inf).reshape(len(far), -1), axis=1)
        _, frac = self._foot(qx, qy, best)
        return self.seg_start[best] + frac * self.seg_len[best]

    def within(self, q):
        """(n, 2) points -> (n,) bool: Euclidean distance to the polyline <= r."""
        point, seg = self.near.pairs(q)
        d2, _ = self._foot(q[:, 0][point], q[:, 1][point], seg)
        out = np.zeros(len(q), bool)
        out[point[np.sqrt(d2) <= self.r]] = True
        return out
