"""The session recorder: one session's directory and journal, and what a failing disk does to them.

A stage of the graph node (issue 18). It decides the session's config when it opens (a resumed session runs under
its own ``config.yaml``, so the same journal gives the same graph), and no write of it raises into the node: a
journal write that fails (a full disk, a read-only directory) keeps the entry buffered in order and refuses new
input until the disk takes it again; a snapshot that cannot be written is skipped. Each change of that state is
said once, through ``on_storage``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

from msn_backend.config import Config, load_config
from msn_backend.storage.journal import Journal, JournalContents, JournalWriteError
from msn_backend.storage.session import CONFIG, SessionDir, Snapshot

log = logging.getLogger(__name__)


class SessionRecorder:
    def __init__(
        self, session: SessionDir | None, journal: Journal | None, on_storage: Callable[[str], None] = lambda m: None
    ):
        """``session`` and ``journal`` None: a session kept in memory only (tests, throw-away benchmarks)."""
        self.session = session
        self.journal = journal
        self.on_storage = on_storage
        self.entries = 0
        """Entries journaled (or buffered) so far, replayed ones included (the replay counts those)."""
        self.error: str | None = None
        """Why the journal cannot be written, while it cannot."""
        self._snapshot_failing = False

    @classmethod
    def create(cls, run_dir: str | Path, cfg: Config, *, overwrite: bool = False) -> SessionRecorder:
        session = SessionDir.create(run_dir, cfg, overwrite=overwrite)
        return cls(session, Journal(session.journal_path, cfg.storage.fsync, min_interval_s=_interval_s(cfg)))

    @classmethod
    def open(cls, run_dir: str | Path, cfg: Config | None = None) -> tuple[SessionRecorder, Config, JournalContents]:
        """An existing session, the config it runs under (its own unless ``cfg``), and its journal's contents."""
        session = SessionDir.open(run_dir)
        if cfg is None:
            cfg = load_config(session.path / CONFIG)
        journal, contents = Journal.open_existing(
            session.journal_path, cfg.storage.fsync, min_interval_s=_interval_s(cfg)
        )
        return cls(session, journal), cfg, contents

    @property
    def recording(self) -> bool:
        return self.journal is not None

    @property
    def run_dir(self) -> Path | None:
        return self.session.path if self.session is not None else None

    def append(self, entry) -> None:
        """Journal one entry; a failed write keeps it buffered (see :meth:`Journal.append`) and the entry counts."""
        try:
            self.journal.append(entry)
        except JournalWriteError as exc:
            self._failed(exc)
        self.entries += 1

    def takes_input(self) -> bool:
        """Whether the journal takes input: after a failure, whether what it buffered can be written now."""
        if self.error is None:
            return True
        try:
            self.journal.sync()
        except JournalWriteError as exc:
            self.error = str(exc)
            return False
        self.error = None
        log.warning("the journal can be written again; taking input")
        self.on_storage("the journal can be written again; taking input")
        return True

    def sync_async(self) -> None:
        """Start making what is appended durable (group commit)."""
        try:
            self.journal.sync_async()
        except JournalWriteError as exc:
            self._failed(exc)

    def sync(self) -> None:
        """Make everything appended so far durable now, where the disk lets it."""
        if self.journal is None:
            return
        try:
            self.journal.sync()
        except JournalWriteError as exc:
            self._failed(exc)

    @property
    def appended(self) -> int:
        return self.journal.appended

    @property
    def durable(self) -> int:
        return self.journal.durable

    def write_snapshot(self, snapshot: Snapshot, kept: int) -> None:
        """A snapshot is a cache of the journal: one that cannot be written is skipped, and said once until one
        is written again."""
        try:
            self.session.write_snapshot(snapshot, kept)
        except OSError as exc:
            if not self._snapshot_failing:
                log.error("cannot write a snapshot: %s", exc)
                self.on_storage(f"cannot write a snapshot: {exc}")
            self._snapshot_failing = True
            return
        self._snapshot_failing = False

    def close(self) -> None:
        if self.journal is not None:
            self.journal.close()

    def _failed(self, exc: Exception) -> None:
        if self.error is None:
            log.error("%s; new input is refused (unacknowledged) until it can be written again", exc)
            self.on_storage(f"{exc}; new input is refused (unacknowledged) until it can be written again")
        self.error = str(exc)


def _interval_s(cfg: Config) -> float:
    return cfg.storage.fsync_interval_ms / 1e3
