"""``tagsmooth run`` with the frontends in their own process (``frontends.forked``): Ctrl-C and
SIGTERM end the run with one line and the frontends process with it; a frontends error is the
same one-line error as in one process."""
import os
import signal
import subprocess
import sys
import time

import pytest

from graph.app.cli import main

pytestmark = [pytest.mark.system, pytest.mark.slow]


@pytest.fixture(scope="module")
def flight10(tmp_path_factory):
    """10 s with images (~500 packets): long enough to catch its frontends process running."""
    path = tmp_path_factory.mktemp("fk") / "f10.mat"
    assert main(["-q", "simulate", str(path), "--trajectory", "figure8", "--duration", "10", "--seed", "6"]) == 0
    return path


def _children(pid):
    return subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_while_the_frontends_run_in_their_process_ends_both_with_one_line(flight10, tmp_path, sig, code):
    env = dict(os.environ, TAGSMOOTH_FIGURE_WORKERS="0", TAGSMOOTH_FRONTEND_PROCESS="1")
    p = subprocess.Popen([sys.executable, "-m", "graph.app.cli", "run", str(flight10), "--out", str(tmp_path / "o")],
                         stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    deadline = time.monotonic() + 120
    kids = []
    while time.monotonic() < deadline and p.poll() is None:
        kids = _children(p.pid)
        if kids:
            break
        time.sleep(0.01)
    assert kids, "the frontends process was never seen"
    time.sleep(0.2)
    p.send_signal(sig)
    out, err = p.communicate(timeout=60)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert p.returncode == code, err
    assert not any("Traceback" in ln for ln in lines), err
    assert sum("interrupted" in ln or "terminated" in ln for ln in lines) == 1, err
    time.sleep(0.5)
    for k in kids:
        assert not os.path.exists(f"/proc/{k}") or open(f"/proc/{k}/stat").read().split()[2] == "Z"
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_the_forked_run_writes_what_the_one_process_run_writes(flight10, tmp_path):
    outs = {}
    for fp in ("0", "1"):
        env = dict(os.environ, TAGSMOOTH_FIGURE_WORKERS="0", TAGSMOOTH_FRONTEND_PROCESS=fp)
        r = subprocess.run([sys.executable, "-m", "graph.app.cli", "-q", "run", str(flight10), "--out",
                            str(tmp_path / fp)], capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, r.stderr
        outs[fp] = {n: (tmp_path / fp / "trajectories" / n).read_bytes()
                    for n in ("vision.csv", "ekf.csv", "smoother_online.csv", "smoother.csv")}
    assert outs["0"] == outs["1"]
