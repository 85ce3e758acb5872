"""Simulated range sensors ray-cast against a ground-truth map: a depth camera and a lidar.

Rays are cast through the map's grid by exact voxel traversal (Amanatides & Woo 1987, "A fast
voxel traversal algorithm for ray tracing") to the first occupied cell, with leaps: where the
map's clearance field says the nearest occupied cell centre is ``c`` metres away, no occupied
cell can start within ``c - sqrt(3)/2 cell`` of the ray's point, so the walk jumps that far and
resumes the exact traversal from there (sphere tracing, Hart 1996, on the distance transform).
The range is the distance to where the ray enters the first occupied cell, plus a ten-thousandth
of a cell, so the returned point lies in the cell it hit, not on its boundary; unknown cells do
not stop rays (they are what a sensor would see through in the truth map: nothing).

Frames (right-handed): the sensor looks along its body ``+x``, ``+y`` left, ``+z`` up (FLU,
REP 103); a pose is a world position and a 3x3 rotation body -> world (:func:`rotation`).

- :class:`DepthCamera`: pinhole, default 424 x 240 px over 87 x 58 deg, 0.2-8 m, 15 Hz, the
  Intel RealSense D435's depth noise as the issue states it, 2% of the depth at 1 sigma
  (``sigma = 0.02 z``, Gaussian, on the depth along the optical axis); pixels beyond the range
  report no depth (NaN). The D435's own figure is under 2% at 2 m, growing as ``z^2``; the
  linear model is the stated simplification.
- :class:`Lidar`: 16 beams over +-15 deg, 0.2 deg azimuth steps (28,800 rays), 30 m, 10 Hz, no
  noise unless asked (``sigma`` metres, Gaussian on the range).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba as nb
import numpy as np

from ._validate import as_point, rng_from_seed
from .collision import SQRT3
from .errors import InputError

__all__ = ["DepthCamera", "Lidar", "SensorFrame", "cast_rays", "cast_rays_py", "rotation"]


def rotation(yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """Body (FLU) -> world (ENU) rotation of yaw about z, then pitch about y (positive: nose
    down), then roll about x, in radians."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


