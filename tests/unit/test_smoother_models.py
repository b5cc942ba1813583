"""The smoother's IMU model (graph.estimators.smoother.models): preintegration of a held sample
against a fine numerical integration, the left Jacobian applied without matrices."""
import gtsam
import numpy as np
import pytest

from frontends.core.geometry import so3_left_jacobian
from graph.config import Config
from graph.estimators.smoother import models as noise


@pytest.mark.slow
def test_imu_integration_is_exact_for_a_held_sample():
    """noise.integrate (the J_l correction of gtsam's start-of-sample rotation) against a fine
    numerical integration of a held body rate and specific force."""
    cfg = Config()
    pim = gtsam.PreintegratedCombinedMeasurements(noise.pim_params(cfg, True))
    w, f, dt = np.array([0.8, -0.5, 1.2]), np.array([0.5, -0.3, 9.9]), 0.04
    from frontends.core.measurements import ImuSamples
    noise.integrate(pim, ImuSamples(0.0, dt, [0.0], w[None], f[None]))
    n = 20000
    h = dt / n
    R, v, p = np.eye(3), np.zeros(3), np.zeros(3)
    dR = gtsam.Rot3.Expmap(w * h).matrix()
    for _ in range(n):  # midpoint rule on a fine grid
        Rm = R @ gtsam.Rot3.Expmap(w * h / 2).matrix()
        a = Rm @ f
        p = p + v * h + 0.5 * a * h * h
        v = v + a * h
        R = R @ dR
    np.testing.assert_allclose(pim.deltaRij().matrix(), R, atol=1e-10)
    np.testing.assert_allclose(pim.deltaVij(), v, atol=1e-9)
    np.testing.assert_allclose(pim.deltaPij(), p, atol=np.linalg.norm(w) * np.linalg.norm(f) * dt**3 / 6)


@pytest.mark.parametrize("scale", [0.0, 1e-8, 1e-3, 0.5, 3.0])
def test_left_jacobian_applied_without_matrices_equals_the_matrix_product(scale):
    rng = np.random.default_rng(7)
    for _ in range(20):
        phi, f = scale * rng.normal(size=3), rng.normal(size=3) * 9.81
        assert np.allclose(noise._left_jacobian_times(phi, f), so3_left_jacobian(phi) @ f, rtol=1e-12, atol=1e-12)
