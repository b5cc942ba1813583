"""The Flight container: the packets of one log, its optional ground truth and its calibration.

Readers (``frontends.logs``) build it; the synthetic generator (``frontends.sim.simulate``) writes
logs that read back into it. Arrays are per packet, index k = camera frame index.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from frontends.core.calib import Calibration


@dataclass(frozen=True, eq=False)
class Tags:
    """Tag detections of one packet: ids (n,) int, corners_px (n, 5, 2) in the order p0..p4."""

    ids: np.ndarray
    corners_px: np.ndarray

    @staticmethod
    def empty() -> "Tags":
        return Tags(np.zeros(0, dtype=int), np.zeros((0, 5, 2)))

    def __len__(self) -> int:
        return int(self.ids.size)


@dataclass(frozen=True, eq=False)
class Truth:
    """Ground truth (Vicon): body pose in the world, world velocity, optional body angular rate.

    t: (M,) s. p_world_body: (M, 3) m. R_world_body: (M, 3, 3). v_world: (M, 3) m/s or None.
    omega: (M, 3) rad/s or None (as the log gives it: Vicon's wx wy wz).
    """

    t: np.ndarray
    p_world_body: np.ndarray
    R_world_body: np.ndarray
    v_world: np.ndarray | None = None
    omega: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.t.size)

    def at(self, t) -> "Truth":
        """Interpolate at times t (linear in position/velocity, slerp in rotation). Times outside
        the truth's span get NaN (never extrapolated)."""
        t = np.asarray(t, dtype=float).ravel()
        inside = (t >= self.t[0]) & (t <= self.t[-1])
        tc = np.clip(t, self.t[0], self.t[-1])

        def lin(a):
            if a is None:
                return None
            out = np.column_stack([np.interp(tc, self.t, a[:, i]) for i in range(a.shape[1])])
            out[~inside] = np.nan
            return out

        if len(self.t) == 1:
            R = np.repeat(self.R_world_body[:1], len(t), axis=0)
        else:
            R = Slerp(self.t, Rotation.from_matrix(self.R_world_body))(tc).as_matrix()
        R[~inside] = np.nan
        return Truth(t, lin(self.p_world_body), R, lin(self.v_world), lin(self.omega))


@dataclass(frozen=True, eq=False)
class ImuData:
    """An IMU stream at its own rate (the course logs: one sample per packet, at the packet times;
    EuRoC folders and bags: hundreds of Hz beside a 20-50 Hz camera).

    t: (M,) s, strictly increasing, on the log's clock (the IMU's own stamps: a time offset to the
    camera is ``Calibration.time_offset_imu_s``). gyro: (M, 3) rad/s, body. accel: (M, 3) specific
    force, m/s², body (converted from g by the reader where needed).
    """

    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray

    def __post_init__(self):
        t = np.asarray(self.t, float).ravel()
        g = np.asarray(self.gyro, float).reshape(-1, 3)
        a = np.asarray(self.accel, float).reshape(-1, 3)
        if not len(t) == len(g) == len(a):
            raise ValueError(f"ImuData: t, gyro, accel lengths differ ({len(t)}, {len(g)}, {len(a)})")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "gyro", g)
        object.__setattr__(self, "accel", a)

    def __len__(self) -> int:
        return int(self.t.size)

    @property
    def rate_hz(self) -> float:
        return float((len(self) - 1) / (self.t[-1] - self.t[0])) if len(self) > 1 and self.t[-1] > self.t[0] else 0.0

    def slice_time(self, t0: float, t1: float) -> "ImuData":
        """Samples with t0 <= t <= t1, led by the one holding at t0 (zero-order hold)."""
        i0 = max(int(np.searchsorted(self.t, t0, side="right")) - 1, 0)
        i1 = int(np.searchsorted(self.t, t1, side="right"))
        return ImuData(self.t[i0:i1], self.gyro[i0:i1], self.accel[i0:i1])


@dataclass(frozen=True, eq=False)
class VisionEstimates:
    """Per-packet vision results handed out with a log (course Project 2 files).

    T_world_body: (N, 4, 4). v_cam, omega_cam: (N, 3), the camera frame's velocity w.r.t. the
    world expressed in the camera frame (m/s, rad/s).
    """

    T_world_body: np.ndarray
    v_cam: np.ndarray
    omega_cam: np.ndarray


