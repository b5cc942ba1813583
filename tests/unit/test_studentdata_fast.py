"""The course reader's fast path (frontends/logs/studentdata.py ``_packets_fast``: every packet's
fields at once) reads every log into the same Flight as the packet-by-packet reader -- every
array, list and meta entry -- on logs with the quirks of DATA.md, takes the fast path on the
common ones, and leaves broken logs to the packet-by-packet reader, which names the packet."""
import numpy as np
import pytest
import scipy.io

from frontends.core.errors import FlightError
from frontends.logs import read_flight, studentdata
from frontends.sim.simulate import SimOptions, simulate
from frontends.sim.studentdata import studentdata_dict
from frontends.sim.trajectory import figure_eight, hover
from tests.unit.same_flight import assert_identical


@pytest.fixture(scope="module")
def base():
    return simulate(figure_eight(duration=2.0), opts=SimOptions(images=False, seed=31))


@pytest.fixture(scope="module")
def with_images():
    return simulate(hover(duration=0.4), opts=SimOptions(images=True, seed=32))


def _set(d, k, field, value):
    d["data"][field][0, k] = value


def _read_both(path, monkeypatch):
    """(fast flight or error, packet-by-packet flight or error, whether the fast path answered)."""
    answered = []
    real = studentdata._packets_fast

    def spy(*a):
        out = real(*a)
        answered.append(out is not None)
        return out

    def read():
        try:
            return read_flight(path)
        except FlightError as e:
            return str(e)
    with monkeypatch.context() as m:
        m.setattr(studentdata, "_packets_fast", spy)
        fast = read()
    with monkeypatch.context() as m:
        m.setattr(studentdata, "_packets_fast", lambda *a: None)
        slow = read()
    return fast, slow, bool(answered and answered[0])


def _quirks(base, with_images):
    """name -> (course-log variables, whether the fast path should take it)."""
    out = {}
    out["plain"] = (studentdata_dict(base), True)
    out["acc in g, drpy"] = (studentdata_dict(base, acc_in_g=True, gyro_field="drpy"), True)
    d = studentdata_dict(base)
    for k in (0, 5, 6):
        _set(d, k, "is_ready", np.bool_(False))
    _set(d, 6, "acc", np.full((3, 1), np.nan))           # a not-ready packet is not validated
    _set(d, 7, "id", np.zeros((0, 0)))
    for f in studentdata.TAG_FIELDS:
        _set(d, 7, f, np.zeros((0, 0)))
    one = base.tags[8]
    _set(d, 8, "id", one.ids[:1].astype(float).reshape(1, 1))
    for j, f in enumerate(studentdata.TAG_FIELDS):
        _set(d, 8, f, one.corners_px[:1, j, :].T.copy())  # one tag: 2x1, squeezed to a 2-vector
    ids = base.tags[4].ids.astype(float).copy()
    ids[0], ids[-1] = 108, -3                             # off the mat
    _set(d, 4, "id", ids.reshape(1, -1))
    p0 = d["data"]["p0"][0, 9].copy()
    p0[0, 0] = 1e4                                        # outside the image
    _set(d, 9, "p0", p0)
    out["not ready, empty, one tag, off the mat, outside the image"] = (d, True)
    d = studentdata_dict(base)
    order = np.arange(d["data"].shape[1])
    order[[3, 4]] = order[[4, 3]]
    d["data"] = np.concatenate([d["data"][:, order][:, :8], d["data"][:, 7:8], d["data"][:, order][:, 8:]], axis=1)
    out["unsorted, duplicate"] = (d, True)
    d = studentdata_dict(base)
    _set(d, 2, "t", np.float32(d["data"]["t"][0, 2]))     # one field of another type
    _set(d, 3, "omg", np.array([[1], [0], [0]], np.int16))
    out["mixed types"] = (d, False)
    d = studentdata_dict(with_images)
    fl = with_images
    _set(d, 0, "img", np.repeat(fl.images[0][:, :, None], 3, axis=2))
    _set(d, 1, "img", fl.images[1] / 255.0)
    _set(d, 2, "img", np.zeros((0, 0)))
    out["rgb, float and missing images"] = (d, True)
    out["images"] = (studentdata_dict(fl), True)
    return out


def test_every_quirk_gives_the_same_flight(base, with_images, tmp_path, monkeypatch):
    for name, (d, fast_expected) in _quirks(base, with_images).items():
        p = tmp_path / "log.mat"
        scipy.io.savemat(p, d)
        fast, slow, answered = _read_both(p, monkeypatch)
        assert not isinstance(slow, str), (name, slow)
        assert_identical(fast, slow, name)
        assert answered == fast_expected, name


@pytest.mark.parametrize("k,field,value", [
    (5, "acc", np.array([[0.1], [np.nan], [9.8]])),
    (7, "omg", np.array([[900.0], [0], [0]])),
    (3, "omg", np.zeros((2, 1))),
    (4, "t", np.nan),
    (2, "t", np.array([[1.0, 2.0]])),
    (2, "t", "noon"),
    (3, "is_ready", np.nan),
    (6, "p1", np.zeros((3, 2))),
    (8, "p2", "bad"),
    (9, "id", np.array([[1.5, 2]])),
    (10, "p3", np.full((2, 1), np.inf)),
    (10, "rpy", np.array([[np.nan], [0], [0]])),
])
def test_broken_packets_are_named_as_before(base, tmp_path, monkeypatch, k, field, value):
    d = studentdata_dict(base)
    _set(d, k, field, value)
    p = tmp_path / "broken.mat"
    scipy.io.savemat(p, d)
    fast, slow, answered = _read_both(p, monkeypatch)
    assert isinstance(slow, str) and f"packet {k} (data({k + 1}))" in slow
    assert fast == slow and not answered


@pytest.mark.parametrize("img", [np.zeros((100, 100), np.uint8), np.full((240, 376), 300, np.uint16)])
def test_a_broken_image_is_named_as_before(with_images, tmp_path, monkeypatch, img):
    d = studentdata_dict(with_images)
    _set(d, 2, "img", img)
    _set(d, 3, "img", img)
    p = tmp_path / "broken.mat"
    scipy.io.savemat(p, d)
    fast, slow, _ = _read_both(p, monkeypatch)
    assert isinstance(slow, str) and "packet 2 (data(3)): img" in slow
    assert fast == slow


@pytest.mark.parametrize("channels", [3, 4])
def test_images_in_matlab_order_convert_as_numpy_would(channels):
    """scipy gives MATLAB's column order; the reader's OpenCV transposes give what converting a
    C-ordered copy gives, gray and RGB(A), integer and float."""
    rng = np.random.default_rng(channels)
    cam = studentdata.Camera()
    h, w = cam.height_px, cam.width_px
    rgb = np.asfortranarray(rng.integers(0, 256, (h, w, channels), dtype=np.uint8))
    code = studentdata.cv2.COLOR_RGB2GRAY if channels == 3 else studentdata.cv2.COLOR_RGBA2GRAY
    want = studentdata.cv2.cvtColor(np.ascontiguousarray(rgb), code)
    for img in (rgb, np.asfortranarray(rgb / 255.0)):
        got, mode = studentdata._packet_image(img, cam, "x")
        assert mode == "rgb" and got.flags.c_contiguous and got.dtype == np.uint8
        np.testing.assert_array_equal(got, want)
    gray = np.asfortranarray(rng.integers(0, 256, (h, w), dtype=np.uint8))
    got, mode = studentdata._packet_image(gray, cam, "x")
    assert mode == "gray" and got.flags.c_contiguous
    np.testing.assert_array_equal(got, gray)
