"""Small helpers for reporting errors in one line."""

from __future__ import annotations

import re

_RUST_SOURCE = re.compile(r"\s*\bat /\S+?\.rs:\d+\.?")
"""Zenoh's errors end with the Rust source file and line they came from, which tells a user nothing."""


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (GTSAM's run to a dozen) without Zenoh's Rust source locations,
    or its type when it has none."""
    text = _RUST_SOURCE.sub("", str(exc)).strip()
    return text.splitlines()[0] if text else type(exc).__name__
