"""``tagsmooth bench``, the lagged output (issue 18): what ``smoother_lagged`` costs per frame and in
memory against the fixed-lag smoother without it, on a long simulated flight (the lawnmower of
``graph.app.bench``, measurement level, 50 Hz, ``lag_s`` 2 s).

- per-frame cost: the two smoothers fed the same frames in one process, interleaved frame by
  frame (which goes first alternates), so the machine's swings hit both alike; the ratio of
  their medians and of their means over the whole flight and over each tenth of it (flat: no
  trend with the flight's length), and the part of the lagged one's step that is the lagged
  output itself (``stats['lagged_step_s']``: the chain's step and the states leaving) -- the
  lagged smoother takes the newest state's covariance from the chain instead of iSAM2's
  marginal query, which the figures show too (``cov_s``);
- memory: each variant alone in a child process, its resident memory (VmRSS) at every tenth of
  the flight; the chain's arrays (their capacity in states, and the states in the window).
  Both smoothers keep every frame's output (the causal states and the frozen ones; the lagged
  one keeps its states in arrays, ``lagged.FrozenRows``: 107 floats, 0.84 KB a frame), so both
  grow by the output's bytes per frame; the difference between them is what the lagged output
  adds.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def rss_mb() -> float:
    """Resident memory of this process now (MB; VmRSS), NaN where /proc is absent."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def bench_frames(minutes: float, seed: int = 0, rate_hz: float = 50.0):
    """The measurement-level lawnmower flight of the bench's smoother runs (``graph.app.bench``
    uses it too): ``minutes`` long, 50 Hz."""
    from frontends.sim import trajectory
    from frontends.sim.frames import simulate_frames

    traj = trajectory.lawnmower(duration=60.0 * minutes)
    return simulate_frames(traj, rate_hz=rate_hz, seed=seed).frames





def _tenths(n: int) -> list:
    return [int(x) for x in np.linspace(0, n, 11)[1:]]


