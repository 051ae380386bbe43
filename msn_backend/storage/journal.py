"""Append-only journal of every accepted input.

Layout: an 8-byte header (``MSNJ`` + format version), then frames of ``u32 length | u32 crc32 | payload``
(little endian). Payloads are MessagePack-tagged entries. Each frame is written with one ``write`` call, so a
SIGKILL never leaves a half-written frame behind the page cache; ``fsync`` per :class:`FsyncPolicy` covers
power loss. A torn or corrupt tail (power cut mid-write) is detected on open, reported, copied aside for
forensics and cut off; everything before it is kept.
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
import subprocess
import sys
import time
import weakref
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import msgspec

from msn_backend.config import FsyncPolicy

log = logging.getLogger(__name__)

MAGIC = b"MSNJ\x01\x00\x00\x00"
_FRAME = struct.Struct("<II")
MAX_FRAME = 1 << 30


class MessageEntry(msgspec.Struct, tag="msg"):
    """An accepted inbound message, as the MessagePack bytes that arrived."""

    message_type: str
    data: bytes


class CommitEntry(msgspec.Struct, tag="commit"):
    """The messages since the previous commit went into one graph update, which made this version."""

    version: int
    quarantined: list[int] = []
    """Record ids the update left out: the graph could not take them even after damping."""


class RefinementEntry(msgspec.Struct, tag="refine"):
    """A batch refinement result was applied (re-seeding iSAM2) at this point."""

    keys: list[int]
    poses: bytes
    """(N, 7) float64 [x y z qx qy qz qw]."""
    final_error: float
    initialization: str
    retracted: list[int] = []
    """Loop ids the consistency check took out of the graph with this result..."""
    reinstated: list[int] = []
    """...and loop ids it put back (with new records, in this order)."""
    decision_d2: list[float] = []
    """Residual d2 of each retracted then reinstated loop at the check's solution (for the decisions' reasons)."""
    checked_loops: int = 0
    """How many loops the check weighed."""
    check_limit: float = 0.0
    """The check's outlier threshold on residual d2."""


class RekernelEntry(msgspec.Struct, tag="rekernel"):
    """Accepted loops whose kernel was set at a noise scale far from the session's got new records (new ids, in
    this order) with the kernel parameter of today's scale."""

    loop_ids: list[int]
    kernel_param: float


class RefusalEntry(msgspec.Struct, tag="refused"):
    """An inbound message refused for good: its seq counts as handled (the ack covers it) and a re-send of the
    same bytes is a duplicate, also after a resume. The message itself is not kept."""

    source: str
    seq: int
    robot: str
    message_type: str
    digest: int
    """crc32 of the refused bytes, to tell a re-send from another message under the same seq."""
    field: str
    reason: str
    keyframe_id: int = -1
    """A refused Keyframe's id: what later refers to it is refused too."""


Entry = MessageEntry | CommitEntry | RefinementEntry | RekernelEntry | RefusalEntry
_ENC = msgspec.msgpack.Encoder()
_DEC = msgspec.msgpack.Decoder(Entry)


class JournalError(RuntimeError):
    pass


class JournalWriteError(JournalError):
    """The journal could not be written (a full disk, a read-only file system). The file is cut back to its
    last whole frame, and frames not written stay buffered for the next try: nothing after a gap, no torn frame
    in the middle once space is back."""

    def __init__(self, path: Path, exc: OSError):
        self.errno = exc.errno
        super().__init__(f"cannot write the journal {path}: {exc.strerror or exc}")


@dataclass
class TornTail:
    offset: int
    """Byte offset of the first bad frame; everything before it is intact."""
    trailing_bytes: int
    reason: str
    saved_to: Path | None = None


@dataclass
class JournalContents:
    entries: list[Entry] = field(default_factory=list)
    valid_bytes: int = len(MAGIC)
    torn: TornTail | None = None


def encode_frame(entry: Entry) -> bytes:
    payload = _ENC.encode(entry)
    return _FRAME.pack(len(payload), zlib.crc32(payload)) + payload


