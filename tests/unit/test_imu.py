"""IMU samples between camera frames (frontends.imu): zero-order hold, gaps, bad samples."""
import dataclasses

import numpy as np
import pytest

from frontends.core.calib import Calibration
from frontends.core.flight import Flight, ImuData, Tags
from frontends.imu import ImuStream


def packet_stream(n=50, seed=0, rate=50.0):
    rng = np.random.default_rng(seed)
    t = 0.02 + np.cumsum(np.r_[0.0, rng.uniform(0.8, 1.2, n - 1) / rate])
    return t, rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) + [0, 0, 9.81]


def test_one_sample_per_packet_is_held_over_the_frame_interval():
    t, g, a = packet_stream()
    imu = ImuStream(t, g, a)
    for k in range(1, len(t)):
        s, info = imu.between(t[k - 1], t[k])
        assert s.t0 == t[k - 1] and s.t1 == t[k]
        np.testing.assert_array_equal(s.t, [t[k - 1]])
        np.testing.assert_array_equal(s.gyro, g[k - 1:k])      # packet k-1 holds over [t_{k-1}, t_k)
        np.testing.assert_array_equal(s.accel, a[k - 1:k])
        np.testing.assert_allclose(s.dt, [t[k] - t[k - 1]])
        assert not info["gap"] and info["n"] == 1
    # the held samples integrate the stream exactly: sum of dt = span
    total = sum(imu.between(t[k - 1], t[k])[0].dt.sum() for k in range(1, len(t)))
    assert total == pytest.approx(t[-1] - t[0], abs=1e-12)


def test_faster_stream_window_starts_with_the_sample_holding_at_t0():
    t = np.arange(0, 1, 0.005)                       # 200 Hz
    g = np.column_stack([t, 2 * t, 3 * t])
    imu = ImuStream(t, g, g)
    s, info = imu.between(0.0123, 0.0321)
    np.testing.assert_allclose(s.t, [0.0123, 0.015, 0.02, 0.025, 0.03])
    np.testing.assert_allclose(s.gyro[:, 0], [0.010, 0.015, 0.02, 0.025, 0.03])
    assert s.dt.sum() == pytest.approx(0.0321 - 0.0123)
    assert info["n"] == 5


def test_gap_is_flagged_but_samples_still_come():
    t, g, a = packet_stream(100)
    keep = (t < 0.8) | (t > 1.8)                     # a 1 s IMU gap
    imu = ImuStream(t[keep], g[keep], a[keep])
    k = np.flatnonzero(t > 1.8)[0]
    s, info = imu.between(t[k - 1], t[k])            # the frame interval inside the gap
    assert s is not None and info["gap"] and info["max_hold_s"] > 0.5
    s, info = imu.between(t[5], t[6])
    assert not info["gap"]
    assert imu.gap_s == pytest.approx(max(5 * np.median(np.diff(t[keep])), 0.1))


def test_nan_samples_are_skipped_and_the_previous_one_holds():
    t, g, a = packet_stream(20)
    g[7] = np.nan
    a[12, 1] = np.inf
    imu = ImuStream(t, g, a)
    assert len(imu) == 18
    s, info = imu.between(t[7], t[8])
    np.testing.assert_array_equal(s.gyro, g[6:7])    # sample 6 keeps holding
    assert info["nan_skipped"] == 1
    s, info = imu.between(t[5], t[9])
    np.testing.assert_array_equal(s.t, [t[5], t[6], t[8]])
    assert info["nan_skipped"] == 1 and np.all(np.isfinite(s.gyro)) and np.all(np.isfinite(s.accel))


def test_stream_starting_late_unsorted_duplicates_and_empty():
    t, g, a = packet_stream(30)
    imu = ImuStream(t[5:], g[5:], a[5:])
    s, info = imu.between(t[0], t[7])
    assert s.t[0] == t[0] and info["held_back_s"] == pytest.approx(t[5] - t[0])
    np.testing.assert_array_equal(s.gyro[0], g[5])
    assert imu.between(t[0], t[3])[0] is None        # nothing before the end of the interval
    assert imu.between(t[3], t[3])[0] is None        # empty interval
    perm = np.random.default_rng(1).permutation(30)
    tt = np.r_[t[perm], t[4]]
    gg = np.r_[g[perm], g[4:5] + 1.0]                # a later duplicate of packet 4's stamp
    imu2 = ImuStream(tt, gg, np.r_[a[perm], a[4:5]])
    np.testing.assert_array_equal(imu2.t, t)
    np.testing.assert_array_equal(imu2.between(t[4], t[5])[0].gyro, g[4:5] + 1.0)
    with pytest.raises(ValueError):
        ImuStream(t, g[:-1], a)
    empty = ImuStream(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))
    assert empty.between(0.0, 1.0)[0] is None


