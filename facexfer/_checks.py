"""Small predicates the argument checks at the API boundary share."""

from __future__ import annotations

import numpy as np


def counted(n: int, one: str, many: str | None = None) -> str:
    """``1 face``, ``2 faces``; ``one`` and ``many`` may carry their verb (``"face repeats"``, ``"faces repeat"``)."""
    return f"{n} {one if n == 1 else (many or one + 's')}"


def is_count(value, least: int = 0) -> bool:
    """An integer (not a bool) of at least ``least``."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= least


def is_positive(value) -> bool:
    """A finite real number (not a bool) above 0."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) \
        and bool(np.isfinite(value)) and value > 0
