"""``steam_jax``'s public API: every exported name resolves, ``import steam_jax`` stays light, the
package docstring's example runs, and docs/DESIGN.md documents every name."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap

import steam_jax
from conftest import REPO  # the repository root

DESIGN = REPO / "docs" / "DESIGN.md"


def test_every_exported_name_resolves():
    names = [n for n in steam_jax.__all__ if n != "__version__"]
    assert len(names) == len(set(names)) >= 40
    for name in names:
        assert getattr(steam_jax, name) is not None, name
        assert name in dir(steam_jax)
    from steam_jax import runner, steam

    assert steam_jax.wrap is steam.wrap and steam_jax.batch_rollout is runner.batch_rollout
    assert steam_jax.steam is steam  # subpackages stay reachable as attributes


def test_import_is_light():
    code = ("import sys, steam_jax; heavy = [m for m in ('jax', 'torch', 'tensorflow', 'numba', 'flax') "
            "if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_package_docstring_example_runs():
    doc = steam_jax.__doc__
    block = doc[doc.index("::\n") + 3:doc.index("\nNames are")]
    namespace = {}
    exec(compile(textwrap.dedent(block), "steam_jax.__doc__", "exec"), namespace)
    # the README quickstart's STEAM arm at its shapes: one compiled program for both tests
    assert namespace["out"].metrics["CSR"].shape == (4,)


def test_design_documents_every_public_name():
    text = DESIGN.read_text()
    section = text[text.index("## Public API"):]
    section = section[:section.index("\n## ", 4)] if "\n## " in section[4:] else section
    missing = [n for n in steam_jax.__all__ if n != "__version__" and not re.search(rf"(?<![\w.]){n}(?!\w)", section)]
    assert not missing, f"docs/DESIGN.md 'Public API' does not name {missing}"
