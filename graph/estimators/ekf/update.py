"""The EKF's measurement update (``filter.Ekf``'s and ``calibrated.CalibEkf``'s): one stacked
Joseph-form update of a frame's parts (pose first, then twist) for a state of any size (the
15-state core, or the core with the calibration blocks), the parts' NIS and the chi-square gate
with its re-initialisation. numpy only."""
from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dposv as _dposv  # (Cholesky solve with little call overhead)

from frontends.core.measurements import Frame
from graph.estimators.ekf.model import Q_, V_, _wrap1, euler_R

__all__ = ["UpdateMixin", "joseph_lowrank", "JOSEPH_PRODUCT_MAX_N"]

# Above this state size the Joseph form goes through its rank-m factors (``joseph_lowrank``):
# the n x n x n products of (I - KH) P (I - KH)^T cost n^3 and, past OpenBLAS's threading
# threshold (n^3 > 262144, n > 64), start its threads -- on a shared two-core machine measured
# 8-80 ms a frame at n = 94 (the vision logs' clones) against 1.2 ms single-threaded.
JOSEPH_PRODUCT_MAX_N = 24


def joseph_lowrank(P, PHt, K, H, Rm):
    """(I - KH) P (I - KH)^T + K R K^T through the m columns of K and H: with B = (I - KH) P =
    P - K (P H^T)^T, the product is B - (B H^T) K^T (the same product, associated so every
    factor is n x m: O(n^2 m) and no BLAS call past its threading threshold)."""
    B = P - K.dot(PHt.T)
    return B - B.dot(H.T).dot(K.T) + K.dot(Rm).dot(K.T)


class UpdateMixin:
    """``_update(parts, frame)`` and the gate's bookkeeping; the filter holds x, P, gate,
    track_nis, nis, stats, config, t, ``_I15`` (and ``_In`` for n > 15), ``_stacks``, ``_masks``, ``_run`` and
    ``_initialise``."""

    def _update(self, parts, frame: Frame) -> None:
        """One stacked Joseph-form update of all parts (pose first, then twist).

        One Cholesky solve S X = [H P | r] gives the gain and the state step; with S = U^T U,
        z = U S^-1 r = U^-T r splits into the parts' NIS: the first part's own (marginal) NIS and
        the next part's NIS given the first -- the NIS a sequential update would see. The gate
        tests them in that order; a rejected part is dropped and the rest solved again."""
        while parts:
            if len(parts) == 1:
                r, H, Rm = parts[0][1], parts[0][2], parts[0][3]
            else:
                (_, r1, H1, R1, _), (_, r2, H2, R2, _) = parts
                m1 = r1.size
                r = np.concatenate((r1, r2))
                H, Rm = self._stack_buffers(m1, r.size, H1.shape[1])  # reused: off-diagonal blocks stay zero
                H[:m1] = H1
                H[m1:] = H2
                Rm[:m1, :m1] = R1
                Rm[m1:, m1:] = R2
            P = self.P
            n = P.shape[0]                 # 15, or more with a layout's extra blocks (ekf.calibrated)
            PHt = P.dot(H.T)       # (ndarray.dot: half the call overhead of @ at these sizes)
            S = H.dot(PHt) + Rm
            rhs = np.empty((r.size, n + 1))
            rhs[:, :n] = PHt.T
            rhs[:, n] = r
            U, sol, info = _dposv(S, rhs)
            if info != 0:
                return
            if not (self.gate or self.track_nis):
                break
            # U's strict lower triangle still holds S (LAPACK leaves it): mask it off
            z = (U * self._triu(r.size)) @ sol[:, n]
            o, rejected = 0, None
            for p in parts:
                m = p[1].size
                zp = z[o:o + m]
                nis = float(zp @ zp)
                o += m
                if self.gate:
                    if nis > self.gate[p[0]]:
                        rejected = p
                        break
                    self._reject(p, True)
                if self.track_nis:
                    self.nis[p[0]].append(nis)
            if rejected is not None:
                if self.track_nis:
                    self.nis[rejected[0]].append(nis)
                parts = [p for p in parts if p is not rejected]
                self._reject(rejected, False)
                continue
            break
        if not parts:
            return
        self.last_innovation, self.last_nis = r, float(r @ sol[:, n])
        self.last_update = parts[0][0] if len(parts) == 1 else "pose+twist"
        K = sol[:, :n].T
        x = self.x
        x += PHt.dot(sol[:, n])
        x[3:6] = [_wrap1(a) for a in x[3:6].tolist()]
        # Joseph form: (I - KH) P (I - KH)^T + K R K^T stays symmetric positive definite under
        # round-off (and for any gain), unlike (I - KH) P.
        if n <= JOSEPH_PRODUCT_MAX_N:
            IKH = (self._I15 if n == 15 else self._In) - K.dot(H)
            P = IKH.dot(P).dot(IKH.T) + K.dot(Rm).dot(K.T)
        else:
            P = joseph_lowrank(P, PHt, K, H, Rm)
        P = P + P.T  # (not P += P.T: the overlap makes numpy copy anyway)
        P *= 0.5
        self.P = P

    def _stack_buffers(self, m1: int, m: int, n: int = 15):
        buf = self._stacks.get((m1, m, n))
        if buf is None:
            buf = self._stacks[(m1, m, n)] = (np.zeros((m, n)), np.zeros((m, m)))
        return buf

    def _triu(self, m: int) -> np.ndarray:
        mask = self._masks.get(m)
        if mask is None:
            mask = self._masks[m] = np.triu(np.ones((m, m)))
        return mask

    def _reject(self, part, ok: bool) -> None:
        """Bookkeeping of the gate; after a run of rejections re-initialise from the
        measurement, so the filter can never lock itself out."""
        kind, meas = part[0], part[4]
        if ok:
            self._run[kind] = 0
            return
        self.stats["rejected"][kind] += 1
        self._run[kind] += 1
        if self._run[kind] < self.config.ekf.gate_reinit_after:
            return
        self._run[kind] = 0
        self.stats["reinit"] += 1
        if kind == "pose":
            self._initialise(Frame(k=0, t=self.t, tag_pose=meas), keep=True)
        else:
            R = euler_R(self.x[Q_])
            self.x[V_] = R @ meas.v_body
            self.P[V_, :] = 0.0
            self.P[:, V_] = 0.0
            self.P[V_, V_] = R @ meas.cov[3:, 3:] @ R.T
