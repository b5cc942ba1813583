"""Nothing lost: every output goes to a temporary file and is renamed into place; Ctrl-C during
``tagsmooth run`` leaves either the complete previous outputs or the complete new ones (never a
mix, never a partial or staging file), says which on stderr and exits 130; a second run into the
same directory replaces the first one whole.

SIGINT is sent to a real ``tagsmooth run`` process at several moments (right after start-up,
during estimation, while the outputs are written); the moments a process cannot be caught at
reliably (inside the write, inside the commit) are also forced in-process.
"""
import hashlib
import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import graph.io
from frontends.simulate import SimOptions, simulate, write_studentdata
from frontends.trajectory import figure_eight
from graph.cli import main

NOTHING = "tagsmooth: interrupted: nothing was written (earlier outputs, if any, are untouched)"
COMPLETE = re.compile(r"tagsmooth: interrupted: the outputs in (.+) are complete \(this run's\)")


@pytest.fixture(scope="module", autouse=True)
def no_figures():
    """In-process runs skip the figures (~2 s a run; they go through the same staging as every
    other file). The ``tagsmooth run`` processes draw them."""
    import graph.report
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(graph.report, "figures", lambda result, errs, truth: {})
        yield


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """A 12 s log (the smoother takes seconds: room to interrupt) and a 2 s one, no images."""
    d = tmp_path_factory.mktemp("logs")
    for name, dur in (("long", 12.0), ("short", 2.0)):
        write_studentdata(simulate(figure_eight(duration=dur), opts=SimOptions(images=False, seed=9)), d / f"{name}.mat")
    return d


def snapshot(root: Path) -> dict:
    """relative path -> sha256 of every file under root (hidden ones included)."""
    if not root.exists():
        return {}
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def leftovers(root: Path) -> list:
    """Staging folders or temporary files a run may have left."""
    if not root.exists():
        return []
    return [str(p) for p in root.rglob("*") if p.name.startswith(".") or p.name.endswith(".tmp")]


def assert_complete_run(out: Path, estimators):
    m = json.loads((out / "metrics.json").read_text())
    assert sorted(m["estimates"]) == sorted(estimators)
    assert sorted(p.stem for p in (out / "trajectories").iterdir()) == sorted(estimators)
    for name in estimators:
        lines = (out / "trajectories" / f"{name}.csv").read_text().splitlines()
        assert lines[0] == graph.io.CSV_HEADER and len(lines) - 1 == m["estimates"][name]["frames_total"]
    assert (out / "report.html").read_text().rstrip().endswith("</html>")
    json.loads((out / "config.json").read_text())


def previous_run(log: Path, out: Path, estimators=("vision", "ekf")) -> dict:
    assert main(["-q", "run", str(log), "--out", str(out), "--estimators", *estimators]) == 0
    assert_complete_run(out, estimators)
    (out / "my-notes.txt").write_text("not the program's")      # a foreign file: always left alone
    return snapshot(out)


# ---- a real process ------------------------------------------------------------------------------
def _command():
    exe = Path(sys.executable).with_name("tagsmooth")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "graph.cli"]


