"""README's "Python quickstart" block runs verbatim, using only ``steam_jax``'s public names."""

from __future__ import annotations

import ast
import contextlib
import io

from test_docs_snippets import python_blocks  # tests/ helper: the block extraction the docs test uses

import steam_jax
from conftest import REPO  # the repository root

README = REPO / "README.md"


def _quickstart() -> str:
    blocks = [code for heading, _, code in python_blocks(README.read_text()) if heading == "Python quickstart"]
    assert len(blocks) == 1, "README's 'Python quickstart' section must hold exactly one python block"
    return blocks[0]


def test_quickstart_uses_only_public_names():
    tree = ast.parse(_quickstart())
    imports = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not [n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert imports == {"jax", "steam_jax"}
    used = {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name)
            and n.value.id == "sj"}
    assert used and used <= set(steam_jax.__all__), used - set(steam_jax.__all__)


def test_quickstart_runs_verbatim(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(_quickstart(), "README.md:quickstart", "exec"), {"__name__": "__readme__"})
    lines = out.getvalue().splitlines()
    assert [x.split()[0] for x in lines] == ["greedy", "greedy+steam"]  # a batch without and with STEAM
