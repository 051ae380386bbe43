"""The import direction of ``../shared/STYLE.md`` §4, read from the source (every import, also those inside
functions): the vocabulary and ``factors`` import nothing above them, front-ends only the vocabulary, and the pure
core neither Zenoh nor the outer layer, and nothing but the CLI's ``bench`` command the benchmarks. Outer layers
(service, storage, tools, CLI) may import anything below them; benchmarks and tests sit on top."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OURS = ("msn_backend", "factors", "frontends", "benchmarks")

VOCABULARY = {
    "msn_backend",  # the package root: lazy names only (see its __init__)
    "msn_backend.schema",
    "msn_backend.errors",
    "msn_backend.geometry",
    "msn_backend.imaging",
    "msn_backend.wire",
    "msn_backend.security",  # the wire's identities (TLS files)
    "msn_backend.config",
    "msn_backend.configfields",
    "msn_backend.submaps.config",
    "msn_backend.rmw_zenoh",
}
CORE = ("msn_backend.graph", "msn_backend.loops", "msn_backend.submaps", "msn_backend.node")
"""Pure: geometry, factors, fields, rendering, losses, the graph, the loop pipeline and the node's stages."""
OUTER = ("msn_backend.storage", "msn_backend.service", "msn_backend.wire", "msn_backend.mapping_node",
         "msn_backend.cli", "benchmarks", "frontends", "zenoh")  # fmt: skip
"""What the core must not reach: files, the network, the processes around it."""


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports() -> dict[str, set[str]]:
    """Module -> the modules of ours (and zenoh) it imports, anywhere in its body."""
    out = {}
    for pkg in OURS:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            found = set()
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Import):
                    found |= {a.name for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    found.add(node.module)
                    modules = {f"{node.module}.{a.name}" for a in node.names}
                    found |= {m for m in modules if (ROOT / Path(*m.split("."))).with_suffix(".py").is_file()}
            out[module_name(path)] = {m for m in found if m.split(".")[0] in (*OURS, "zenoh")}
    return out


def within(module: str, prefixes) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def violations() -> set[tuple[str, str]]:
    bad = set()
    for module, deps in imports().items():
        for dep in deps:
            if within(module, ("factors",)) or module in VOCABULARY - {"msn_backend"}:
                ok = dep in VOCABULARY or within(dep, ("factors", "zenoh"))
            elif within(module, ("frontends",)):
                ok = (
                    dep in VOCABULARY
                    or within(dep, ("factors", "frontends", "zenoh"))
                    or (
                        module == "frontends.cli" and dep == "msn_backend.cliapp"  # the CLIs' shared error handling
                    )
                )
            elif within(module, CORE):
                ok = not within(dep, OUTER)
            elif module == "msn_backend.mapping_node":
                ok = not within(dep, ("frontends",))
            else:
                ok = True
            if within(dep, ("benchmarks",)) and not within(module, ("benchmarks",)) and module != "msn_backend.cli":
                ok = False  # benchmarks sit on top: only the CLI's `bench` command reaches them
            if not ok:
                bad.add((module, dep))
    return bad


def test_the_scan_sees_the_imports_it_judges():
    found = imports()
    assert "msn_backend.schema" in found["factors.records"] and "zenoh" in found["msn_backend.service"]
    assert "frontends.ros2_inputs" in found["msn_backend.ros2_bridge"]  # an import inside a function counts too


def test_imports_point_down_the_layers():
    bad = sorted(violations())
    assert not bad, f"imports against STYLE §4's direction: {bad}"