@nb.njit(cache=True, nogil=True)
def _cast_nb(occ, clear, origin, res, o, rot, dirs, scale, max_range,
             out):  # pragma: no cover - compiled
    """Range of each unit ray ``rot @ dirs[r]`` times ``scale[r]`` (``inf``: nothing within
    ``max_range`` or the grid). The rays are turned here, one by one, rather than by a
    (n, 3) product in numpy (on a warehouse depth frame the numpy around the cast, that
    product among it, took 6 of the frame's 18.6 ms, measured). The traversal is written out
    in this one loop: the same code as a helper returning each range ran 25% slower
    (median 20 against 16 ms a frame on one thread, measured)."""
    nx, ny, nz = occ.shape
    # from a point of cell (i, j, k) to the nearest occupied cell's boundary: at least its
    # clearance (centre to centre) less half a diagonal at each end
    leap_tol = SQRT3 * res
    inv_res = 1.0 / res
    inf = np.inf
    for r in range(dirs.shape[0]):
        b0, b1, b2 = dirs[r, 0], dirs[r, 1], dirs[r, 2]
        d0 = rot[0, 0] * b0 + rot[0, 1] * b1 + rot[0, 2] * b2
        d1 = rot[1, 0] * b0 + rot[1, 1] * b1 + rot[1, 2] * b2
        d2 = rot[2, 0] * b0 + rot[2, 1] * b1 + rot[2, 2] * b2
        # per ray, not per restart: the inverse direction (products where there were
        # divisions) and the steps; with the leap tried before the traversal is set up,
        # 17.0 -> 13.5 ms a warehouse depth frame on one thread (measured, the same ranges
        # to 4e-14 m)
        si = 1 if d0 > 0.0 else -1
        sj = 1 if d1 > 0.0 else -1
        sk = 1 if d2 > 0.0 else -1
        e0 = 1.0 / d0 if d0 != 0.0 else inf
        e1 = 1.0 / d1 if d1 != 0.0 else inf
        e2 = 1.0 / d2 if d2 != 0.0 else inf
        di, dj, dk = res * abs(e0), res * abs(e1), res * abs(e2)
        f0 = origin[0] + (si > 0) * res
        f1 = origin[1] + (sj > 0) * res
        f2 = origin[2] + (sk > 0) * res
        out[r] = np.inf
        t = 0.0
        while t < max_range:
            # (re)start at the ray's point t: a leap again in open space, else the exact
            # traversal from there
            px, py, pz = o[0] + t * d0, o[1] + t * d1, o[2] + t * d2
            i = int(math.floor((px - origin[0]) * inv_res))
            j = int(math.floor((py - origin[1]) * inv_res))
            k = int(math.floor((pz - origin[2]) * inv_res))
            if i < 0 or j < 0 or k < 0 or i >= nx or j >= ny or k >= nz:
                break  # left the map
            if occ[i, j, k]:
                out[r] = t
                break
            leap = clear[i, j, k] - leap_tol
            if leap > 2.0 * res:
                t = max(t, 0.0) + leap
                continue
            ti = ((f0 + i * res - px) * e0 + t) if d0 != 0.0 else inf
            tj = ((f1 + j * res - py) * e1 + t) if d1 != 0.0 else inf
            tk = ((f2 + k * res - pz) * e2 + t) if d2 != 0.0 else inf
            restart = False
            while True:
                leap = clear[i, j, k] - leap_tol
                if leap > 2.0 * res:  # open space: jump, then restart the traversal there
                    t = max(t, 0.0) + leap
                    restart = True
                    break
                # Amanatides & Woo: cross the nearest cell boundary
                if ti <= tj and ti <= tk:
                    t = ti
                    ti += di
                    i += si
                elif tj <= tk:
                    t = tj
                    tj += dj
                    j += sj
                else:
                    t = tk
                    tk += dk
                    k += sk
                if t >= max_range or i < 0 or j < 0 or k < 0 or i >= nx or j >= ny \
                        or k >= nz:
                    break
                if occ[i, j, k]:
                    out[r] = t
                    break
            if not restart:
                break
        if out[r] > max_range:
            out[r] = np.inf
        else:  # inside the cell hit, not on its face
            out[r] = (out[r] + 1e-4 * res) * scale[r]


