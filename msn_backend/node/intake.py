"""The intake ledger: which ``(source, seq)`` the backend holds, what each one's bytes were, and how far each
source is covered without a gap (what an ack covers). Pure: the backend asks it before anything else happens to a
message, and tells it once a message is journaled (accepted or refused for good)."""

from __future__ import annotations

import enum

DIGEST_WINDOW = 100_000
"""Content digests kept per source below its contiguous point: a reused seq with other bytes is told from a
re-send that far back; older seqs are plain duplicates, so memory stays bounded on long sessions."""


class Seen(enum.Enum):
    NEW = "new"
    DUPLICATE = "duplicate"
    """The same bytes again (a front-end's resend): nothing to do but ack."""
    CONFLICT = "conflict"
    """The seq was used by a different message: refused."""


class SeqLedger:
    """Per-source de-duplication, content digests and the highest contiguous sequence number."""

    def __init__(self, digest_window: int = DIGEST_WINDOW) -> None:
        self.contiguous: dict[str, int] = {}
        self.window = digest_window
        self._above: dict[str, set[int]] = {}
        self._digests: dict[str, dict[int, int]] = {}
        self._pruned: dict[str, int] = {}

    def seen(self, source: str, seq: int) -> bool:
        return seq <= self.contiguous.get(source, -1) or seq in self._above.get(source, ())

    def check(self, source: str, seq: int, digest: int) -> Seen:
        """What ``(source, seq)`` with these bytes is to the ledger; changes nothing."""
        if not self.seen(source, seq):
            return Seen.NEW
        return Seen.DUPLICATE if self._digests.get(source, {}).get(seq, digest) == digest else Seen.CONFLICT

    def record(self, source: str, seq: int, digest: int) -> None:
        """A message now held (journaled, accepted or refused for good)."""
        above = self._above.setdefault(source, set())
        above.add(seq)
        c = self.contiguous.get(source, -1)
        while c + 1 in above:
            c += 1
            above.discard(c)
        self.contiguous[source] = c
        digests = self._digests.setdefault(source, {})
        digests[seq] = digest
        limit, pruned = c - self.window, self._pruned.get(source, -1)
        while pruned < limit:
            pruned += 1
            digests.pop(pruned, None)
        self._pruned[source] = pruned

    def digests_held(self, source: str) -> int:
        return len(self._digests.get(source, {}))
