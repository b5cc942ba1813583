"""The output folder owns only what it wrote (issue 17): never a user's file deleted, never a link
followed out of OUT, never a mix of two runs -- whatever the interleaving of runs and signals."""
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from graph.app.cli import main
from graph.outputs.rundir import HOME, RunDir, check_run_dir, read_manifest
from tests.conftest import ROOT


@pytest.fixture(scope="module")
def log(short_log):
    return short_log


@pytest.fixture(autouse=True)
def _no_figures(no_figures):
    """Every test here is about files and exit codes (tests/system/conftest.py)."""


def run(*args) -> int:
    return main(["-q", "run", *map(str, args)])


def files_of(root: Path) -> dict:
    """Every file under root, by relative path, with its bytes (our bookkeeping excluded)."""
    out = {}
    for d, _, names in os.walk(root, followlinks=True):
        rel = Path(d).relative_to(root)
        if rel.parts[:1] == (HOME,):
            continue
        for n in names:
            p = Path(d) / n
            if p.exists():
                out[str(rel / n)] = p.read_bytes()
    return out


# ---- the data-loss cases of the issue ----------------------------------------------------------
def test_out_is_the_inputs_folder_nothing_of_the_user_is_touched(log, tmp_path, monkeypatch, capsys):
    proj = tmp_path / "proj"
    (proj / "figures").mkdir(parents=True)
    (proj / "trajectories").mkdir()
    (proj / "flight.mat").write_bytes(log.read_bytes())
    (proj / "figures" / "my_plot.png").write_text("mine")
    (proj / "trajectories" / "gps_track.csv").write_text("mine")
    (proj / "summary.json").write_text("{}")
    before = files_of(proj)
    monkeypatch.chdir(proj)
    capsys.readouterr()
    assert run("flight.mat", "--out", ".") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds the input" in err[0], err
    assert files_of(proj) == before and not (proj / HOME).exists()


@pytest.mark.slow
def test_input_inside_out_trajectories_is_refused_and_kept(log, tmp_path, capsys):
    out = tmp_path / "out"
    assert run(log, "--out", out, "--estimators", "vision", "ekf") == 0
    inner = out / "trajectories"
    target = Path(os.path.realpath(inner)) / "flight.mat"
    target.write_bytes(log.read_bytes())
    capsys.readouterr()
    assert run(inner / "flight.mat", "--out", out) == 1
    assert "holds the input" in capsys.readouterr().err
    assert target.read_bytes() == log.read_bytes()


