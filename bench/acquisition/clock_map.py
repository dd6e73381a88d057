"""Map a device's clock to host ``time.monotonic()`` from (device time, host time) pairs.

Each device stamps events with its own clock; the host can only say when it *saw* them.
Host time = offset + rate × device time (rate: host seconds per device second; 1/speed in
the simulator, 1 ± a few ppm on hardware) plus a latency that is never negative and jitters.
Averaging would put the line in the middle of the jitter; the lower envelope does not.  The
fit is the linear programme of Moon, Skelly & Towsley (IEEE INFOCOM 1999, "Estimation and
removal of clock skew from network delay measurements"): the highest line that no
observation lies below, i.e. the lower convex hull's edge above the window's mean device
time.  A late observation cannot move it; only the fastest ones pin it.

Two kinds of observation:

- one-sided, ``add(device_s, host_s)``: the event happened at or before ``host_s`` (a
  streamed frame, stamped when it arrived);
- bracketed, ``add_bracket(device_s, before_s, after_s)``: it happened between the two (a
  polled register read: the device took its snapshot while the request was out).  The
  ``before`` points give a second, upper envelope; the true line lies between the two, so
  the fit takes the middle and reports half the gap as a hard bound.

A wrong device stamp is another matter: one frame claiming device time 10¹³ s would be a
hull vertex and tilt the fitted rate to nothing.  So before the envelope the fit drops
points far off a robust line (the median of slopes between points half the window apart,
the median intercept): a residual beyond ``OUTLIER_MADS`` robust standard deviations of the
residuals and beyond ``OUTLIER_FLOOR_S`` is not latency but a wrong stamp.  Late points that
this drops never bind the envelope anyway; a single wild point cannot move the median line.

See ``docs/timing.md`` for the error budget.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from bench.reference.robust import MAD_TO_SIGMA

WINDOW_S = 120.0  # host seconds of observations kept: long enough to pin the rate
MAX_POINTS = 50_000
_RESOLUTION_RANK = 10  # residual rank used for the envelope-resolution estimate
OUTLIER_MADS = 25.0  # a residual beyond this many robust σ of the jitter ...
OUTLIER_FLOOR_S = 0.01  # ... and beyond this many host seconds is a wrong stamp
MIN_ROBUST_POINTS = 8  # fewer points: no spread to judge by, every point is kept


@dataclass(frozen=True)
class ClockFit:
    """host = host_at_ref_s + rate × (device − ref_device_s)."""

    ref_device_s: float  # mean device time of the window: where the fit is pinned best
    host_at_ref_s: float
    rate: float  # host seconds per device second
    n: int  # observations used
    bound_s: float  # bracketed data: half the gap between the two envelopes, else 0
    resolution_s: float  # one-sided data: how tightly the fastest observations pin it

    @property
    def offset_s(self) -> float:
        """Host time at device time 0."""
        return self.host_at_ref_s - self.rate * self.ref_device_s

    @property
    def uncertainty_s(self) -> float:
        """Error bound of ``to_host`` near the window, host seconds.  Bracketed: the true
        line lies within ``bound_s``.  One-sided: excludes the link's unobservable minimum
        latency, which the caller must allow for (``docs/timing.md``)."""
        return self.bound_s + self.resolution_s

    def to_host(self, device_s: np.ndarray | float) -> np.ndarray | float:
        return self.host_at_ref_s + self.rate * (np.asarray(device_s) - self.ref_device_s)

    def to_device(self, host_s: np.ndarray | float) -> np.ndarray | float:
        return self.ref_device_s + (np.asarray(host_s) - self.host_at_ref_s) / self.rate

    @classmethod
    def identity(cls) -> ClockFit:
        return cls(0.0, 0.0, 1.0, 0, 0.0, 0.0)


_EPS = float(np.finfo(float).eps)


def lower_hull(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Indices of the lower convex hull of points sorted by strictly increasing ``x``.

    Quickhull on the x-sorted slice: each step is one vectorised pass over the points
    between two hull vertices, so a few thousand points cost a few milliseconds.
    """
    n = len(x)
    if n <= 2:
        return np.arange(n)
    keep = [0, n - 1]
    stack = [(0, n - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        xs, ys = x[i + 1:j], y[i + 1:j]
        dx, dy = xs - x[i], ys - y[i]
        # < 0: below the chord from i to j.  A point on it in exact arithmetic comes out at
        # ± the product's rounding, so "below" means below by more than that bound: a
        # collinear point is then never a vertex, whichever sign the CPU's rounding gives
        cross = (x[j] - x[i]) * dy - (y[j] - y[i]) * dx
        k = int(np.argmin(cross))
        bound = 4 * _EPS * (abs(x[j] - x[i]) * abs(dy[k]) + abs(y[j] - y[i]) * abs(dx[k]))
        if cross[k] >= -bound:
            continue
        k += i + 1
        keep.append(k)
        stack += [(i, k), (k, j)]
    return np.array(sorted(keep))


def envelope_line(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """(value at mean x, slope, resolution) of the highest line below every point.

    The LP optimum of Moon et al.: the lower-hull edge spanning the mean of ``x``.  The
    resolution is the spacing of the lowest residuals (rank ``_RESOLUTION_RANK``), roughly
    how far above the true floor the envelope may sit.
    """
    x0, y0 = x[0], y[0]  # work relative to the first point: full float precision
    xr, yr = x - x0, y - y0
    hull = lower_hull(xr, yr)
    if len(hull) < 2:
        raise ValueError("a clock fit needs observations at two device times or more")
    xm = float(xr.mean())
    e = int(np.clip(np.searchsorted(xr[hull], xm) - 1, 0, len(hull) - 2))
    a, b = hull[e], hull[e + 1]
    slope = (yr[b] - yr[a]) / (xr[b] - xr[a])
    at_mean = yr[a] + slope * (xm - xr[a])
    resid = np.sort(yr - (at_mean + slope * (xr - xm)))
    k = min(_RESOLUTION_RANK, len(resid) - 1)
    resolution = max(float(resid[k]) / max(k - 1, 1), 0.0)
    return float(at_mean + y0), float(slope), resolution


def inliers(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Mask of the points near a robust line through ``x``-sorted, distinct-``x`` points.

    The slope is the median of the slopes from each point to the one half the points later
    (each point is in one pair, so one wild point spoils one slope), the intercept the median
    residual.  A point is out if its residual is beyond ``OUTLIER_MADS`` times the residuals'
    scaled median absolute deviation and beyond ``OUTLIER_FLOOR_S``.
    """
    n = len(x)
    keep = np.ones(n, bool)
    if n < MIN_ROBUST_POINTS:
        return keep
    xr, yr = x - x[0], y - y[0]
    h = n // 2
    slope = float(np.median((yr[h:2 * h] - yr[:h]) / (xr[h:2 * h] - xr[:h])))
    r = yr - slope * xr
    dev = np.abs(r - np.median(r))
    limit = max(OUTLIER_MADS * MAD_TO_SIGMA * float(np.median(dev)), OUTLIER_FLOOR_S)
    keep = dev <= limit
    return keep if keep.sum() >= 2 else np.ones(n, bool)


def _dedupe(x: np.ndarray, y: np.ndarray, lowest: bool) -> tuple[np.ndarray, np.ndarray]:
    """Sort by x; of observations at the same x keep the one that binds (lowest/highest y)."""
    order = np.lexsort((y if lowest else -y, x))
    x, y = x[order], y[order]
    first = np.r_[True, x[1:] != x[:-1]]
    return x[first], y[first]


class ClockMap:
    """Online lower-envelope fit of one device clock against host time (thread-safe use:
    one writer; ``fit`` works on a snapshot).  Old observations leave after ``window_s``
    host seconds, so a slowly drifting crystal is followed."""

    def __init__(self, window_s: float = WINDOW_S, max_points: int = MAX_POINTS) -> None:
        self.window_s = window_s
        self._obs: deque[tuple[float, float, float]] = deque(maxlen=max_points)
        self._fit: ClockFit | None = None

    def __len__(self) -> int:
        return len(self._obs)

    def add(self, device_s: float, host_s: float) -> None:
        """One-sided: the event happened at or before ``host_s``."""
        self.add_bracket(device_s, np.nan, host_s)

    def add_bracket(self, device_s: float, before_s: float, after_s: float) -> None:
        """The event happened between ``before_s`` and ``after_s``."""
        self._obs.append((device_s, before_s, after_s))
        while self._obs and self._obs[0][2] < after_s - self.window_s:
            self._obs.popleft()
        self._fit = None

    def fit(self) -> ClockFit:
        fit = self._fit
        if fit is None:
            fit = self._fit = fit_clock(np.array(self._obs, float).reshape(-1, 3))
        return fit


def fit_clock(obs: np.ndarray) -> ClockFit:
    """Fit rows of (device_s, before_s or NaN, after_s); see ``ClockMap``.  Wrong stamps
    (``inliers``) are left out; ``n`` counts the observations that remain."""
    d, before, after = obs[:, 0], obs[:, 1], obs[:, 2]
    good = np.isfinite(d) & np.isfinite(after)
    x, y = _dedupe(d[good], after[good], lowest=True)
    keep = inliers(x, y)
    if not keep.all():  # a wrong stamp: out of both envelopes
        x, y = x[keep], y[keep]
        good &= np.isin(d, x)
    d, before = d[good], before[good]
    hi_at, hi_slope, hi_res = envelope_line(x, y)
    ref = float(x.mean())
    bracketed = ~np.isnan(before)
    if bracketed.sum() < 2:
        return ClockFit(ref, hi_at, hi_slope, len(d), 0.0, hi_res)
    xl, yl = _dedupe(d[bracketed], before[bracketed], lowest=False)
    keep = inliers(xl, -yl)
    xl, yl = xl[keep], yl[keep]
    neg_at, neg_slope, _ = envelope_line(xl, -yl)  # the upper envelope of the befores
    lo_slope = -neg_slope
    lo_at = -neg_at + lo_slope * (ref - float(xl.mean()))  # moved to the same reference
    return ClockFit(ref, 0.5 * (hi_at + lo_at), 0.5 * (hi_slope + lo_slope), len(d),
                    0.5 * abs(hi_at - lo_at), 0.0)
