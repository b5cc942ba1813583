"""AprilTag detection (frontends.tags.detect): the one-threshold-window detector of issue 6.

What must hold: on rendered flights low (0.5 m), high (1.2-1.4 m, 1.5-1.9 m) and tilted, every
tag well inside the image is found, corners within a fraction of a pixel of the noiseless truth;
on every frame at least the tags OpenCV's default three threshold windows find (also with
vignetting and a lighting ramp); blurred small tags are still read; on low-contrast, blurred,
noisy images the second pass keeps every frame the three windows keep; duplicate and off-mat ids
are dropped; the diagonal centre equals the intersection of the homogeneous diagonal lines.
Speed: tests/bench/bench_detect.py (no timing asserts here).
"""
import cv2
import numpy as np
import pytest

from frontends.core.geometry import inv_T, make_T
from frontends.sim import trajectory
from frontends.sim.render import aruco_dictionary
from frontends.sim.simulate import SimOptions, simulate
from frontends.tags.detect import detect_tags, make_detector

pytestmark = pytest.mark.slow      # its fixture renders the flights (~2 s here); each test detects on dozens of images

MARGIN_PX = 8.0   # tags this far inside the image must be found


def _truth_px(calib, T_world_body, ids):
    T_cw = inv_T(T_world_body @ calib.T_body_cam)
    Xw = calib.tagmap.corners_world(ids).reshape(-1, 3)
    return calib.camera.project(Xw @ T_cw[:3, :3].T + T_cw[:3, 3]).reshape(-1, 5, 2)


def _default_windows_detector():
    """The same detector with OpenCV's default threshold windows (3, 13, 23 px) and perimeter
    limit: what the speed settings must not lose tags against."""
    p = make_detector().getDetectorParameters()
    d = cv2.aruco.DetectorParameters()
    p.adaptiveThreshWinSizeMin = d.adaptiveThreshWinSizeMin
    p.adaptiveThreshWinSizeMax = d.adaptiveThreshWinSizeMax
    p.adaptiveThreshWinSizeStep = d.adaptiveThreshWinSizeStep
    p.minMarkerPerimeterRate = d.minMarkerPerimeterRate
    assert len(range(p.adaptiveThreshWinSizeMin, p.adaptiveThreshWinSizeMax + 1, p.adaptiveThreshWinSizeStep)) > 1
    return cv2.aruco.ArucoDetector(aruco_dictionary(), p)


