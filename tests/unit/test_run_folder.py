"""The run folder itself (graph.outputs.rundir.RunDir): files beside a run are kept and the
old run's entries go, an interrupted first run leaves nothing, paths outside the run and a file
as the folder are refused (through the command line and processes: tests/system/test_rundir.py)."""
import json
import os

import pytest

from graph.outputs.rundir import HOME, OutputError, RunDir, check_run_dir, read_manifest


def one_run(rd: RunDir, tag: str, names=("a.csv", "b.csv"), extra=()):
    for n in names:
        rd.write_text(f"trajectories/{n}", tag)
    for rel in extra:
        rd.write_text(rel, tag)
    rd.write_text("metrics.json", json.dumps({"tag": tag}))
    rd.commit()


def test_user_files_beside_an_earlier_run_are_kept_and_old_entries_go(tmp_path):
    out = tmp_path / "out"
    with RunDir(out) as rd:
        one_run(rd, "1", ("a.csv", "b.csv"), extra=("figures/x.png",))
    assert sorted(os.listdir(out)) == [HOME, "figures", "metrics.json", "trajectories"]
    (out / "notes.txt").write_text("mine")
    with RunDir(out) as rd:
        one_run(rd, "2", ("a.csv",))
    assert sorted(os.listdir(out)) == [HOME, "metrics.json", "notes.txt", "trajectories"]
    assert sorted(os.listdir(out / "trajectories")) == ["a.csv"]
    assert check_run_dir(out)["files"][0]["path"] == "metrics.json"
    assert os.listdir(out / HOME / "runs") == [read_manifest(out)["id"]]


def test_an_interrupted_first_run_leaves_nothing(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        with RunDir(out) as rd:
            rd.write_text("metrics.json", "x")
            raise KeyboardInterrupt
    assert not out.exists()


def test_paths_outside_the_run_are_refused(tmp_path):
    with RunDir(tmp_path / "out") as rd:
        for bad in ("../x", "/etc/x", f"{HOME}/x", "a/../../x"):
            with pytest.raises(ValueError):
                rd.write_text(bad, "x")


def test_refusals_are_output_errors(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError):
        RunDir(tmp_path / "f")
