"""Trajectory and covariance files other tools read as they are (DESIGN.md's additions):

``trajectories/<name>.tum`` and ``truth.tum`` -- ``t x y z qx qy qz qw``, single spaces, no header,
no trailing space, no blank line, only rows where the pose exists, never an empty file. That is
what evo's ``file_interface.read_tum_trajectory_file`` accepts (a csv reader with a one-space
delimiter, '#' lines skipped, exactly 8 fields in the first row, every field a float; a double
space, a trailing space, a ``nan`` field or an empty file breaks it). Quaternion world <- body,
scalar last (evo rolls it to wxyz), qw >= 0. The truth is written *at the frame times*, so
``evo_ape tum trajectories/truth.tum trajectories/smoother.tum`` associates every frame exactly.

``trajectories/truth.csv`` -- the contract's CSV layout (``t,x,y,z,qw,qx,qy,qz,vx,vy,vz``) of the
truth at the frame times (``nan`` where the truth does not reach).

``trajectories/<name>.ov_eval.txt`` -- OpenVINS's ov_eval layout (``ov_eval/src/utils/Loader.cpp``,
``Recorder.h``): the 8 TUM columns and 12 covariance entries ``Pr11 Pr12 Pr13 Pr22 Pr23 Pr33 Pt11
Pt12 Pt13 Pt22 Pt23 Pt33`` (upper triangles, row-major), space separated, its ``#`` header line.
Frames, from its NEES code (``ResultTrajectory.cpp``: ``e_R = -Log(R_gt R_est^T)`` on JPL
quaternions, ``e_p = p_gt - p_est``): Pr is the covariance of the *body-frame* (right) rotation
error -- the project's rotation block unchanged -- and Pt the *world-frame* position covariance,
``R Sigma_tt R^T`` of the project's body-frame translation block. No cross terms, no velocity:

``trajectories/<name>.cov.npz`` -- the lossless one: ``t`` (N,), ``valid`` (N,), ``cov`` (N, 9, 9)
in the project's convention and ``cov_world`` every block in the world frame; ``convention`` says
which in words (numpy reads it: ``np.load(f, allow_pickle=False)['cov']``).
"""
from __future__ import annotations

import io

import numpy as np

from frontends.core.geometry import R_to_quat_wxyz
from graph.estimators.base import TrajectoryEstimate
from graph.outputs.contract import trajectory_csv

__all__ = ["tum_text", "ov_eval_text", "cov_npz_bytes", "world_covariance", "export_files", "OV_EVAL_HEADER",
           "COV_CONVENTION"]

OV_EVAL_HEADER = "# timestamp(s) tx ty tz qx qy qz qw Pr11 Pr12 Pr13 Pr22 Pr23 Pr33 Pt11 Pt12 Pt13 Pt22 Pt23 Pt33"
COV_CONVENTION = ("cov: 9x9 [rotation, translation, velocity]; rotation and translation are the right "
                  "(body-frame) perturbation of T_world_body, T_true = T_est Exp(xi); velocity world frame. "
                  "cov_world: G cov G^T, G = blockdiag(R_world_body, R_world_body, I): rotation about the world "
                  "axes (R_true = Exp(dtheta_w) R_est), world position, world velocity.")


def _valid(t, p, R) -> np.ndarray:
    return np.isfinite(t) & np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(R), axis=(1, 2))


def _f(v: float) -> str:
    return f"{v:.9f}" if abs(v) < 1e6 else repr(float(v))


_ROW8 = " ".join(["%.9f"] * 8) + "\n"


def _rows_text(rows: np.ndarray) -> str:
    """Rows of 8 numbers, each as ``_f`` writes it: one format a row where every value is below
    1e6 (the usual case: ~5x faster than a format a value), ``_f`` value by value elsewhere."""
    small = np.all(np.abs(rows) < 1e6, axis=1)
    return "".join(_ROW8 % tuple(r) if s else " ".join(_f(v) for v in r) + "\n"
                   for r, s in zip(rows.tolist(), small.tolist()))


def tum_text(t, p_world_body, R_world_body) -> str:
    """TUM rows of the poses that exist ("" when none does)."""
    t, p, R = np.asarray(t, float), np.asarray(p_world_body, float), np.asarray(R_world_body, float)
    ok = _valid(t, p, R)
    if not np.any(ok):
        return ""
    q = R_to_quat_wxyz(R[ok])
    return _rows_text(np.column_stack([t[ok], p[ok], q[:, 1:], q[:, :1]]))