def read_journal(path: Path) -> JournalContents:
    """Read all intact entries; a bad frame ends the valid prefix and is reported as a torn tail."""
    data = Path(path).read_bytes()
    if len(data) < len(MAGIC):
        if MAGIC.startswith(data):
            return JournalContents(valid_bytes=0, torn=TornTail(0, len(data), "header incomplete") if data else None)
        raise JournalError(f"{path}: not an msn-backend journal")
    if data[: len(MAGIC)] != MAGIC:
        raise JournalError(f"{path}: not an msn-backend journal (bad header {data[:8]!r})")
    out = JournalContents()
    pos = len(MAGIC)
    while pos < len(data):
        if len(data) - pos < _FRAME.size:
            out.torn = TornTail(pos, len(data) - pos, "frame header cut short")
            break
        length, crc = _FRAME.unpack_from(data, pos)
        start, end = pos + _FRAME.size, pos + _FRAME.size + length
        if length > MAX_FRAME or end > len(data):
            out.torn = TornTail(pos, len(data) - pos, f"frame of {length} bytes runs past the end of the file")
            break
        payload = data[start:end]
        if zlib.crc32(payload) != crc:
            out.torn = TornTail(pos, len(data) - pos, "checksum mismatch")
            break
        try:
            out.entries.append(_DEC.decode(payload))
        except msgspec.DecodeError as exc:
            out.torn = TornTail(pos, len(data) - pos, f"undecodable entry: {exc}")
            break
        pos = end
        out.valid_bytes = pos
    return out


_SYNC_HELPER = """
import os, signal, sys
signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent shuts it down: EOF on stdin, also if it was killed
fd, pending = int(sys.argv[1]), b""
while True:
    data = os.read(0, 65536)
    if not data:  # no interpreter teardown: the journal's close waits for this exit (7 ms with it)
        os._exit(0)
    pending += data
    whole = len(pending) // 8 * 8
    if whole:
        target, pending = pending[whole - 8 : whole], pending[whole:]
        os.fdatasync(fd)
        os.write(1, target)
"""


