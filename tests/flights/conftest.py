"""Helpers shared by the simulated-flight tests (every test of this folder is a flight test)."""
import pytest


@pytest.fixture
def fail_smoother_update(monkeypatch):
    """``fail_smoother_update(n)``: the online smoother's n-th iSAM2 update raises the error
    gtsam gives for an indeterminate system (injected), the others run; returns the call counter."""
    from graph.estimators.smoother.online import Smoother

    def arm(n: int) -> dict:
        calls = {"n": 0}
        real = Smoother._update

        def flaky(self, g, vals, stamps):
            calls["n"] += 1
            if calls["n"] == n:
                raise RuntimeError("Indeterminate linear system detected (injected)")
            return real(self, g, vals, stamps)
        monkeypatch.setattr(Smoother, "_update", flaky)
        return calls
    return arm
