"""IMU samples between camera frames, ready for preintegration (smoother) and propagation (EKF).

The course logs carry one IMU sample per packet, stamped with the packet time. The model is a
zero-order hold: the sample of packet k-1 holds over [t_{k-1}, t_k), so the samples of frame k
(covering [t_{k-1}, t_k)) are exactly the one of packet k-1. A stream with its own time stamps
(several samples per frame) is handled the same way: the samples whose time falls in [t0, t1),
led by the sample that was holding at t0.

Bad samples: rows with a non-finite value are dropped when the stream is built and the previous
sample keeps holding (counted per window in ``info['nan_skipped']``). Gaps: a hold longer than
``gap_s`` still produces samples (the estimators integrate across it) but is flagged in the info
(``gap`` True, ``max_hold_s``), so the caller can inflate, log or reset. Unit conversion (g to
m/s²) is the reader's job: accel arrives in m/s².
"""
from __future__ import annotations

import numpy as np

from frontends.core.measurements import ImuSamples

__all__ = ["ImuStream"]


class ImuStream:
    """An IMU stream: t (N,) s, gyro (N, 3) rad/s body, accel (N, 3) m/s² body (specific force).

    gap_s: a sample holding longer than this is a gap (default: 5 median sample periods, at
    least 0.1 s; a 50 Hz log's normal jitter reaches 52 ms).
    """

    def __init__(self, t, gyro, accel, gap_s: float | None = None):
        t = np.asarray(t, dtype=float).ravel()
        gyro = np.asarray(gyro, dtype=float).reshape(-1, 3)
        accel = np.asarray(accel, dtype=float).reshape(-1, 3)
        if not (len(t) == len(gyro) == len(accel)):
            raise ValueError(f"ImuStream: t, gyro, accel lengths differ ({len(t)}, {len(gyro)}, {len(accel)})")
        good = np.isfinite(t) & np.all(np.isfinite(gyro), axis=1) & np.all(np.isfinite(accel), axis=1)
        self._bad_t = np.sort(t[~good & np.isfinite(t)])
        t, gyro, accel = t[good], gyro[good], accel[good]
        order = np.argsort(t, kind="stable")
        t, gyro, accel = t[order], gyro[order], accel[order]
        # duplicate stamps: the later sample wins (it is the newer reading of that instant)
        last = np.r_[t[1:] != t[:-1], True] if len(t) else np.zeros(0, bool)
        self.t, self.gyro, self.accel = t[last], gyro[last], accel[last]
        if gap_s is None:
            period = float(np.median(np.diff(self.t))) if len(self.t) > 1 else 0.02
            gap_s = max(5.0 * period, 0.1)
        self.gap_s = float(gap_s)

    def __len__(self) -> int:
        return int(self.t.size)

    @classmethod
    def from_flight(cls, flight, gap_s: float | None = None) -> "ImuStream | None":
        """The flight's IMU stream (``Flight.imu``, at its own rate), its stamps moved onto the
        camera's clock by the calibration's ``time_offset_imu_s`` (the sample stamped t was
        measured at t - d); None when the log has no IMU."""
        if not flight.has_imu:
            return None
        d = flight.calib.time_offset_imu_s
        return cls(flight.imu.t - d if d else flight.imu.t, flight.imu.gyro, flight.imu.accel, gap_s)

    def between(self, t0: float, t1: float):
        """Samples covering [t0, t1) -> ``(ImuSamples | None, info)``.

        The first sample is the one holding at t0 (the last one stamped at or before t0), re-stamped
        t0; when the stream starts after t0, its first sample is held back to t0 (``info['held_back_s']``).
        None when t1 <= t0 or the stream has no sample before t1.
        """
        info = {"n": 0, "gap": False, "max_hold_s": 0.0, "nan_skipped": 0}
        if not t1 > t0 or len(self.t) == 0:
            info["reason"] = "empty interval" if not t1 > t0 else "no IMU samples"
            return None, info
        i0 = int(np.searchsorted(self.t, t0, side="right")) - 1     # holding at t0
        i1 = int(np.searchsorted(self.t, t1, side="left"))          # first at or after t1
        if i1 <= 0:
            info["reason"] = "no IMU sample before the end of the interval"
            return None, info
        if i0 < 0:
            info["held_back_s"] = float(self.t[0] - t0)
            i0 = 0
        ts = self.t[i0:i1].copy()
        # a gap shows as a long hold measured from the sample's own stamp: the sample holding at
        # t0 may be much older than t0
        hold = t1 - float(ts[-1])
        if len(ts) > 1:
            hold = max(hold, float((ts[1:] - ts[:-1]).max()))
        ts[0] = t0
        info["n"] = int(len(ts))
        info["max_hold_s"] = hold
        info["gap"] = bool(info["max_hold_s"] > self.gap_s or info.get("held_back_s", 0.0) > self.gap_s)
        if len(self._bad_t):
            info["nan_skipped"] = int(np.searchsorted(self._bad_t, t1, "left") - np.searchsorted(self._bad_t, t0, "left"))
        return ImuSamples(float(t0), float(t1), ts, self.gyro[i0:i1], self.accel[i0:i1]), info
