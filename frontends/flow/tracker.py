"""Corner tracking between camera frames: FAST / Shi-Tomasi corners, pyramidal KLT from
the twist's prediction, and the twist of each frame pair (``FlowTracker``).
"""
from __future__ import annotations

import time

import cv2
import numpy as np

from frontends.config import FlowConfig
from frontends.core.geometry import adjoint
from frontends.core.measurements import Twist
from frontends.core.backend import flow as kernels
from frontends.flow.twist import (
    inverse_depth,
    motion_field_matrix,
    twist_from_tracks,
)


def detect_corners(image: np.ndarray, cfg: FlowConfig = FlowConfig(), detector=None) -> np.ndarray:
    """Corners (N, 2) float32 pixels spread over the image: the strongest ``ceil(max_corners /
    cells)`` per cell of a ``cfg.grid`` (rows, cols) grid, at most ``max_corners`` in all, none
    closer than ``border_px`` to the edge (KLT's window would leave the image)."""
    h, w = image.shape[:2]
    if cfg.detector == "fast":
        det = detector if detector is not None else cv2.FastFeatureDetector_create(cfg.fast_threshold, True)
        kps = det.detect(image, None)
        if not kps:
            return np.zeros((0, 2), np.float32)
        pts = cv2.KeyPoint_convert(kps)
        score = np.fromiter((k.response for k in kps), float, len(kps))
    else:
        g = cv2.goodFeaturesToTrack(image, maxCorners=4 * cfg.max_corners, qualityLevel=0.01,
                                    minDistance=cfg.min_distance_px)
        if g is None:
            return np.zeros((0, 2), np.float32)
        pts = g.reshape(-1, 2)
        score = -np.arange(len(pts), dtype=float)          # returned strongest first
    b = cfg.border_px
    inside = (pts[:, 0] >= b) & (pts[:, 0] <= w - 1 - b) & (pts[:, 1] >= b) & (pts[:, 1] <= h - 1 - b)
    pts, score = pts[inside], score[inside]
    gr, gc = int(cfg.grid[0]), int(cfg.grid[1])
    cell = (np.minimum((pts[:, 1] * gr / h).astype(int), gr - 1) * gc
            + np.minimum((pts[:, 0] * gc / w).astype(int), gc - 1))
    order = np.lexsort((-score, cell))                    # by cell, strongest first in each
    cell_sorted = cell[order]
    start = np.flatnonzero(np.r_[True, cell_sorted[1:] != cell_sorted[:-1]])
    rank = np.arange(len(order)) - np.repeat(start, np.diff(np.r_[start, len(order)]))
    per_cell = int(np.ceil(cfg.max_corners / (gr * gc)))
    keep = order[rank < per_cell]
    if len(keep) > cfg.max_corners:
        keep = keep[np.argsort(-score[keep], kind="stable")[: cfg.max_corners]]
    return np.ascontiguousarray(pts[keep], dtype=np.float32)


