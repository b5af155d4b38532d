"""Batched 2-D LiDAR on ``pybullet.rayTestBatch``.

* Beam angles come from :meth:`LidarProfile.angles` (centred bins over the field of view, robot
  frame, radians); the scanner sits at the profile's mount point ``(x, y, z)`` in the robot frame.
* The rays of **all** robots are cast together: one ``rayTestBatch`` call per 16383 rays
  (PyBullet's limit per call is ``MAX_RAY_INTERSECTION_BATCH_SIZE = 16384``, and a batch of exactly
  16384 silently returns nothing useful), so N robots x 1080 beams take ``ceil(N * 1080 / 16383)``
  calls (one up to N = 15).
* ``rayTestBatch`` is always called with keyword arguments and contiguous ``(M, 3)`` float64
  arrays; a ``None`` result raises a clear error instead of propagating garbage.
* Positions are handed to PyBullet in its units (``world.scale`` per metre, centimetres; see
  :mod:`fanav_trl.sim.world` for why); hit fractions are unitless.
* range = ``hitFraction * max_range`` (m); misses report ``hitFraction == 1``, i.e. max range.
* Robots have no PyBullet bodies (see :mod:`fanav_trl.sim.world`), so a ray can never hit its
  own robot or another robot of the batch.
* Per call there is no Python loop over beams: ray end points are computed with numpy into
  preallocated buffers, hit fractions are read with ``np.fromiter(map(itemgetter(2), ...))``.
"""

from __future__ import annotations

from operator import itemgetter

import numpy as np
import pybullet as pb

from fanav_trl.sim.scenario import LidarProfile

__all__ = ["Lidar", "MAX_RAYS_PER_CALL"]

MAX_RAYS_PER_CALL = 16383
"""Largest ray count one ``rayTestBatch`` call handles (16384 fails silently)."""

_FRACTION = itemgetter(2)


class Lidar:
    """Cast the LiDAR of many robots in one world.

    Args:
        world: a :class:`~fanav_trl.sim.world.World` (or anything with ``.client`` and ``.scale``),
            or a PyBullet client id (int, geometry in metres unless ``scale`` is given).
        scale: PyBullet units per metre when ``world`` is a bare client id.
        profile: the :class:`LidarProfile` (beams, field of view [rad], range [m], mount [m]).
        num_threads: ``numThreads`` of ``rayTestBatch`` (1 = single-threaded, deterministic cost;
            0 = all cores).
        max_rays_per_call: split size (tests lower it; never above 16383).
    """

    def __init__(self, world, profile: LidarProfile, num_threads: int = 1,
                 max_rays_per_call: int = MAX_RAYS_PER_CALL, scale: float = 1.0):
        if isinstance(world, (int, np.integer)):
            self.client, self.scale = int(world), float(scale)
        else:
            self.client, self.scale = int(world.client), float(world.scale)
        if not isinstance(profile, LidarProfile):
            raise TypeError(f"Lidar needs a LidarProfile, got {type(profile).__name__}; use robot.lidar")
        if not 1 <= int(max_rays_per_call) <= MAX_RAYS_PER_CALL:
            raise ValueError(f"max_rays_per_call must be in 1..{MAX_RAYS_PER_CALL}, got {max_rays_per_call}")
        self.profile = profile
        self.beams = int(profile.beams)
        self.max_range = float(profile.range)
        self.angles = profile.angles().astype(np.float64)  # (B,) rad, robot frame
        self.mount = np.asarray(profile.mount, dtype=np.float64)
        self.num_threads = int(num_threads)
        self.max_rays_per_call = int(max_rays_per_call)
        self._n = -1
        self.calls_last_cast = 0

    def _alloc(self, n: int) -> None:
        m = n * self.beams
        self._from = np.empty((n, self.beams, 3), dtype=np.float64)
        self._to = np.empty((n, self.beams, 3), dtype=np.float64)
        self._ang = np.empty((n, self.beams), dtype=np.float64)
        self._flat_from = self._from.reshape(m, 3)
        self._flat_to = self._to.reshape(m, 3)
        self._chunks = [(s, min(s + self.max_rays_per_call, m)) for s in range(0, m, self.max_rays_per_call)]
        self._n = n

    def rays(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray start and end points ``(N * beams, 3)`` float64, PyBullet units, for ``poses (N, 3)``.

        ``poses`` are (x [m], y [m], theta [rad]).  The arrays are internal buffers, overwritten by
        the next call.
        """
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 2 or poses.shape[1] != 3:
            raise ValueError(f"poses must have shape (N, 3) = (x [m], y [m], theta [rad]), got {poses.shape}")
        n = poses.shape[0]
        if n != self._n:
            self._alloc(n)
        k = self.scale
        x, y, th = poses[:, 0] * k, poses[:, 1] * k, poses[:, 2]
        c, s = np.cos(th), np.sin(th)
        mx, my, mz = self.mount * k
        ox = x + c * mx - s * my
        oy = y + s * mx + c * my
        f, t, ang = self._from, self._to, self._ang
        f[:, :, 0] = ox[:, None]
        f[:, :, 1] = oy[:, None]
        f[:, :, 2] = mz
        np.add(th[:, None], self.angles[None, :], out=ang)
        np.cos(ang, out=t[:, :, 0])
        np.sin(ang, out=t[:, :, 1])
        t[:, :, 0] *= self.max_range * k
        t[:, :, 1] *= self.max_range * k
        t[:, :, 0] += ox[:, None]
        t[:, :, 1] += oy[:, None]
        t[:, :, 2] = mz
        return self._flat_from, self._flat_to

    def cast_rays(self, ray_from: np.ndarray, ray_to: np.ndarray) -> np.ndarray:
        """Bare batched ray test: hit fractions ``(M,)`` float64 of rays ``(M, 3)`` float64."""
        m = len(ray_from)
        out = np.empty(m, dtype=np.float64)
        chunks = self._chunks if (self._n * self.beams == m) else \
            [(s, min(s + self.max_rays_per_call, m)) for s in range(0, m, self.max_rays_per_call)]
        for s, e in chunks:
            try:
                res = pb.rayTestBatch(
                    rayFromPositions=ray_from[s:e],
                    rayToPositions=ray_to[s:e],
                    numThreads=self.num_threads,
                    physicsClientId=self.client,
                )
            except pb.error as err:
                raise RuntimeError(
                    f"pybullet.rayTestBatch failed ({err}); the world's PyBullet client {self.client} is "
                    f"closed or invalid: build a new World/NavEnv"
                ) from None
            if res is None or len(res) != e - s:
                got = "None" if res is None else f"{len(res)} results"
                raise RuntimeError(
                    f"pybullet.rayTestBatch returned {got} for {e - s} rays; is the client connected and the "
                    f"batch <= {MAX_RAYS_PER_CALL} rays?"
                )
            out[s:e] = np.fromiter(map(_FRACTION, res), dtype=np.float64, count=e - s)
        self.calls_last_cast = len(chunks)
        return out

    def cast(self, poses: np.ndarray) -> np.ndarray:
        """LiDAR ranges ``(N, beams)`` float32 in metres for ``poses (N, 3)``; misses read ``max_range``."""
        f, t = self.rays(poses)
        frac = self.cast_rays(f, t)
        frac *= self.max_range
        return frac.reshape(self._n, self.beams).astype(np.float32)
