"""Progress for the long commands (evaluation, benchmarks): a tqdm bar in a
terminal, and in a log (stderr not a terminal) one plain line per step, so
that CI output and `tee`d logs stay readable."""

from __future__ import annotations

import sys
import time


class Progress:
    """`with Progress(total, "what") as p: ... p.step("detail")`."""

    def __init__(self, total: int, desc: str, stream=None):
        self.total, self.desc, self.done = int(total), desc, 0
        self._stream = stream or sys.stderr
        self._t0 = time.perf_counter()
        self._bar = None
        if getattr(self._stream, "isatty", lambda: False)():
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, desc=desc, file=self._stream, dynamic_ncols=True)

    def step(self, detail: str = "", n: int = 1) -> None:
        self.done += n
        if self._bar is not None:
            self._bar.update(n)
            if detail:
                self._bar.set_postfix_str(detail, refresh=True)
            return
        wall = time.perf_counter() - self._t0
        eta = wall / self.done * (self.total - self.done) if self.done else float("nan")
        print(f"{self.desc}: {self.done}/{self.total} ({wall:.0f} s, about {eta:.0f} s left)"
              + (f" {detail}" if detail else ""), file=self._stream, flush=True)

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.close()
