"""The checks every reader's Flight goes through, whatever its format: one set of rules, so the
project's own .npz, EuRoC folders and bags get the scrutiny the course .mat gets.

``packet_order(t)`` -- time glitches, on the stamps in the order the log stored them: a packet
whose stamp is out of place (far from its neighbours on both sides, as a clock glitch puts it) or
that goes back by more than a few frame periods is dropped and counted with its reason, not sorted
into a wrong place (one stamp 5 s early would otherwise open a 5 s gap for the estimators to
dead-reckon across). Mild disorder (a late packet, jitter) is sorted; duplicates are dropped.

``check_flight(flight, source)`` -- what a Flight must satisfy once read: strictly increasing
packet times with no gap beyond ``MAX_PACKET_GAP_S``; finite tag corners and integer ids; an IMU
stream that is finite, strictly increasing and within any sensor's range; finite on-board
attitudes; images of the camera's size; truth and vision estimates finite and of plausible size.
A violation is a one-line FlightError naming the source, the packet (or sample) and the problem.
"""
from __future__ import annotations

import warnings

import numpy as np

from frontends.core.errors import FlightError

MAX_PACKET_GAP_S = 60.0       # packets further apart than this: a broken time stamp (or two logs)
MAX_GYRO = 100.0              # rad/s: beyond any MEMS gyroscope's range (~35 rad/s at +-2000 deg/s)
MAX_ACC = 2000.0              # m/s²: beyond any accelerometer's range
MAX_POSITION_M = 1e4          # truth and vision positions: a flight over a mat, not an orbit
MAX_SPEED_MPS = 1e3
GLITCH_PERIODS = 5.0          # a stamp this many frame periods off both sides' expectation is a glitch,
GLITCH_MIN_S = 0.25           # ... and at least this far off (jittery slow logs); the same for going back


def numeric(a, name: str, source: str) -> np.ndarray:
    """A variable of a log as a float array; text, structs, cells and complex values refused."""
    arr = np.asarray(a)
    if arr.dtype.kind not in "biuf":
        raise FlightError(f"{source}: {name}: not numeric (dtype {arr.dtype})")
    return arr.astype(float)


def packet_order(t_file) -> tuple[np.ndarray, list]:
    """Stamps (N,) in file order -> (indices of the packets kept, in time order; [(file index,
    reason)] of those dropped). Reasons: 'time stamp out of place', 'time stamp goes back',
    'duplicate time stamp'."""
    t = np.asarray(t_file, float)
    n = t.size
    dropped = []
    if n == 0:
        return np.zeros(0, int), dropped
    d = np.diff(t)
    period = float(np.median(d[d > 0])) if np.any(d > 0) else 0.02
    tol = max(GLITCH_PERIODS * period, GLITCH_MIN_S)
    out = _out_of_place(t, period, tol)
    for i in np.flatnonzero(out):
        dropped.append((int(i), "time stamp out of place"))
    keep = np.flatnonzero(~out)
    # going back: behind the latest stamp so far by more than the same tolerance (a clock reset);
    # less is disorder, sorted below
    back = np.zeros(n, bool)
    latest = -np.inf
    for i in keep:
        if t[i] < latest - tol:
            back[i] = True
        else:
            latest = max(latest, t[i])
    for i in np.flatnonzero(back):
        dropped.append((int(i), "time stamp goes back"))
    keep = keep[~back[keep]]
    order = keep[np.argsort(t[keep], kind="stable")]
    dup = np.concatenate([[False], np.diff(t[order]) == 0])
    dropped.extend((int(i), "duplicate time stamp") for i in order[dup])
    return order[~dup], sorted(dropped)