class _SyncHelper:
    """``fdatasync`` in a tiny child process that shares the journal's open file.

    A sync thread costs the graph node more than the disk does: GTSAM holds the GIL through every update, so
    each hand-over to the thread and back is a pair of context switches at the mercy of the GIL (about 0.4 ms
    each on the 2-core development machine, against 0.2 ms for the fdatasync). The helper reads a target entry count
    from a pipe, syncs the file (the kernel flushes the file, whichever descriptor asks) and writes the count
    back. It exits when its stdin closes, so a killed graph node leaves no helper behind.
    """

    def __init__(self, fd: int):
        self._proc = subprocess.Popen(
            [sys.executable, "-I", "-S", "-c", _SYNC_HELPER, str(fd)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            pass_fds=(fd,),
            bufsize=0,
        )
        self._req = self._proc.stdin.fileno()
        self._rep = self._proc.stdout.fileno()
        os.set_blocking(self._rep, False)
        self._partial = b""
        self.requested = 0
        self.done = 0
        self._finalizer = weakref.finalize(self, _stop_helper, self._proc)

    def request(self, target: int) -> None:
        try:
            os.write(self._req, target.to_bytes(8, "little"))
        except OSError as exc:  # BrokenPipeError: it is gone
            raise JournalError(f"journal sync helper exited (code {self._proc.poll()})") from exc
        self.requested = target

    def poll(self) -> int:
        """The highest count the helper has synced (reads its replies without waiting)."""
        if self.done >= self.requested:
            return self.done
        try:
            data = os.read(self._rep, 4096)
        except BlockingIOError:
            return self.done
        if not data:
            raise JournalError(f"journal sync helper exited (code {self._proc.poll()})")
        data = self._partial + data
        whole = len(data) // 8 * 8
        self._partial = data[whole:]
        if whole:
            self.done = max(self.done, int.from_bytes(data[whole - 8 : whole], "little"))
        return self.done

    def shutdown(self) -> None:
        """EOF on its requests: it exits while the journal does its own last sync; :meth:`close` reaps it."""
        with contextlib.suppress(OSError):
            self._proc.stdin.close()

    def close(self) -> None:
        self._finalizer()


def _stop_helper(proc: subprocess.Popen) -> None:
    try:
        proc.stdin.close()
        proc.wait(timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        proc.kill()
        proc.wait()
    proc.stdout.close()


class Journal:
    """Appender. Open an existing journal with :meth:`open_existing` to recover its torn tail first."""

    def __init__(self, path: Path, fsync: FsyncPolicy, *, min_interval_s: float = 0.0, _fd: int | None = None):
        self.path = Path(path)
        self.policy = fsync
        self.min_interval_s = min_interval_s
        self._last_sync_start = -1e9
        if _fd is None:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
            os.write(fd, MAGIC)
            os.fsync(fd)
            self._fd = fd
        else:
            self._fd = _fd
        self._size = os.fstat(self._fd).st_size
        """Bytes of whole frames in the file (where a failed write is cut back to)."""
        self._buffer = bytearray()  # frames not yet written (commit policy: one write per group commit)
        self.appended = 0
        """Entries appended by this writer."""
        self._durable = 0
        self._helper = _SyncHelper(self._fd) if fsync is FsyncPolicy.COMMIT else None

    @classmethod
    def open_existing(
        cls, path: Path, fsync: FsyncPolicy, *, min_interval_s: float = 0.0
    ) -> tuple[Journal, JournalContents]:
        contents = read_journal(path)
        if contents.torn is not None:
            torn = contents.torn
            data = Path(path).read_bytes()
            aside = Path(f"{path}.torn-{torn.offset}")
            aside.write_bytes(data[torn.offset :])
            torn.saved_to = aside
            log.warning(
                "%s: torn record at byte %d (%d trailing bytes, %s); kept %d entries before it, tail saved to %s",
                path,
                torn.offset,
                torn.trailing_bytes,
                torn.reason,
                len(contents.entries),
                aside,
            )
            with open(path, "r+b") as f:
                f.truncate(torn.offset if torn.offset >= len(MAGIC) else 0)
                if torn.offset < len(MAGIC):
                    f.write(MAGIC)
                f.flush()
                os.fsync(f.fileno())
        fd = os.open(path, os.O_WRONLY | os.O_APPEND)
        return cls(path, fsync, min_interval_s=min_interval_s, _fd=fd), contents

    def append(self, entry: Entry) -> None:
        """Append one entry (buffered until the next sync under the commit policy, written at once otherwise).

        Raises :class:`JournalWriteError` where the write fails: the entry is appended all the same, in order,
        but not durable; it stays buffered and goes out with the next successful write."""
        self._buffer += encode_frame(entry)
        self.appended += 1
        if self.policy is FsyncPolicy.COMMIT:  # nothing is acknowledged before the next sync: buffer until then
            return
        self.flush()
        if self.policy is FsyncPolicy.ALWAYS:
            self._fsync()
        self._durable = self.appended  # ALWAYS: synced; NEVER: as durable as this policy ever gets

    def flush(self) -> None:
        """Hand buffered frames to the OS (they survive a killed process, not a power cut).

        Raises :class:`JournalWriteError`; the frames stay buffered and the next call tries again."""
        if self._buffer:
            self._write(bytes(self._buffer))
            self._buffer = bytearray()

    def _write(self, data: bytes) -> None:
        written = 0
        try:
            while written < len(data):
                written += os.write(self._fd, data[written:])
        except OSError as exc:
            if written:  # a torn frame at the end would end every later replay there: cut it off
                with contextlib.suppress(OSError):
                    os.ftruncate(self._fd, self._size)
            raise JournalWriteError(self.path, exc) from None
        self._size += len(data)

    def _fsync(self) -> None:
        try:
            os.fdatasync(self._fd)
        except OSError as exc:
            raise JournalWriteError(self.path, exc) from None

    @property
    def durable(self) -> int:
        """Entries of this writer known to be on disk (fsynced)."""
        if self._helper is not None:
            try:
                self._durable = max(self._durable, self._helper.poll())
            except JournalError as exc:
                self._helper_failed(exc)
        return self._durable

    def _helper_failed(self, exc: JournalError) -> None:
        log.error("%s; the journal now syncs in the graph node itself", exc)
        self._helper.close()
        self._helper = None

    def sync(self) -> None:
        """Block until everything appended so far is durable."""
        self.flush()
        if self.durable < self.appended:
            target = self.appended
            self._fsync()
            self._durable = target

    def sync_async(self) -> None:
        """Group commit: start an fsync of everything appended so far unless one is already running.

        ``durable`` advances when it finishes; acknowledge only entries below ``durable``. The sync runs in a
        helper process, so graph updates go on meanwhile and never wait for the disk.
        """
        if self.policy is not FsyncPolicy.COMMIT or self.durable >= self.appended:
            return
        if self._helper is not None and self._helper.requested > self._durable:
            return  # one in flight
        now = time.monotonic()
        if now - self._last_sync_start < self.min_interval_s:
            return
        self._last_sync_start = now
        if self._helper is not None:
            self.flush()
            try:
                self._helper.request(self.appended)
                return
            except JournalError as exc:
                self._helper_failed(exc)
        self.sync()  # no helper (it died): sync here rather than never

    def close(self) -> None:
        helper, self._helper = self._helper, None  # the last sync is this process's own
        if helper is not None:
            helper.shutdown()  # it exits meanwhile, so reaping it below does not wait
        try:
            if self._fd >= 0:
                self.sync()
        except JournalWriteError as exc:  # what was acknowledged is on disk; the rest was never acknowledged
            log.error("%s: %d entries appended after the last write are lost", exc, self.appended - self._durable)
        if helper is not None:
            helper.close()
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