def ov_eval_text(t, p_world_body, R_world_body, cov) -> str:
    """ov_eval rows (see the module docstring); a row without a finite pose covariance keeps its
    8 pose columns. Quaternions and world covariances for all rows at once (one scipy call, one
    batched product: the per-row ones cost ~1.4 s on a 26 s flight's four estimates)."""
    t, p, R = np.asarray(t, float), np.asarray(p_world_body, float), np.asarray(R_world_body, float)
    out = io.StringIO()
    out.write(OV_EVAL_HEADER + "\n")
    ok = np.flatnonzero(_valid(t, p, R))
    if ok.size == 0:
        return out.getvalue()
    q = R_to_quat_wxyz(R[ok])
    iu = np.triu_indices(3)
    C = None if cov is None else np.asarray(cov, float)[ok]
    has = np.zeros(ok.size, bool) if C is None else np.all(np.isfinite(C[:, :6, :6]), axis=(1, 2))
    Pr = Pt = None
    if has.any():
        Rk = R[ok]
        Pr = C[:, 0:3, 0:3][:, iu[0], iu[1]]
        Pt = (Rk @ C[:, 3:6, 3:6] @ np.swapaxes(Rk, 1, 2))[:, iu[0], iu[1]]
    pose = np.column_stack([t[ok], p[ok], q[:, 1:], q[:, :1]])
    if Pr is None:
        out.write(_rows_text(pose))
        return out.getvalue()
    small = np.all(np.abs(pose) < 1e6, axis=1).tolist()
    covs = np.column_stack([Pr, Pt]).tolist()
    for r, c, s, h in zip(pose.tolist(), covs, small, has.tolist()):
        head = _ROW8[:-1] % tuple(r) if s else " ".join(_f(v) for v in r)
        out.write(head + (" " + " ".join(map(repr, c)) if h else "") + "\n")
    return out.getvalue()


def world_covariance(R_world_body, cov) -> np.ndarray:
    """(N, 9, 9) project covariance -> every block in the world frame (see the module docstring)."""
    R = np.asarray(R_world_body, float)
    G = np.zeros(R.shape[:-2] + (9, 9))
    G[..., 0:3, 0:3] = R
    G[..., 3:6, 3:6] = R
    G[..., 6:9, 6:9] = np.eye(3)
    return G @ np.asarray(cov, float) @ np.swapaxes(G, -1, -2)


def cov_npz_bytes(est: TrajectoryEstimate) -> bytes:
    cov = np.asarray(est.cov, float)
    valid = est.valid & np.all(np.isfinite(cov.reshape(len(est), -1)), axis=1)
    cw = np.full_like(cov, np.nan)
    if valid.any():
        cw[valid] = world_covariance(est.R_world_body[valid], cov[valid])
    buf = io.BytesIO()
    np.savez_compressed(buf, t=est.t, valid=valid, cov=cov, cov_world=cw, convention=np.array(COV_CONVENTION),
                        name=np.array(est.name))
    return buf.getvalue()


def export_files(estimates: dict, truth_at_t) -> dict:
    """{path in the run folder: text or bytes} of every export of a run: TUM of each estimate and
    of the truth, truth.csv, and the covariance files of estimates that have one."""
    out = {}
    for name, est in estimates.items():
        text = tum_text(est.t, est.p_world_body, est.R_world_body)
        if text:
            out[f"trajectories/{name}.tum"] = text
        if est.cov is not None and est.valid.any():
            out[f"trajectories/{name}.ov_eval.txt"] = ov_eval_text(est.t, est.p_world_body, est.R_world_body, est.cov)
            out[f"trajectories/{name}.cov.npz"] = cov_npz_bytes(est)
    if truth_at_t is not None:
        tr = truth_at_t
        v = tr.v_world if tr.v_world is not None else np.full((len(tr.t), 3), np.nan)
        out["trajectories/truth.csv"] = trajectory_csv(TrajectoryEstimate("truth", tr.t, tr.p_world_body,
                                                                          tr.R_world_body, v))
        text = tum_text(tr.t, tr.p_world_body, tr.R_world_body)
        if text:
            out["trajectories/truth.tum"] = text
    return out
