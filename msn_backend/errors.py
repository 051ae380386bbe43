"""The error types that cross the node's stages, and helpers for reporting errors in one line."""

from __future__ import annotations

import re

_RUST_SOURCE = re.compile(r"\s*\bat /\S+?\.rs:\d+\.?")
"""Zenoh's errors end with the Rust source file and line they came from, which tells a user nothing."""


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (GTSAM's run to a dozen) without Zenoh's Rust source locations,
    or its type when it has none."""
    text = _RUST_SOURCE.sub("", str(exc)).strip()
    return text.splitlines()[0] if text else type(exc).__name__


class InputRejected(ValueError):
    """A message that is valid on the wire but not acceptable to the graph (unknown id, conflict, ...).

    ``final``: refused for good (journaled, covered by the ack, a re-send is a duplicate). A refusal that later
    input can lift (a reference to a keyframe that has not arrived yet, a full disk) is not final: the message
    stays unacknowledged and its front-end sends it again.
    """

    def __init__(self, msg: object, field: str, reason: str, *, final: bool = True):
        self.field = field
        self.reason = reason
        self.final = final
        name = type(msg).__name__
        where = f"{getattr(msg, 'source', '?')}#{getattr(msg, 'seq', '?')}"
        super().__init__(f"{name} {where}: {field}: {reason}")
