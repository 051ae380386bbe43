"""Inspection of a session directory (works while the backend is stopped or running) or of a live backend.

Everything here is report data (plain dataclasses and dicts); the terminal tables are in :func:`render_report`
and :func:`render_node`, the command line only wires them up.
"""

from __future__ import annotations

import enum
import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import gtsam
import msgspec
import numpy as np

from factors.builders import gaussian_noise, graph_from_records, to_gtsam
from factors.keys import POSE_CHR, ROBOT_LABELS, SUBMAP_CHR, KeyScheme
from factors.records import FactorKind, FactorRecord
from msn_backend import schema
from msn_backend.backend import Backend
from msn_backend.config import load_config
from msn_backend.graph.refine import arrays_to_values
from msn_backend.storage.journal import CommitEntry, JournalContents, MessageEntry, RefinementEntry, read_journal
from msn_backend.storage.session import CONFIG, SUMMARY, SessionDir, Snapshot

DEFAULT_WORST = 10
LOOP_ROWS = 40
"""Loop decisions shown in the terminal table (rejected first); --json has them all."""


class GraphSource(enum.StrEnum):
    SNAPSHOT = "snapshot"
    JOURNAL_REPLAY = "journal replay"
    LIVE = "live"


def load_session_graph(run_dir: str | Path) -> tuple[Snapshot, str, dict]:
    """The session's graph: its latest snapshot when it is up to date, else a read-only journal replay."""
    session = SessionDir.open(run_dir)
    contents = read_journal(session.journal_path)
    snap, source, notes = _session_graph(session, contents)
    return snap, source.value, notes


def _session_graph(session: SessionDir, contents: JournalContents) -> tuple[Snapshot, GraphSource, dict]:
    snap = session.latest_snapshot()
    notes: dict = {"journal_entries": len(contents.entries)}
    if contents.torn is not None:
        notes["journal_torn_at"] = contents.torn.offset
        notes["journal_torn_reason"] = contents.torn.reason
    if snap is not None and snap.journal_entries == len(contents.entries):
        return snap, GraphSource.SNAPSHOT, notes
    backend = Backend(load_config(session.path / CONFIG), None, None, workers=False)
    backend.replay(contents)
    return backend.snapshot(), GraphSource.JOURNAL_REPLAY, notes


# -- the graph, from wherever it came -------------------------------------------------------------------


@dataclass(frozen=True)
class RefinementInfo:
    """One applied batch refinement, as the journal records it."""

    journal_index: int
    graph_version: int
    """Graph version of the last commit before it was applied."""
    initialization: str
    batch_final_error: float
    poses: int


@dataclass
class GraphView:
    """A session's graph and what else the run left: the one input of every report, export and plot."""

    snapshot: Snapshot
    source: GraphSource
    origin: str
    """The run directory or the live endpoint."""
    notes: dict = field(default_factory=dict)
    summary: dict | None = None
    """summary.json of a closed session, or the live backend's state."""
    refinements: list[RefinementInfo] | None = None
    """None where the journal could not be read (a live backend on another machine)."""
    run_dir: Path | None = None

    def __post_init__(self) -> None:
        self.scheme = KeyScheme(self.snapshot.robots)
        self.poses = np.frombuffer(self.snapshot.poses).reshape(-1, 7)
        self.values = arrays_to_values(self.snapshot.keys, self.poses)
        self.row_of = {k: i for i, k in enumerate(self.snapshot.keys)}

    def describe(self, key: int) -> str:
        return self.scheme.describe(key)

    def keyframe_messages(self) -> list[schema.Keyframe]:
        """The journal's Keyframe messages: the front-ends' own poses and images, which the snapshot does not
        keep. None without a run directory (a live view)."""
        if self.run_dir is None:
            return []
        entries = read_journal(SessionDir.open(self.run_dir).journal_path).entries
        return [
            schema.decode(e.data, "Keyframe")
            for e in entries
            if isinstance(e, MessageEntry) and e.message_type == "Keyframe"
        ]

    def pose_row(self, key: int) -> np.ndarray | None:
        i = self.row_of.get(key)
        return None if i is None else self.poses[i]

    def trajectory(self, robot: str | None = None) -> tuple[str, np.ndarray, np.ndarray]:
        """(robot, stamps in ns, (N, 7) [x y z qx qy qz qw] rows) of one robot's keyframes, by stamp."""
        robots = self.snapshot.robots
        if not robots:
            raise ValueError(f"{self.origin}: the graph has no robots")
        robot = robot or robots[0]
        if robot not in robots:
            raise ValueError(f"{self.origin}: no robot {robot!r} (robots: {', '.join(robots)})")
        kfs = sorted(
            (k for k in self.snapshot.keyframes if k.robot == robot and k.key in self.row_of),
            key=lambda k: (k.stamp_ns, k.id),
        )
        stamps = np.array([k.stamp_ns for k in kfs], dtype=np.int64)
        rows = self.poses[[self.row_of[k.key] for k in kfs]].reshape(-1, 7)
        return robot, stamps, rows


