"""Camera images of the AprilTag mat (synthetic flights).

A mat texture (white paper, tag36h11 markers drawn by ``cv2.aruco.generateImageMarker``, 1 mm per
texel so that the course layout -- 152 mm tags of 8x8 cells of 19 mm, 304 mm pitch, 26 mm gaps --
falls exactly on texel boundaries) is built once, with a mip pyramid of 2x box-filtered levels.
Each frame warps the level whose texel best matches the footprint of a pixel through the
plane-to-image homography (``cv2.warpPerspective``), rendered at 2x and area-downsampled
(anti-aliasing), then Gaussian blur and sensor noise. A distorted camera renders an enlarged
pinhole canvas and ``cv2.remap``s it through a precomputed map.

Orientation (DATA.md): a tag is drawn upright with its top edge at x0 (world x down the mat, y to
the right), so the marker image's rows run along world x and its columns along world y. The
marker's top-left, top-right, bottom-right, bottom-left corners -- the order in which cv2.aruco
returns corners -- are the tag's p4, p3, p2, p1. Any other board (``frontends.core.board``) is
drawn as its ``aruco_order`` says, with its border width (``frontends.sim.board_texture``).

Pixel convention: OpenCV's (integer coordinates are pixel centres), the same as the zero-indexed
calibration.
"""
from __future__ import annotations

import threading

import cv2
import numpy as np

from frontends.core.board import aruco_dictionary as _board_dictionary
from frontends.core.calib import Calibration
from frontends.core.geometry import inv_T
from frontends.sim.board_texture import paint_board

TEXEL_M = 0.001          # level-0 texel size (m): every course dimension is a whole number of mm
MAT_MARGIN_M = 0.10      # white paper beyond the outermost tags
INK, PAPER, FLOOR = 25, 230, 110   # grey levels: tag black, paper white, floor around the mat
N_LEVELS = 6             # mip levels: 1, 2, 4, ..., 32 mm per texel


def aruco_dictionary(family: str = "tag36h11"):
    """The cv2.aruco dictionary of a tag family (``frontends.core.board.aruco_dictionary``)."""
    return _board_dictionary(family)


