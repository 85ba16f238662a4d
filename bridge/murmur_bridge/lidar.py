"""The 32 LiDAR sector distances of the protocol, computed exactly (numpy, float64).

Sector ``k`` is centred on azimuth ``k*pi/16`` and spans half a sector to either side; it
holds the distance from the robot centre to the nearest obstacle point inside that wedge,
capped at ``d_o_max``. Obstacles are the scenario's circles and polygons, the arena walls,
and the robots of *other* flocks (disks of the robot radius); robots of the robot's own
flock are not obstacles. A robot whose centre is inside an obstacle sees 0 everywhere.

Like murmur's ``world/src/lidar.rs`` this is exact, not ray-sampled: for a convex
primitive (a disk, a segment) the nearest point inside a convex wedge is either the
primitive's unconstrained nearest point, when it lies in the wedge, or the first hit of one
of the wedge's two boundary rays. So every primitive offers its nearest point to the
sector that contains it, and every one of the 32 boundary rays offers its first hit to the
two sectors it separates. Polygons are taken edge by edge. murmur computes in float32,
this in float64: the two agree to ~1e-5 m (``bridge/tests`` and ``tests/bridge.rs`` check
it), not bit for bit.
"""

from __future__ import annotations

import numpy as np

N_SECTORS = 32
DELTA = 2 * np.pi / N_SECTORS
# Boundary ray j lies between sectors j-1 and j, at azimuth (j - 1/2) * DELTA.
_RAYS = np.stack(
    [np.cos((np.arange(N_SECTORS) - 0.5) * DELTA), np.sin((np.arange(N_SECTORS) - 0.5) * DELTA)],
    axis=1,
)


def sector_of(d: np.ndarray) -> np.ndarray:
    """Sector index of direction(s) ``d`` (..., 2)."""
    a = np.arctan2(d[..., 1], d[..., 0])
    return np.floor((a + 0.5 * DELTA) / DELTA).astype(np.int64) % N_SECTORS


def _offer_points(out: np.ndarray, rel: np.ndarray, dist: np.ndarray, range_: float) -> None:
    """Offer nearest points ``rel`` (N, P, 2) at ``dist`` (N, P) to their sectors."""
    ok = dist < range_
    if not ok.any():
        return
    rows = np.broadcast_to(np.arange(out.shape[0])[:, None], dist.shape)[ok]
    np.minimum.at(out, (rows, sector_of(rel[ok])), dist[ok])


def _offer_rays(out: np.ndarray, t: np.ndarray) -> None:
    """Offer ray hits ``t`` (N, P, 32) (inf: no hit) to the two sectors of each ray."""
    best = t.min(axis=1)  # (N, 32): ray j
    np.minimum(out, best, out=out)  # ray j -> sector j
    np.minimum(out, np.roll(best, -1, axis=1), out=out)  # ray j+1 -> sector j


def scan(
    p: np.ndarray,
    flock: np.ndarray,
    radius: float,
    range_: float,
    circles: np.ndarray,
    segments: np.ndarray,
    polygons: list[np.ndarray] | None = None,
) -> np.ndarray:
    """Sector distances (N, 32) of robots at ``p`` (N, 2).

    ``circles``: (C, 3) static disks (x, y, r); ``segments``: (S, 2, 2) polygon edges and
    walls; ``polygons``: vertex loops, for the inside test only; robots of another flock
    (``flock`` differs) are disks of ``radius``.
    """
    p = np.asarray(p, dtype=np.float64)
    n = len(p)
    out = np.full((n, N_SECTORS), range_, dtype=np.float64)
    if n == 0:
        return out
    flock = np.asarray(flock)
    # Disks: the static ones plus, per robot, the other flocks' robots.
    cen = np.broadcast_to(np.asarray(circles, float).reshape(-1, 3)[None, :, :2], (n, len(circles), 2))
    rad = np.broadcast_to(np.asarray(circles, float).reshape(-1, 3)[None, :, 2], (n, len(circles)))
    if (flock != flock[0]).any():
        other = flock[None, :] != flock[:, None]  # (N, N)
        mov_c = np.where(other[..., None], p[None, :, :], np.nan)
        mov_r = np.where(other, radius, np.nan)
        cen = np.concatenate([cen, mov_c], axis=1)
        rad = np.concatenate([rad, mov_r], axis=1)
    inside = np.zeros(n, dtype=bool)
    if cen.shape[1]:
        c = cen - p[:, None, :]  # (N, C, 2)
        dcen = np.hypot(c[..., 0], c[..., 1])
        d = dcen - rad
        valid = np.isfinite(d)
        inside |= (valid & (d <= 0)).any(axis=1)
        near = np.where(valid & (d > 0), d, np.inf)
        _offer_points(out, c, near, range_)
        b = np.einsum("ncx,kx->nck", c, _RAYS)  # (N, C, 32)
        disc = b * b - (dcen * dcen - rad * rad)[..., None]
        with np.errstate(invalid="ignore"):
            t = b - np.sqrt(np.where(disc >= 0, disc, np.nan))
        hit = (b > 0) & (disc >= 0) & (d > 0)[..., None] & (t < range_)
        _offer_rays(out, np.where(hit, t, np.inf))
    segs = np.asarray(segments, float).reshape(-1, 2, 2)
    if len(segs):
        a = segs[None, :, 0, :] - p[:, None, :]  # (N, S, 2)
        e = (segs[:, 1, :] - segs[:, 0, :])[None, :, :]
        l2 = (e * e).sum(-1)
        s = np.clip(np.where(l2 > 0, -(a * e).sum(-1) / np.where(l2 > 0, l2, 1), 0), 0, 1)
        cp = a + e * s[..., None]
        dc = np.hypot(cp[..., 0], cp[..., 1])
        # The centre on a segment: the sectors towards its ends see 0.
        on = dc == 0
        if on.any():
            for i, k in zip(*np.nonzero(on)):
                for end in (a[i, k], a[i, k] + e[0, k]):
                    if end.any():
                        out[i, sector_of(end)] = 0.0
        _offer_points(out, cp, np.where(on, np.inf, dc), range_)
        # Boundary rays u: hit at t with t*u = a + s*e, 0 <= s <= 1, t > 0.
        ux, uy = _RAYS[:, 0], _RAYS[:, 1]
        ex, ey = e[..., 0][..., None], e[..., 1][..., None]
        ax, ay = a[..., 0][..., None], a[..., 1][..., None]
        den = ux * ey - uy * ex  # u x e, (1, S, 32)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (ax * ey - ay * ex) / den
            sp = (ax * uy - ay * ux) / den
        hit = (np.abs(den) >= 1e-12) & (t > 0) & (t < range_) & (sp >= 0) & (sp <= 1)
        _offer_rays(out, np.where(hit, t, np.inf))
    for poly in polygons or []:
        for i in range(n):
            if not inside[i] and _contains(poly, p[i]):
                inside[i] = True
    out[inside] = 0.0
    return out


def _contains(pts: np.ndarray, q: np.ndarray) -> bool:
    x, y = float(q[0]), float(q[1])
    inside = False
    for k in range(len(pts)):
        (x1, y1), (x2, y2) = pts[k], pts[(k + 1) % len(pts)]
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


def polygon_edges(points: np.ndarray) -> np.ndarray:
    """The edges (K, 2, 2) of a closed vertex loop."""
    pts = np.asarray(points, float)
    return np.stack([pts, np.roll(pts, -1, axis=0)], axis=1)