def _read_summary(run_dir: Path) -> dict | None:
    path = run_dir / SUMMARY
    return json.loads(path.read_text()) if path.is_file() else None


def _refinements(contents: JournalContents) -> list[RefinementInfo]:
    out, version = [], 0
    for i, e in enumerate(contents.entries):
        if isinstance(e, CommitEntry):
            version = e.version
        elif isinstance(e, RefinementEntry):
            out.append(RefinementInfo(i, version, e.initialization, float(e.final_error), len(e.keys)))
    return out


def load_run(run_dir: str | Path) -> GraphView:
    """The graph of a session directory, with its summary and refinement history."""
    session = SessionDir.open(run_dir)
    contents = read_journal(session.journal_path)
    snap, source, notes = _session_graph(session, contents)
    return GraphView(
        snap, source, str(run_dir), notes, _read_summary(session.path), _refinements(contents), session.path
    )


def load_live(endpoint: str, prefix: str = "msn", timeout_s: float = 10.0) -> GraphView:
    """The graph of a running backend, through its ``<prefix>/backend/graph`` and ``state`` queryables."""
    import zenoh

    from msn_backend.wire import Keys, client_config, get_one

    keys = Keys(prefix)
    try:
        # client_config: client mode on the given loopback endpoints, multicast and gossip scouting off
        session = zenoh.open(client_config([endpoint]))
    except zenoh.ZError as exc:
        reason = str(exc).split(" at /")[0].strip()  # without the Rust source path
        raise RuntimeError(f"cannot reach a backend at {endpoint}: {reason}") from None
    try:
        snap = msgspec.msgpack.decode(get_one(session, keys.graph, timeout_s=timeout_s), type=Snapshot)
        state = json.loads(get_one(session, keys.state, timeout_s=timeout_s))
    finally:
        session.close()
    refinements = None
    run_dir = Path(state["run_dir"]) if state.get("run_dir") else None
    if run_dir is not None and (run_dir / "journal.msnj").is_file():  # same machine: the history is readable
        refinements = _refinements(read_journal(run_dir / "journal.msnj"))
    return GraphView(snap, GraphSource.LIVE, endpoint, {}, state, refinements, run_dir)


# -- residuals ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FactorResidual:
    record_id: int
    kind: FactorKind
    keys: list[str]
    error: float
    """The factor's contribution to the graph error (robust kernel applied)."""
    whitened: float
    """Norm of the whitened residual without the kernel: the Mahalanobis distance (sqrt of chi2)."""
    kernel: str
    source: str


@dataclass(frozen=True)
class KindTotal:
    kind: FactorKind
    count: int
    error: float
    max_whitened: float


def residuals(view: GraphView) -> list[FactorResidual]:
    """Every factor's error and whitened residual at the graph's estimate, in record order."""
    out = []
    values = view.values
    for r in view.snapshot.records:
        f = to_gtsam(r)
        whitened = gaussian_noise(r.covariance).whiten(f.unwhitenedError(values))
        out.append(
            FactorResidual(
                record_id=r.id,
                kind=r.kind,
                keys=[view.describe(k) for k in r.keys],
                error=float(f.error(values)),
                whitened=float(np.linalg.norm(whitened)),
                kernel=r.kernel.value,
                source=r.origin.source,
            )
        )
    return out


