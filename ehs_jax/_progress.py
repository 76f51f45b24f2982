"""A progress bar for long host loops: tqdm when installed, else plain stderr lines."""

from __future__ import annotations

import sys
import time

from .distributed import is_main


class _PlainBar:
    """Fallback for when tqdm (an optional extra) is missing: a line every ~10 s."""

    def __init__(self, total: int, desc: str):
        self.total, self.desc, self.n = total, desc, 0
        self._last, self._start, self._postfix = 0.0, time.perf_counter(), ""

    def update(self, k: int = 1) -> None:
        self.n += k
        now = time.perf_counter()
        if now - self._last > 10.0 or self.n >= self.total:
            self._last = now
            print(f"{self.desc}: {self.n}/{self.total} {self._postfix} [{now - self._start:.0f} s]",
                  file=sys.stderr, flush=True)

    def set_postfix_str(self, text: str) -> None:
        self._postfix = text

    def close(self) -> None:
        pass


class _NoBar:
    def update(self, k: int = 1) -> None:
        pass

    def set_postfix_str(self, text: str) -> None:
        pass

    def close(self) -> None:
        pass


def progress_bar(total: int, desc: str = "", enabled: bool = True):
    """An object with update(k), set_postfix_str(s) and close(); shown on process 0 only (across processes)."""
    if not enabled or not is_main():
        return _NoBar()
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return _PlainBar(total, desc)
    return tqdm(total=total, desc=desc)
