"""The service talks to the graph node through a small facade, never its parts (issue 18: the service reached
into ``Backend.core``, ``stats``, ``session`` and ``sources``)."""

import ast
from pathlib import Path

import msn_backend
from msn_backend.backend import Backend

FACADE = {
    # lifecycle
    "create", "resume", "wait_ready", "close", "abort",
    # input and the update it leads to
    "submit", "commit", "refuse_undecodable", "housekeeping_due", "housekeeping",
    # outputs
    "graph_version", "settle", "moved", "estimates", "take_duplicate_sources", "ack_points", "on_event", "emit",
    # state
    "summary", "snapshot", "run_dir",
}  # fmt: skip


def backend_attributes(path: Path) -> set[str]:
    """Every attribute the module reads or sets on ``backend`` or ``self.backend``."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, ast.Attribute):
            continue
        v = node.value
        bare = isinstance(v, ast.Name) and v.id == "backend"
        on_self = isinstance(v, ast.Attribute) and v.attr == "backend" and isinstance(v.value, ast.Name)
        if bare or (on_self and v.value.id == "self"):
            out.add(node.attr)
    return out


def test_the_service_uses_only_the_graph_nodes_facade():
    used = backend_attributes(Path(msn_backend.__file__).parent / "service.py")
    assert used, "the walk found no use at all: the test itself is broken"
    assert used <= FACADE, f"the service reaches past the facade: {sorted(used - FACADE)}"
    assert all(hasattr(Backend, name) or name == "on_event" for name in FACADE)


def test_the_walk_sees_a_reach_past_the_facade(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("def f(self, backend):\n    self.backend.core.settle()\n    backend.stats.rejected += 1\n")
    assert backend_attributes(probe) == {"core", "stats"}
