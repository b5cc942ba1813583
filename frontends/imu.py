"""IMU samples between camera frames, ready for preintegration (smoother) and propagation (EKF).

Two kinds of stream, one zero-order hold each sample keeps until the next one's hold begins:

- a log's IMU (``ImuStream.from_flight``, ``instants=True``): the sample stamped t is the rate
  and specific force *at* t (DESIGN.md: measured at t - d; the simulators write the truth at the
  stamp), so it holds over the half-intervals around its stamp, from the midpoint with its
  predecessor to the midpoint with its successor (the midpoint rule: no lag, O(dt^2) per
  sample). The course logs' one sample per packet stamped t_k then holds over
  [(t_{k-1} + t_k) / 2, (t_k + t_{k+1}) / 2), and frame k ([t_{k-1}, t_k)) gets the second half of
  packet k-1's and the first half of packet k's. A hold from the stamp to the next sample instead
  (the convention before) puts an instantaneous sample half a period late: the offset
  estimators found exactly that, time_offset_imu_s = dt / 2 on noiseless flights whose true
  offset is 0 (10 ms with one sample a 50 Hz packet, 2.5 ms at 200 Hz);
- held samples (``instants=False``, the constructor's default: the frames' own ``ImuSamples``
  cut anew, ``calibration.startup.recut_stream``): the sample stamped t holds over [t, t_next).

Frame k gets the samples whose hold begins in [t0, t1), led by the one holding at t0.

Bad samples: rows with a non-finite value are dropped when the stream is built and the samples
around them hold over their time (held samples: the previous one keeps holding; counted per
window in ``info['nan_skipped']``). Gaps: a hold longer than ``gap_s`` still produces samples (the estimators integrate across it) but is flagged in the info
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
    least 0.1 s; a 50 Hz log's normal jitter reaches 52 ms); with instants, the gap is the time
    between two samples either side of it (each holds over half of it).
    instants: the samples are values at their stamps (a log's IMU), held around them; else held
    samples, each from its stamp on (see the module docstring).
    """

    def __init__(self, t, gyro, accel, gap_s: float | None = None, instants: bool = False):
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
        self.instants = bool(instants)
        # where each sample's hold begins: its stamp, or the midpoint with its predecessor
        self._start = self.t
        if instants and len(self.t) > 1:
            mid = 0.5 * (self.t[1:] + self.t[:-1])
            self._start = np.r_[self.t[0] - (mid[0] - self.t[0]), mid]

    def __len__(self) -> int:
        return int(self.t.size)

    @classmethod
    def from_flight(cls, flight, gap_s: float | None = None, shift_s: float = 0.0) -> "ImuStream | None":
        """The flight's IMU stream (``Flight.imu``, at its own rate: instantaneous samples), its
        stamps moved onto the camera's clock by the calibration's ``time_offset_imu_s`` plus
        ``shift_s`` (the sample stamped t was measured at t - d); None when the log has no IMU."""
        if not flight.has_imu:
            return None
        d = flight.calib.time_offset_imu_s + shift_s
        return cls(flight.imu.t - d if d else flight.imu.t, flight.imu.gyro, flight.imu.accel, gap_s, instants=True)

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
        start = self._start
        i0 = int(np.searchsorted(start, t0, side="right")) - 1     # holding at t0
        i1 = int(np.searchsorted(start, t1, side="left"))          # first whose hold begins at or after t1
        if i1 <= 0:
            info["reason"] = "no IMU sample before the end of the interval"
            return None, info
        if i0 < 0:
            info["held_back_s"] = float(self.t[0] - t0)
            i0 = 0
        ts = start[i0:i1].copy()
        hold = self._hold(t0, t1, ts)
        ts[0] = t0
        info["n"] = int(len(ts))
        info["max_hold_s"] = hold
        info["gap"] = bool(info["max_hold_s"] > self.gap_s or info.get("held_back_s", 0.0) > self.gap_s)
        if len(self._bad_t):
            info["nan_skipped"] = int(np.searchsorted(self._bad_t, t1, "left") - np.searchsorted(self._bad_t, t0, "left"))
        return ImuSamples(float(t0), float(t1), ts, self.gyro[i0:i1], self.accel[i0:i1]), info

    def _hold(self, t0: float, t1: float, ts) -> float:
        """The longest time [t0, t1) is bridged by holding a sample. Held samples: the holds
        themselves, measured from each sample's own stamp (the one holding at t0 may be much
        older than t0; ts: the stamps of the window's samples). Instants: the longest time
        between two consecutive samples whose span meets [t0, t1) (each of the two holds over
        half of it), and beyond the last sample the time from it to t1."""
        if not self.instants:
            hold = t1 - float(ts[-1])
            return max(hold, float((ts[1:] - ts[:-1]).max())) if len(ts) > 1 else hold
        t = self.t
        lo = max(int(np.searchsorted(t, t0, side="right")) - 1, 0)
        hi = int(np.searchsorted(t, t1, side="left"))
        hold = t1 - float(t[-1]) if hi == len(t) else 0.0
        span = t[lo:min(hi, len(t) - 1) + 1]
        return max(hold, float((span[1:] - span[:-1]).max())) if len(span) > 1 else hold
