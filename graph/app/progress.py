"""Progress of the stages of a command, on stderr.

The protocol: ``frontends.core.progress`` (``progress(stage, done, total)``).

On a terminal each stage gets one line, redrawn at most ten times a second: a bar with an
estimate of the time left once a tenth is done, or a spinner; the line stays when the stage
ends, with its time. Elsewhere (CI logs, a file) a stage that ends within ``quiet_s`` prints
nothing, a longer one a line at each quarter after that and one at its end, so a log shows the
stages that took time and what they took.
"""
from __future__ import annotations

import logging
import sys
import time

from frontends.core.progress import stage

__all__ = ["Progress", "ProgressAwareHandler", "stage"]


class Progress:
    """Progress lines of a command's stages (see the module's docstring)."""

    def __init__(self, enabled: bool = True, stream=None, quiet_s: float = 0.5, clock=time.monotonic,
                 tty: bool | None = None):
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.tty = enabled and (self.stream.isatty() if tty is None else tty)
        self.quiet_s = quiet_s
        self._clock = clock
        self._stage = None
        self._t0 = self._last_draw = 0.0
        self._quarter = -1
        self._done = self._total = 0
        self._drawn = False             # a stage's line is on the terminal, without its newline
        self.times: dict = {}           # stage -> seconds, of the stages that ended

    def __call__(self, stage: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        now = self._clock()
        if stage != self._stage:
            self.close()
            self._stage, self._t0, self._quarter, self._last_draw = stage, now, -1, -1.0
        self._done, self._total = done, total
        finished = total > 0 and done >= total
        if finished:
            self._end(now)
        elif self.tty:
            if now - self._last_draw >= 0.1:
                self._last_draw = now
                self._draw(now)
        elif total > 0 and now - self._t0 >= self.quiet_s:
            q = 4 * done // total
            if q > self._quarter:
                self._quarter = q
                self._line(f"{stage}: {done}/{total} ({now - self._t0:.1f} s)")

    def close(self) -> None:
        """End the current stage, if any (at the end of a command, or before printing)."""
        if self.enabled and self._stage is not None:
            self._end(self._clock())

    def clear_line(self) -> None:
        """Take the stage's line off the terminal (before a log line; the next call redraws it)."""
        if self._drawn:
            self.stream.write("\r" + " " * 72 + "\r")
            self.stream.flush()
            self._drawn = False
            self._last_draw = -1.0

    # ------------------------------------------------------------------------------------------

    def _end(self, now: float) -> None:
        el = now - self._t0
        self.times[self._stage] = self.times.get(self._stage, 0.0) + el
        if self.tty:
            self._draw(now, final=True)
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False
        elif el >= self.quiet_s:
            count = f"{self._done}/{self._total}, " if self._total > 1 else ""
            self._line(f"{self._stage}: done ({count}{el:.1f} s)")
        self._stage = None

    def _draw(self, now: float, final: bool = False) -> None:
        el = now - self._t0
        done, total = self._done, self._total
        if total > 1 or (total == 1 and not final):
            frac = min(done / total, 1.0) if total > 0 else 0.0
            n = int(25 * frac)
            eta = f"  {el * (1 - frac) / frac:.0f} s left" if 0.1 <= frac < 1 and not final else ""
            txt = f"\r{self._stage:>10} [{'#' * n}{'-' * (25 - n)}] {done}/{total} {el:5.1f} s{eta}"
        elif final:
            txt = f"\r{self._stage:>10} done {el:5.1f} s"
        else:
            spin = "|/-\\"[int(4 * el) % 4]
            txt = f"\r{self._stage:>10} {spin} {el:5.1f} s" + (f" ({done})" if done else "")
        self.stream.write(txt + " " * max(0, 64 - len(txt)))
        self.stream.flush()
        self._drawn = True

    def _line(self, s: str) -> None:
        self.stream.write(s + "\n")
        self.stream.flush()


class ProgressAwareHandler(logging.StreamHandler):
    """A log handler that takes a progress line off the terminal before it writes a log line."""

    def __init__(self, progress: Progress, stream=None):
        super().__init__(stream)
        self.progress = progress

    def emit(self, record) -> None:
        self.progress.clear_line()
        super().emit(record)
