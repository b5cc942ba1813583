"""The rough edges a new user met on a first run (issue 16), each one through the command line:
output options after the subcommand, what the first lines say, the sweep without Dask, the
simulator's file names, ``--detect``, and the bench's short summary."""
import builtins
import json
import logging

import numpy as np
import pytest

from graph.app.cli import main

pytestmark = pytest.mark.system


def _err_lines(capsys):
    return [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]


@pytest.fixture(scope="module")
def short_flight(tmp_path_factory):
    """A 3 s course-format flight with images (and the corners the simulator gives)."""
    path = tmp_path_factory.mktemp("fr") / "short.mat"
    assert main(["-q", "simulate", str(path), "--trajectory", "figure8", "--duration", "3", "--seed", "4"]) == 0
    return path


@pytest.mark.slow
@pytest.mark.parametrize("where", ["before", "after"])
def test_quiet_works_before_and_after_the_subcommand(short_flight, tmp_path, capsys, where):
    argv = ["run", str(short_flight), "--out", str(tmp_path / "o"), "--estimators", "vision", "ekf"]
    argv = ["-q"] + argv if where == "before" else argv + ["-q"]
    assert main(argv) == 0
    cap = capsys.readouterr()
    assert cap.err == "" and cap.out == ""           # errors only
    assert (tmp_path / "o" / "metrics.json").is_file()


@pytest.mark.slow
def test_verbose_after_the_subcommand_gives_debug_lines_and_q_with_v_is_a_usage_error(short_flight, tmp_path, capsys):
    assert main(["run", str(short_flight), "--out", str(tmp_path / "o"), "--estimators", "vision", "-v"]) == 0
    assert logging.getLogger("tagsmooth").getEffectiveLevel() == logging.DEBUG
    capsys.readouterr()
    assert main(["run", str(short_flight), "--out", str(tmp_path / "o2"), "-q", "-v"]) == 2
    err = _err_lines(capsys)
    assert len(err) == 1 and "contradict" in err[0]
    assert not (tmp_path / "o2").exists()
    assert main(["run", str(short_flight), "--log-level", "warning", "--out", str(tmp_path / "o3"),
                 "--estimators", "vision"]) == 0
    assert logging.getLogger("tagsmooth").getEffectiveLevel() == logging.WARNING


@pytest.mark.slow
def test_the_first_line_says_what_differs_from_the_defaults_not_the_whole_configuration(short_flight, tmp_path,
                                                                                        capsys):
    assert main(["run", str(short_flight), "--out", str(tmp_path / "a"), "--estimators", "vision"]) == 0
    err = _err_lines(capsys)
    assert err[0].startswith("configuration: the defaults")
    assert all(len(ln) < 400 for ln in err), max(err, key=len)
    cfg = tmp_path / "c.toml"
    cfg.write_text("[prior]\npos_sigma = 0.02\n")
    assert main(["run", str(short_flight), "--config", str(cfg), "--out", str(tmp_path / "b"), "--estimators", "vision"]) == 0
    first = _err_lines(capsys)[0]
    assert first.startswith("configuration:") and "pos_sigma" in first and "the defaults" not in first
    assert len(first) < 400
    # the whole of it is in config.json
    assert json.loads((tmp_path / "b" / "config.json").read_text())["prior"]["pos_sigma"] == 0.02


@pytest.mark.slow
def test_run_detect_detects_the_tags_even_when_the_log_has_corners(short_flight, tmp_path, capsys):
    for flag, out in (([], "given"), (["--detect"], "detected")):
        assert main(["-q", "run", str(short_flight), "--out", str(tmp_path / out), "--estimators", "vision"] + flag) == 0
    given = np.loadtxt(tmp_path / "given" / "trajectories" / "vision.csv", delimiter=",", skiprows=1)
    det = np.loadtxt(tmp_path / "detected" / "trajectories" / "vision.csv", delimiter=",", skiprows=1)
    assert given.shape == det.shape
    # the simulator's corners are exact plus 0.5 px noise; the detector finds its own: close, not equal
    assert not np.array_equal(given[:, 1:4], det[:, 1:4])
    assert np.nanmedian(np.linalg.norm(given[:, 1:4] - det[:, 1:4], axis=1)) < 0.02


def test_run_detect_without_images_is_a_usage_error(tmp_path, capsys):
    path = tmp_path / "noimg.mat"
    assert main(["-q", "simulate", str(path), "--trajectory", "hover", "--duration", "2", "--no-images"]) == 0
    assert main(["run", str(path), "--detect", "--out", str(tmp_path / "o")]) == 2
    err = _err_lines(capsys)       # the run's info lines, then the error in one line, no traceback
    assert "--detect" in err[-1] and "no images" in err[-1] and not any("Traceback" in ln for ln in err)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("name", ["foo.csv", "foo.txt", "foo.MAT.gz"])