def totals_by_kind(res: list[FactorResidual]) -> list[KindTotal]:
    out: dict[FactorKind, KindTotal] = {}
    for r in res:
        t = out.get(r.kind, KindTotal(r.kind, 0, 0.0, 0.0))
        out[r.kind] = KindTotal(r.kind, t.count + 1, t.error + r.error, max(t.max_whitened, r.whitened))
    return list(out.values())


# -- the report -----------------------------------------------------------------------------------------


@dataclass
class InspectionReport:
    origin: str
    read_from: GraphSource
    graph_version: int
    robots: list[str]
    poses: int
    submaps: int
    keyframes: int
    factors: int
    removed_factors: int
    error: float
    by_kind: list[KindTotal]
    worst: list[FactorResidual]
    loops: list[dict]
    refinements: list[RefinementInfo] | None
    refinement_counts: dict[str, int]
    latency_ms: dict[str, float]
    notes: dict

    def loop_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for lp in self.loops:
            name = f"rejected_{lp['layer']}" if lp["status"] == "rejected" else lp["status"]
            counts[name] = counts.get(name, 0) + 1
        return counts

    def to_json(self) -> dict:
        """One JSON object; the first keys are those of the plain summary, so scripts reading it keep working."""
        return {
            "run_dir": self.origin,
            "poses": self.poses,
            "submaps": self.submaps,
            "keys": self.poses + self.submaps,
            "factors": self.factors,
            "factors_by_kind": {t.kind.value: t.count for t in self.by_kind},
            "error_by_kind": {t.kind.value: t.error for t in self.by_kind},
            "removed_factors": self.removed_factors,
            "error": self.error,
            "graph_version": self.graph_version,
            "robots": self.robots,
            "keyframes": self.keyframes,
            "loop_decisions": self.loop_counts(),
            "read_from": self.read_from.value,
            "worst_factors": [{**asdict(w), "kind": w.kind.value} for w in self.worst],
            "loops": self.loops,
            "refinements": None if self.refinements is None else [asdict(r) for r in self.refinements],
            "refinement_counts": self.refinement_counts,
            "latency_ms": self.latency_ms,
            **self.notes,
        }


def build_report(view: GraphView, worst: int = DEFAULT_WORST) -> InspectionReport:
    snap = view.snapshot
    res = residuals(view)
    kinds, _, _ = view.scheme.split(snap.keys)
    summary = view.summary or {}
    lat_keys = ("p50_update_ms", "p90_update_ms", "p99_update_ms", "max_update_ms")
    latency = {k: float(summary[k]) for k in lat_keys} if all(k in summary for k in lat_keys) else {}
    return InspectionReport(
        origin=view.origin,
        read_from=view.source,
        graph_version=snap.graph_version,
        robots=list(snap.robots),
        poses=int(np.count_nonzero(kinds == ord(POSE_CHR))),
        submaps=int(np.count_nonzero(kinds == ord(SUBMAP_CHR))),
        keyframes=len(snap.keyframes),
        factors=len(snap.records),
        removed_factors=len(snap.removed),
        error=float(sum(r.error for r in res)),
        by_kind=totals_by_kind(res),
        worst=sorted(res, key=lambda r: -r.whitened)[:worst],
        loops=[msgspec.to_builtins(lp) for lp in snap.loops],
        refinements=view.refinements,
        refinement_counts={k: int(summary[k]) for k in ("refinements_started", "refinements_applied") if k in summary},
        latency_ms=latency,
        notes=view.notes,
    )


def summarize(run_dir: str | Path) -> dict:
    """The report of a session directory as one JSON-ready dict."""
    return build_report(load_run(run_dir)).to_json()


# -- one node -------------------------------------------------------------------------------------------

