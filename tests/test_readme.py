"""The README's Python examples run as they are written (only the endpoint and the run directory change)."""

import contextlib
import io
import re

from tests.conftest import REPO


def example(name: str) -> str:
    text = (REPO / "README.md").read_text()
    m = re.search(rf"<!-- example: {name} -->\n```python\n(.*?)```", text, re.S)
    assert m, f"the README has no '{name}' example"
    return m.group(1)


def run(code: str) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, "README.md", "exec"), {"__name__": "readme"})  # noqa: S102 - our own README
    return out.getvalue()


def test_the_in_process_example(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code = example("in-process")
    assert len(code.strip().splitlines()) <= 16
    assert run(code).startswith("10 poses, error ")
    assert (tmp_path / "runs" / "in-process" / "journal.msnj").is_file()


def test_the_front_end_example(backend_process):
    backend = backend_process()
    code = example("front-end")
    assert "tcp/127.0.0.1:7447" in code and len(code.strip().splitlines()) <= 14
    assert run(code.replace("tcp/127.0.0.1:7447", backend.endpoint)).strip() == "all acknowledged: True"
