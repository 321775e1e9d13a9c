"""Every ```python block of README.md and docs/*.md runs as written.

A block that cannot run on its own (signatures, a multi-process job, official weights) is written as
```text or ```bash instead. README's "Python quickstart" block is left to its own verbatim test.
Blocks run in a fresh namespace, in a temporary directory that sees the repository's checkpoints/.
"""

from __future__ import annotations

import re

import pytest
from conftest import REPO  # the repository root

ROOT = REPO
FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
QUICKSTART = ("README.md", "Python quickstart")  # tested verbatim elsewhere


def python_blocks(text: str) -> list[tuple[str, int, str]]:
    """-> [(nearest '## ' heading above, line number of the fence, code)] for every ```python block."""
    out, heading, lines = [], "", text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("## "):
            heading = line[3:].strip()
        fence = re.match(r"^(\s*)```(\w*)", line)
        if fence:
            j = i + 1
            while not lines[j].strip().startswith("```"):
                j += 1
            if fence.group(2) == "python":
                indent = len(fence.group(1))
                out.append((heading, i + 1, "\n".join(x[indent:] for x in lines[i + 1:j])))
            i = j
        i += 1
    return out


def _cases():
    for path in FILES:
        for heading, line, code in python_blocks(path.read_text()):
            if (path.name, heading) != QUICKSTART:
                yield pytest.param(code, id=f"{path.name}:{line}")


CASES = list(_cases())


def test_block_extraction_sees_headings_indents_and_languages():
    text = "## A\n```python\nx = 1\n```\n## B\n  ```python\n  y = 2\n  ```\n```text\nz(\n```\n```bash\nls\n```\n"
    assert python_blocks(text) == [("A", 2, "x = 1"), ("B", 6, "y = 2")]


def test_the_docs_have_python_blocks_and_the_quickstart_is_where_it_is_excluded():
    assert len(CASES) >= 4
    readme = python_blocks((ROOT / "README.md").read_text())
    assert [h for h, _, _ in readme].count(QUICKSTART[1]) == 1


@pytest.mark.parametrize("code", CASES)
def test_python_block_runs(code, tmp_path, monkeypatch):
    (tmp_path / "checkpoints").symlink_to(ROOT / "checkpoints")
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "<doc block>", "exec"), {"__name__": "__doc_block__"})