_DESCRIBED = re.compile(r"^([A-Za-z]):(.+):(\d+)$")  # x:robot1:42, the form KeyScheme.describe prints
_LABELLED = re.compile(r"^([A-Za-z])([A-Za-z0-9]):?(\d+)$")  # x3:42 or xa42: kind character, robot label, index
_SINGLE = re.compile(r"^([A-Za-z]):(\d+)$")  # x:42 when the graph has one robot


def parse_key(text: str, scheme: KeyScheme) -> int:
    """A key as people write it: ``x:ROBOT:ID``, ``xL:ID`` (L a robot label: a, b, ..., 3), ``x:ID`` when there
    is one robot, or the raw integer key."""
    text = text.strip()
    robots = scheme.robots
    if text.isdigit():
        return int(text)
    if m := _DESCRIBED.match(text):
        chr_, robot, index = m.group(1), m.group(2), int(m.group(3))
        if robot not in robots:
            raise ValueError(f"key {text!r}: no robot {robot!r} in the graph (robots: {', '.join(robots)})")
        return gtsam.LabeledSymbol(ord(chr_), ord(scheme.label(robot)), index).key()
    if m := _SINGLE.match(text):
        if len(robots) != 1:
            raise ValueError(f"key {text!r}: the graph has {len(robots)} robots; write x:ROBOT:ID")
        return gtsam.LabeledSymbol(ord(m.group(1)), ord(scheme.label(robots[0])), int(m.group(2))).key()
    if m := _LABELLED.match(text):
        label = m.group(2)
        if label not in ROBOT_LABELS[: len(robots)]:
            raise ValueError(f"key {text!r}: no robot with label {label!r} (labels: {ROBOT_LABELS[: len(robots)]})")
        return gtsam.LabeledSymbol(ord(m.group(1)), ord(label), int(m.group(3))).key()
    raise ValueError(f"key {text!r}: expected x:ROBOT:ID, xL:ID (L a robot label), x:ID or an integer")


@dataclass
class NodeReport:
    key: int
    name: str
    T_world_node: list[float]
    """[x y z qx qy qz qw]."""
    stamp_ns: int | None
    covariance: list[list[float]] | None
    """6x6 marginal covariance, GTSAM tangent order [rot, trans]; None when the graph is singular there."""
    covariance_note: str
    factors: list[FactorResidual]
    loops: list[dict]

    def to_json(self) -> dict:
        d = asdict(self)
        d["factors"] = [{**asdict(f), "kind": f.kind.value} for f in self.factors]
        return d


def node_report(view: GraphView, key_text: str) -> NodeReport:
    key = parse_key(key_text, view.scheme)
    row = view.pose_row(key)
    if row is None:
        raise ValueError(f"key {key_text!r} ({view.describe(key)}) is not in the graph of {view.origin}")
    records: list[FactorRecord] = [r for r in view.snapshot.records if key in r.keys]
    mine = {r.id for r in records}
    res = [r for r in residuals(view) if r.record_id in mine]
    cov, note = None, ""
    try:
        marginals = gtsam.Marginals(graph_from_records(view.snapshot.records), view.values)
        cov = np.asarray(marginals.marginalCovariance(key)).tolist()
    except RuntimeError as exc:
        note = f"no marginal covariance: {exc}"
    kind, robot, index = view.scheme.decode(key)
    stamp = next((k.stamp_ns for k in view.snapshot.keyframes if k.key == key), None)
    loops = [
        msgspec.to_builtins(lp)
        for lp in view.snapshot.loops
        if kind == POSE_CHR
        and ((lp.robot_from, lp.id_from) == (robot, index) or (lp.robot_to, lp.id_to) == (robot, index))
    ]
    return NodeReport(key, view.describe(key), row.tolist(), stamp, cov, note, res, loops)


# -- terminal rendering ---------------------------------------------------------------------------------


def _fmt(v: float) -> str:
    return f"{v:.6g}"


