"""Nothing lost: a run stages every output in its own run folder and shows it by one rename
(graph.outputs.rundir); Ctrl-C during ``tagsmooth run`` leaves either the complete previous outputs or the
complete new ones (never a mix, never a partial or staging file), says which on stderr and exits
130; a second run into the same directory replaces the first one whole.

SIGINT is sent to a real ``tagsmooth run`` process at several moments (right after start-up,
during estimation, while the outputs are written); the moments a process cannot be caught at
reliably (inside the write, inside the commit) are also forced in-process.
"""
import hashlib
import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import graph.outputs.contract
import graph.outputs.rundir
from frontends.sim.simulate import SimOptions, simulate
from frontends.sim.studentdata import write_studentdata
from frontends.sim.trajectory import figure_eight
from graph.app.cli import main
from graph.outputs.rundir import HOME, RunDir, check_run_dir, read_manifest

pytestmark = [pytest.mark.slow,     # real tagsmooth run processes, interrupted (0.4-16 s each here)
              pytest.mark.usefixtures("no_figures")]

NOTHING = "tagsmooth: interrupted: nothing was written (earlier outputs, if any, are untouched)"
COMPLETE = re.compile(r"tagsmooth: interrupted: the outputs in (.+) are complete \(this run's\)")


@pytest.fixture(scope="module")
def logs(tmp_path_factory, short_log):
    """A 12 s log (the smoother takes seconds: room to interrupt) and the session's 2 s one
    (tests/system/conftest.py), no images."""
    d = tmp_path_factory.mktemp("logs")
    write_studentdata(simulate(figure_eight(duration=12.0), opts=SimOptions(images=False, seed=9)), d / "long.mat")
    shutil.copyfile(short_log, d / "short.mat")
    return d


def snapshot(root: Path) -> dict:
    """relative path -> sha256 of every file the folder shows (through its links; our
    bookkeeping in .tagsmooth/ excluded, its lock holds a pid)."""
    if not root.exists():
        return {}
    out = {}
    for d, _, names in os.walk(root, followlinks=True):
        rel = Path(d).relative_to(root)
        if rel.parts[:1] == (HOME,):
            continue
        for n in names:
            out[str(rel / n)] = hashlib.sha256((Path(d) / n).read_bytes()).hexdigest()
    return dict(sorted(out.items()))


def new_run_folders(root: Path) -> list:
    """Run folders other than the one shown (a run being staged, or left over)."""
    runs = root / HOME / "runs"
    if not runs.is_dir():
        return []
    cur = read_manifest(root)
    return [p for p in runs.iterdir() if cur is None or p.name != cur["id"]]


def leftovers(root: Path) -> list:
    """Staging folders, stray pointer links or temporary files a run may have left."""
    if not root.exists():
        return []
    bad = [str(p) for p in root.rglob("*") if p.name.endswith(".tmp")] + [str(p) for p in new_run_folders(root)]
    if (root / HOME).is_dir():
        bad += [str(p) for p in (root / HOME).iterdir() if p.name.startswith(".current-")]
    return bad


def assert_complete_run(out: Path, estimators):
    m = json.loads((out / "metrics.json").read_text())
    assert sorted(m["estimates"]) == sorted(estimators)
    # the contract's CSVs (beside them: TUM, covariance and truth files, DESIGN.md's additions)
    assert sorted(p.stem for p in (out / "trajectories").glob("*.csv") if p.stem != "truth") == sorted(estimators)
    for name in estimators:
        lines = (out / "trajectories" / f"{name}.csv").read_text().splitlines()
        assert lines[0] == graph.outputs.contract.CSV_HEADER and len(lines) - 1 == m["estimates"][name]["frames_total"]
    assert (out / "report.html").read_text().rstrip().endswith("</html>")
    json.loads((out / "config.json").read_text())
    check_run_dir(out)


def previous_run(log: Path, out: Path, estimators=("vision", "ekf")) -> dict:
    assert main(["-q", "run", str(log), "--out", str(out), "--estimators", *estimators]) == 0
    assert_complete_run(out, estimators)
    (out / "my-notes.txt").write_text("not the program's")      # a foreign file: always left alone
    return snapshot(out)


# ---- a real process ------------------------------------------------------------------------------
def _command():
    exe = Path(sys.executable).with_name("tagsmooth")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "graph.app.cli"]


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
    assert p.p.poll() is None and not [f for d in new_run_folders(out) for f in d.rglob("*")]
    rc, lines = p.interrupt_and_wait()
    _check_interrupted(rc, lines, out, before)


def test_sigint_while_the_outputs_are_written(logs, tmp_path):
    """SIGINT the moment the first output file is staged. Either the write is cut short (the
    previous outputs stay, 'nothing was written') or the commit had begun (it finishes with SIGINT
    held: the new outputs, complete, and stderr says so). Never a mix, never a staging file."""
    out = tmp_path / "out"
    before = previous_run(logs / "short.mat", out, ("vision", "ekf", "smoother_online", "smoother"))
    p = Proc(logs / "short.mat", "--out", out, "--estimators", "vision", "ekf", cwd=tmp_path)
    seen = False
    end = time.monotonic() + 120
    while p.p.poll() is None and time.monotonic() < end:
        if any(f for d in new_run_folders(out) for f in d.rglob("*")):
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
    real, calls = RunDir.write_text, []

    def write_then_ctrl_c(self, rel, text):
        calls.append(rel)
        if len(calls) == 3:                                      # two files staged, the third not
            raise KeyboardInterrupt
        return real(self, rel, text)

    monkeypatch.setattr(RunDir, "write_text", write_then_ctrl_c)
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
            os.kill(os.getpid(), signal.SIGINT)                  # Ctrl-C at the switch
        moved.append(Path(dst))
        return real(src, dst)

    monkeypatch.setattr(graph.outputs.rundir.os, "replace", replace_and_ctrl_c)
    capsys.readouterr()
    assert main(["-q", "run", str(logs / "short.mat"), "--out", str(out), "--estimators", "vision", "ekf"]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and COMPLETE.fullmatch(err[0]) and Path(COMPLETE.fullmatch(err[0])[1]) == out, err
    assert_complete_run(out, ["vision", "ekf"])                  # the new run, whole: smoother.csv is gone
    assert moved == [out / HOME / "current"]                     # one rename switched the whole run
    assert leftovers(out) == [] and (out / "my-notes.txt").exists()


def test_one_rename_switches_the_run(logs, tmp_path, monkeypatch):
    """Every file the folder shows lies in the current run's folder; the only rename of the run
    is the pointer's (so no moment shows half a run)."""
    out = tmp_path / "out"
    real, renames = os.replace, []

    def spy(src, dst):
        renames.append(Path(dst))
        return real(src, dst)

    monkeypatch.setattr(graph.outputs.rundir.os, "replace", spy)
    for _ in range(2):
        renames.clear()
        assert main(["-q", "run", str(logs / "short.mat"), "--out", str(out), "--estimators", "vision", "ekf"]) == 0
        assert renames == [out / HOME / "current"]
        man = check_run_dir(out)
        run = (out / HOME / "runs" / man["id"]).resolve()
        shown = [p for p in snapshot(out)]
        assert len(shown) >= 4 and sorted(shown) == sorted(f["path"] for f in man["files"])
        for rel in shown:
            assert (out / rel).resolve().is_relative_to(run), rel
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
