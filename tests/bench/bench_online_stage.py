"""The online stage with the frontends in their own process or not (a script, not collected by
pytest):

    python tests/bench/bench_online_stage.py LOG [--rounds 4]

Interleaved rounds of ``runner.run(flight, mode="online", frontend_process=False / True)`` on one
log: the stage's wall time, the time the estimators waited for frames, the frontends' and each
estimator's own seconds. Wall-clock on a shared machine: compare the two within a round.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from frontends import forked  # noqa: E402
from frontends.logs import read_flight  # noqa: E402
from graph import runner  # noqa: E402
from graph.config import Config  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("log")
    ap.add_argument("--rounds", type=int, default=4)
    args = ap.parse_args(argv)
    flight = read_flight(args.log)
    own = forked.forked_frames
    waits: list = []

    def timed(pipe):                  # the runner's own timer around the child's frames: the waits
        for item, wait in runner._timed(own(pipe)):
            waits.append(wait)
            yield item
    forked.forked_frames = timed
    for _ in range(args.rounds):
        for fp in (False, True):
            waits.clear()
            t0 = time.perf_counter()
            res = runner.run(flight, Config(), mode="online", frontend_process=fp)
            wall = time.perf_counter() - t0
            own_s = ", ".join(f"{n} {sum(v):.2f} s" for n, v in res.latencies.items())
            print(f"frontend process {'yes' if fp else 'no '}: online {wall:.2f} s; waited for frames "
                  f"{sum(waits):.2f} s; frontends {res.timing['frontends_s']:.2f} s; {own_s}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