def render_report(rep: InspectionReport, console) -> None:
    """Rich tables for people; ``--json`` prints :meth:`InspectionReport.to_json` instead."""
    from rich.markup import escape as esc
    from rich.table import Table

    overview = Table(title=f"{rep.origin} (read from {rep.read_from.value})", show_header=False)
    for k, v in [
        ("graph version", rep.graph_version),
        ("robots", ", ".join(rep.robots) or "-"),
        ("poses", rep.poses),
        ("submaps", rep.submaps),
        ("keyframes", rep.keyframes),
        ("factors", f"{rep.factors} ({rep.removed_factors} removed)"),
        ("total error", _fmt(rep.error)),
        *[(k, v) for k, v in rep.notes.items()],
    ]:
        overview.add_row(k, str(v))
    console.print(overview)

    kinds = Table(title="factors by kind")
    for col in ("kind", "count", "error", "share", "max whitened"):
        kinds.add_column(col, justify="left" if col == "kind" else "right")
    for t in rep.by_kind:
        share = t.error / rep.error if rep.error > 0 else 0.0
        kinds.add_row(t.kind.value, str(t.count), _fmt(t.error), f"{share:.1%}", _fmt(t.max_whitened))
    console.print(kinds)

    worst = Table(title=f"{len(rep.worst)} worst factors by whitened residual")
    for col in ("record", "kind", "keys", "whitened", "error", "kernel", "source"):
        worst.add_column(col)
    for w in rep.worst:
        worst.add_row(str(w.record_id), w.kind.value, esc(" -> ".join(w.keys)), _fmt(w.whitened), _fmt(w.error),
                      w.kernel, esc(w.source or "-"))  # fmt: skip
    console.print(worst)

    loops = Table(title=f"loop-closure audit: {rep.loop_counts() or 'no loop decisions'}")
    for col in ("loop", "from", "to", "source", "status", "layer", "reason", "numbers"):
        loops.add_column(col, overflow="fold")
    shown = sorted(rep.loops, key=lambda lp: (lp["status"] != "rejected", lp["loop_id"]))[:LOOP_ROWS]
    if len(rep.loops) > len(shown):
        loops.caption = f"{len(rep.loops) - len(shown)} more accepted loops: see --json"
    for lp in shown:
        style = "green" if lp["status"] == "accepted" else "red"
        numbers = ", ".join(f"{k}={v:.3g}" for k, v in lp["numbers"].items())
        ends = f"{lp['robot_from']}/{lp['id_from']}", f"{lp['robot_to']}/{lp['id_to']}"
        loops.add_row(str(lp["loop_id"]), *ends, lp["source"], f"[{style}]{lp['status']}[/]", lp["layer"],
                      esc(lp["reason"]), esc(numbers))  # fmt: skip
    console.print(loops)

    refine = Table(title=f"refinement history {rep.refinement_counts or ''}")
    for col in ("journal entry", "after version", "initialization", "batch error", "poses"):
        refine.add_column(col)
    for r in rep.refinements or []:
        refine.add_row(str(r.journal_index), str(r.graph_version), r.initialization, _fmt(r.batch_final_error),
                       str(r.poses))  # fmt: skip
    if rep.refinements is None:
        refine.caption = "journal not readable from here"
    console.print(refine)

    lat = Table(title="update latency (ms)")
    for col in ("p50", "p90", "p99", "max"):
        lat.add_column(col, justify="right")
    if rep.latency_ms:
        lat.add_row(*[f"{rep.latency_ms[f'{c}_update_ms']:.3f}" for c in ("p50", "p90", "p99", "max")])
    else:
        lat.caption = "not recorded (no summary.json: the session did not close)"
    console.print(lat)