class FlowTracker:
    """Twist between consecutive frames from KLT tracks. State (explicit, see ``reset``): the
    previous image, its time stamp and the corners detected in it.

    ``step(t, image, T_world_body_prev, T_world_body_now=None) -> (Twist | None, info)``:
    T_world_body_prev is the body pose at the previous frame (depth of the tracks); the pose at
    this frame, when known, refines the midpoint pose. info holds counts, the reason when there is
    no twist, and per-stage times (s, by ``clock``): ``t_corners``, ``t_klt``, ``t_ransac``.
    """

    def __init__(self, calib, cfg: FlowConfig = FlowConfig(), rng=None, clock=time.perf_counter):
        self.calib = calib
        self.cfg = cfg
        self._clock = clock           # for the stage times in info (time.process_time: CPU time)
        self.rng = np.random.default_rng(cfg.seed) if rng is None else rng
        self._fast = cv2.FastFeatureDetector_create(cfg.fast_threshold, True)
        K = calib.camera.K
        self._focal = 0.5 * (K[0, 0] + K[1, 1])
        self._Ad = adjoint(calib.T_body_cam)
        self._win = (int(cfg.klt_win_px), int(cfg.klt_win_px))
        self._crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(cfg.klt_iters), float(cfg.klt_eps))
        self.reset()

    def reset(self) -> None:
        """Forget the previous frame: the next ``step`` only detects corners."""
        self._prev_img = None
        self._prev_t = None
        self._prev_pts = None
        self._n_detected = 0
        self._last_xi = None          # latest camera twist [omega; v] (KLT prediction)
        self._err_ref = None          # median KLT patch difference of the latest tracks

    @staticmethod
    def _gray(image) -> np.ndarray:
        img = np.asarray(image)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY if img.shape[2] == 3 else cv2.COLOR_RGBA2GRAY)
        if img.dtype != np.uint8:
            img = np.clip(img, 0, 255).astype(np.uint8)
        return np.ascontiguousarray(img)

    def _remember(self, t, img, info, kept=None):
        """Make img the previous frame. Its corners are the tracks that survived (kept, pixels)
        while they number at least redetect_fraction of the last detection; below that, fresh
        corners are detected (FAST costs about as much as the KLT of 60 tracks on this size)."""
        if kept is not None and len(kept) >= max(self.cfg.redetect_fraction * self._n_detected, self.cfg.min_inliers):
            self._prev_pts = np.ascontiguousarray(kept, dtype=np.float32)
        else:
            t0 = self._clock()
            self._prev_pts = detect_corners(img, self.cfg, self._fast)
            self._n_detected = len(self._prev_pts)
            info["t_corners"] = self._clock() - t0
        info["n_corners_next"] = int(len(self._prev_pts))
        self._prev_img, self._prev_t = img, float(t)

    def _predict(self, p0, dt, T_world_body_prev):
        """Pixels where the previous corners should land, from the latest camera twist
        (constant-velocity motion field with the depth of T_world_body_prev), or None."""
        if self._last_xi is None or T_world_body_prev is None or not 0 < dt <= self.cfg.max_dt:
            return None
        T_wc0 = np.asarray(T_world_body_prev, float) @ self.calib.T_body_cam
        cam = self.calib.camera
        if not cam.has_distortion:
            return kernels.predict_pixels(p0, cam.K_inv, cam.K, T_wc0, self._last_xi, float(dt),
                                          float(self.cfg.min_inv_depth))
        xy0 = cam.normalize(p0)
        rho = inverse_depth(xy0, T_wc0)
        rho = np.where(rho > self.cfg.min_inv_depth, rho, 0.0)    # unknown depth: rotation only
        pred = cam.distort_normalized(xy0 + (motion_field_matrix(xy0, rho) @ self._last_xi) * dt)
        return np.where(np.isfinite(pred), pred, p0).astype(np.float32)

    def _klt(self, img, p0, guess, levels):
        flags = 0 if guess is None else cv2.OPTFLOW_USE_INITIAL_FLOW
        g1 = None if guess is None else guess.reshape(-1, 1, 2).copy()
        p1, st1, err = cv2.calcOpticalFlowPyrLK(self._prev_img, img, p0.reshape(-1, 1, 2), g1,
                                                winSize=self._win, maxLevel=levels, criteria=self._crit, flags=flags)
        p1 = p1.reshape(-1, 2)
        h, w = img.shape[:2]
        # the tracks found inside the image, and their median patch difference (mean absolute
        # grey-level difference over the window): the sign of a prediction that led KLT astray
        # (see ``track``)
        ok, med_err = kernels.klt_found(p1, st1.ravel(), err.ravel(), w, h)
        if not self.cfg.fb_check:
            return p1, ok, med_err
        # backward from p1, started where the same predicted displacement leads back: the check
        # must not be told where p0 is
        g0 = None if guess is None else (p1 - (guess - p0)).reshape(-1, 1, 2).astype(np.float32)
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(img, self._prev_img, p1.reshape(-1, 1, 2), g0,
                                               winSize=self._win, maxLevel=levels, criteria=self._crit, flags=flags)
        fb = np.sqrt(np.sum((p0b.reshape(-1, 2) - p0) ** 2, axis=1))
        ok &= (st2.ravel() == 1) & (fb < self.cfg.fb_max_px)
        return p1, ok, med_err

    def track(self, img: np.ndarray, dt: float | None = None, T_world_body_prev=None):
        """KLT of the previous corners into img (and back, with ``fb_check``) -> (p0, p1) pixels of
        the tracks KLT found (that pass the forward-backward check) and that stay in the image.

        With a prediction (the latest twist, dt and the previous pose known) KLT starts at the
        predicted positions and searches only ``klt_levels_predicted`` pyramid levels (none by
        default: ~2.5x cheaper than the full pyramid). The prediction is taken as failed (the
        motion changed), and the full pyramid without prediction is run instead, when fewer than
        half of the tracks survive or when their median patch difference exceeds
        ``klt_err_jump`` times that of the previous frame's tracks: a wrong prediction leads KLT
        to consistent but wrong local minima, which RANSAC alone would accept.
        """
        p0 = self._prev_pts.reshape(-1, 2)
        guess = self._predict(p0, dt, T_world_body_prev) if dt is not None else None
        if guess is not None:
            p1, ok, med = self._klt(img, p0, guess, int(self.cfg.klt_levels_predicted))
            ref = self._err_ref
            if np.count_nonzero(ok) * 2 >= len(p0) and (ref is None or med <= self.cfg.klt_err_jump * ref):
                self._err_ref = med
                return p0[ok].astype(float), p1[ok].astype(float)
        p1, ok, med = self._klt(img, p0, None, int(self.cfg.klt_levels))
        self._err_ref = med if np.isfinite(med) else None
        return p0[ok].astype(float), p1[ok].astype(float)

    def step(self, t: float, image, T_world_body_prev, T_world_body_now=None):
        img = self._gray(image)
        info = {"reason": "", "t_corners": 0.0, "t_klt": 0.0, "t_ransac": 0.0}
        if self._prev_img is None or len(self._prev_pts) == 0:
            info["reason"] = "first frame" if self._prev_img is None else "no corners in the previous frame"
            self._remember(t, img, info)
            return None, info
        if img.shape != self._prev_img.shape:
            self._remember(t, img, info)
            info["reason"] = "image size changed"
            return None, info
        t_prev = self._prev_t
        dt = float(t) - t_prev
        if not dt > 0:
            self._remember(t, img, info)
            info["reason"], info["detail"] = "time did not advance", f"dt {dt} s"
            return None, info
        t0 = self._clock()
        p0, p1 = self.track(img, dt, T_world_body_prev)
        info["t_klt"] = self._clock() - t0
        info["n_corners"] = int(len(self._prev_pts))
        info["n_tracked"] = int(len(p0))
        twist = None
        kept = p1
        if T_world_body_prev is None:
            info["reason"] = "no pose at the previous frame (depth unknown)"
        elif dt > self.cfg.max_dt:
            info["reason"], info["detail"] = "frames further apart than max_dt", f"{dt:.3f} s > {self.cfg.max_dt} s"
        elif len(p0) < self.cfg.min_inliers:
            info["reason"], info["detail"] = "too few tracks survive KLT", f"{len(p0)}"
        else:
            t0 = self._clock()
            T_bc = self.calib.T_body_cam
            T_wc0 = np.asarray(T_world_body_prev, float) @ T_bc
            T_wc1 = None if T_world_body_now is None else np.asarray(T_world_body_now, float) @ T_bc
            xi, cov, inl, tinfo = twist_from_tracks(self.calib.camera.normalize(p0), self.calib.camera.normalize(p1), dt, T_wc0,
                                                    self._focal, self.cfg, self.rng, T_wc1)
            info.update(tinfo)
            n_inl = int(np.count_nonzero(inl))
            kept = p1[inl] if n_inl >= self.cfg.min_inliers else p1
            self._last_xi = xi
            if xi is not None:
                Ad = self._Ad
                xb = Ad @ xi
                cov_b = Ad @ cov @ Ad.T
                try:
                    twist = Twist(t_prev, float(t), xb[:3], xb[3:], 0.5 * (cov_b + cov_b.T), n_inl)
                except ValueError as e:
                    info["reason"], info["detail"] = "invalid twist", str(e)
            info["t_ransac"] = self._clock() - t0
        self._remember(t, img, info, kept)
        return twist, info
