"""What ``metrics.json`` adds to the unaligned figures (DESIGN.md's additions): per estimate, the
SE(3)-aligned RMSE with its alignment (``align``) and the NEES on P + R_truth with its chi2
verdict (``truthnoise``), aligned and not; for the flight, the truth's time offset
(``timeoffset``) and the truth noise assumed (``[truth]``).

    estimates.<name>.aligned            {position_rmse_m, rotation_rmse_deg, velocity_rmse_mps, frames,
                                         alignment: {T_truth_est, translation_m, rotation_deg, ...},
                                         nees_truth_noise: {pose: {mean, dof, frames, interval, verdict}}}
    estimates.<name>.nees_truth_noise   {pose: {...}[, full: {... 9 dof}]}   (unaligned)
    truth                               {noise: {position_sigma_m, rotation_sigma_rad, velocity_sigma_mps, source},
                                         time_offset: {offset_s, peak_correlation, signal, ...} | {error},
                                         time_offset_applied_s, alignment: {estimate, ...}}

The truth's noise: ``[truth]`` when the configuration sets it; else what the log says of its own
truth (``flight.meta['truth_noise']``: the simulator's is exact, 0 and 0); else a typical Vicon's
(the ``[truth]`` defaults).
"""
from __future__ import annotations

import dataclasses
import logging

import numpy as np

from frontends.core.flight import Truth
from graph.evaluation.align import alignment_errors
from graph.evaluation.metrics import metrics
from graph.evaluation.timeoffset import truth_time_offset
from graph.evaluation.truthnoise import TruthSettings, nees_verdict, nees_with_truth_noise

log = logging.getLogger("tagsmooth")

__all__ = ["shifted_truth", "evaluate_against_truth", "truth_noise_settings", "PREFERRED"]

# the estimate whose alignment is "the" mat-to-truth offset, and whose velocity finds the truth's
# time offset when the log has no IMU: the best one the run has
PREFERRED = ("smoother", "smoother_fixed_lag", "smoother_online", "ekf", "ekf_twist", "vision")


def shifted_truth(truth: Truth, d: float) -> Truth:
    """The truth on the log's clock when its stamps are d late (the sample stamped t is the state
    at t - d)."""
    if not d:
        return truth
    return Truth(truth.t - d, truth.p_world_body, truth.R_world_body, truth.v_world, truth.omega)


def _nees(est, truth_at_t, s: TruthSettings) -> dict:
    v = nees_with_truth_noise(est, truth_at_t, s.rotation_sigma, s.position_sigma, s.velocity_sigma or None)
    out = {"pose": nees_verdict(v["nees_pose"], 6)}
    if np.any(np.isfinite(v["nees"])):
        out["full"] = nees_verdict(v["nees"], 9)
    return out


def truth_noise_settings(settings: TruthSettings | None, flight) -> tuple[TruthSettings, str]:
    """The [truth] settings with the noise to assume, and where it came from (see the docstring)."""
    s = settings or TruthSettings()
    d = TruthSettings()
    set_here = (s.position_sigma, s.rotation_sigma, s.velocity_sigma) != (d.position_sigma, d.rotation_sigma, d.velocity_sigma)
    own = getattr(flight, "meta", {}).get("truth_noise") if flight is not None else None
    if set_here or not own:
        return s, "[truth]" if set_here else "[truth] defaults (a typical Vicon)"
    return dataclasses.replace(s, position_sigma=float(own.get("position_sigma_m", 0.0)),
                               rotation_sigma=float(own.get("rotation_sigma_rad", 0.0)),
                               velocity_sigma=float(own.get("velocity_sigma_mps", 0.0))), \
        f"the log ({own.get('what', 'its own truth')})"


def evaluate_against_truth(estimates: dict, truth_at_t: Truth, flight, settings: TruthSettings | None = None,
                           truth_raw: Truth | None = None) -> tuple[dict, dict]:
    """(per-estimate additions, the flight's ``truth`` entry). ``truth_at_t``: the truth (shifted
    by ``[truth] time_offset_s``) at the frame times; ``truth_raw``: the truth as the log gave it
    (for the time offset estimate)."""
    s, source = truth_noise_settings(settings, flight)
    per = {}
    for name, est in estimates.items():
        entry = {}
        if est.cov is not None:
            entry["nees_truth_noise"] = _nees(est, truth_at_t, s)
        try:
            A, al = alignment_errors(est, truth_at_t)
        except ValueError as e:
            entry["aligned"] = {"error": str(e)}
        else:
            m = metrics(al, truth_at_t)
            entry["aligned"] = {k: m[k] for k in ("position_rmse_m", "rotation_rmse_deg", "velocity_rmse_mps", "frames")}
            entry["aligned"]["alignment"] = A.to_dict()
            if al.cov is not None:
                entry["aligned"]["nees_truth_noise"] = _nees(al, truth_at_t, s)
        per[name] = entry
    top = {"noise": {"position_sigma_m": s.position_sigma, "rotation_sigma_rad": s.rotation_sigma,
                     "velocity_sigma_mps": s.velocity_sigma or None, "source": source},
           "time_offset_applied_s": s.time_offset_s}
    best = next((n for n in PREFERRED if "alignment" in per.get(n, {}).get("aligned", {})), None)
    if best is not None:
        top["alignment"] = {"estimate": best, **per[best]["aligned"]["alignment"]}
    if s.estimate_time_offset:
        top["time_offset"] = _time_offset(estimates, flight, truth_raw if truth_raw is not None else flight.truth, s)
    return per, top


def _time_offset(estimates, flight, truth, s: TruthSettings) -> dict:
    from frontends.imu import ImuStream
    imu = ImuStream.from_flight(flight)        # on the camera's clock
    est = None
    if imu is None:
        est = next((estimates[n] for n in PREFERRED if n in estimates
                    and np.sum(np.all(np.isfinite(estimates[n].v_world), axis=1)) >= 4), None)
    try:
        r = truth_time_offset(truth, imu=imu, estimate=est, max_lag_s=s.max_time_offset_s)
    except ValueError as e:
        return {"error": str(e)}
    return r.to_dict()