class Proc:
    """``tagsmooth run ...`` with its stderr read line by line in a thread."""

    def __init__(self, *args, cwd):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        # SIGINT back to its default in the child, whatever the test runner's parent did with it
        self.p = subprocess.Popen([*_command(), "run", *map(str, args)], cwd=cwd, env=env, text=True,
                                  stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        self.lines, self.q = [], queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stderr:
            self.q.put(line.rstrip("\n"))
        self.q.put(None)

    def wait_for(self, pattern: str, timeout: float = 60.0) -> bool:
        """Until a stderr line matches (True) or the process ends (False)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.q.get(timeout=0.05)
            except queue.Empty:
                continue
            if line is None:
                return False
            self.lines.append(line)
            if re.search(pattern, line):
                return True
        raise AssertionError(f"timeout waiting for {pattern!r}; stderr so far: {self.lines[-5:]}")

    def interrupt_and_wait(self, send: bool = True):
        if send and self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
        rc = self.p.wait(timeout=120)
        while (line := self.q.get(timeout=30)) is not None:
            self.lines.append(line)
        return rc, self.lines


def _check_interrupted(rc, lines, out, before):
    assert rc == 130, lines[-5:]
    assert not any("Traceback" in ln for ln in lines), lines
    assert lines[-1] == NOTHING, lines[-3:]
    assert snapshot(out) == before                               # the previous outputs, byte for byte
    assert leftovers(out) == []


@pytest.mark.parametrize("previous", [True, False], ids=["over-a-previous-run", "into-nothing"])
def test_sigint_right_after_start(logs, tmp_path, previous):
    """SIGINT as soon as the resolved configuration is logged (before the flight is read)."""
    out = tmp_path / "out"
    before = previous_run(logs / "short.mat", out) if previous else {}
    p = Proc(logs / "long.mat", "--out", out, cwd=tmp_path)
    assert p.wait_for(r"^configuration: ")
    rc, lines = p.interrupt_and_wait()
    _check_interrupted(rc, lines, out, before)
    assert out.exists() == previous                              # nothing created when there was nothing


def test_sigint_during_estimation(logs, tmp_path):
    """SIGINT a second into the estimators (the 12 s log takes the smoother several seconds):
    the process has not begun to write."""
    out = tmp_path / "out"
    before = previous_run(logs / "short.mat", out)
    p = Proc(logs / "long.mat", "--out", out, cwd=tmp_path)
    assert p.wait_for(r"^flight long \(studentdata\): ")         # logged just before the estimators start
    time.sleep(1.0)
    assert p.p.poll() is None and not [q for q in out.iterdir() if q.name.startswith(".tagsmooth-staging")]
    rc, lines = p.interrupt_and_wait()
    _check_interrupted(rc, lines, out, before)


def test_sigint_while_the_outputs_are_written(logs, tmp_path):
    """SIGINT the moment the staging folder appears. Either the write is cut short (the previous
    outputs stay, 'nothing was written') or the commit had begun (it finishes with SIGINT held:
    the new outputs, complete, and stderr says so). Never a mix, never a staging file."""
    out = tmp_path / "out"
    before = previous_run(logs / "short.mat", out, ("vision", "ekf", "smoother_online", "smoother"))
    p = Proc(logs / "short.mat", "--out", out, "--estimators", "vision", "ekf", cwd=tmp_path)
    seen = False
    end = time.monotonic() + 120
    while p.p.poll() is None and time.monotonic() < end:
        if any(q.name.startswith(".tagsmooth-staging") for q in out.iterdir()):
            p.p.send_signal(signal.SIGINT)
            seen = True
            break
        time.sleep(0.0005)
    rc, lines = p.interrupt_and_wait(send=False)
    assert not any("Traceback" in ln for ln in lines), lines
    assert leftovers(out) == []
    print(f"staging seen: {seen}, exit {rc}, last line: {lines[-1] if lines else ''}")
    if rc == 0:                                                  # finished before the signal: the new run
        assert not seen
        assert_complete_run(out, ["vision", "ekf"])
    elif lines[-1] == NOTHING:
        assert rc == 130 and snapshot(out) == before
    else:
        assert rc == 130 and COMPLETE.fullmatch(lines[-1]), lines[-3:]
        assert_complete_run(out, ["vision", "ekf"])
        assert (out / "my-notes.txt").read_text() == "not the program's"


# ---- the same moments, forced in-process ------------------------------------------------------------
def test_interrupt_in_the_middle_of_writing_keeps_the_previous_outputs(logs, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    before = previous_run(logs / "short.mat", out)
    real, calls = graph.io.OutputDir.write_text, []

    def write_then_ctrl_c(self, rel, text):
        calls.append(rel)
        if len(calls) == 3:                                      # two files staged, the third not
            raise KeyboardInterrupt
        return real(self, rel, text)

    monkeypatch.setattr(graph.io.OutputDir, "write_text", write_then_ctrl_c)
    capsys.readouterr()
    assert main(["-q", "run", str(logs / "short.mat"), "--out", str(out), "--estimators", "vision", "ekf", "smoother"]) == 130
    assert capsys.readouterr().err.strip().splitlines() == [NOTHING]
    assert len(calls) == 3
    assert snapshot(out) == before and leftovers(out) == []


def test_sigint_during_the_commit_is_held_until_it_is_complete(logs, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    previous_run(logs / "short.mat", out, ("vision", "ekf", "smoother"))
    real, moved = os.replace, []

    def replace_and_ctrl_c(src, dst):
        if not moved:
            os.kill(os.getpid(), signal.SIGINT)                  # Ctrl-C at the first rename
        moved.append(dst)
        return real(src, dst)

    monkeypatch.setattr(graph.io.os, "replace", replace_and_ctrl_c)
    capsys.readouterr()
    assert main(["-q", "run", str(logs / "short.mat"), "--out", str(out), "--estimators", "vision", "ekf"]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and COMPLETE.fullmatch(err[0]) and Path(COMPLETE.fullmatch(err[0])[1]) == out, err
    assert_complete_run(out, ["vision", "ekf"])                  # the new run, whole: smoother.csv is gone
    assert sorted(moved) == sorted(p for p in out.rglob("*") if p.is_file() and p.name != "my-notes.txt")
    assert leftovers(out) == [] and (out / "my-notes.txt").exists()


def test_every_output_is_renamed_into_place(logs, tmp_path, monkeypatch):
    out = tmp_path / "out"
    real, renames = os.replace, {}

    def spy(src, dst):
        renames[Path(dst)] = Path(src)
        return real(src, dst)

    monkeypatch.setattr(graph.io.os, "replace", spy)
    assert main(["-q", "run", str(logs / "short.mat"), "--out", str(out), "--estimators", "vision", "ekf"]) == 0
    files = [p for p in out.rglob("*") if p.is_file()]
    assert len(files) >= 4
    for f in files:                                              # each one came from the staging folder
        assert f in renames, f
        assert renames[f].parent.name.startswith(".tagsmooth-staging") or \
            renames[f].parent.parent.name.startswith(".tagsmooth-staging"), renames[f]
    assert leftovers(out) == []


def test_second_run_replaces_never_mixes(logs, tmp_path):
    """Four estimators, then two on a shorter span into the same folder: the folder holds
    exactly what the second run alone writes (plus the user's own file), nothing of the first."""
    out, fresh = tmp_path / "out", tmp_path / "fresh"
    four = ["vision", "ekf", "smoother_online", "smoother"]
    second_args = ["--estimators", "vision", "ekf", "--t1", "1.0"]
    assert main(["-q", "run", str(logs / "short.mat"), "--out", str(out), "--estimators", *four]) == 0
    assert_complete_run(out, four)
    first, first_m = snapshot(out), json.loads((out / "metrics.json").read_text())
    (out / "my-notes.txt").write_text("mine")
    assert main(["-q", "run", str(logs / "short.mat"), "--out", str(out), *second_args]) == 0
    assert main(["-q", "run", str(logs / "short.mat"), "--out", str(fresh), *second_args]) == 0
    assert_complete_run(out, ["vision", "ekf"])                  # only 2 CSVs, metrics.json matches
    second = snapshot(out)
    assert set(second) == set(snapshot(fresh)) | {"my-notes.txt"}
    m = json.loads((out / "metrics.json").read_text())
    assert m == json.loads((fresh / "metrics.json").read_text()) | {"timing": m["timing"]}
    assert m["estimates"]["ekf"]["frames_total"] == m["summary"]["packets"] < first_m["summary"]["packets"]
    for rel in set(first) & set(second) - {"config.json"}:       # every result file rewritten
        assert first[rel] != second[rel], rel
    assert (out / "my-notes.txt").read_text() == "mine" and leftovers(out) == []