def test_from_flight():
    """A log's samples are values at their stamps: each holds over the half-intervals around its
    stamp, so the window [t_2, t_3) gets the second half of sample 2's hold and the first half of
    sample 3's."""
    t, g, a = packet_stream(10)
    fl = Flight("x", t, [Tags.empty()] * 10, imu=ImuData(t, g, a))
    imu = ImuStream.from_flight(fl)
    s, info = imu.between(t[2], t[3])
    np.testing.assert_allclose(s.t, [t[2], 0.5 * (t[2] + t[3])])
    np.testing.assert_array_equal(s.accel, a[2:4])
    assert not info["gap"] and info["max_hold_s"] == pytest.approx(t[3] - t[2])
    assert ImuStream.from_flight(Flight("y", t, [Tags.empty()] * 10)) is None
    # a known IMU time offset d: the sample stamped t was measured at t - d, so on the camera's
    # clock it stands at t - d: the window [t_2, t_3) is led by sample 2 and, from the midpoint of
    # samples 2 and 3 moved by -d, held by sample 3
    d = 0.25 * (t[3] - t[2])
    late = Flight("z", t, [Tags.empty()] * 10, imu=ImuData(t, g, a),
                  calib=dataclasses.replace(Calibration.default(), time_offset_imu_s=d))
    s, _ = ImuStream.from_flight(late).between(t[2], t[3])
    np.testing.assert_allclose(s.t, [t[2], 0.5 * (t[2] + t[3]) - d])
    np.testing.assert_array_equal(s.gyro, g[2:4])
    # shift_s adds to the calibration's offset (the start-up's re-cut)
    s2, _ = ImuStream.from_flight(fl, shift_s=d).between(t[2], t[3])
    np.testing.assert_allclose(s2.t, s.t)


def test_instants_integrate_a_ramp_without_lag():
    """Instantaneous samples of a ramp held around their stamps integrate it without lag: exactly
    over a window whose ends are midpoints of samples (the midpoint rule), and over any other to
    within its two partial holds' end effects, at most 2 (dt / 2)^2 / (t1 - t0) as a lag; held
    from their stamps on, they lag by half a sample period (the bias the offset estimators found
    before: time_offset_imu_s = dt / 2 on flights with a true offset of 0)."""
    dt = 0.005                                                   # 200 Hz
    t = 0.003 + np.arange(400) * dt
    slope = np.array([2.0, -1.0, 0.5])
    w = t[:, None] * slope
    centred, forward = ImuStream(t, w, w, instants=True), ImuStream(t, w, w)

    def lag(stream, t0, t1):
        s, _ = stream.between(t0, t1)
        exact = 0.5 * (t1 ** 2 - t0 ** 2) * slope
        return (exact - s.dt @ s.gyro) / (slope * (t1 - t0))

    np.testing.assert_allclose(lag(centred, t[20] + 0.5 * dt, t[24] + 0.5 * dt), 0.0, atol=1e-12)
    for t0, t1 in ((0.1, 0.12), (0.2013, 0.2391), (1.0, 1.5)):
        end = 2 * (0.5 * dt) ** 2 / (t1 - t0) + 1e-12
        assert np.all(np.abs(lag(centred, t0, t1)) <= end)
        assert np.all(np.abs(lag(forward, t0, t1) - 0.5 * dt) <= end)


def test_instants_gap_is_flagged_across_its_two_halves():
    """With instants the two samples either side of a gap each hold over half of it: a frame
    anywhere in the gap is flagged with the gap's whole length; one away from it is not."""
    t, g, a = packet_stream(100)
    keep = (t < 0.8) | (t > 1.8)                                # a 1 s IMU gap
    imu = ImuStream(t[keep], g[keep], a[keep], instants=True)
    tk = t[keep]
    G = tk[np.flatnonzero(tk > 1.8)[0]] - tk[np.flatnonzero(tk < 0.8)[-1]]
    for k in (np.flatnonzero(t > 0.8)[0], np.flatnonzero(t > 1.3)[0], np.flatnonzero(t > 1.8)[0]):
        s, info = imu.between(t[k - 1], t[k])
        assert s is not None and info["gap"] and info["max_hold_s"] == pytest.approx(G)
    s, info = imu.between(t[5], t[6])
    assert not info["gap"]
    s, info = imu.between(t[-1], t[-1] + 1.0)                   # beyond the last sample
    assert info["gap"] and info["max_hold_s"] == pytest.approx(1.0)