def test_simulate_refuses_a_name_whose_suffix_is_no_format_it_writes(tmp_path, capsys, name):
    assert main(["simulate", str(tmp_path / name), "--duration", "1"]) == 2
    err = _err_lines(capsys)
    assert len(err) == 1 and name in err[0] and ".mat" in err[0]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_sweep_without_dask_runs_serially_and_says_what_to_install(tmp_path, capsys, monkeypatch):
    real_import = builtins.__import__

    def no_dask(name, *a, **kw):
        if name.split(".")[0] in ("dask", "distributed"):
            raise ModuleNotFoundError(f"No module named '{name}'")
        return real_import(name, *a, **kw)

    import importlib.util
    real_find = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name.split(".")[0] in ("dask", "distributed") else real_find(name, *a))
    monkeypatch.setattr(builtins, "__import__", no_dask)
    out = tmp_path / "sw"
    rc = main(["sweep", "--scenario", "hover", "--seeds", "0-1", "--duration", "2", "--level", "measurement",
               "--estimators", "ekf", "--out", str(out)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "pip install -e '.[sweep]'" in cap.err and "serially" in cap.err
    assert (out / "results.csv").is_file() and len((out / "results.csv").read_text().splitlines()) == 1 + 2
    # with a scheduler named, there is nothing to fall back on: a usage error saying what to install
    rc = main(["sweep", "--scenario", "hover", "--seeds", "0", "--duration", "2", "--scheduler", "tcp://127.0.0.1:1",
               "--out", str(tmp_path / "sw2")])
    err = _err_lines(capsys)
    assert rc == 2 and len(err) == 1 and "pip install -e '.[sweep]'" in err[0]


def test_help_texts_have_no_issue_numbers_and_every_option_has_help(capsys):
    from graph.app.cli import build_parser
    p = build_parser()
    subs = next(a for a in p._actions if a.__class__.__name__ == "_SubParsersAction").choices
    for name, sp in subs.items():
        for a in sp._actions:
            if a.option_strings and a.dest != "help":
                assert a.help, f"{name} {a.option_strings}: no help text"
        text = sp.format_help()
        assert "issue" not in text.lower(), name


@pytest.mark.slow
def test_figure_workers_draw_the_same_figures_as_the_main_process(short_flight, tmp_path, capsys, monkeypatch):
    """The report's figures drawn by two spawned workers (``graph.outputs.figworkers``, the
    default of ``tagsmooth run`` on a machine with two cores) are those of the main process, byte
    for byte (the latency histogram excepted: it shows this run's own timings)."""
    outs = {}
    for n in ("0", "2"):
        monkeypatch.setenv("TAGSMOOTH_FIGURE_WORKERS", n)
        outs[n] = tmp_path / f"w{n}"
        assert main(["-q", "run", str(short_flight), "--out", str(outs[n])]) == 0
    a = sorted(p.name for p in (outs["0"] / "figures").iterdir())
    assert a == sorted(p.name for p in (outs["2"] / "figures").iterdir()) and len(a) >= 5
    for name in a:
        if name != "latency.png":
            assert (outs["0"] / "figures" / name).read_bytes() == (outs["2"] / "figures" / name).read_bytes(), name
    monkeypatch.setenv("TAGSMOOTH_FIGURE_WORKERS", "two")
    assert main(["run", str(short_flight), "--out", str(tmp_path / "bad")]) == 2
    err = _err_lines(capsys)
    assert "TAGSMOOTH_FIGURE_WORKERS='two'" in err[-1] and not (tmp_path / "bad").exists()


@pytest.mark.slow
def test_a_failing_figure_worker_fails_the_run_in_one_line_and_writes_nothing(short_flight, tmp_path, capsys):
    from graph.outputs.figworkers import FigureWorkers
    with FigureWorkers(2) as w:
        with pytest.raises(RuntimeError, match=r"figure worker: AttributeError"):
            w.draw([("x.png", "no_such_figure", ())])
        # the workers still answer after a failed job
        got = w.draw([("n.png", "nees", ({},))])
        assert got["n.png"][:8] == b"\x89PNG\r\n\x1a\n"
        # two submits, one collect (the online figures go out before the offline smoother):
        # every PNG, in the submits' order; a failure in the second batch is raised after all
        # answers are in, and the workers are in step for the next jobs
        w.submit([("a.png", "nees", ({},)), ("b.png", "nees", ({},))])
        w.submit([("c.png", "nees", ({},))])
        assert list(w.collect()) == ["a.png", "b.png", "c.png"]
        w.submit([("d.png", "nees", ({},))])
        w.submit([("e.png", "nees", ({},)), ("x.png", "no_such_figure", ())])
        with pytest.raises(RuntimeError, match=r"figure worker: AttributeError"):
            w.collect()
        assert list(w.draw([("f.png", "nees", ({},)), ("g.png", "nees", ({},))])) == ["f.png", "g.png"]
        with pytest.raises(RuntimeError, match="without submit"):
            w.collect()


@pytest.mark.slow
def test_sigint_with_figure_workers_prints_one_line_and_leaves_no_process(short_flight, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time
    env = dict(os.environ, TAGSMOOTH_FIGURE_WORKERS="2")
    p = subprocess.Popen([sys.executable, "-m", "graph.app.cli", "run", str(short_flight), "--out", str(tmp_path / "o")],
                         stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:           # the workers are started with the run
        kids = subprocess.run(["pgrep", "-P", str(p.pid)], capture_output=True, text=True).stdout.split()
        if len(kids) >= 2:
            break
        time.sleep(0.05)
    assert len(kids) >= 2, "no figure workers started"
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(("configuration:", "calibration:"))]
    assert p.returncode == 130, err
    assert not any("Traceback" in ln for ln in lines) and "interrupted" in lines[-1]
    time.sleep(0.5)
    for k in kids:                               # the workers went with it
        assert not os.path.exists(f"/proc/{k}") or open(f"/proc/{k}/stat").read().split()[2] == "Z"
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_ctrl_c_inside_a_string_exec_still_exits_130_under_python_m(tmp_path):
    """A Ctrl-C that lands while a dataclass or namedtuple is being built (a string exec inside
    CPython) used to make ``python -m graph.app.cli`` die of SIGINT (-2) after printing its line,
    instead of exiting 130: CPython remembers such a KeyboardInterrupt even when it is caught."""
    import os
    import subprocess
    import sys
    (tmp_path / "ctrlc_in_exec.py").write_text(
        "import sys\n"
        "import graph.app.cli as cli\n"
        "def interrupted(args):\n"
        "    exec('raise KeyboardInterrupt')\n"
        "cli.cmd_run = interrupted\n"
        "sys.argv = ['tagsmooth', 'run', 'x.mat']\n"
        "sys.exit(cli.main())\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.getcwd(), os.environ.get("PYTHONPATH", "")]))
    p = subprocess.run([sys.executable, "-m", "ctrlc_in_exec"], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=120)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 130, p.stderr
    assert len(lines) == 1 and "interrupted" in lines[0], p.stderr


def test_the_command_ends_at_once_with_mains_code_its_exit_handlers_run_and_its_output_flushed(tmp_path):
    """``entry`` (the ``tagsmooth`` script) skips the interpreter's teardown: the exit code is
    main's, atexit handlers still run, and what was printed (without a newline, unflushed)
    still arrives."""
    import subprocess
    import sys
    mark = tmp_path / "atexit_ran"
    code = ("import atexit, sys; from graph.app import cli; "
            f"atexit.register(lambda: open({str(mark)!r}, 'w').write('yes')); "
            "sys.stdout.write('unflushed'); "
            f"sys.argv = ['tagsmooth', 'run', {str(tmp_path / 'missing.mat')!r}, '--out', {str(tmp_path / 'o')!r}]; "
            "cli.entry()")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 1, p.stderr
    assert p.stdout == "unflushed" and mark.read_text() == "yes"
    err = [ln for ln in p.stderr.splitlines() if ln.strip() and not ln.startswith("configuration:")]
    assert len(err) == 1 and "missing.mat: file: no such file" in err[0], p.stderr


@pytest.mark.slow
def test_a_whole_run_with_self_calibration_never_imports_scipy_stats(short_flight, tmp_path):
    """scipy.stats costs ~1 s of every run to import; the χ² and normal quantiles of the report
    and of the self-calibration's significance tests come from scipy.special (a 3 s flight is
    shorter than the start-up window: its estimate and plan run at the end, the same code)."""
    import subprocess
    import sys
    code = ("import sys; from graph.app.cli import main; "
            f"rc = main(['-q', 'run', {str(short_flight)!r}, '--out', {str(tmp_path / 'o')!r}]); "
            "print(rc, sorted(m for m in sys.modules if m.startswith('scipy.stats')))")
    env = {**__import__("os").environ, "TAGSMOOTH_FIGURE_WORKERS": "0"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "0 []", out.stdout[-2000:]
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["calibration"]["estimated"], "self-calibration ran"


@pytest.fixture
def no_rosbags(monkeypatch):
    """This process as a fresh install without the [ros] extra: rosbags cannot be found."""
    import importlib.util
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a, **k: None if name == "rosbags" else real(name, *a, **k))


@pytest.mark.parametrize("argv", [["run", "{bag}", "--out", "{tmp}/o"],
                                  ["run", "{flight}", "--out", "{tmp}/o", "--bag", "{tmp}/odom.bag"],
                                  ["simulate", "{tmp}/new.bag", "--duration", "1"]])
def test_bags_without_the_ros_extra_say_what_to_install_in_one_line(no_rosbags, short_flight, tmp_path, capsys, argv):
    bag = tmp_path / "in.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 64)
    args = [a.format(bag=bag, tmp=tmp_path, flight=short_flight) for a in argv]
    assert main(["-q", *args]) == 2
    lines = _err_lines(capsys)
    assert len(lines) == 1 and "pip install -e '.[ros]'" in lines[0], lines
    assert not (tmp_path / "o").exists() and not (tmp_path / "new.bag").exists() and not (tmp_path / "odom.bag").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["in.bag"]          # nothing half-written
