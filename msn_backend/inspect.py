"""Offline inspection of a session directory (works while the backend is stopped or running)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from factors.builders import graph_from_records
from msn_backend.backend import Backend
from msn_backend.config import load_config
from msn_backend.graph.refine import arrays_to_values
from msn_backend.storage.journal import read_journal
from msn_backend.storage.session import CONFIG, SessionDir, Snapshot


def load_session_graph(run_dir: str | Path) -> tuple[Snapshot, str, dict]:
    """The session's graph: its latest snapshot when it is up to date, else a read-only journal replay."""
    session = SessionDir.open(run_dir)
    contents = read_journal(session.journal_path)
    snap = session.latest_snapshot()
    notes: dict = {"journal_entries": len(contents.entries)}
    if contents.torn is not None:
        notes["journal_torn_at"] = contents.torn.offset
        notes["journal_torn_reason"] = contents.torn.reason
    if snap is not None and snap.journal_entries == len(contents.entries):
        return snap, "snapshot", notes
    backend = Backend(load_config(session.path / CONFIG), None, None, workers=False)
    backend.replay(contents)
    return backend.snapshot(), "journal replay", notes


def summarize(run_dir: str | Path) -> dict:
    snap, source, notes = load_session_graph(run_dir)
    values = arrays_to_values(snap.keys, np.frombuffer(snap.poses).reshape(-1, 7))
    kinds: dict[str, int] = {}
    for r in snap.records:
        kinds[r.kind.value] = kinds.get(r.kind.value, 0) + 1
    loops: dict[str, int] = {}
    for lp in snap.loops:
        name = f"{lp.status}_{lp.layer}" if lp.status == "rejected" else lp.status
        loops[name] = loops.get(name, 0) + 1
    return {
        "run_dir": str(run_dir),
        "poses": len(snap.keys),
        "factors": len(snap.records),
        "factors_by_kind": kinds,
        "removed_factors": len(snap.removed),
        "error": graph_from_records(snap.records).error(values) if snap.records else 0.0,
        "graph_version": snap.graph_version,
        "robots": snap.robots,
        "keyframes": len(snap.keyframes),
        "loop_decisions": loops,
        "read_from": source,
        **notes,
    }
