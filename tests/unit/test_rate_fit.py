"""``calibrated._moving_line``: the straight-line fit of held IMU samples over a time window
(the rate of the offline smoother's offset column, ``rate_function``)."""
import numpy as np
import pytest

from graph.estimators.smoother.calibrated import _moving_line, _nodes


def _intervals(rng, n, lo, hi):
    ends = np.cumsum(rng.uniform(lo, hi, n))
    return np.concatenate(([0.0], ends[:-1])), ends


@pytest.mark.parametrize("order", [1, 2])
def test_a_rate_polynomial_in_time_comes_out_exact_with_uneven_intervals(order):
    """Samples on a polynomial of the fit's order (at their midpoints), uneven intervals, some
    nodes only (``at``): the fit returns them, ends included."""
    rng = np.random.default_rng(1)
    t0, t1 = _intervals(rng, 400, 0.001, 0.03)
    tm = 0.5 * (t0 + t1)
    curve = 0.5 * tm * tm if order == 2 else 0.0 * tm
    x = np.column_stack((0.3 + 2.0 * tm - curve, -1.0 * tm + curve, np.full_like(tm, 0.7)))
    np.testing.assert_allclose(_moving_line(t0, t1, x, 0.14, order), x, atol=1e-9)
    at = _nodes(tm, 0.05)
    assert at[0] == 0 and at[-1] == len(tm) - 1 and np.all(np.diff(tm[at])[:-1] >= 0.05 - 0.03)
    np.testing.assert_allclose(_moving_line(t0, t1, x, 0.14, order, at), x[at], atol=1e-9)


def test_equal_intervals_give_the_mean_of_the_samples_around():
    """h = 3.5 dt: the interior value is the mean of the 7 samples around (the old fit over
    seven samples at one sample a 50 Hz frame); the ends the line through the first / last 7."""
    rng = np.random.default_rng(2)
    n, dt = 200, 0.02
    t0 = np.arange(n) * dt
    x = rng.normal(size=(n, 3))
    y = _moving_line(t0, t0 + dt, x, 3.5 * dt)
    mean7 = np.array([x[i - 3:i + 4].mean(axis=0) for i in range(3, n - 3)])
    np.testing.assert_allclose(y[3:-3], mean7, atol=1e-10)
    k = np.arange(7) - 3.0
    slope = (k[:, None] * x[:7]).sum(axis=0) / np.sum(k * k)
    np.testing.assert_allclose(y[:3], x[:7].mean(axis=0) + slope * k[:3, None], atol=1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("order,factor", [(1, 1.0), (2, 2.25)])
def test_the_noise_left_depends_on_the_span_not_on_the_sample_rate(order, factor):
    """White noise of one density held at 50 Hz and at 400 Hz (a sample's variance q / dt): the
    fitted rate's variance in the interior is the same, q / (2 h) for a line, 9/4 of it for a
    parabola (the centre value of a quadratic least-squares fit), within the scatter."""
    rng = np.random.default_rng(3)
    q, h, span = 1.0, 0.14, 200.0
    var = []
    for dt in (0.02, 0.0025):
        n = int(span / dt)
        t0 = np.arange(n) * dt
        x = rng.normal(size=(n, 1)) * np.sqrt(q / dt)
        y = _moving_line(t0, t0 + dt, x, h, order)
        var.append(float(np.var(y[n // 10:-n // 10])))
    np.testing.assert_allclose(var, factor * q / (2 * h), rtol=0.1)