@nb.njit(cache=True, nogil=True)
def _decimate_nb(depth, k, edge, out):  # pragma: no cover - compiled
    """RealSense's decimation filter: each ``k`` x ``k`` block of ``depth`` (NaN: no
    return) becomes the mean of its valid pixels (NaN if it has none), to be read along the
    ray through the block's centre, provided the block sees one surface: every valid pixel
    within ``edge`` times the lower median of that median. Otherwise it is dropped.
    The mean is the better estimate of a surface's depth (with 16 independent Gaussian
    depths its deviation is 0.25 of one's, the median's 0.31), and with every pixel on one
    surface it cannot float between two: a block straddling surfaces a few cells apart (a
    shelf's front and the boards behind it at 3-5 m) read at its mean or median marked a
    cell between them, in free space. Blocks dropped for this: 3.4% of a flight's, against
    2.2% for the centre rule below alone.

    The four central pixels (those about the centre ray) must also have returned (then on
    the median's surface, as every pixel is): one with no return means the centre ray may
    pass beside the surface (the point would mark a cell beside the object: a column of such
    cells beside a shelf's edge closed a warehouse aisle). A dropped block is -1: neither a
    return nor a miss."""
    h, w = out.shape
    buf = np.empty(k * k)
    c0, c1 = (k - 1) // 2, k // 2
    for bi in range(h):
        for bj in range(w):
            n = 0
            for a in range(bi * k, bi * k + k):
                for b in range(bj * k, bj * k + k):
                    v = depth[a, b]
                    if v == v:  # not NaN
                        # insertion sort: blocks are at most 64 pixels
                        m = n
                        while m > 0 and buf[m - 1] > v:
                            buf[m] = buf[m - 1]
                            m -= 1
                        buf[m] = v
                        n += 1
            if n == 0:
                out[bi, bj] = np.nan
                continue
            med = buf[(n - 1) // 2]
            # every pixel on the median's surface (else the block straddles two, or a
            # surface too steep to read through one ray) and the centre's all returned
            agree = med - buf[0] <= edge * med and buf[n - 1] - med <= edge * med
            for a in (bi * k + c0, bi * k + c1):
                for b in (bj * k + c0, bj * k + c1):
                    if depth[a, b] != depth[a, b]:  # NaN
                        agree = False
            if not agree:
                out[bi, bj] = -1.0
                continue
            total = 0.0
            for q in range(n):  # in ascending order, as the twin sums them
                total += buf[q]
            out[bi, bj] = total / n


@nb.njit(cache=True, nogil=True)
def _planar_nb(img, near, tol, out):  # pragma: no cover - compiled
    """The decimated image's neighbourhood rule: a block whose 3 x 3 blocks all returned and
    lie, in inverse depth (linear in the pixel coordinates on a plane), within ``tol``
    (relative) of the plane fitted to them is read at that plane through its centre (the
    mean of the nine inverse depths); any other block is kept as it is nearer than
    ``near`` and dropped (-1) from there on. Why: a block's mean still errs by 0.5% of the
    depth (1 sigma), and with the estimate's error that put returns from 3-5 m two cells in
    front of surfaces, or between two surfaces a step apart that its band let through;
    offline over 3.3 M blocks of 16 flights' frames, 392 landed beyond one cell of the
    truth, 1 with this rule (see DESIGN.md)."""
    h, w = img.shape
    for i in range(h):
        for j in range(w):
            z = img[i, j]
            out[i, j] = z
            if not z > 0.0:  # no return (NaN) or dropped (-1)
                continue
            ok = 0 < i < h - 1 and 0 < j < w - 1
            s = 0.0
            sd = 0.0
            sj = 0.0
            if ok:
                for di in range(-1, 2):
                    for dj in range(-1, 2):
                        v = img[i + di, j + dj]
                        if not v > 0.0:
                            ok = False
                        else:
                            q = 1.0 / v
                            s += q
                            sd += di * q
                            sj += dj * q
            if ok:
                a, b, c = s / 9.0, sd / 6.0, sj / 6.0
                for di in range(-1, 2):
                    for dj in range(-1, 2):
                        if abs(1.0 / img[i + di, j + dj] - (a + b * di + c * dj)) > tol * a:
                            ok = False
            if ok:
                out[i, j] = 1.0 / a
            elif z >= near:
                out[i, j] = -1.0


def planar_py(img: np.ndarray, near: float, tol: float) -> np.ndarray:
    """Plain twin of the neighbourhood rule (the same sums in the same order)."""
    h, w = img.shape
    out = img.copy()
    pad = np.pad(img, 1, constant_values=np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        good = pad > 0
        inv = np.where(good, 1.0 / np.where(good, pad, 1.0), np.nan)
        s = np.zeros((h, w))
        sd = np.zeros((h, w))
        sj = np.zeros((h, w))
        ok = good[1:-1, 1:-1].copy()
        ok[0, :] = ok[-1, :] = False
        ok[:, 0] = ok[:, -1] = False
        nbrs = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1)]
        for di, dj in nbrs:
            q = inv[1 + di:1 + di + h, 1 + dj:1 + dj + w]
            ok &= np.isfinite(q)
            qz = np.where(np.isfinite(q), q, 0.0)
            s, sd, sj = s + qz, sd + di * qz, sj + dj * qz
        a, b, c = s / 9.0, sd / 6.0, sj / 6.0
        for di, dj in nbrs:
            q = inv[1 + di:1 + di + h, 1 + dj:1 + dj + w]
            ok &= ~(np.abs(q - (a + b * di + c * dj)) > tol * a)
        ret = img > 0
        out[ret & ok] = 1.0 / a[ret & ok]
        out[ret & ~ok & (img >= near)] = -1.0
    return out


