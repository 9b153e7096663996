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
    def stage(self, name: str, key: str | None = None):
        """Time a stage: said as ``name``, timed under ``key`` (default ``name``; a key that does not change
        with the request, such as how many expressions, so that timings of several runs line up)."""
        start = time.perf_counter()
        yield
        elapsed = time.perf_counter() - start
        key = name if key is None else key
        self.timings[key] = self.timings.get(key, 0.0) + elapsed
        self.say(f"{name}: {elapsed:.2f} s")


def as_progress(progress) -> Progress:
    """Accept ``bool`` (or None: quiet) or a :class:`Progress` wherever the API takes ``progress``; anything else
    is refused (``progress="no"`` would read as true)."""
    import numpy as np

    from .errors import FacexferError

    if isinstance(progress, Progress):
        return progress
    if progress is None or isinstance(progress, (bool, np.bool_)):
        return Progress(bool(progress))
    raise FacexferError(f"progress must be True, False or a facexfer.progress.Progress; got {progress!r}")
