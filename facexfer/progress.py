"""Per-stage timing and optional progress lines (quiet unless asked)."""

from __future__ import annotations

import contextlib
import sys
import time


class Progress:
    """Times named stages; prints one line per stage when enabled.

    Parameters
    ----------
    enabled : bool
        Print progress lines to ``stream``. The API passes ``progress=False``
        by default, the CLI ``True``.
    stream : file-like, optional
        Where lines go (default ``sys.stderr``).

    Attributes
    ----------
    timings : dict of str -> float
        Seconds spent in each stage, in the order the stages ran.
    """

    def __init__(self, enabled: bool = False, stream=None):
        self.enabled = bool(enabled)
        self.stream = stream
        self.timings: dict[str, float] = {}

    def say(self, message: str) -> None:
        if self.enabled:
            # what was printed to stdout before this line comes before it, also when stdout is a pipe
            # (block-buffered) and both go to one file
            sys.stdout.flush()
            print(f"[facexfer] {message}", file=self.stream or sys.stderr, flush=True)

    @contextlib.contextmanager
    def stage(self, name: str):
        start = time.perf_counter()
        yield
        elapsed = time.perf_counter() - start
        self.timings[name] = self.timings.get(name, 0.0) + elapsed
        self.say(f"{name}: {elapsed:.2f} s")


def as_progress(progress) -> Progress:
    """Accept ``bool`` or a :class:`Progress` wherever the API takes ``progress``."""
    return progress if isinstance(progress, Progress) else Progress(bool(progress))
