"""What a sweep is made of (graph.sweep.spec, graph.app.sweep_cli): settings named by key and
rejected by name, grids and random samples, run keys (stable, distinct, versioned, by content),
seeds and values from the command line (the sweeps themselves: tests/flights/test_sweep.py)."""
import json

import numpy as np
import pytest

from frontends.core.errors import ConfigError, FlightError, UsageError
from graph.app import sweep_cli as sweep
from graph.sweep import spec as sweep_spec
from graph.sweep.execute import run_sweep
from graph.sweep.spec import FlightSpec, Scenario, SweepSpec, grid, random_settings
from tests.flights.test_sweep import spec_of


@pytest.mark.parametrize("key, value, needle", [
    ("imu.gyro_sigm", 1e-3, "'imu.gyro_sigm'"),           # unknown field
    ("imux.gyro_sigma", 1e-3, "'imux.gyro_sigma'"),        # unknown section
    ("smoother.huber_k", "big", "'smoother.huber_k'"),     # wrong type
    ("imu.gyro_sigma", -1.0, "imu.gyro_sigma"),            # impossible value
    ("imu", 1.0, "'imu'"),                                 # a section given a value
])
def test_unknown_or_bad_setting_rejected_by_name(key, value, needle):
    with pytest.raises(ConfigError) as e:
        spec_of(1, [{"imu.gyro_sigma": 2e-3}, {key: value}])
    msg = str(e.value)
    assert needle in msg and "\n" not in msg


def test_unknown_key_rejected_before_any_run(tmp_path):
    with pytest.raises(ConfigError, match="'ekf.gate'"):
        run_sweep(spec_of(1, [{"ekf.gate": 0.5}]), tmp_path / "out", serial=True)
    assert not (tmp_path / "out").exists()


def test_grid_and_random_settings():
    g = grid({"imu.gyro_sigma": [1e-3, 2e-3, 4e-3], "smoother.huber_k": [2.0, 4.0]})
    assert len(g) == 6 and len({json.dumps(s, sort_keys=True) for s in g}) == 6
    space = {"imu.gyro_sigma": ("log", 1e-4, 1e-2), "ekf.variant": ["filter1", "filter2"]}
    a, b = random_settings(space, 20, seed=3), random_settings(space, 20, seed=3)
    assert a == b and a != random_settings(space, 20, seed=4)
    v = np.array([s["imu.gyro_sigma"] for s in a])
    assert np.all((v >= 1e-4 * 0.9999) & (v <= 1e-2 * 1.0001))
    assert {s["ekf.variant"] for s in a} == {"filter1", "filter2"}
    with pytest.raises(ConfigError, match="imu.gyro_sigma"):
        random_settings({"imu.gyro_sigma": ("log", 0.0, 1.0)}, 2)


def test_run_keys_stable_distinct_and_versioned(monkeypatch):
    s1 = spec_of(3, [{"imu.gyro_sigma": 1e-3, "smoother.huber_k": 3.0}, {"imu.gyro_sigma": 2e-3}])
    s2 = spec_of(3, [{"smoother.huber_k": 3.0, "imu.gyro_sigma": 1e-3}, {"imu.gyro_sigma": 2e-3}])
    k1 = [t["key"] for t in s1.tasks()]
    assert k1 == [t["key"] for t in s2.tasks()]          # dict order does not matter
    assert len(set(k1)) == 6                             # every (flight, setting) its own key
    for t in s1.tasks("/tmp/x"):                         # tasks are plain values (nothing of GTSAM)
        assert json.loads(json.dumps(t)) == t
    # A setting equal to the default resolves to the same configuration: the same run.
    from frontends.config import ImuNoise
    default = spec_of(1, [{}]).tasks()[0]["key"]
    assert spec_of(1, [{"imu.gyro_sigma": ImuNoise().gyro_sigma}]).tasks()[0]["key"] == default
    assert spec_of(1, [{"imu.gyro_sigma": 3 * ImuNoise().gyro_sigma}]).tasks()[0]["key"] != default
    monkeypatch.setattr(sweep_spec, "tagsmooth_version", lambda: "9.9.9")
    assert not set(k1) & {t["key"] for t in s1.tasks()}  # a new version redoes everything


def test_parse_seeds_and_values():
    assert sweep.parse_seeds("0-3,7,9-10") == [0, 1, 2, 3, 7, 9, 10]
    assert sweep.parse_seeds("5") == [5]
    for bad in ("3-1", "a", ""):
        with pytest.raises(UsageError, match="--seeds"):
            sweep.parse_seeds(bad)
    assert sweep.parse_value("1e-3") == 1e-3 and sweep.parse_value("200") == 200
    assert sweep.parse_value("true") is True and sweep.parse_value("filter2") == "filter2"


def test_file_flights_are_keyed_by_content(tmp_path):
    a, b, c = tmp_path / "a.npz", tmp_path / "b.npz", tmp_path / "c.npz"
    a.write_bytes(b"flight one")
    b.write_bytes(b"flight one")
    c.write_bytes(b"flight two")
    keys = [SweepSpec([FlightSpec.file(p)], estimators=("vision",)).tasks()[0]["key"] for p in (a, b, c)]
    assert keys[0] == keys[1] != keys[2]
    with pytest.raises(FlightError, match="missing.npz"):
        SweepSpec([FlightSpec.file(tmp_path / "missing.npz")]).tasks()


def test_unknown_simulator_option_rejected_by_name():
    with pytest.raises(ConfigError, match="'no_such_option'"):
        Scenario("figure8", duration=3.0, options={"no_such_option": 1})
    with pytest.raises(ConfigError, match="'imu_noise.gyro'"):
        Scenario("figure8", options={"imu_noise.gyro": 1e-3})
    with pytest.raises(ConfigError, match="'rgb_typo'"):
        Scenario("figure8", level="images", options={"rgb_typo": True})


def test_unknown_trajectory_rejected_and_replay_keyed_by_content(tmp_path):
    with pytest.raises(ConfigError, match="'figure9'"):
        Scenario("figure9")
    t = np.linspace(0, 4, 81)
    rows = np.column_stack([t, 1.7 + 0.1 * np.sin(t), 1.3 + 0.1 * np.cos(t), 1.0 + 0 * t, 0 * t, 0 * t, 0.1 * t])
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    np.savetxt(a, rows)
    np.savetxt(b, rows)
    key = lambda p: SweepSpec([FlightSpec.simulated(Scenario(str(p)), 0)], estimators=("vision",)).tasks()[0]["key"]
    assert key(a) == key(b)
    np.savetxt(b, rows * 1.01)
    assert key(a) != key(b)
