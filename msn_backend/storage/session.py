"""Session directory: everything a run leaves behind, readable while the backend is stopped.

```
runs/<name>/
  config.yaml                 the config used
  journal.msnj                append-only journal of accepted inputs (see journal.py)
  snapshots/snapshot-<v>.msgpack   records + estimate + keyframe registry, written atomically
  trajectory_<robot>.tum      TUM trajectories (timestamp tx ty tz qx qy qz qw)
  summary.json                written when the session closes
```
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import msgspec
import numpy as np

from factors.records import FactorRecord
from msn_backend.config import Config, dump_config

JOURNAL = "journal.msnj"
CONFIG = "config.yaml"
SNAPSHOTS = "snapshots"
SUMMARY = "summary.json"


class SessionError(RuntimeError):
    pass


class KeyframeInfo(msgspec.Struct, frozen=True):
    robot: str
    id: int
    key: int
    stamp_ns: int


class LoopAudit(msgspec.Struct, frozen=True):
    """One loop-closure decision: where the loop came from, which layer decided, and the numbers it used."""

    loop_id: int
    source: str
    robot_from: str
    id_from: int
    robot_to: str
    id_to: int
    status: str
    layer: str
    reason: str
    numbers: dict[str, float]
    T_from_to: list[float] | None
    """[x y z qx qy qz qw], or None when verification found no pose."""
    covariance: list[float] | None
    record_id: int


class Snapshot(msgspec.Struct):
    graph_version: int
    journal_entries: int
    robots: list[str]
    """Robots in key-label order (see factors.keys)."""
    keyframes: list[KeyframeInfo]
    records: list[FactorRecord]
    removed: list[FactorRecord]
    keys: list[int]
    poses: bytes
    """(N, 7) float64 [x y z qx qy qz qw] in the order of ``keys``."""
    loops: list[LoopAudit] = []
    """Every loop-closure decision so far (accepted and rejected), for inspection."""


_SNAP_ENC = msgspec.msgpack.Encoder()
_SNAP_DEC = msgspec.msgpack.Decoder(Snapshot)


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class SessionDir:
    def __init__(self, path: Path):
        self.path = Path(path)

    @property
    def journal_path(self) -> Path:
        return self.path / JOURNAL

    @classmethod
    def create(cls, path: str | Path, cfg: Config, *, overwrite: bool = False) -> SessionDir:
        path = Path(path)
        if path.exists() and any(path.iterdir()):
            if not overwrite:
                raise SessionError(f"{path}: run directory exists and is not empty (use --resume to continue it)")
            shutil.rmtree(path)
        path.mkdir(parents=True, exist_ok=True)
        (path / SNAPSHOTS).mkdir()
        (path / CONFIG).write_text(dump_config(cfg))
        return cls(path)

    @classmethod
    def open(cls, path: str | Path) -> SessionDir:
        path = Path(path)
        if not (path / JOURNAL).is_file():
            raise SessionError(f"{path}: no {JOURNAL}; not an msn-backend session directory")
        (path / SNAPSHOTS).mkdir(exist_ok=True)
        return cls(path)

    def write_snapshot(self, snap: Snapshot, keep: int) -> Path:
        target = self.path / SNAPSHOTS / f"snapshot-{snap.graph_version:08d}.msgpack"
        _atomic_write(target, _SNAP_ENC.encode(snap))
        for old in self.snapshots()[:-keep] if keep > 0 else []:
            old.unlink(missing_ok=True)
        return target

    def snapshots(self) -> list[Path]:
        return sorted((self.path / SNAPSHOTS).glob("snapshot-*.msgpack"))

    def latest_snapshot(self) -> Snapshot | None:
        snaps = self.snapshots()
        return _SNAP_DEC.decode(snaps[-1].read_bytes()) if snaps else None

    def write_tum(self, robot: str, stamps_ns: list[int], poses: np.ndarray) -> Path:
        """One TUM file per robot: ``timestamp tx ty tz qx qy qz qw`` (seconds, metres)."""
        lines = [f"{s / 1e9:.9f} " + " ".join(f"{v:.9f}" for v in row) for s, row in zip(stamps_ns, poses, strict=True)]
        target = self.path / f"trajectory_{robot}.tum"
        _atomic_write(target, ("\n".join(lines) + "\n").encode() if lines else b"")
        return target

    def write_summary(self, summary: dict) -> None:
        _atomic_write(self.path / SUMMARY, (json.dumps(summary, indent=2) + "\n").encode())