def timing(config, frames) -> dict:
    """The two fixed-lag smoothers, interleaved frame by frame (see the module docstring)."""
    from graph.estimators.smoother.online import Smoother

    plain = Smoother(config, mode="fixed_lag")
    lagged = Smoother(config, mode="fixed_lag", lagged=True)
    t_plain, t_lagged = np.empty(len(frames)), np.empty(len(frames))
    clock = time.perf_counter
    for k, f in enumerate(frames):
        for sm, out in ((plain, t_plain), (lagged, t_lagged)) if k % 2 else ((lagged, t_lagged), (plain, t_plain)):
            t0 = clock()
            sm.add(f)
            sm.estimate()
            out[k] = clock() - t0
    skip = min(200, len(frames) // 10)          # the start-up (window filling, first linearisations)
    a, b = t_plain[skip:], t_lagged[skip:]
    own = np.asarray(lagged.stats["lagged_step_s"][skip:])
    stretches = []
    edges = [skip] + _tenths(len(frames))
    for lo, hi in zip(edges[:-1], edges[1:]):
        if hi > lo:
            x, y = t_plain[lo:hi], t_lagged[lo:hi]
            stretches.append({"frames": [lo, hi], "plain_median_ms": 1e3 * float(np.median(x)),
                              "lagged_median_ms": 1e3 * float(np.median(y)),
                              "ratio_median": float(np.median(y) / np.median(x))})
    return {"frames": len(frames), "lag_s": float(config.smoother.lag_s),
            "plain_median_ms": 1e3 * float(np.median(a)), "lagged_median_ms": 1e3 * float(np.median(b)),
            "plain_mean_ms": 1e3 * float(a.mean()), "lagged_mean_ms": 1e3 * float(b.mean()),
            "ratio_median": float(np.median(b) / np.median(a)), "ratio_mean": float(b.mean() / a.mean()),
            "plain_p99_ms": 1e3 * float(np.percentile(a, 99)), "lagged_p99_ms": 1e3 * float(np.percentile(b, 99)),
            "lagged_output_median_ms": 1e3 * float(np.median(own)), "lagged_output_mean_ms": 1e3 * float(own.mean()),
            "lagged_output_p99_ms": 1e3 * float(np.percentile(own, 99)),      # the flips: O(window) once a window
            # the lagged output's own work against the plain step: the cost if the newest state's
            # covariance still came from iSAM2 (its marginal query, cov_s, is what it saves)
            "lagged_output_over_plain_median": float(np.median(own) / np.median(a)),
            "cov_plain_median_ms": 1e3 * float(np.median(plain.stats["cov_s"][skip:])),
            "cov_lagged_median_ms": 1e3 * float(np.median(lagged.stats["cov_s"][skip:])),
            "stretches": stretches, "lagged_full_lag": int(lagged.stats["lagged_full_lag"])}


def memory_child(minutes: float, lagged: bool) -> dict:
    """One fixed-lag smoother (with or without the lagged output) over a simulated flight in a
    child process: VmRSS at every tenth, the chain's size at the end."""
    from graph.config import Config
    from graph.estimators.smoother.online import Smoother

    frames = bench_frames(minutes)
    sm = Smoother(Config(), mode="fixed_lag", lagged=lagged)
    marks, rss = set(_tenths(len(frames))), []
    rss0 = rss_mb()
    for k, f in enumerate(frames, 1):
        sm.add(f)
        sm.estimate()
        if k in marks:
            rss.append([k, rss_mb()])
    out = {"frames": len(frames), "lagged": lagged, "rss_mb_frames_only": rss0, "rss_mb": rss}
    if lagged:
        out.update(chain_capacity_states=sm._lag.capacity, window_states=len(sm._lag),
                   lagged_rows_valid=int(sm.lagged_trajectory().valid.sum()))
    return out


def _memory_in_child(minutes: float, lagged: bool) -> dict:
    code = ("import json; from graph.app.bench_lagged import memory_child; "
            f"print(json.dumps(memory_child({minutes!r}, {lagged!r})))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def lagged_bench(config, minutes: float) -> dict:
    frames = bench_frames(minutes)
    out = {"minutes": minutes, "timing": timing(config, frames)}
    del frames
    plain, lag = _memory_in_child(minutes, False), _memory_in_child(minutes, True)
    diff = [[k, b - a] for (k, a), (_, b) in zip(plain["rss_mb"], lag["rss_mb"])]
    n_half = len(diff) // 2
    out["memory"] = {"plain": plain, "lagged": lag, "lagged_minus_plain_mb": diff,
                     # growth of the difference per frame, first and second half of the flight
                     "extra_kb_per_frame_first_half": 1024 * (diff[n_half - 1][1] - diff[0][1])
                     / max(diff[n_half - 1][0] - diff[0][0], 1) if n_half > 1 else float("nan"),
                     "extra_kb_per_frame_second_half": 1024 * (diff[-1][1] - diff[n_half - 1][1])
                     / max(diff[-1][0] - diff[n_half - 1][0], 1) if n_half > 1 else float("nan"),
                     "lagged_row_kb": 107 * 8 / 1024}
    return out


def summary_lines(r: dict) -> list:
    t, m = r["timing"], r["memory"]
    lines = [f"lagged output, {r['minutes']:g} min ({t['frames']} frames, lag {t['lag_s']:g} s), interleaved: "
             f"fixed-lag {t['plain_median_ms']:.3f} ms, with the lagged output {t['lagged_median_ms']:.3f} ms per frame "
             f"(median; x{t['ratio_median']:.3f}, means x{t['ratio_mean']:.3f}); the lagged output itself "
             f"{t['lagged_output_median_ms']:.3f} ms ({100 * t['lagged_output_over_plain_median']:.1f} % of a plain step; "
             f"p99 {t['lagged_output_p99_ms']:.3f} ms), "
             f"newest-state covariance {t['cov_plain_median_ms']:.3f} ms from iSAM2 -> {t['cov_lagged_median_ms']:.3f} ms "
             "from the chain",
             "  per tenth of the flight, ratio of medians: " + " ".join(f"{s['ratio_median']:.2f}" for s in t["stretches"])]
    lp, ll = m["plain"]["rss_mb"], m["lagged"]["rss_mb"]
    lines.append(f"  RSS plain {lp[0][1]:.0f} -> {lp[-1][1]:.0f} MB, lagged {ll[0][1]:.0f} -> {ll[-1][1]:.0f} MB; "
                 f"lagged - plain grows {m['extra_kb_per_frame_first_half']:.2f} / {m['extra_kb_per_frame_second_half']:.2f}"
                 f" KB a frame (first / second half; a stored lagged row is {m['lagged_row_kb']:.2f} KB); "
                 f"chain capacity {m['lagged']['chain_capacity_states']} states, {m['lagged']['window_states']} in the window")
    return lines
