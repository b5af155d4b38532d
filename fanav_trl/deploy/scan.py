"""Real sensors -> the policy's beam layout, in numpy (no ROS, no torch, no simulator).

The layout (:class:`fanav_trl.sim.scenario.LidarProfile`): ``beams`` beams over a field of view of
``fov_deg`` centred on the heading, beam ``j`` at the centre of its bin,
``theta_j = -fov/2 + (j + 0.5) * fov / beams`` (radians, robot frame, counter-clockwise positive,
so beam 0 is the rightmost), ranges in metres with misses reading ``max_range``, measured from a
scanner on the robot's vertical axis facing forward (the robot profile's mount is (0, 0, z)): give
these functions a scan or cloud in such a frame (a scanner mounted yawed by ``psi`` only needs
``angle_min + psi``; an upside-down one is passed as ``-angle_min, -angle_increment``: a negative
increment is accepted).

:func:`laserscan_to_ranges` (a 2-D scan, the fields of ROS ``sensor_msgs/LaserScan``), rules:

* ``rule="chord"`` (default) emulates what the simulator does, one ray at each bin centre: the
  output range of bin ``j`` is where the ray at ``theta_j`` meets the straight segment between the
  two input returns whose angles bracket ``theta_j`` (``1/r = (sin(a1 - t)/r0 + sin(t - a0)/r1) /
  sin(a1 - a0)``; exact on a flat wall at any incidence). **At obstacle edges** the segment is not
  trusted: when one of the two returns is missing (no return, NaN) or the segment is seen from
  the sensor at less than ``edge_angle_deg`` (2 deg) from the ray (the adaptive-breakpoint test of
  Borges & Aldon 2004: a depth jump, not a surface), the bin takes the **nearer** of the two
  returns. Either way the range is never farther than the farther of the two bracketing returns
  (a chord point lies inside the cone of its end points, at most as far as the farther one).
* ``rule="min"``: per output bin, the minimum of the input returns whose angles fall in the bin
  (edges included, so a return on an edge counts for both bins), or the nearer of the two
  bracketing returns when none falls in it (input coarser than the output). Conservative (an
  obstacle grows by up to one bin, never shrinks), but each bin reads a return up to half a bin
  away from its centre, which on a wall seen at incidence ``theta`` is off by about
  ``r tan(theta) * res / 2``.

REP 117 semantics for the input ranges: ``+inf`` = no return within range -> ``max_range``;
``-inf`` = too close to measure -> ``range_min``; **NaN = an invalid measurement, treated as no
return** (as ``+inf``: it never hides an obstacle that a neighbouring return sees, because a bin
beside a missing return takes the other return). Finite values above ``range_max`` are no return,
finite values below ``range_min`` read ``range_min``; outputs are clipped to ``max_range``.
Input beams outside the field of view are dropped; any resolution is resampled by angle.
Angles are wrapped into (-pi, pi], a negative ``angle_increment`` (an upside-down scanner) is
allowed, and a scan covering the full circle is treated as circular.

:func:`pointcloud_to_ranges` (a 3-D cloud, e.g. a Livox MID-360, z up): the points within the
height band ``[z_min, z_max]`` above the floor, binned by azimuth into the same bins; per bin the
nearest horizontal distance ``hypot(x, y)``, ``max_range`` where a bin has no point.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["beam_angles", "laserscan_to_ranges", "pointcloud_to_ranges", "RULES"]

RULES = ("chord", "min")
_TWO_PI = 2.0 * math.pi


def beam_angles(fov_deg: float = 270.0, beams: int = 1080) -> np.ndarray:
    """Centres of the ``beams`` bins over ``fov_deg`` (rad, float64), as ``LidarProfile.angles()``."""
    fov = math.radians(float(fov_deg))
    res = fov / beams
    return -fov / 2 + (np.arange(beams) + 0.5) * res


def _check_layout(fov_deg, beams, max_range):
    if isinstance(beams, bool) or not isinstance(beams, (int, np.integer)) or beams < 1:
        raise ValueError(f"beams must be a positive int, got {beams!r}")
    if not (0 < float(fov_deg) <= 360.0):
        raise ValueError(f"fov_deg must be in (0, 360], got {fov_deg!r}")
    if not (math.isfinite(max_range) and max_range > 0):
        raise ValueError(f"max_range must be a finite number > 0 m, got {max_range!r}")


def _wrap(a: np.ndarray) -> np.ndarray:
    return math.pi - np.mod(math.pi - a, _TWO_PI)


def laserscan_to_ranges(angle_min: float, angle_increment: float, ranges, range_min: float, range_max: float, *,
                        angle_max: float | None = None, fov_deg: float = 270.0, beams: int = 1080,
                        max_range: float = 30.0, rule: str = "chord",
                        edge_angle_deg: float = 2.0) -> np.ndarray:
    """A LaserScan's fields -> ``(beams,)`` float32 ranges in our layout (rules in the module doc).

    Args:
        angle_min, angle_increment: rad, angle of ``ranges[0]`` and step between readings (ROS).
        ranges: ``(N,)`` metres (``msg.ranges``), REP 117 values allowed.
        range_min, range_max: m, the scanner's valid interval (``msg.range_min``, ``msg.range_max``).
        angle_max: rad, optional ``msg.angle_max``; when given, ``ranges`` must hold
            ``round((angle_max - angle_min) / angle_increment) + 1`` readings.
        fov_deg, beams, max_range: our layout (270 deg, 1080 beams, 30 m: the robot profile).
        rule: ``"chord"`` or ``"min"``.
        edge_angle_deg: ``"chord"``'s edge test, degrees between the ray and the segment.

    Raises:
        ValueError (one line): bad fields, ranges of the wrong length for ``angle_max``, or angles
        that do not cover the field of view.
    """
    _check_layout(fov_deg, beams, max_range)
    if rule not in RULES:
        raise ValueError(f"rule={rule!r} is not one of {', '.join(map(repr, RULES))}")
    r = np.asarray(ranges, dtype=np.float64)
    if r.ndim != 1 or r.size < 2:
        raise ValueError(f"ranges must be a 1-D sequence of at least 2 readings, got shape {r.shape}")
    a0, inc = float(angle_min), float(angle_increment)
    if not (math.isfinite(a0) and math.isfinite(inc) and inc != 0.0):
        raise ValueError(f"angle_min={angle_min!r} and angle_increment={angle_increment!r} must be finite, "
                         f"the increment non-zero")
    if not (0 <= range_min < range_max) or not math.isfinite(range_min):
        raise ValueError(f"need 0 <= range_min < range_max, got range_min={range_min!r}, range_max={range_max!r}")
    if angle_max is not None:
        expected = int(round((float(angle_max) - a0) / inc)) + 1
        if expected != r.size:
            raise ValueError(f"ranges has {r.size} readings but angle_min={a0:.6g}, angle_max={float(angle_max):.6g}, "
                             f"angle_increment={inc:.6g} rad give {expected}")
    n = r.size
    if n * abs(inc) > _TWO_PI + 1.5 * abs(inc):
        raise ValueError(f"{n} readings of {inc:.6g} rad span more than a full turn; check angle_increment")
    # REP 117 -> metres; missing (no return, NaN) as +inf while pairing, max_range at the end
    vals = r.copy()
    vals[np.isneginf(r)] = range_min
    vals[np.isnan(r) | (r > range_max)] = np.inf
    vals = np.where(np.isfinite(vals) & (vals < range_min), range_min, vals)
    ang = _wrap(a0 + inc * np.arange(n))
    order = np.argsort(ang, kind="stable")
    ang, vals = ang[order], vals[order]
    full_circle = n * abs(inc) >= _TWO_PI - 1e-9
    if full_circle:  # circular: pad one reading on each side across the +-pi seam
        ang = np.concatenate([[ang[-1] - _TWO_PI], ang, [ang[0] + _TWO_PI]])
        vals = np.concatenate([[vals[-1]], vals, [vals[0]]])
    centres = beam_angles(fov_deg, beams)
    tol = 1e-9
    if ang[0] > centres[0] + tol or ang[-1] < centres[-1] - tol:
        raise ValueError(
            f"scan angles [{math.degrees(ang[0]):.3f}, {math.degrees(ang[-1]):.3f}] deg do not cover the "
            f"{float(fov_deg):g} deg field of view (bin centres from {math.degrees(centres[0]):.3f} to "
            f"{math.degrees(centres[-1]):.3f} deg)")
    # bracketing readings k, k + 1 with ang[k] <= centre <= ang[k + 1]
    k = np.clip(np.searchsorted(ang, centres, side="right") - 1, 0, len(ang) - 2)
    a_lo, a_hi = ang[k], ang[k + 1]
    r_lo, r_hi = vals[k], vals[k + 1]
    nearer = np.minimum(r_lo, r_hi)
    if rule == "chord":
        both = np.isfinite(r_lo) & np.isfinite(r_hi) & (a_hi > a_lo)
        # edge test: the angle at the farther return between its ray and the segment to the nearer one
        span = a_hi - a_lo
        rn, rf = nearer, np.maximum(r_lo, r_hi)
        with np.errstate(invalid="ignore", divide="ignore"):
            seg = np.sqrt(rn ** 2 + rf ** 2 - 2 * rn * rf * np.cos(span))
            # sine rule: sin(angle at the far return) = rn sin(span) / seg; grazing if it is < sin(edge)
            sin_far = rn * np.sin(span) / seg
            surface = both & (sin_far >= math.sin(math.radians(edge_angle_deg)))
            t = centres
            inv = (np.sin(a_hi - t) / r_lo + np.sin(t - a_lo) / r_hi) / np.sin(span)
            chord = 1.0 / inv
        out = np.where(surface, np.minimum(chord, rf), nearer)
    else:
        res = math.radians(float(fov_deg)) / beams
        lo_edge = centres - res / 2 - tol
        hi_edge = centres + res / 2 + tol
        first = np.searchsorted(ang, lo_edge, side="left")
        last = np.searchsorted(ang, hi_edge, side="right")  # readings first..last-1 lie in the bin
        has = np.flatnonzero(last > first)
        out = nearer.copy()
        out[has] = _range_min(vals, first[has], last[has])
    out = np.where(np.isfinite(out), out, max_range)
    return np.minimum(out, max_range).astype(np.float32)


def _range_min(vals: np.ndarray, first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """``min(vals[first[i]:last[i]])`` for every i (non-empty runs), vectorised by run length."""
    lengths = last - first
    out = np.full(len(first), np.inf)
    for length in np.unique(lengths):
        sel = np.flatnonzero(lengths == length)
        idx = first[sel, None] + np.arange(length)[None, :]
        out[sel] = vals[idx].min(axis=1)
    return out


def pointcloud_to_ranges(points_xyz, z_min: float, z_max: float, *, fov_deg: float = 270.0, beams: int = 1080,
                         max_range: float = 30.0, sensor_height: float = 0.0,
                         min_range: float = 0.0) -> np.ndarray:
    """A 3-D point cloud -> ``(beams,)`` float32 ranges: per bin the nearest point in the height band.

    Args:
        points_xyz: ``(M, 3)`` (or more columns; the first three are x, y, z) metres, in a frame
            with x forward, y left, z up, centred on the robot (transform a tilted sensor's cloud
            first). Non-finite points are dropped.
        z_min, z_max: m, the height band above the floor that counts as an obstacle.
        fov_deg, beams, max_range: our layout (270 deg, 1080 beams, 30 m).
        sensor_height: m, height of the cloud's origin above the floor (``z + sensor_height`` is the
            height compared with the band); 0 when the cloud is already in a floor-level frame.
        min_range: m, points with a horizontal distance below it are dropped (the robot's own body).
    """
    _check_layout(fov_deg, beams, max_range)
    if not (z_min < z_max):
        raise ValueError(f"need z_min < z_max, got z_min={z_min!r}, z_max={z_max!r}")
    p = np.asarray(points_xyz, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"points_xyz must have shape (M, 3), got {p.shape}")
    x, y, z = p[:, 0], p[:, 1], p[:, 2] + float(sensor_height)
    d = np.hypot(x, y)
    fov = math.radians(float(fov_deg))
    res = fov / beams
    keep = np.isfinite(x) & np.isfinite(y) & np.isfinite(z) & (z >= z_min) & (z <= z_max) & (d >= min_range)
    theta = np.arctan2(y[keep], x[keep])
    if fov_deg < 360.0:
        inside = np.abs(theta) <= fov / 2
        theta, dk = theta[inside], d[keep][inside]
    else:
        dk = d[keep]
    j = np.floor((theta + fov / 2) / res).astype(np.int64)
    j = np.clip(j, 0, beams - 1) if fov_deg < 360.0 else np.mod(j, beams)
    out = np.full(beams, np.inf)
    np.minimum.at(out, j, dk)
    return np.minimum(out, max_range).astype(np.float32)