@dataclass(eq=False)
class Flight:
    """One flight log.

    t: (N,) packet (camera frame) times (s), strictly increasing after reading.
    tags: list of N ``Tags``. images: list of N uint8 (H, W) arrays or None, or None for the log.
    imu: the IMU stream at its own rate (``ImuData``), or None. rpy: (N, 3) on-board attitude per
    packet, or None.
    vision: per-packet vision estimates (measurement-level flights) or None.
    skipped: (packet index in the file, reason) for every packet the reader dropped.
    meta: provenance and extras (JSON-able values, numpy arrays, lists of arrays); the keys named
    in meta['packet_arrays'] hold one entry per packet and are subset with the packets.
    """

    name: str
    t: np.ndarray
    tags: list
    calib: Calibration = field(default_factory=Calibration)
    images: list | None = None
    imu: ImuData | None = None
    rpy: np.ndarray | None = None
    truth: Truth | None = None
    vision: VisionEstimates | None = None
    skipped: list = field(default_factory=list)
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t.size)

    @property
    def has_imu(self) -> bool:
        return self.imu is not None and len(self.imu) > 0

    @property
    def has_images(self) -> bool:
        return self.images is not None and any(im is not None for im in self.images)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self) > 1 else 0.0

    @property
    def n_tags(self) -> np.ndarray:
        return np.array([len(g) for g in self.tags], dtype=int)

    def truth_at_packets(self) -> Truth | None:
        return None if self.truth is None else self.truth.at(self.t)

    def slice_time(self, t0: float = -np.inf, t1: float = np.inf) -> "Flight":
        """Packets with t0 <= t <= t1, the IMU over the same span (truth kept whole)."""
        idx = np.flatnonzero((self.t >= t0) & (self.t <= t1))
        out = self.subset(idx)
        if out.imu is not None:
            out.imu = out.imu.slice_time(t0, t1)
        return out

    def subset(self, idx) -> "Flight":
        """The packets ``idx`` (the IMU stream, at its own rate, is kept whole)."""
        idx = np.asarray(idx, dtype=int)
        take = lambda a: None if a is None else a[idx]
        vision = None
        if self.vision is not None:
            vision = VisionEstimates(self.vision.T_world_body[idx], self.vision.v_cam[idx], self.vision.omega_cam[idx])
        # per-packet meta entries (listed in meta['packet_arrays']) follow the packets
        meta = dict(self.meta)
        for k in meta.get("packet_arrays", ()):
            v = meta.get(k)
            if v is not None:
                meta[k] = v[idx] if isinstance(v, np.ndarray) else [v[i] for i in idx]
        return replace(
            self,
            t=self.t[idx],
            tags=[self.tags[i] for i in idx],
            images=None if self.images is None else self.images.take(idx) if hasattr(self.images, "take")
            else [self.images[i] for i in idx],         # (images read when needed: take, not load)
            rpy=take(self.rpy),
            vision=vision, skipped=list(self.skipped), meta=meta,
        )

    def longest_gap_without_tags(self) -> float:
        """Longest time span (s) between two packets with tags (or the flight's ends)."""
        if len(self) == 0:
            return 0.0
        has = self.n_tags > 0 if self.vision is None else np.ones(len(self), bool)
        ts = np.concatenate([[self.t[0]], self.t[has], [self.t[-1]]])
        return float(np.max(np.diff(ts))) if ts.size > 1 else 0.0

    def summary(self) -> dict:
        """The flight summary: duration, rate, frames with tags, gaps, skipped packets and why."""
        n = len(self)
        dt = np.diff(self.t) if n > 1 else np.zeros(0)
        reasons = Counter(r for _, r in self.skipped)
        return {
            "name": self.name,
            "format": self.meta.get("format", "?"),
            "packets": n,
            "duration_s": round(self.duration, 3),
            "rate_hz": round((n - 1) / self.duration, 2) if self.duration > 0 else 0.0,
            "dt_min_ms": round(1e3 * float(dt.min()), 2) if dt.size else 0.0,
            "dt_max_ms": round(1e3 * float(dt.max()), 2) if dt.size else 0.0,
            "frames_with_tags": int(np.sum(self.n_tags > 0)) if self.vision is None else n,
            "frames_with_vision_pose": (int(np.sum(np.isfinite(self.vision.T_world_body).all(axis=(1, 2))))
                                        if self.vision is not None else 0),
            "tags_per_frame_mean": round(float(self.n_tags.mean()), 2) if n and self.vision is None else 0.0,
            "longest_gap_without_tags_s": round(self.longest_gap_without_tags(), 3),
            "has_images": self.has_images,
            "has_imu": self.has_imu,
            "imu_rate_hz": round(self.imu.rate_hz, 1) if self.has_imu else 0.0,
            "has_truth": self.truth is not None,
            "measurement_level": self.vision is not None,
            "skipped_packets": len(self.skipped),
            "skipped_reasons": dict(reasons),
            # what the reader dropped inside packets that it kept, and from the truth
            "tags_dropped": {k: n for k, n in (("id not on the mat", len(self.meta.get("dropped_tags", ()))),
                                               ("corners outside the image", len(self.meta.get("tags_outside_image", ()))))
                             if n},
            "truth_samples_dropped": int(self.meta.get("truth_samples_dropped", 0)),
        }

    def summary_text(self) -> str:
        s = self.summary()
        imu = f"{s['imu_rate_hz']:.0f} Hz" if s["has_imu"] else "no"
        if s["measurement_level"]:      # a vision-estimate log: poses and twists, no tag detections
            seen = (f"  frames with a vision pose {s['frames_with_vision_pose']}/{s['packets']} (the log's own "
                    f"estimates, no tag detections), longest gap without one {s['longest_gap_without_tags_s']:.2f} s")
        else:
            seen = (f"  frames with tags {s['frames_with_tags']}/{s['packets']} ({s['tags_per_frame_mean']:.1f} "
                    f"tags/frame), longest gap without tags {s['longest_gap_without_tags_s']:.2f} s")
        lines = [
            f"flight {s['name']} ({s['format']}): {s['packets']} packets over {s['duration_s']:.2f} s "
            f"({s['rate_hz']:.1f} Hz, gaps {s['dt_min_ms']:.0f}-{s['dt_max_ms']:.0f} ms)",
            seen,
            f"  images {'yes' if s['has_images'] else 'no'}, IMU {imu}, "
            f"truth {'yes' if s['has_truth'] else 'no'}",
        ]
        if s["skipped_packets"]:
            why = ", ".join(f"{r}: {c}" for r, c in sorted(s["skipped_reasons"].items()))
            lines.append(f"  skipped {s['skipped_packets']} packets ({why})")
        if s["tags_dropped"]:
            why = ", ".join(f"{r}: {c}" for r, c in sorted(s["tags_dropped"].items()))
            lines.append(f"  dropped {sum(s['tags_dropped'].values())} tag detections ({why})")
        if s["truth_samples_dropped"]:
            lines.append(f"  dropped {s['truth_samples_dropped']} truth samples (non-finite or repeated time stamps)")
        return "\n".join(lines)
