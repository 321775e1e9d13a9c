"""XLA's HLO module text (``compiled.as_text()``) as data: the one parser of the bench scripts that
read compiled programs (``mapf_gpt_profile`` attributes thunks to network parts, ``steam_roofline``
counts the bytes each kernel moves).

    import _hlo
    comps, entry = _hlo.parse(jax.jit(f).lower(x).compile().as_text())
    for ins in comps[entry]:
        print(ins.name, ins.op, _hlo.shape_bytes(ins.shape), ins.operands, _hlo.called(ins.attrs, "calls"))

A computation starts at a line ``[ENTRY ]%name (...) -> ... {`` and holds the instruction lines
``[ROOT ]%name = shape opcode(operands), attributes`` that follow it, in order.
"""

from __future__ import annotations

import math
import re
from typing import NamedTuple

#: bytes per element of each HLO element type
DTYPE_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4, "u32": 4, "f32": 4,
               "s64": 8, "u64": 8, "f64": 8}
_HEAD = re.compile(r"^(ENTRY )?%([\w.\-]+) .*\{$")
_INSTR = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = (.*)$")
_NAME = re.compile(r"%([\w.\-]+)")


class Instr(NamedTuple):
    """One instruction: its name, opcode, result shape text (a tuple shape with its parentheses), the
    names of its operands, the text after the operand list (``, calls=%f, metadata={...}``) and the
    whole line."""

    name: str
    op: str
    shape: str
    operands: list
    attrs: str
    line: str


def parse(text: str) -> tuple[dict, str | None]:
    """``({computation name: [Instr, ...]}, entry computation's name)`` of an HLO module's text."""
    comps, entry, cur = {}, None, None
    for line in text.splitlines():
        head = _HEAD.match(line)
        if head:
            cur = comps.setdefault(head.group(2), [])
            entry = head.group(2) if head.group(1) else entry
            continue
        m = _INSTR.match(line) if cur is not None else None
        if not m:
            continue
        rest = m.group(2)
        if rest.startswith("("):  # a tuple shape: up to its matching parenthesis
            depth = 0
            for i, ch in enumerate(rest):
                depth += {"(": 1, ")": -1}.get(ch, 0)
                if depth == 0:
                    break
            shape, rest = rest[:i + 1], rest[i + 1:].lstrip()
        else:
            shape, _, rest = rest.partition(" ")
        op, _, rest = rest.partition("(")
        args, _, attrs = rest.partition(")")
        cur.append(Instr(m.group(1), op, shape, _NAME.findall(args), attrs, line))
    return comps, entry


def shape_bytes(shape: str) -> int:
    """Bytes of a shape's arrays (every element of a tuple shape; a token or an unknown type: 0)."""
    total = 0
    for dt, dims in re.findall(r"\b(" + "|".join(DTYPE_BYTES) + r")\[([\d,]*)\]", shape):
        total += DTYPE_BYTES[dt] * math.prod(int(d) for d in dims.split(",") if d)
    return total


def called(attrs: str, key: str) -> list[str]:
    """The computations an instruction's attribute ``key`` names (``calls=%f``, ``body=%b``,
    ``branch_computations={%t, %f}``), in order; [] without it."""
    m = re.search(key + r"=\{?([^}]*?)\}?(?:, [a-z_]+=|$)", attrs)
    return _NAME.findall(m.group(1)) if m else []