def decimate_py(depth: np.ndarray, k: int, edge: float) -> np.ndarray:
    """Plain twin of the decimation filter (numpy's sort of the blocks)."""
    h, w = depth.shape[0] // k, depth.shape[1] // k
    blocks = depth[:h * k, :w * k].reshape(h, k, w, k).transpose(0, 2, 1, 3)
    srt = np.sort(blocks.reshape(h, w, -1), axis=2)  # NaN sorts last
    n = np.count_nonzero(~np.isnan(srt), axis=2)
    med = np.take_along_axis(srt, np.maximum(n - 1, 0)[..., None] // 2, axis=2)[..., 0]
    c = sorted({(k - 1) // 2, k // 2})
    centre = blocks[:, :, c][:, :, :, c].reshape(h, w, -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        valid = ~np.isnan(srt)
        agree = ~np.isnan(centre).any(axis=2) & np.all(
            ~valid | (np.abs(srt - med[..., None]) <= edge * med[..., None]), axis=2)
        # summed in ascending order, one by one (cumsum), as the kernel sums them
        mean = np.cumsum(np.where(valid, srt, 0.0), axis=2)[..., -1] / np.maximum(n, 1)
    return np.where(n > 0, np.where(agree, mean, -1.0), np.nan)


def cast_rays_py(occupancy, o, dirs, max_range: float) -> np.ndarray:
    """Plain twin of :func:`cast_rays`: fixed steps of a hundredth of a cell (slow)."""
    occ = occupancy.occupied
    res = occupancy.resolution
    out = np.full(len(dirs), np.inf)
    step = res / 100.0
    ts = np.arange(0.0, max_range, step)
    for r, d in enumerate(np.asarray(dirs, float)):
        p = o[None, :] + ts[:, None] * d[None, :]
        idx = np.floor((p - occupancy.origin) / res).astype(np.int64)
        inside = ((idx >= 0) & (idx < np.array(occupancy.shape))).all(axis=1)
        stop = np.argmin(inside) if not inside.all() else len(ts)
        hit = occ[idx[:stop, 0], idx[:stop, 1], idx[:stop, 2]]
        if hit.any():
            out[r] = ts[int(np.argmax(hit))]
    return out


#: how far from a block's median its central pixels may see before the block counts as an
#: edge and is dropped (decimation): three sigmas of depth noise plus 2% of the depth (a
#: surface seen at 20 deg changes its depth by that much between the centre and the central
#: pixels of a 4 x 4 block)
EDGE_SIGMAS, EDGE_FLOOR = 3.0, 0.02

#: the decimated image's neighbourhood rule (:func:`_planar_nb`): a block's nine
#: neighbours within this many sigmas of a block's mean (the pixels' noise over the
#: decimation k: 16 pixels' mean has a quarter of one's) of their plane; blocks not so read
#: are dropped from this depth (metres) on. 2 m, not 3: the blocks it drops between 2 and
#: 3 m are beside a dropped edge block or a hole, and with the vision estimate's error some
#: were read in front of the edge (offline, 10 warehouse flights: 1-6 returns beyond one
#: cell of the truth, all at 2.4-3.0 m, none with 2 m; see ``explore.MAP_RANGE``)
PLANAR_SIGMAS, PLANAR_NEAR = 4.0, 2.0

#: rays per thread below which one thread casts them all
_THREAD_MIN_RAYS = 8192


def cast_rays(occupancy, origin: object, dirs: np.ndarray, max_range: float, *,
              threads: int | None = None, rot: np.ndarray | None = None,
              scale: np.ndarray | None = None) -> np.ndarray:
    """Ranges (metres, ``inf`` for no return) of unit rays ``dirs`` (n, 3) from ``origin``
    against the occupied cells of ``occupancy``; ``threads`` (default: the machine's cores, at
    most 4) share the rays of a large frame: 1.5-1.65x on this 2-core machine's depth frames
    (17.8 -> 10.8 ms and 15.9 -> 10.6 ms a frame, measured). ``rot`` (3, 3): the rays are
    ``rot @ dirs[r]`` (turned in the kernel); ``scale`` (n,): each range comes back times it
    (a camera's depth along its axis)."""
    o = as_point(origin, "sensor origin")
    if not occupancy.contains(o):
        raise InputError(f"sensor origin {o.round(3).tolist()} is outside the map")
    d = np.ascontiguousarray(dirs, dtype=np.float64).reshape(-1, 3)
    r = np.eye(3) if rot is None else np.ascontiguousarray(rot, dtype=np.float64)
    f = np.ones(len(d)) if scale is None else np.ascontiguousarray(scale, dtype=np.float64)
    out = np.empty(len(d))
    # occupied: computed once per map, not per frame; the clearance field is to blocked
    # cells, here only occupied cells stop a ray, and unknown ones counted as blocked only
    # make leaps shorter (still exact)
    args = (occupancy.occupied, occupancy.clearance_field, occupancy.origin,
            float(occupancy.resolution), o, r)
    from ._threads import pool, workers

    n = min(workers(threads), max(1, len(d) // _THREAD_MIN_RAYS))
    if n == 1:
        _cast_nb(*args, d, f, float(max_range), out)
        return out
    cuts = np.linspace(0, len(d), n + 1).astype(int)
    jobs = [pool(n).submit(_cast_nb, *args, d[lo:hi], f[lo:hi], float(max_range), out[lo:hi])
            for lo, hi in zip(cuts[:-1], cuts[1:], strict=True)]
    for j in jobs:
        j.result()
    return out


@dataclass(frozen=True)
class SensorFrame:
    """One frame of a sensor.

    Attributes
    ----------
    origin : (3,) float64, the sensor's world position.
    rotation : (3, 3) float64, body -> world.
    points : (m, 3) float64, world positions of the returns.
    points_body : (m, 3) float64, the same in the sensor's frame (FLU).
    misses : (k, 3) float64, world unit directions of the rays with no return within range
        (a mapper clears along them up to the range and marks nothing).
    max_range : float.
    depth : (h, w) float32 depth image (NaN: no return), depth cameras only.
    """

    origin: np.ndarray
    rotation: np.ndarray
    points: np.ndarray
    points_body: np.ndarray
    misses: np.ndarray
    max_range: float
    depth: np.ndarray | None = field(default=None)


class DepthCamera:
    """A pinhole depth camera (see the module docstring for the defaults and noise model).

    Examples
    --------
    >>> from octopilot.occupancy import OccupancyMap
    >>> m = OccupancyMap.from_boxes([(3, 3.5, -2, 2, 0, 2)], resolution=0.1,
    ...                             bounds=[0, 4, -2, 2, 0, 2])
    >>> f = DepthCamera(width=32, height=24, noise=0.0).frame(m, [1, 0, 1])
    >>> round(float(f.depth[12, 16]), 2)  # the wall's face at x = 3
    2.0
    """

    def __init__(self, *, width: int = 424, height: int = 240, hfov_deg: float = 87.0,
                 vfov_deg: float = 58.0, min_range: float = 0.2, max_range: float = 8.0,
                 rate_hz: float = 15.0, noise: float = 0.02, decimation: int = 1) -> None:
        if width < 1 or height < 1:
            raise InputError(f"camera size must be >= 1 x 1 px, got {width} x {height}")
        if not (isinstance(decimation, int | np.integer) and 1 <= decimation <= 8
                and decimation <= min(width, height)):
            raise InputError(f"decimation must be a whole 1 to 8 pixels (and no more than the "
                             f"image), got {decimation!r}")
        if not (0 < hfov_deg < 180 and 0 < vfov_deg < 180):
            raise InputError("camera fields of view must be in (0, 180) degrees")
        if not (0 <= min_range < max_range) or not math.isfinite(max_range):
            raise InputError(f"camera range must be 0 <= min < max, got {min_range}..{max_range}")
        if not (noise >= 0 and math.isfinite(noise)):
            raise InputError(f"camera noise must be >= 0, got {noise}")
        self.width, self.height = int(width), int(height)
        self.fx = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
        self.fy = 0.5 * height / math.tan(math.radians(vfov_deg) / 2)
        self.cx, self.cy = 0.5 * width, 0.5 * height
        self.min_range, self.max_range = float(min_range), float(max_range)
        self.rate_hz = float(rate_hz)
        self.noise = float(noise)
        #: half the vertical field of view, rad (how steeply up and down it sees)
        self.half_vfov = math.radians(vfov_deg) / 2
        self.decimation = int(decimation)
        self._ray_z, self._dirs = self._rays(np.arange(width) + 0.5, np.arange(height) + 0.5)
        norm = np.linalg.norm(self._ray_z, axis=1)
        self._inv_norm = 1.0 / norm
        self._norm_max = float(norm.max())
        k = self.decimation
        # the filtered image: one pixel per whole k x k block, its ray through the block's
        # centre (the pixels of a last partial row or column of blocks are dropped)
        self.out_width, self.out_height = width // k, height // k
        self._out_ray_z, self._out_dirs = self._rays(
            np.arange(self.out_width) * k + 0.5 * k, np.arange(self.out_height) * k + 0.5 * k)

    def _rays(self, us: np.ndarray, vs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Optical rays (forward component 1: depth = t along them) and unit directions of
        the pixel positions ``us`` x ``vs``, in FLU: forward 1, left -(u - cx)/fx, up
        -(v - cy)/fy."""
        u, v = np.meshgrid(us, vs)
        ray = np.stack([np.ones_like(u), -(u - self.cx) / self.fx, -(v - self.cy) / self.fy],
                       axis=-1).reshape(-1, 3)
        return ray, ray / np.linalg.norm(ray, axis=1)[:, None]

    def cast_limit(self, mapper_range: float) -> float:
        """How far a frame must be cast for a mapper that ignores returns beyond
        ``mapper_range`` metres (of depth): that range plus four sigmas of depth noise there;
        a surface further away comes back beyond ``mapper_range`` but at 3e-5 odds."""
        return min(self.max_range, float(mapper_range) * (1.0 + 4.0 * self.noise))

    def frame(self, occupancy, position: object, rot: object = None, *,
              seed: int | np.random.Generator | None = None,
              cast_range: float | None = None, threads: int | None = None) -> SensorFrame:
        """The frame seen from ``position`` with body -> world rotation ``rot`` (default:
        looking along +x). ``cast_range`` (metres of depth, default the camera's range):
        rays are cast only this far, and those with nothing nearer come back as misses (for
        a mapper with a shorter range, :meth:`cast_limit`; most of a frame's cost is the
        cast). With ``decimation`` k > 1 the points, misses and depth image are those of the
        filtered (h / k, w / k) image."""
        p = as_point(position, "camera position")
        r = np.eye(3) if rot is None else np.asarray(rot, dtype=np.float64).reshape(3, 3)
        limit = self.max_range if cast_range is None else min(self.max_range,
                                                                float(cast_range))
        depth = cast_rays(occupancy, p, self._dirs, limit * self._norm_max, threads=threads,
                          rot=r, scale=self._inv_norm)  # depth along the optical axis
        if self.noise > 0:
            rng = rng_from_seed(seed)
            hit = np.flatnonzero(np.isfinite(depth))
            d = depth[hit]
            depth[hit] = d + rng.standard_normal(len(hit)) * (self.noise * d)
        depth[~((depth >= self.min_range) & (depth <= self.max_range))] = np.nan  # NaN, inf
        ray_z, dirs = self._ray_z, self._dirs
        if self.decimation > 1:
            out = np.empty((self.out_height, self.out_width))
            _decimate_nb(depth.reshape(self.height, self.width), self.decimation,
                         EDGE_SIGMAS * self.noise + EDGE_FLOOR, out)
            if self.noise > 0:
                img = out
                out = np.empty_like(img)
                _planar_nb(img, PLANAR_NEAR, PLANAR_SIGMAS * self.noise / self.decimation, out)
            depth = out.ravel()
            ray_z, dirs = self._out_ray_z, self._out_dirs
        miss = np.isnan(depth)
        depth[depth < 0] = np.nan  # dropped edge blocks: neither a return nor a miss
        ok = np.isfinite(depth)
        dk = depth[ok]
        pts_b = ray_z[ok] * dk[:, None]
        pts_w = p[None, :] + pts_b @ r.T
        misses = dirs[miss] @ r.T
        return SensorFrame(p, r, pts_w, pts_b, misses, self.max_range,
                           depth.reshape(self.out_height, self.out_width).astype(np.float32))


class Lidar:
    """A spinning multi-beam lidar (see the module docstring for the defaults)."""

    def __init__(self, *, beams: int = 16, vfov_deg: float = 30.0, az_step_deg: float = 0.2,
                 min_range: float = 0.2, max_range: float = 30.0, rate_hz: float = 10.0,
                 noise: float = 0.0) -> None:
        if beams < 1 or not (0 < az_step_deg <= 360):
            raise InputError("lidar needs >= 1 beam and an azimuth step in (0, 360] deg")
        if not (0 <= min_range < max_range) or not math.isfinite(max_range):
            raise InputError(f"lidar range must be 0 <= min < max, got {min_range}..{max_range}")
        self.min_range, self.max_range = float(min_range), float(max_range)
        self.rate_hz = float(rate_hz)
        self.noise = float(noise)
        #: half the vertical field of view, rad (how steeply up and down it sees)
        self.half_vfov = math.radians(vfov_deg) / 2 if beams > 1 else 0.0
        el = np.radians(np.linspace(-vfov_deg / 2, vfov_deg / 2, beams)) if beams > 1 \
            else np.zeros(1)
        az = np.radians(np.arange(0.0, 360.0, az_step_deg))
        a, e = np.meshgrid(az, el)
        self._dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)],
                              axis=-1).reshape(-1, 3)

    def cast_limit(self, mapper_range: float) -> float:
        """As :meth:`DepthCamera.cast_limit` (the lidar's noise is metres, not a fraction)."""
        return min(self.max_range, float(mapper_range) + 4.0 * self.noise)

    def frame(self, occupancy, position: object, rot: object = None, *,
              seed: int | np.random.Generator | None = None,
              cast_range: float | None = None) -> SensorFrame:
        """As :meth:`DepthCamera.frame` (``cast_range`` in metres along each beam)."""
        p = as_point(position, "lidar position")
        r = np.eye(3) if rot is None else np.asarray(rot, dtype=np.float64).reshape(3, 3)
        dirs_w = self._dirs @ r.T
        limit = self.max_range if cast_range is None else min(self.max_range,
                                                                float(cast_range))
        ranges = cast_rays(occupancy, p, dirs_w, limit)
        if self.noise > 0:
            rng = rng_from_seed(seed)
            ranges = ranges + rng.normal(0.0, self.noise, ranges.shape)
        ranges = np.where((ranges >= self.min_range) & (ranges <= self.max_range), ranges,
                          np.inf)
        ok = np.isfinite(ranges)
        pts_b = self._dirs[ok] * ranges[ok, None]
        return SensorFrame(p, r, p[None, :] + dirs_w[ok] * ranges[ok, None], pts_b,
                           dirs_w[~ok], self.max_range)
