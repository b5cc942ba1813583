"""When each stage of a command ends, from its start (a script, not collected by pytest):

    python tests/bench/stage_times.py tagsmooth run LOG --out OUT

Runs the command and prints its stderr lines (the stages' "done" lines among them) with the
seconds since the start, then the exit code at the end.
"""
from __future__ import annotations

import subprocess
import sys
import time


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    t0 = time.perf_counter()
    p = subprocess.Popen(argv, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, bufsize=1)
    for line in p.stderr:
        print(f"{time.perf_counter() - t0:6.2f} {line.rstrip()}")
    p.wait()
    print(f"{time.perf_counter() - t0:6.2f} exit {p.returncode}")
    return p.returncode


if __name__ == "__main__":
    sys.exit(main())