def test_a_folder_of_other_files_is_refused(log, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert run(log, "--out", out) == 1
    err = capsys.readouterr().err
    assert "not a tagsmooth run's (notes.txt)" in err and err.count("\n") == 1
    assert sorted(os.listdir(out)) == ["notes.txt"]


@pytest.mark.slow
def test_out_trajectories_linked_to_a_user_folder_is_never_followed(log, tmp_path, capsys):
    out, user = tmp_path / "out", tmp_path / "data"
    assert run(log, "--out", out, "--estimators", "vision", "ekf") == 0
    user.mkdir()
    (user / "precious.csv").write_text("mine")
    (out / "trajectories").unlink()
    (out / "trajectories").symlink_to(user)
    capsys.readouterr()
    assert run(log, "--out", out) == 1
    assert "trajectories: not written by tagsmooth (a link to" in capsys.readouterr().err
    assert sorted(os.listdir(user)) == ["precious.csv"] and (user / "precious.csv").read_text() == "mine"


def test_out_that_is_a_file_fails_at_once(log, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    t0 = time.perf_counter()
    assert run(log, "--out", f) == 1
    assert time.perf_counter() - t0 < 2.0
    assert "exists and is not a folder" in capsys.readouterr().err and f.read_text() == "x"


@pytest.mark.slow
def test_contradictory_mode_is_a_usage_error_and_keeps_the_earlier_run(log, tmp_path, capsys):
    out = tmp_path / "out"
    assert run(log, "--out", out, "--estimators", "vision", "ekf") == 0
    before = files_of(out)
    for args in (("--mode", "online", "--estimators", "smoother"), ("--mode", "offline", "--estimators", "ekf")):
        capsys.readouterr()
        assert run(log, "--out", out, *args) == 2
        assert "cannot run" in capsys.readouterr().err
    assert files_of(out) == before


@pytest.mark.slow
def test_a_failure_halfway_leaves_the_earlier_run_whole(log, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    assert run(log, "--out", out, "--estimators", "vision", "ekf") == 0
    before, man = files_of(out), read_manifest(out)
    real, calls = RunDir.write_bytes, []

    def fail_third(self, rel, data):
        calls.append(rel)
        if len(calls) == 3:
            raise OSError(28, "No space left on device", str(self.stage / rel))
        return real(self, rel, data)

    monkeypatch.setattr(RunDir, "write_bytes", fail_third)
    assert run(log, "--out", out) == 1
    assert files_of(out) == before and read_manifest(out) == man
    assert os.listdir(out / HOME / "runs") == [man["id"]]          # the failed run's folder is gone
    check_run_dir(out)


def test_a_second_run_into_a_locked_folder_fails_with_a_clear_message(log, tmp_path, capsys):
    out = tmp_path / "out"
    with RunDir(out):
        capsys.readouterr()
        assert run(log, "--out", out) == 1
        err = capsys.readouterr().err.strip()
        assert "another tagsmooth run is writing here (pid" in err and "\n" not in err
    assert run(log, "--out", out, "--estimators", "vision") == 0


# ---- interleavings of two runs and SIGTERM -------------------------------------------------------
WRITER = textwrap.dedent("""
    import signal, sys, time
    sys.path.insert(0, {root!r})
    from graph.outputs.rundir import InterruptedAfterCommit, RunDir, Terminated, OutputError
    def term(s, f):
        raise Terminated()
    signal.signal(signal.SIGTERM, term)
    out, tag, n, pause = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
    try:
        with RunDir(out) as rd:
            print("open", flush=True)
            for i in range(n):
                rd.write_text(f"trajectories/t{{i}}.csv", tag * (i + 1))
                time.sleep(pause)
            rd.write_text("metrics.json", '{{"tag": "' + tag + '", "n": ' + str(n) + '}}')
            rd.commit()
        print("committed", flush=True)
    except OutputError as e:
        print("refused", e, flush=True)
        sys.exit(1)
    except InterruptedAfterCommit:
        print("committed", flush=True)
        sys.exit(143)
    except Terminated:
        sys.exit(143)
""")


def shown(out: Path):
    """(tag, n) of the run the folder shows, or None; asserts the shown run is whole. The pointer
    is read before and after: a sample that straddles a switch says nothing and is dropped."""
    before = read_manifest(out)
    if before is None:         # the pointer was read, then its run removed by a switch: a straddle
        return "switched" if (out / ".tagsmooth" / "current").is_symlink() else None
    try:
        man = check_run_dir(out)
        meta = json.loads((out / "metrics.json").read_text())
        bodies = {p.name: p.read_text() for p in (out / "trajectories").iterdir()}
    except (FileNotFoundError, AssertionError):
        after = read_manifest(out)
        if after is None or after["id"] != before["id"]:
            return "switched"
        raise
    after = read_manifest(out)
    if after is None or after["id"] != before["id"] or man["id"] != before["id"]:
        return "switched"
    tag, n = meta["tag"], meta["n"]
    assert bodies == {f"t{i}.csv": tag * (i + 1) for i in range(n)}, (tag, n, sorted(bodies))
    return tag, n


@pytest.mark.slow
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(n=st.tuples(st.integers(1, 6), st.integers(1, 6)), start_b=st.floats(0.0, 0.6),
       pause=st.sampled_from([0.0, 0.01, 0.05]), kill=st.sampled_from(["none", "a", "b"]),
       kill_at=st.floats(0.0, 0.6))
def test_interleaved_runs_and_sigterm_always_show_one_whole_run(tmp_path_factory, n, start_b, pause, kill, kill_at):
    out = tmp_path_factory.mktemp("il") / "out"
    script = WRITER.format(root=str(ROOT))
    first = subprocess.run([sys.executable, "-c", script, str(out), "z", "2", "0"], capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    procs, t0, sent = {}, time.monotonic(), False
    procs["a"] = subprocess.Popen([sys.executable, "-c", script, str(out), "a", str(n[0]), str(pause)],
                                  stdout=subprocess.PIPE, text=True)
    seen = set()
    while any(p.poll() is None for p in procs.values()) or "b" not in procs:
        now = time.monotonic() - t0
        if "b" not in procs and now >= start_b:
            procs["b"] = subprocess.Popen([sys.executable, "-c", script, str(out), "b", str(n[1]), str(pause)],
                                          stdout=subprocess.PIPE, text=True)
        if kill != "none" and not sent and now >= kill_at and kill in procs and procs[kill].poll() is None:
            procs[kill].send_signal(signal.SIGTERM)
            sent = True
        s = shown(out)                               # at every moment: one whole run
        assert s is not None
        seen.add(s)
    rcs = {k: p.wait() for k, p in procs.items()}
    outs = {k: p.stdout.read() for k, p in procs.items()}
    for k, rc in rcs.items():      # -15: killed while Python starts (before the handler) or shuts down
        # (after its last word: committed, or refused because the other run held the folder)
        assert rc in (0, 1, 143) or (rc == -signal.SIGTERM and (not outs[k] or "committed" in outs[k]
                                                                or outs[k].startswith("refused"))), (rcs, outs)
    committed = [k for k in ("a", "b") if "committed" in outs[k]]
    final = shown(out)
    if committed:
        assert final[0] in committed
        assert final == (final[0], n["ab".index(final[0])])
    else:
        assert final == ("z", 2)
    # nothing left over: only the shown run's folder and our bookkeeping
    assert os.listdir(out / HOME / "runs") == [read_manifest(out)["id"]]
    assert not [p for p in (out / HOME).iterdir() if p.name.startswith(".current-")]
    assert sorted(os.listdir(out)) == [HOME, "metrics.json", "trajectories"]
