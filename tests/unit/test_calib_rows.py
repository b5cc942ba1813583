"""The calibrated smoother's measurement factors stacked by shape (calib_factors.FrameRows): a
state with a tag pose and a flow twist gets one factor, the tag's rows over the twist's, equal
to the rows each measurement gives alone; the factors' order and keys; their cost."""
import dataclasses

import numpy as np
from gtsam.symbol_shorthand import X

from frontends.core.calib import Calibration
from frontends.sim import trajectory as tr
from frontends.sim.frames import simulate_frames
from graph.config import Config
from graph.estimators.calibration.plan import plan_for
from graph.estimators.settings import SelfCalSettings
from graph.estimators.smoother import calib_factors as cf
from graph.estimators.smoother import calibrated as sc


def _problem(drop_tags=()):
    traj = tr.make("figure8", duration=2.0, period=5.0, yaw_rate=0.3)
    calib = Calibration.default()
    frames = simulate_frames(traj, calib, seed=4).frames
    frames = [dataclasses.replace(f, tag_pose=None) if k in drop_tags else f for k, f in enumerate(frames)]
    plan = plan_for(SelfCalSettings(mount=True), calib, True, False, None)
    graph, init, key, n, records = sc._batch(frames, Config(), True, plan.kind)
    prob = sc._Problem(frames, Config(), plan, True, np.array([f.t for f in frames])[key >= 0], records)
    init.insert(cf.KEY_C, vector=np.asarray(plan.prior_mean, float) + 1e-3)
    return prob, init, n, records


def _rows(prob, init, n, rec):
    c = np.asarray(init.atVector(cf.KEY_C), float)
    T, v, bias = sc._states(init, n)
    _, d = prob.lay.split(c)
    return cf.frame_rows(rec, T, prob.xi(T, v, bias, d), prob.lay, prob.T0, c, prob.huber_k)


def test_tag_and_twist_rows_stack_into_one_factor_per_state():
    # some frames without a tag pose: states with only a twist
    prob, init, n, records = _problem(drop_tags=(5, 6, 11))
    rows = _rows(prob, init, n, prob.rec)
    tag_only = _rows(prob, init, n, cf.FrameRecords.build(records, use_twist=False))
    twist_only = _rows(prob, init, n, cf.FrameRecords.build(
        [(i, dataclasses.replace(f, tag_pose=None), dt) for i, f, dt in records]))
    per_state = lambda fr: {int(i[k]): (A0 if A0 is None else A0[k], A1[k], Ac[k], b[k])
                            for i, A0, A1, Ac, b, _ in fr.groups for k in range(len(i))}
    full, tags, twists = per_state(rows), per_state(tag_only), per_state(twist_only)
    assert set(full) == set(tags) | set(twists)
    assert set(tags) & set(twists) and set(twists) - set(tags)
    for i, (A0, A1, Ac, b) in full.items():
        parts = [p for p in (tags.get(i), twists.get(i)) if p is not None]
        np.testing.assert_array_equal(A1, np.vstack([p[1] for p in parts]))
        np.testing.assert_array_equal(Ac, np.vstack([p[2] for p in parts]))
        np.testing.assert_array_equal(b, np.concatenate([p[3] for p in parts]))
        if i in twists:
            want = np.vstack([np.zeros((6, 6))] * (i in tags) + [twists[i][0]])
            np.testing.assert_array_equal(A0, want)
        else:
            assert A0 is None
    # the factors: the tag states in order, then the twist-only ones; their keys; their cost
    facs = cf.jacobian_factors(rows)
    order = sorted(tags) + sorted(set(twists) - set(tags))
    assert len(facs) == rows.count == len(order)
    for i, f in zip(order, facs):
        want = ([X(i - 1)] if i in twists else []) + [X(i), cf.KEY_C]
        assert list(f.keys()) == want
        np.testing.assert_array_equal(f.getb(), full[i][3])
    cost = sum(0.5 * float(f.getb() @ f.getb()) for f in facs)
    np.testing.assert_allclose(cf.rows_cost(rows, prob.huber_k), cost, rtol=1e-12)
