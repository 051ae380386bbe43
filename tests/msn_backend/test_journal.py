import os
import time

import numpy as np
import pytest

from benchmarks.pgo import encoded_stream, feed
from msn_backend.backend import Backend
from msn_backend.config import FsyncPolicy
from msn_backend.storage.journal import MAGIC, CommitEntry, Journal, JournalError, MessageEntry, read_journal
from tests.conftest import data_file
from tests.msn_backend.test_graph_core import poses_of


def write_entries(path, n):
    j = Journal(path, FsyncPolicy.COMMIT)
    for i in range(n):
        j.append(MessageEntry("RelativePose", bytes([i]) * (10 + i)))
        j.append(CommitEntry(i))
    j.close()


def test_roundtrip(tmp_path):
    p = tmp_path / "journal.msnj"
    write_entries(p, 5)
    c = read_journal(p)
    assert c.torn is None and len(c.entries) == 10
    assert c.entries[2] == MessageEntry("RelativePose", bytes([1]) * 11)


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage"])
def test_torn_tail_is_reported_skipped_and_cut(tmp_path, damage):
    p = tmp_path / "journal.msnj"
    write_entries(p, 5)
    good = p.stat().st_size
    data = p.read_bytes()
    if damage == "truncate":  # power cut in the middle of the last frame
        p.write_bytes(data[:-4])
    elif damage == "flip":  # last frame's payload corrupted
        p.write_bytes(data[:-1] + bytes([data[-1] ^ 0xFF]))
    else:  # a frame header that promises more than was written
        p.write_bytes(data + b"\x40\x00\x00\x00\x01\x02\x03\x04partial")
    c = read_journal(p)
    assert c.torn is not None
    kept = 10 if damage == "garbage" else 9
    assert len(c.entries) == kept
    j, contents = Journal.open_existing(p, FsyncPolicy.COMMIT)
    assert contents.torn.saved_to is not None and contents.torn.saved_to.is_file()
    j.append(CommitEntry(99))
    j.close()
    again = read_journal(p)
    assert again.torn is None and len(again.entries) == kept + 1 and again.entries[-1] == CommitEntry(99)
    assert p.stat().st_size <= good + 64


def test_not_a_journal(tmp_path):
    p = tmp_path / "x"
    p.write_bytes(b"hello world, not a journal")
    with pytest.raises(JournalError):
        read_journal(p)
    assert MAGIC.startswith(b"MSNJ")


@pytest.mark.parametrize("reorder_factor", [20.0, 0.5])
def test_replaying_a_journal_gives_the_same_graph(cfg, tmp_path, reorder_factor):
    """Also with reorders: they are decided from re-elimination counts, which a replay reproduces."""
    cfg.graph.isam2.reorder_factor = reorder_factor
    path = data_file("posegraphs/smallGrid3D/smallGrid3D.g2o")
    run = tmp_path / "run"
    live = Backend.create(cfg, run)
    feed(live, encoded_stream(path, cfg))
    live.close()
    assert live.stats.refinements_started >= 1
    assert (live.core.reorders > 0) == (reorder_factor < 1)
    replayed = Backend.resume(run, workers=False)
    assert [r.id for r in replayed.core.records] == [r.id for r in live.core.records]
    assert replayed.core.records == live.core.records
    np.testing.assert_array_equal(poses_of(replayed.core.estimate()), poses_of(live.core.estimate()))
    assert replayed.core.version == live.core.version
    assert replayed.core.reorders == live.core.reorders
    replayed.close()


def test_resume_after_torn_write_keeps_everything_before(cfg, tmp_path):
    path = data_file("posegraphs/tinyGrid3D/tinyGrid3D.g2o")
    run = tmp_path / "run"
    cfg.refinement.enabled = False
    live = Backend.create(cfg, run)
    batches = encoded_stream(path, cfg)
    feed(live, batches)
    live.flush()
    n_messages = live.stats.messages
    live.journal.close()  # simulate a crash: no close(), no final snapshot
    journal = run / "journal.msnj"
    with open(journal, "ab") as f:
        f.write(b"\xff\xff\x00\x00torn")
        os.fsync(f.fileno())
    resumed = Backend.resume(run, workers=False)
    assert resumed.stats.messages == n_messages
    assert len(resumed.core.keys()) == len(batches)
    assert any("torn" in e.message for e in resumed.events)
    resumed.close()


def wait_durable(j: Journal, target: int, timeout_s: float = 10.0) -> int:
    deadline = time.monotonic() + timeout_s
    while j.durable < target and time.monotonic() < deadline:
        j.sync_async()
        time.sleep(0.005)
    return j.durable


def test_group_commit_syncs_in_a_helper_and_survives_its_death(tmp_path):
    """The commit policy's fsync runs in a helper process; if that dies, the journal syncs by itself."""
    p = tmp_path / "journal.msnj"
    j = Journal(p, FsyncPolicy.COMMIT)
    helper = j._helper._proc
    j.append(MessageEntry("RelativePose", b"a" * 100))
    j.sync_async()
    assert wait_durable(j, 1) == 1
    assert read_journal(p).entries == [MessageEntry("RelativePose", b"a" * 100)]  # written before it was synced
    helper.kill()
    helper.wait()
    j.append(CommitEntry(1))
    assert wait_durable(j, 2) == 2  # the helper's exit is noticed; the sync happens in the journal instead
    assert j._helper is None
    j.close()
    assert len(read_journal(p).entries) == 2


def test_helper_exits_with_the_journal(tmp_path):
    j = Journal(tmp_path / "journal.msnj", FsyncPolicy.COMMIT)
    helper = j._helper._proc
    j.close()
    assert helper.poll() is not None
