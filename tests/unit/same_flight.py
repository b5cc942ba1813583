"""One comparison of two flights packet by packet, for the round-trip tests of the readers, the
writers and the properties (imported as ``tests.unit.same_flight``; not a test module)."""
import numpy as np


def assert_same_packets(a, b, *, accel_rtol: float = 0.0, images: bool = True) -> None:
    """Stamps, tags (ids, corners), rpy, the IMU stream (the accelerometer to ``accel_rtol``: a
    log in g rounds it), the images when ``images``, and the skipped packets, all equal."""
    np.testing.assert_array_equal(a.t, b.t)
    assert len(a.tags) == len(b.tags)
    for x, y in zip(a.tags, b.tags):
        np.testing.assert_array_equal(x.ids, y.ids)
        np.testing.assert_array_equal(x.corners_px.reshape(-1, 5, 2), y.corners_px.reshape(-1, 5, 2))
    assert (a.rpy is None) == (b.rpy is None) and (a.imu is None) == (b.imu is None)
    if a.rpy is not None:
        np.testing.assert_array_equal(a.rpy, b.rpy)
    if a.imu is not None:
        np.testing.assert_array_equal(a.imu.t, b.imu.t)
        np.testing.assert_array_equal(a.imu.gyro, b.imu.gyro)
        # subnormals: the g round trip
        np.testing.assert_allclose(b.imu.accel, a.imu.accel, rtol=accel_rtol, atol=1e-300 if accel_rtol else 0)
    if images:
        assert (a.images is None) == (b.images is None) and a.has_images == b.has_images
        for x, y in zip(a.images or (), b.images or ()):
            assert (x is None) == (y is None)
            if x is not None:
                np.testing.assert_array_equal(x, y)
    assert a.skipped == b.skipped


def assert_identical(a, b, where: str = "flight") -> None:
    """Everything of two flights (or any of their parts) the same: every dataclass field, list,
    dict and array -- arrays in dtype, shape and value (NaN equal to NaN), C-ordered where the
    first is."""
    import dataclasses
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        assert type(a) is type(b), where
        for f in dataclasses.fields(a):
            assert_identical(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, where
        assert not a.flags.c_contiguous or b.flags.c_contiguous, where
        np.testing.assert_array_equal(a, b, err_msg=where)
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_identical(x, y, f"{where}[{i}]")
    elif isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), where
        for k in a:
            assert_identical(a[k], b[k], f"{where}[{k!r}]")
    else:
        assert type(a) is type(b) and (a == b or (a != a and b != b)), f"{where}: {a!r} != {b!r}"
