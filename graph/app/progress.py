"""Progress on the terminal.
"""
from __future__ import annotations

import sys
import time


class Progress:
    """A one-line progress bar on a terminal; a few plain lines elsewhere (CI logs)."""

    def __init__(self, enabled: bool = True, stream=sys.stderr):
        self.stream, self.enabled = stream, enabled
        self.tty = enabled and stream.isatty()
        self._last, self._stage, self._t0, self._pct = 0.0, None, time.monotonic(), -1

    def __call__(self, stage: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if stage != self._stage:
            if self._stage is not None and self.tty:
                self.stream.write("\n")
            self._stage, self._t0, self._pct = stage, now, -1
        if total <= 0:
            return
        pct = int(100 * done / total)
        if self.tty:
            if now - self._last < 0.1 and done < total:
                return
            self._last = now
            bar = "#" * (pct // 4) + "-" * (25 - pct // 4)
            self.stream.write(f"\r{stage:>8} [{bar}] {done}/{total} {now - self._t0:5.1f}s")
            if done >= total:
                self.stream.write("\n")
            self.stream.flush()
        elif pct // 25 != self._pct // 25 or done >= total:
            self._pct = pct
            if now - self._t0 > 1.0 or done >= total:
                self.stream.write(f"{stage}: {done}/{total} ({now - self._t0:.1f} s)\n")
                self.stream.flush()
