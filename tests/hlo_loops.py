"""Reading compiled XLA programs in tests: which loops sit beside which."""

from __future__ import annotations

import re


def computations(hlo: str) -> dict[str, list[str]]:
    """Compiled HLO text -> {computation name: its instruction lines}."""
    out, name = {}, None
    for line in hlo.splitlines():
        head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if head and not line.startswith(" "):
            name = head.group(1)
            out[name] = []
        elif name is not None and line.startswith(" "):
            out[name].append(line)
    return out


def hoisted_loops(compiled_text: str, scope: str) -> list[str]:
    """Computations where a loop of the named scope sits beside a loop outside it. Work guarded by
    ``ops.at_most_once(..., name=scope)`` keeps its loops in the guard's body, apart from the loops
    that run every call (the episode's, the env's, the guard itself); [] when none is hoisted.
    Raises AssertionError when no loop of ``scope`` is in the program."""
    loops = {c: [ln for ln in lines if " while(" in ln] for c, lines in computations(compiled_text).items()}
    holders = [c for c, ws in loops.items() if any(scope in ln for ln in ws)]
    assert holders, f"no loop of scope {scope!r} in the program"
    return [c for c in holders if not all(scope in ln for ln in loops[c])]