class MatRenderer:
    """Renders (H, W) uint8 images of the mat for one calibration. Build once, render many.

    ``render(T_world_cam)`` takes the camera pose in the world; ``tags=False`` renders a floor
    texture instead (a camera that has left the mat: texture for optical flow, no tags).
    """

    def __init__(self, calib: Calibration | None = None, supersample: int = 2):
        self.calib = calib if calib is not None else Calibration.default()
        self.ss = int(supersample)
        cam = self.calib.camera
        self.width, self.height = cam.width_px, cam.height_px
        self._levels, self._x_min, self._y_min = self._mat_texture()
        self._floor = self._floor_texture()
        # Supersampled render pixel p_r -> 1x pixel p: p = (p_r + 0.5) / ss - 0.5 (pixel centres).
        s = self.ss
        self._S = np.array([[1 / s, 0, 0.5 / s - 0.5], [0, 1 / s, 0.5 / s - 0.5], [0, 0, 1.0]])
        self._distortion_map()

    # ---- textures (built once) -------------------------------------------------------------
    def _mat_texture(self):
        board = self.calib.tagmap
        (x_lo, y_lo, _), (x_max, y_max, _) = board.bounds
        # the paper's corner on a whole number of texels (0 for the course mat's tag 0)
        x_min = np.floor((x_lo - MAT_MARGIN_M) / TEXEL_M) * TEXEL_M
        y_min = np.floor((y_lo - MAT_MARGIN_M) / TEXEL_M) * TEXEL_M
        align = 2 ** (N_LEVELS - 1)  # every level an exact 2x downsample of the one before
        rows = int(np.ceil((x_max + MAT_MARGIN_M - x_min) / TEXEL_M / align)) * align
        cols = int(np.ceil((y_max + MAT_MARGIN_M - y_min) / TEXEL_M / align)) * align
        if rows * cols > 2**28:
            raise ValueError(f"board {board.name}: {rows * TEXEL_M:.0f} x {cols * TEXEL_M:.0f} m is too large to render")
        tex = np.full((rows, cols), PAPER, np.uint8)
        paint_board(tex, board, x_min, y_min, TEXEL_M, INK, PAPER)
        levels = [tex]
        for _ in range(N_LEVELS - 1):
            t = levels[-1]
            levels.append(cv2.resize(t, (t.shape[1] // 2, t.shape[0] // 2), interpolation=cv2.INTER_AREA))
        return levels, x_min, y_min

    @staticmethod
    def _floor_texture():
        """Grey floor with blobs at a few scales (4 mm texels, reflected beyond its 4 m side)."""
        rng = np.random.default_rng(12345)
        n = 1024
        acc = np.zeros((n, n), np.float32)
        for cell, amp in ((64, 40.0), (16, 30.0), (4, 20.0)):
            small = rng.standard_normal((n // cell, n // cell)).astype(np.float32)
            acc += amp * cv2.resize(small, (n, n), interpolation=cv2.INTER_CUBIC)
        img = np.clip(FLOOR + acc, 0, 255).astype(np.uint8)
        return [img] + [cv2.resize(img, (n >> k, n >> k), interpolation=cv2.INTER_AREA) for k in range(1, N_LEVELS)]

    def _distortion_map(self):
        cam = self.calib.camera
        W, H = self.width * self.ss, self.height * self.ss
        self._canvas = None
        if not cam.has_distortion:
            return
        # Every render pixel of the distorted image -> its undistorted normalised coordinates ->
        # a pixel of a virtual pinhole canvas (same focal lengths, at ss, shifted to contain all).
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        p1 = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
        p1 = (self._S @ p1)[:2].T
        xy = cam.normalize(p1)
        K = cam.K
        px = xy @ (self.ss * K[:2, :2]).T
        lo = np.floor(px.min(axis=0)) - 2
        hi = np.ceil(px.max(axis=0)) + 2
        size = (hi - lo).astype(int) + 1
        if np.any(size > 8 * np.array([W, H])):
            raise ValueError("camera distortion folds the image too far for the renderer")
        # canvas pixel c = ss*K2 xy - lo  <=>  canvas camera matrix
        self._K_canvas = np.array([[self.ss * K[0, 0], self.ss * K[0, 1], -lo[0]],
                                   [0, self.ss * K[1, 1], -lo[1]], [0, 0, 1.0]])
        m = (px - lo).astype(np.float32).reshape(H, W, 2)
        self._map1, self._map2 = cv2.convertMaps(m, None, cv2.CV_16SC2)
        self._canvas = (int(size[0]), int(size[1]))

    # ---- per frame ---------------------------------------------------------------------------
    def _homography_render_from_world(self, T_world_cam):
        """H mapping world-plane (x, y, 1) to render pixels (supersampled, or the canvas)."""
        T_cam_world = inv_T(T_world_cam)
        R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
        M = np.column_stack([R[:, 0], R[:, 1], t])  # plane z = 0
        if self._canvas is not None:
            return self._K_canvas @ M
        return np.linalg.inv(self._S) @ self.calib.camera.K @ M

    def render(self, T_world_cam, *, blur_sigma_px: float = 0.7, noise_sigma: float = 2.0,
               seed: int | None = None, tags: bool = True) -> np.ndarray:
        """Image (H, W) uint8 seen by a camera at ``T_world_cam``.

        blur_sigma_px: Gaussian blur (1x pixels); noise_sigma: white sensor noise (grey levels),
        drawn from OpenCV's RNG seeded with ``seed`` (deterministic when given).
        """
        H_rw = self._homography_render_from_world(np.asarray(T_world_cam, float))
        W_r, H_r = (self._canvas if self._canvas is not None else (self.width * self.ss, self.height * self.ss))
        # Footprint of one render pixel on the mat at the image centre (m) -> mip level.
        H_wr = np.linalg.inv(H_rw)
        c = np.array([W_r / 2, H_r / 2, 1.0])
        pts = H_wr @ np.column_stack([c, c + [1, 0, 0], c + [0, 1, 0]])
        if np.all(pts[2] > 0):
            xy = pts[:2] / pts[2]
            du, dv = xy[:, 1] - xy[:, 0], xy[:, 2] - xy[:, 0]
            foot = np.sqrt(abs(du[0] * dv[1] - du[1] * dv[0]))   # sqrt of the pixel's area on the mat
        else:  # the image centre looks above the horizon: coarsest level
            foot = np.inf
        levels = self._levels if tags else self._floor
        base = TEXEL_M if tags else 0.004
        L = int(np.clip(np.floor(np.log2(min(max(foot / base, 1.0), 2.0**N_LEVELS))), 0, N_LEVELS - 1))
        r = base * 2**L
        if tags:
            x_min, y_min = self._x_min, self._y_min
        else:
            x_min, y_min = 0.0, 0.0
        # texel (u, v) centre -> world (x, y): rows run along x, columns along y
        A = np.array([[0, r, x_min + 0.5 * r], [r, 0, y_min + 0.5 * r], [0, 0, 1.0]])
        H_tex_render = np.linalg.inv(A) @ H_wr
        H_tex_render /= H_tex_render[2, 2] if abs(H_tex_render[2, 2]) > 1e-12 else 1.0
        img = cv2.warpPerspective(
            levels[L], H_tex_render, (W_r, H_r), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT if tags else cv2.BORDER_REFLECT_101, borderValue=FLOOR)
        behind = self._behind_mask(H_wr, W_r, H_r)
        if behind is not None:
            img[behind] = FLOOR
        if self._canvas is not None:
            img = cv2.remap(img, self._map1, self._map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if self.ss > 1:
            img = cv2.resize(img, (self.width, self.height), interpolation=cv2.INTER_AREA)
        if blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
        if noise_sigma > 0:
            if seed is not None:
                cv2.setRNGSeed(int(seed) & 0x7FFFFFFF)
            noise = np.empty(img.shape, np.float32)
            cv2.randn(noise, 0.0, float(noise_sigma))
            img = cv2.add(img, noise, dtype=cv2.CV_8U)  # saturating
        return img

    @staticmethod
    def _behind_mask(H_wr, W, H):
        """Render pixels whose ray misses the mat plane in front of the camera (horizon in view).

        For a pixel p, ``H_wr p`` is the plane point (x, y, 1) scaled by 1 / z_cam, so its third
        component is positive exactly for points in front of the camera; it is affine in (u, v),
        so checking the four image corners decides whether any pixel is behind.
        """
        corners = np.array([[0, 0, 1], [W - 1, 0, 1], [0, H - 1, 1], [W - 1, H - 1, 1]], float).T
        if np.all(H_wr[2] @ corners > 0):
            return None
        u, v = np.meshgrid(np.arange(W), np.arange(H))
        return H_wr[2, 0] * u + H_wr[2, 1] * v + H_wr[2, 2] <= 0


_CACHE: dict = {}
_LOCK = threading.Lock()


def get_renderer(calib: Calibration | None = None) -> MatRenderer:
    """A renderer for ``calib``, built once per process and calibration (the texture is ~15 MB)."""
    calib = calib if calib is not None else Calibration.default()
    cam, tm = calib.camera, calib.tagmap
    key = (cam.K.tobytes(), cam.dist.tobytes(), cam.width_px, cam.height_px, tm.key())
    with _LOCK:
        r = _CACHE.get(key)
        if r is None:
            r = _CACHE[key] = MatRenderer(calib)
        return r


def render_image(calib: Calibration | None, T_world_cam, **kw) -> np.ndarray:
    """One image of the mat from a camera at ``T_world_cam`` (see ``MatRenderer.render``)."""
    return get_renderer(calib).render(T_world_cam, **kw)