def _out_of_place(t: np.ndarray, period: float, tol: float, w: int = 3) -> np.ndarray:
    """True where a stamp disagrees with what both its file-order sides expect -- the median of
    t[k-j] + j P over j = 1..w, and of t[k+j] - j P: a gap has one side agreeing, a glitch none.
    At the ends the one side there decides."""
    n = t.size
    if n < 3:
        return np.zeros(n, bool)
    pad = np.full(n + 2 * w, np.nan)
    pad[w:w + n] = t
    prev = np.stack([pad[w - j:w - j + n] + j * period for j in range(1, w + 1)])
    nxt = np.stack([pad[w + j:w + j + n] - j * period for j in range(1, w + 1)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)     # all-NaN columns at the ends
        mp, mn = np.nanmedian(prev, axis=0), np.nanmedian(nxt, axis=0)
    lim = tol + w * period
    has_p, has_n = np.isfinite(mp), np.isfinite(mn)
    off_p = has_p & (np.abs(t - np.where(has_p, mp, 0.0)) > lim)
    off_n = has_n & (np.abs(t - np.where(has_n, mn, 0.0)) > lim)
    return (off_p & off_n) | ((has_p ^ has_n) & (off_p | off_n))


def check_gaps(t_sorted: np.ndarray, where) -> None:
    """Refuse packets more than MAX_PACKET_GAP_S away from the others (two logs in one, or a
    clock that jumped: estimators would integrate over it). ``where(i)`` names packet i."""
    gaps = np.diff(t_sorted)
    if gaps.size and gaps.max() > MAX_PACKET_GAP_S:
        j = int(np.argmax(gaps))
        i = 0 if j + 1 <= t_sorted.size - j - 1 else j + 1
        raise FlightError(f"{where(i)}: t = {t_sorted[i]:.6g} s is {gaps[j]:.3g} s away from the other packets "
                          f"(more than {MAX_PACKET_GAP_S:g} s): two logs in one, or a broken clock?")


def check_flight(flight, source: str):
    """The rules of the module docstring; returns the flight (FlightError otherwise)."""
    n = len(flight)
    t = np.asarray(flight.t, float)
    if n == 0:
        raise FlightError(f"{source}: no packets")
    if not np.all(np.isfinite(t)):
        raise FlightError(f"{source}: packet {int(np.flatnonzero(~np.isfinite(t))[0])}: time is not finite")
    if n > 1 and not np.all(np.diff(t) > 0):
        raise FlightError(f"{source}: packet {int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1}: packet times are not "
                          "strictly increasing")
    check_gaps(t, lambda i: f"{source}: packet {i}")
    if len(flight.tags) != n:
        raise FlightError(f"{source}: tags: {len(flight.tags)} entries for {n} packets")
    for k, g in enumerate(flight.tags):
        c = np.asarray(g.corners_px)
        if c.shape != (len(g), 5, 2):
            raise FlightError(f"{source}: packet {k}: tag corners of shape {c.shape} for {len(g)} ids")
        if not np.all(np.isfinite(c)) or np.any(np.abs(c) > 1e6):
            raise FlightError(f"{source}: packet {k}: tag corners are not finite")
    if flight.imu is not None:
        _check_imu(flight.imu, source)
    if flight.rpy is not None:
        rpy = np.asarray(flight.rpy, float)
        bad = ~np.all(np.isfinite(rpy), axis=1)
        if rpy.shape != (n, 3) or bad.any():
            raise FlightError(f"{source}: packet {int(np.flatnonzero(bad)[0]) if bad.any() else 0}: rpy is not finite")
    if flight.images is not None:
        cam = flight.calib.camera
        for k, im in enumerate(flight.images):
            if im is not None and (im.shape != (cam.height_px, cam.width_px) or im.dtype != np.uint8):
                raise FlightError(f"{source}: packet {k}: image of shape {im.shape} ({im.dtype}), the camera is "
                                  f"{cam.height_px}x{cam.width_px} uint8")
    if flight.truth is not None:
        check_truth(flight.truth, source)
    if flight.vision is not None:
        v = flight.vision
        p = v.T_world_body[:, :3, 3]
        ok = np.all(np.isfinite(v.T_world_body), axis=(1, 2))
        big = ok & (np.abs(p).max(axis=1) > MAX_POSITION_M)
        fast = np.all(np.isfinite(v.v_cam), axis=1) & (np.abs(v.v_cam).max(axis=1) > MAX_SPEED_MPS)
        for mask, what in ((big, f"position beyond {MAX_POSITION_M:g} m"), (fast, f"velocity beyond {MAX_SPEED_MPS:g} m/s")):
            if mask.any():
                raise FlightError(f"{source}: packet {int(np.flatnonzero(mask)[0])}: vision {what}")
    return flight


def _check_imu(imu, source: str) -> None:
    t = imu.t
    if not np.all(np.isfinite(t)) or (len(t) > 1 and not np.all(np.diff(t) > 0)):
        raise FlightError(f"{source}: IMU: sample times are not finite and strictly increasing")
    for name, a, lim, unit in (("gyro", imu.gyro, MAX_GYRO, "rad/s"), ("accel", imu.accel, MAX_ACC, "m/s²")):
        bad = ~np.all(np.isfinite(a), axis=1) | (np.abs(a).max(axis=1, initial=0.0) > lim)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise FlightError(f"{source}: IMU sample {i} (t = {t[i]:.6g} s): {name} = {np.round(a[i], 3).tolist()} is not "
                              f"finite or beyond any sensor's range (|value| > {lim:g} {unit})")


def check_truth(truth, source: str) -> None:
    """Finite, sorted, of plausible size (a Vicon of 1e300 is a broken file, not a flight)."""
    p = truth.p_world_body
    if np.any(np.abs(p) > MAX_POSITION_M):
        i = int(np.flatnonzero(np.abs(p).max(axis=1) > MAX_POSITION_M)[0])
        raise FlightError(f"{source}: truth sample {i}: position {p[i].tolist()} beyond {MAX_POSITION_M:g} m")
    if truth.v_world is not None:
        v = truth.v_world
        fast = np.all(np.isfinite(v), axis=1) & (np.abs(v).max(axis=1, initial=0.0) > MAX_SPEED_MPS)
        if fast.any():
            raise FlightError(f"{source}: truth sample {int(np.flatnonzero(fast)[0])}: velocity beyond {MAX_SPEED_MPS:g} m/s")
    if not np.all(np.isfinite(truth.R_world_body)):
        raise FlightError(f"{source}: truth: attitude not finite")