def render_node(node: NodeReport, console) -> None:
    from rich.markup import escape as esc
    from rich.table import Table

    t = Table(title=f"{node.name} (key {node.key})", show_header=False)
    x, y, z, qx, qy, qz, qw = node.T_world_node
    t.add_row("t_world_node", f"[{x:.6g}, {y:.6g}, {z:.6g}]")
    t.add_row("q_world_node (xyzw)", f"[{qx:.6g}, {qy:.6g}, {qz:.6g}, {qw:.6g}]")
    t.add_row("stamp_ns", str(node.stamp_ns) if node.stamp_ns is not None else "-")
    if node.covariance is not None:
        sig = np.sqrt(np.maximum(np.diag(node.covariance), 0.0))
        t.add_row("sigma rot (rad)", ", ".join(f"{s:.3g}" for s in sig[:3]))
        t.add_row("sigma trans (m)", ", ".join(f"{s:.3g}" for s in sig[3:]))
    else:
        t.add_row("covariance", esc(node.covariance_note))
    console.print(t)
    if node.covariance is not None:
        cov = Table(title="marginal covariance, GTSAM order (rot, trans)")
        labels = ["rx", "ry", "rz", "tx", "ty", "tz"]
        cov.add_column("")
        for lab in labels:
            cov.add_column(lab, justify="right")
        for lab, row in zip(labels, node.covariance, strict=True):
            cov.add_row(lab, *[f"{v:.3e}" for v in row])
        console.print(cov)
    f = Table(title=f"{len(node.factors)} factors")
    for col in ("record", "kind", "keys", "whitened", "error", "kernel"):
        f.add_column(col)
    for r in node.factors:
        f.add_row(str(r.record_id), r.kind.value, esc(" -> ".join(r.keys)), _fmt(r.whitened), _fmt(r.error), r.kernel)
    console.print(f)
    if node.loops:
        lt = Table(title="loop decisions involving it")
        for col in ("loop", "from", "to", "status", "layer", "reason"):
            lt.add_column(col)
        for lp in node.loops:
            lt.add_row(str(lp["loop_id"]), f"{lp['robot_from']}/{lp['id_from']}", f"{lp['robot_to']}/{lp['id_to']}",
                       lp["status"], lp["layer"], esc(lp["reason"]))  # fmt: skip
        console.print(lt)


# -- history (replayed) ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class HistoryPoint:
    commit: int
    graph_version: int
    error: float
    factors: int
    poses: int
    refinement: bool = False
    """True for the point just after an applied refinement."""


def error_history(run_dir: str | Path, max_points: int = 300) -> list[HistoryPoint]:
    """The graph error over the session, by replaying its journal (the journal records no errors itself).

    The error is evaluated at about ``max_points`` evenly spaced commits and after every applied refinement,
    so a long session costs ``max_points`` error evaluations, not one per commit.
    """
    session = SessionDir.open(run_dir)
    contents = read_journal(session.journal_path)
    commits = sum(isinstance(e, CommitEntry) for e in contents.entries)
    every = max(1, commits // max(1, max_points))
    backend = Backend(load_config(session.path / CONFIG), None, None, workers=False)
    out: list[HistoryPoint] = []
    n = 0

    def sample(refinement: bool = False) -> None:
        core = backend.core
        err = core.measured_error() if core.records else 0.0
        out.append(HistoryPoint(n, core.version, float(err), len(core.records), len(core.keys()), refinement))

    def after(entry) -> None:
        nonlocal n
        if isinstance(entry, CommitEntry):
            n += 1
            if n % every == 0:
                sample()
        elif isinstance(entry, RefinementEntry):
            sample(refinement=True)

    # Backend.replay itself, so that the history is the graph a resume builds (refusals and quarantines too).
    backend.replay(contents, after=after)
    if not out or out[-1].commit != n:
        sample()
    return out


def loop_segments(view: GraphView) -> list[tuple[dict, np.ndarray | None, np.ndarray | None]]:
    """Each loop decision with the estimated positions of its two keyframes (None where not in the graph)."""
    keyframe_key = {(k.robot, k.id): k.key for k in view.snapshot.keyframes}
    out = []
    for lp in view.snapshot.loops:
        a = view.pose_row(keyframe_key.get((lp.robot_from, lp.id_from), -1))
        b = view.pose_row(keyframe_key.get((lp.robot_to, lp.id_to), -1))
        out.append((msgspec.to_builtins(lp), None if a is None else a[:3], None if b is None else b[:3]))
    return out
