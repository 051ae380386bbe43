"""The session recorder alone: which config a session runs under, and a snapshot the disk refuses."""

from msn_backend.config import load_config
from msn_backend.storage.recorder import SessionRecorder
from msn_backend.storage.session import SNAPSHOTS, Snapshot


def test_open_decides_the_config_the_session_was_created_with(tmp_path):
    cfg = load_config()
    cfg.loops.pcm_window = 7  # not the default: what the session was made with must come back
    SessionRecorder.create(tmp_path / "run", cfg).close()
    recorder, opened, contents = SessionRecorder.open(tmp_path / "run")
    recorder.close()
    assert opened.loops.pcm_window == 7 and contents.entries == []
    given = load_config()
    _, chosen, _ = SessionRecorder.open(tmp_path / "run", given)
    assert chosen is given  # an explicit config wins (serve --resume --config, with a warning there)


def test_a_snapshot_the_disk_refuses_is_skipped_and_said_once(tmp_path):
    said = []
    recorder = SessionRecorder.create(tmp_path / "run", load_config())
    recorder.on_storage = said.append
    snapshots = tmp_path / "run" / SNAPSHOTS
    if snapshots.exists():
        snapshots.rmdir()
    snapshots.write_text("")  # a file where the directory should be: every write fails (also as root)
    try:
        empty = Snapshot(
            graph_version=0, journal_entries=0, robots=[], keyframes=[], records=[], removed=[], keys=[], poses=b""
        )
        recorder.write_snapshot(empty, kept=3)
        recorder.write_snapshot(empty, kept=3)
    finally:
        recorder.close()
    assert len(said) == 1 and "cannot write a snapshot" in said[0]
