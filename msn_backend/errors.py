"""Small helpers for reporting errors in one line."""

from __future__ import annotations


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (GTSAM's run to a dozen), or its type when it has none."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