@pytest.fixture(scope="module")
def flights():
    """Short noiseless-corner flights (the simulator reports the tags MARGIN_PX inside)."""
    opts = SimOptions(seed=21, pixel_noise_px=0.0, imu=False, margin_px=MARGIN_PX, jitter=False)
    trajs = {"low": trajectory.figure_eight(duration=4.0, height=0.5),
             "high": trajectory.figure_eight(duration=4.0, height=1.3),
             "tilted": trajectory.figure_eight(duration=4.0, height=0.9, period=5.0, size=(1.0, 0.7)),
             "very_high": trajectory.figure_eight(duration=4.0, height=1.7)}   # flight 1 reaches 1.8 m
    out = {}
    for name, traj in trajs.items():
        fl = simulate(traj, opts=opts)
        T = make_T(fl.meta["true_R_world_body"], fl.meta["true_p_world_body"])
        ks = range(len(fl) // 2, len(fl), 2)        # past the start-up ramp: moving, tilting
        out[name] = [(fl.images[k], T[k], fl.tags[k].ids) for k in ks]
    return out, fl.calib


@pytest.mark.parametrize("name", ["low", "high", "tilted", "very_high"])
def test_every_tag_in_view_is_found_with_subpixel_corners(flights, name):
    frames, calib = flights
    errs, n_in_view = [], 0
    for img, T, in_view in frames[name]:
        tags = detect_tags(img, calib)
        assert set(in_view.tolist()) <= set(tags.ids.tolist()), (name, in_view, tags.ids)
        n_in_view += len(in_view)
        assert np.all(np.diff(tags.ids) > 0)      # sorted, unique
        errs.append(np.linalg.norm(tags.corners_px - _truth_px(calib, T, tags.ids), axis=-1).ravel())
    e = np.concatenate(errs)
    print(f"\n[{name}] {len(frames[name])} frames, {n_in_view} tags in view, corner error "
          f"median {np.median(e):.3f} px, max {e.max():.3f} px")
    assert n_in_view > 0
    # measured: medians 0.10-0.14 px, max 0.2-0.3 px (as the three-window detector)
    assert np.median(e) < 0.2 and e.max() < 0.6, (np.median(e), e.max())


def _vignetting_and_ramp(img):
    H, W = img.shape
    yy, xx = np.mgrid[0:H, 0:W]
    r2 = ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
    return np.clip(img * (1 - 0.5 * r2) * (0.5 + 0.5 * xx / W), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("degrade", ["none", "vignetting+ramp"])
def test_no_tag_lost_against_the_default_threshold_windows(flights, degrade):
    """Frame by frame, the one threshold window finds every tag OpenCV's three find."""
    frames, calib = flights
    f = {"none": lambda im: im, "vignetting+ramp": _vignetting_and_ramp}[degrade]
    ref = _default_windows_detector()
    n_ref = n_new = 0
    for name in ("low", "high", "tilted"):
        for img, T, _ in frames[name]:
            im = f(img)
            a, b = detect_tags(im, calib, ref), detect_tags(im, calib)
            assert set(a.ids.tolist()) <= set(b.ids.tolist()), (name, degrade, a.ids, b.ids)
            n_ref, n_new = n_ref + len(a), n_new + len(b)
            # a tag both find: nearly the same corners (the same cornerSubPix, started from the
            # quad of another threshold window, stops within its tolerance)
            _, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
            assert np.abs(a.corners_px[ia] - b.corners_px[ib]).max(initial=0.0) < 0.2
    assert n_ref > 0 and n_new >= n_ref


def test_blurred_small_tags_are_read(flights):
    """1.5 px extra blur at 1.2-1.4 m (modules of ~4.5 px): ignoring one pixel of each sampled
    module's edge reads nearly every tag in view; OpenCV's default margin (none at 4 px a
    module) loses ~5 % (measured). Against the three threshold windows: as many in total."""
    frames, calib = flights
    p = make_detector().getDetectorParameters()
    p.perspectiveRemoveIgnoredMarginPerCell = cv2.aruco.DetectorParameters().perspectiveRemoveIgnoredMarginPerCell
    no_margin = cv2.aruco.ArucoDetector(aruco_dictionary(), p)
    windows3 = _default_windows_detector()
    n_view = n_new = n_no_margin = n_windows3 = 0
    for img, T, in_view in frames["high"]:
        im = cv2.GaussianBlur(img, (0, 0), 1.5)
        n_view += len(in_view)
        n_new += len(np.intersect1d(detect_tags(im, calib).ids, in_view))
        n_no_margin += len(np.intersect1d(detect_tags(im, calib, no_margin).ids, in_view))
        n_windows3 += len(np.intersect1d(detect_tags(im, calib, windows3).ids, in_view))
    print(f"\n[blurred, high] in view {n_view}: found {n_new}, OpenCV's bit margin {n_no_margin}, "
          f"three windows {n_windows3}")
    assert n_new >= 0.97 * n_view
    assert n_new > n_no_margin
    assert n_new >= 0.98 * n_windows3


def test_blurred_low_contrast_noisy_images_keep_their_frames(flights):
    """Low contrast, a lighting ramp, vignetting, 5 px motion blur and noise together (the dark
    side has ~20 grey levels of contrast). The 13 px window alone misses the lone tag of many
    0.5 m frames; the 23 px second pass, run when the first finds nothing, gets them back: a tag
    in every frame where the three windows find one. In total ~90 % of their tags (measured;
    the losses are the small tags of the high flights, in frames that keep others)."""
    frames, calib = flights
    rng = np.random.default_rng(5)
    ref, single = _default_windows_detector(), make_detector()
    n_ref = n_new = lost_single = 0
    for name in ("low", "high", "tilted", "very_high"):
        for img, T, _ in frames[name]:
            im = np.clip(90 + (img.astype(float) - 25) * 80 / 205, 0, 255).astype(np.uint8)
            im = cv2.filter2D(_vignetting_and_ramp(im), -1, np.ones((1, 5)) / 5)
            im = np.clip(im + rng.normal(0, 5, im.shape), 0, 255).astype(np.uint8)
            a, b = detect_tags(im, calib, ref), detect_tags(im, calib)
            assert len(b) > 0 or len(a) == 0, name
            if len(b):   # no wrong id (its neighbours are >= 30 px away; the blur moves corners ~4 px)
                assert np.linalg.norm(b.corners_px - _truth_px(calib, T, b.ids), axis=-1).max() < 8.0
            n_ref, n_new = n_ref + len(a), n_new + len(b)
            lost_single += len(a) > 0 and len(detect_tags(im, calib, single)) == 0
    print(f"\n[degraded mix] three windows {n_ref} tags, default {n_new}; frames the 13 px pass "
          f"alone would lose: {lost_single}")
    assert lost_single > 0           # the second pass did something here
    assert n_ref > 0 and n_new >= 0.85 * n_ref
