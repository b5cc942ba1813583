"""What a run estimates of the calibration, with which priors, and how an estimate is reported.

``CalibPlan`` is resolved once per run (``plan_for``) from the ``[selfcal]`` settings, the given
calibration (``flight.calib``), whether the log has an IMU or gives instantaneous vision twists,
and the start-up estimate (``calibration.startup``); every estimator reads the same plan, so the
comparison stays fair. ``CalibEstimate`` is one estimator's answer: the mount, the offsets and
their sigmas, as metrics.json and calibration.toml write them (DESIGN.md's output contract).

The calibration vector of the estimators is ``c = [m (6); delta (1)]`` (``models.CalibLayout``):

- image + IMU logs (``kind == "imu"``): the mount ``T_body_cam = T0 Exp(m)`` and the residual
  ``delta = time_offset_imu_s - applied_imu_offset_s`` of the IMU offset after the frames' IMU
  samples were cut with the applied offset (the given one plus the start-up's);
- vision-estimate logs (``kind == "twist"``): ``delta = time_offset_twist_s`` itself (the twists
  are not re-timed; the estimators model the delay). The mount is not observable there: the pose
  and the twist come through the same assumed mount and nothing measures the true body.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from frontends.core.geometry import se3_exp_batch, so3_log
from graph.estimators.calibration.models import CalibLayout, mount_cov_body

__all__ = ["CalibPlan", "CalibEstimate", "CalibHistory", "plan_for", "given_dict"]


@dataclass(frozen=True, eq=False)
class CalibPlan:
    """kind: "imu", "twist" or "" (nothing estimated). T0: the given mount. prior_mean /
    prior_sigma: of c (the mount's at zero). applied_imu_offset_s: what the frames' IMU samples
    were cut with. given: the given calibration's reported parts. startup: what the start-up
    found (offset_s, sigma_s, window_s, what), or None."""

    kind: str
    layout: CalibLayout
    T0: np.ndarray
    prior_mean: np.ndarray
    prior_sigma: np.ndarray
    applied_imu_offset_s: float = 0.0
    given: dict = field(default_factory=dict)
    startup: dict | None = None

    apply_p: float = 0.01
    excite_ratio: float = 1.0              # a mount part is applied only where excitation() <= this
    reference: np.ndarray | None = None    # what the gate tests against (None: prior_mean)
    seed: dict | None = None               # the start-up window's estimate the prior came from

    @property
    def active(self) -> bool:
        return self.layout.dim > 0

    def blocks(self) -> list:
        """(name, indices into c) of the parts that are applied or not as a whole."""
        lay = self.layout
        out = []
        if lay.mount:
            out += [("rotation", np.arange(0, 3)), ("translation", np.arange(3, 6))]
        if lay.offset:
            out.append(("time_offset", np.array([lay.i_d])))
        return out

    def significance(self, c, cov_c) -> dict:
        """Per part: the chi-square statistic of its estimate against the prior mean (the given
        calibration, or the start-up's offset) and whether the trajectory uses it: significant at
        ``apply_p`` and, for the mount's rotation and translation, excited by the flight
        (``excitation`` at most ``excite_ratio``: where the prior is still a large part of what
        is known, an error of the measurement models -- one IMU sample held over a packet --
        moves the estimate unchecked: README, self-calibration)."""
        c = np.asarray(c, float)
        out = {}
        ref = self.prior_mean if self.reference is None else self.reference
        exc = self.excitation(cov_c) if self.excite_ratio < 1.0 else {}
        for name, idx, lim in self._limits():
            dev = c[idx] - ref[idx]
            if cov_c is None:
                stat = np.inf
            else:
                C = np.asarray(cov_c, float)[idx[0]:idx[-1] + 1, idx[0]:idx[-1] + 1]   # (a block is contiguous)
                stat = float(dev @ np.linalg.solve(C, dev))
            use = bool(self.apply_p <= 0 or stat > lim)
            if name != "time_offset" and exc.get(name, 0.0) > self.excite_ratio:
                use = False
            out[name] = (stat, use)
        return out

    def excitation(self, cov_c) -> dict:
        """Per part: how little the flight has told of it -- the largest ratio, over the part's
        directions, of its posterior sigma to its prior sigma (the square root of the largest
        eigenvalue of ``D^-1/2 Sigma D^-1/2``, D the prior's variances): 1 when the flight says
        nothing, 0.1 when its information is 99x the prior's in every direction.

        The prior is the given calibration's, also in a seeded plan (``seeded``): the seed is
        what the start-up window of this flight told, not a prior of the flight. Measured
        against the seeded sigmas an estimator that starts from them (the EKF with the mount in
        its state) found the mount unexcited for its first 1.4 s and handed out states conditioned
        on the given mount, 2 deg off, with the seed's tight covariance (flight A: NEES 83 over
        the first 2 s, 13.4 over the flight)."""
        out = {}
        if cov_c is None:
            return out
        C = np.asarray(cov_c, float)
        base = (self.seed or {}).get("base")
        sigma = base.prior_sigma if base is not None and base.layout == self.layout else self.prior_sigma
        for name, idx in self.blocks():
            s = np.asarray(sigma, float)[idx]
            Cn = C[np.ix_(idx, idx)] / np.outer(s, s)
            out[name] = float(np.sqrt(max(float(np.max(np.linalg.eigvalsh(0.5 * (Cn + Cn.T)))), 0.0)))
        return out

    def _limits(self):
        lim = self.__dict__.get("_lims")
        if lim is None:
            from graph.evaluation.stats import chi2_ppf
            lim = [(name, idx, np.inf if self.apply_p <= 0 else float(chi2_ppf(1.0 - self.apply_p, len(idx))))
                   for name, idx in self.blocks()]
            object.__setattr__(self, "_lims", lim)
        return lim

    def conditioned(self, c, cov_c, used: dict | None = None):
        """What the trajectory uses: ``(c_used, b, w, used)``. The parts that are not significant
        (indices b) are set to the prior mean and the rest conditioned on them (the Gaussian
        conditional of the joint estimate); a state whose cross-covariance with c is X moves by
        ``X[:, b] @ w``, ``w = Sigma_bb^-1 (c0_b - c_b)``. used: {part: applied} (given: the
        caller's decision, else ``significance``'s)."""
        c = np.asarray(c, float)
        if used is None:
            sig = self.significance(c, cov_c)
            used = {name: sig[name][1] for name, _ in self.blocks()}
        b = np.concatenate([idx for name, idx in self.blocks() if not used[name]] or [np.zeros(0, int)]).astype(int)
        if not len(b) or cov_c is None:
            return c.copy(), b, np.zeros(len(b)), used
        C = np.asarray(cov_c, float)
        ref = self.prior_mean if self.reference is None else self.reference
        w = np.linalg.solve(C[np.ix_(b, b)], ref[b] - c[b])
        return c + C[:, b] @ w, b, w, used

    def without_mount(self) -> "CalibPlan":
        """This plan with the mount left out of the estimated vector (the offset kept)."""
        if not self.layout.mount:
            return self
        import dataclasses
        keep = np.arange(6, self.layout.dim)
        ref = None if self.reference is None else self.reference[keep]
        return dataclasses.replace(self, layout=CalibLayout(False, self.layout.offset),
                                   prior_mean=self.prior_mean[keep], prior_sigma=self.prior_sigma[keep], reference=ref)

    def seeded(self, c, cov_c, scale: float, t_end: float | None = None) -> "CalibPlan":
        """This plan with the mount's prior from a start-up window's estimate (c, cov_c of the
        offline smoother over the window): mean c's mount part, sigmas ``scale`` times its own
        (the online estimators see the window's frames again: the scale keeps that honest). The
        gate still tests against the given mount. t_end: the window's last frame time."""
        if not self.layout.mount or cov_c is None:
            return self
        import dataclasses
        mean, sig = self.prior_mean.copy(), self.prior_sigma.copy()
        mean[:6] = np.asarray(c, float)[:6]
        sig[:6] = np.minimum(sig[:6], scale * np.sqrt(np.clip(np.diag(np.asarray(cov_c, float))[:6], 0.0, None)))
        ref = self.prior_mean.copy() if self.reference is None else self.reference
        est = self.estimate(c, cov_c)
        return dataclasses.replace(self, prior_mean=mean, prior_sigma=sig, reference=ref,
                                   seed={"c": np.asarray(c, float).copy(), "cov_c": np.asarray(cov_c, float).copy(),
                                         "estimate": est, "scale": float(scale), "base": self,
                                         "t_end": None if t_end is None else float(t_end)})

    def estimate(self, c, cov_c=None) -> "CalibEstimate":
        """The estimate of a calibration vector (and its covariance)."""
        lay = self.layout
        m, d = lay.split(c)
        T = self.T0 @ se3_exp_batch(m)
        cov_b = var_d = None
        if cov_c is not None:
            cov_c = np.asarray(cov_c, float)
            if lay.mount:
                from frontends.core.geometry import se3_jr_batch
                Jm = se3_jr_batch(m)          # M Exp(dm') with dm' = J_r(m) dm: the mount's own tangent
                cov_b = mount_cov_body(T, Jm @ cov_c[:6, :6] @ Jm.T)
            if lay.offset:
                var_d = float(cov_c[lay.i_d, lay.i_d])
        imu = twist = None
        if lay.offset and self.kind == "imu":
            imu = self.applied_imu_offset_s + d
        if lay.offset and self.kind == "twist":
            twist = d
        applied = {}
        if cov_c is not None and self.active:
            applied = {k: v[1] for k, v in self.significance(c, cov_c).items()}
        return CalibEstimate(T, imu, twist, cov_b, var_d if imu is not None else None,
                             var_d if twist is not None else None, applied)

    def prior_estimate(self) -> "CalibEstimate":
        """The given calibration as an estimate with the prior's sigmas (metrics.json's "given")."""
        lay = self.layout
        sig = np.zeros(lay.dim) if not self.active else self.prior_sigma
        return self.estimate(self.prior_mean, np.diag(sig**2) if self.active else None)


def _deg(v):
    return [float(x) for x in np.degrees(v)]


@dataclass(frozen=True, eq=False)
class CalibEstimate:
    """One estimator's calibration: T_body_cam (4x4); time_offset_imu_s / time_offset_twist_s
    (s, None where not estimated); cov_mount_body: 6x6 [rotation, translation] errors of
    T_body_cam in the body frame (None when the mount is not estimated); the offsets' variances."""

    T_body_cam: np.ndarray
    time_offset_imu_s: float | None = None
    time_offset_twist_s: float | None = None
    cov_mount_body: np.ndarray | None = None
    var_time_offset_imu: float | None = None
    var_time_offset_twist: float | None = None
    applied: dict = field(default_factory=dict)    # part -> the trajectory uses it (plan.applied)

    def sigma(self) -> dict:
        """{rotation_deg: [x, y, z] (body frame), translation_m: [x, y, z], time_offset_imu_s,
        time_offset_twist_s}: None for what was not estimated."""
        c = self.cov_mount_body
        sd = None if c is None else np.sqrt(np.clip(np.diag(c), 0.0, None))
        root = lambda v: None if v is None else float(np.sqrt(max(v, 0.0)))
        return {"rotation_deg": None if sd is None else _deg(sd[:3]),
                "translation_m": None if sd is None else [float(x) for x in sd[3:]],
                "time_offset_imu_s": root(self.var_time_offset_imu),
                "time_offset_twist_s": root(self.var_time_offset_twist)}

    def to_dict(self) -> dict:
        """metrics.json's form: T_body_cam as a 4x4 nested list, the offsets that apply, sigma."""
        out = {"T_body_cam": [[float(x) for x in row] for row in self.T_body_cam]}
        if self.time_offset_imu_s is not None:
            out["time_offset_imu_s"] = float(self.time_offset_imu_s)
        if self.time_offset_twist_s is not None:
            out["time_offset_twist_s"] = float(self.time_offset_twist_s)
        out["sigma"] = self.sigma()
        if self.applied:
            out["applied"] = dict(self.applied)
        return out

    def calibration_table(self, calib) -> dict:
        """The ``[calibration]`` table of the run's calibration with this estimate in it (what
        calibration.toml holds: ``--config`` reads it back)."""
        d = calib.to_dict()
        d["extrinsics"] = {"T_body_cam": [[float(x) for x in row] for row in self.T_body_cam]}
        if self.time_offset_imu_s is not None:
            d["time_offset_imu_s"] = float(self.time_offset_imu_s)
        if self.time_offset_twist_s is not None:
            d["time_offset_twist_s"] = float(self.time_offset_twist_s)
        return d

    def errors_to(self, T_true, imu_true=None, twist_true=None) -> dict:
        """Errors against a known truth (tests, simulations): rotation (deg, body frame vector),
        translation (m), offsets (s), and the NEES of the mount (6) and of each offset (1)."""
        dR = so3_log(np.asarray(T_true, float)[:3, :3] @ self.T_body_cam[:3, :3].T)
        dp = np.asarray(T_true, float)[:3, 3] - self.T_body_cam[:3, 3]
        out = {"rotation_deg": _deg(dR), "translation_m": [float(x) for x in dp]}
        if self.cov_mount_body is not None:
            e = np.r_[dR, dp]
            out["mount_nees"] = float(e @ np.linalg.solve(self.cov_mount_body, e))
        for name, est, var, true in (("time_offset_imu_s", self.time_offset_imu_s, self.var_time_offset_imu, imu_true),
                                     ("time_offset_twist_s", self.time_offset_twist_s, self.var_time_offset_twist,
                                      twist_true)):
            if est is not None and true is not None:
                out[name] = float(true - est)
                if var:
                    out[name.replace("_s", "_nees")] = float((true - est) ** 2 / var)
        return out


@dataclass(eq=False)
class CalibHistory:
    """An online estimator's calibration over the flight: at each frame's time t, the estimate's
    change from the given calibration in the body frame -- rotation (rad), translation (m) -- and
    the offsets (s), with their sigmas (NaN where absent: the mount of an estimator that does
    not estimate it, so the figure draws nothing for it)."""

    t: list = field(default_factory=list)
    values: list = field(default_factory=list)     # (7,): rot xyz, trans xyz, offset
    sigmas: list = field(default_factory=list)

    def append(self, t: float, est: CalibEstimate, T0) -> None:
        T0 = np.asarray(T0, float)
        v = np.full(7, np.nan)
        s = np.full(7, np.nan)
        off, var = ((est.time_offset_imu_s, est.var_time_offset_imu) if est.time_offset_imu_s is not None
                    else (est.time_offset_twist_s, est.var_time_offset_twist))
        if est.cov_mount_body is not None:           # an estimator that does not estimate the mount: NaN
            v[:3] = so3_log(est.T_body_cam[:3, :3] @ T0[:3, :3].T)
            v[3:6] = est.T_body_cam[:3, 3] - T0[:3, 3]
            s[:6] = np.sqrt(np.clip(np.diag(est.cov_mount_body), 0.0, None))
        if off is not None:
            v[6] = off
            s[6] = np.sqrt(var) if var is not None else np.nan
        self.t.append(float(t))
        self.values.append(v)
        self.sigmas.append(s)

    def arrays(self):
        """(t (N,), values (N, 7), sigmas (N, 7))."""
        if not self.t:
            return np.zeros(0), np.zeros((0, 7)), np.zeros((0, 7))
        return np.asarray(self.t), np.asarray(self.values), np.asarray(self.sigmas)


def given_dict(calib) -> dict:
    """The given calibration's parts that the estimates report."""
    return {"T_body_cam": np.asarray(calib.T_body_cam, float), "time_offset_imu_s": float(calib.time_offset_imu_s),
            "time_offset_twist_s": float(calib.time_offset_twist_s)}


def _significant_startup(startup: dict, p: float, given: float = 0.0) -> bool:
    """The start-up's offset differs from the given one (the residual after it, for the IMU)
    at the significance p (two-sided normal); with p = 0 always."""
    if p <= 0:
        return True
    from scipy.special import ndtri       # scipy.stats.norm.ppf's formula, without importing scipy.stats
    return abs(float(startup["offset_s"]) - given) > float(ndtri(1.0 - 0.5 * p)) * float(startup["sigma_s"])


def plan_for(settings, calib, has_imu: bool, vision: bool, startup: dict | None = None,
             imu_per_frame: float | None = None) -> CalibPlan:
    """The plan of a run. settings: ``[selfcal]`` (``SelfCalSettings``); calib: the given
    calibration; has_imu / vision: what the log gives (vision: instantaneous vision-estimate
    twists); startup: ``{"offset_s", "sigma_s", ...}`` of the start-up estimate, or None;
    imu_per_frame: the log's IMU samples per frame (the mount needs ``mount_min_imu_per_frame``;
    None: not checked)."""
    s = settings
    T0 = np.asarray(calib.T_body_cam, float)
    mount = bool(s.mount) and (imu_per_frame is None or imu_per_frame >= s.mount_min_imu_per_frame)
    if has_imu and (mount or s.imu_offset):
        lay = CalibLayout(mount, bool(s.imu_offset))
        applied = float(calib.time_offset_imu_s)
        d_sigma = s.imu_offset_sigma
        if startup is not None and lay.offset:
            d_sigma = max(s.startup_sigma_scale * float(startup["sigma_s"]), s.startup_sigma_floor_s)
            if _significant_startup(startup, s.apply_p):
                applied += float(startup["offset_s"])
        sig = np.r_[[s.mount_rot_sigma] * 3 * lay.mount, [s.mount_pos_sigma] * 3 * lay.mount,
                    [d_sigma] * lay.offset]
        return CalibPlan("imu", lay, T0, np.zeros(lay.dim), sig, applied, given_dict(calib), startup, s.apply_p,
                         excite_ratio=s.excite_ratio)
    if not has_imu and vision and s.twist_offset:
        lay = CalibLayout(False, True)
        mean, sigma = float(calib.time_offset_twist_s), s.twist_offset_sigma
        if startup is not None:
            sigma = max(s.startup_sigma_scale * float(startup["sigma_s"]), s.startup_sigma_floor_s)
            if _significant_startup(startup, s.apply_p, mean):
                mean = float(startup["offset_s"])
        return CalibPlan("twist", lay, T0, np.array([mean]), np.array([sigma]), 0.0, given_dict(calib), startup,
                         s.apply_p)
    return CalibPlan("", CalibLayout(False, False), T0, np.zeros(0), np.zeros(0), float(calib.time_offset_imu_s),
                     given_dict(calib), None)
