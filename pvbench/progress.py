"""Progress of long loops (render, train, evaluate, benchmarks), on tqdm.

On a terminal a tqdm bar shows the count, the rate, the ETA and an optional
postfix (training losses). When stderr is not a terminal (a log file, CI) the
bar is silent and a single summary line is written when the loop ends, so logs
hold results rather than redraws. ``enabled=False`` silences both.

    with Progress(len(jobs), "render train", unit="img") as bar:
        for job in jobs:
            ...
            bar.update(1)
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

from tqdm import tqdm

__all__ = ["Progress"]


class Progress:
    """A progress bar over ``total`` items, optionally starting at ``initial`` (a resumed run).

    Args:
        total: items in the whole loop.
        label: what is running ("render train", "train pvnet-duck-cpu").
        unit: item name for the rate ("img", "step", "pred").
        initial: items already done before this run.
        enabled: False: no output at all; None/True: a bar on a terminal, a
            summary line otherwise.
        stream: where to write (stderr).
    """

    def __init__(self, total: int, label: str, unit: str = "it", initial: int = 0,
                 enabled: bool | None = True, stream: TextIO | None = None):
        self.total, self.label, self.unit = int(total), label, unit
        self.initial = self.done = int(initial)
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled is not False
        self.start = time.perf_counter()
        self._closed = False
        tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._bar = (
            tqdm(total=self.total, initial=self.initial, desc=label, unit=unit, file=self.stream,
                 dynamic_ncols=True, smoothing=0.1, mininterval=0.2)
            if self.enabled and tty else None
        )

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def rate(self) -> float:
        """Items per second in this run (items done before ``initial`` excluded)."""
        dt = time.perf_counter() - self.start
        return (self.done - self.initial) / dt if dt > 0 else 0.0

    def update(self, n: int = 1, postfix: str | None = None) -> None:
        """``n`` more items done; ``postfix`` replaces the text after the bar."""
        self.done += n
        if self._bar is not None:
            if postfix is not None:
                self._bar.set_postfix_str(postfix, refresh=False)
            self._bar.update(n)

    def close(self) -> None:
        """End the bar; off a terminal, write the summary line."""
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._bar.close()
        elif self.enabled:
            elapsed = time.perf_counter() - self.start
            self.stream.write(f"{self.label}: {self.done}/{self.total} in {elapsed:.1f}s "
                              f"({self.rate:.1f} {self.unit}/s)\n")
            self.stream.flush()
