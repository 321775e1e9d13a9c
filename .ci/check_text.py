"""Fail on text that describes how the repository was produced instead of the software.

    python .ci/check_text.py            # every tracked text file (git ls-files)
    python .ci/check_text.py PATH ...   # only these files

Each finding is printed as ``file:line: what (the matched text)``; the exit status is 1 when there is
one. The repository speaks about the software: no work-period or session numbers, no CI run numbers,
no notes on who ran what or under which load, no absolute paths of one machine, no references to
files outside the repository. A measured table keeps its provenance line (CPU model, stack, date,
command, episodes): that is not flagged. A line that must quote a pattern (this checker's own docs)
carries ``check-text: allow``.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ALLOW = "check-text: allow"

# (name, pattern, applies to path?) -- the name is the message.
RULES: list[tuple[str, re.Pattern, object]] = [
    ("work-period / session number", re.compile(r"\b(?:work[- ]periods?|sessions?)[ -]#?\d+", re.I), None),
    ("session tag", re.compile(r"(?<![\w.])\(s\d+\)|\bs\d+ \d\d:\d\d\b|_s\d+\.(?:txt|json|md)\b"), None),
    ("work stop number", re.compile(r"\bstops? \d+\b(?![.,]\d)"), None),
    ("CI run number", re.compile(r"\bCI(?:'s)? runs? #?\d+|\brun #\d+", re.I), None),
    ("nice level", re.compile(r"\bnice(?: -n)? ?-?\d+\b|\bnice-\d+\b"), None),
    ("load of other jobs", re.compile(r"\bbackground (?:\w+ )?jobs?\b"
                                      r"|\bbeside (?:a|the|other|another|two)\b[^.\n]{0,40}?\b(?:jobs?|runs)\b", re.I), None),
    ("who did what", re.compile(r"\bthe lead(?:'s| engineer)?\b|\bhelpers? (?:session|agent)s?\b", re.I), None),
    ("absolute machine path", re.compile(r"(?<![\w.~-])/(?:work|root|tmp)/"), lambda p: not p.startswith("tests/")),
    ("reference outside the repository", re.compile(r"\.\./shared\b"), lambda p: not p.startswith("tests/")),
    ("spec file reference", re.compile(r"\bspecs?/"), None),
]

# This checker and its test quote every pattern.
SKIP = {".ci/check_text.py", "tests/docs/test_check_text.py"}


def check_text(path: str, text: str) -> list[str]:
    """Findings in ``text`` (the contents of ``path``, repo-relative with '/'), one string each."""
    out = []
    rules = [(name, rx) for name, rx, where in RULES if where is None or where(path)]
    for i, line in enumerate(text.splitlines(), 1):
        if ALLOW in line:
            continue
        for name, rx in rules:
            m = rx.search(line)
            if m:
                out.append(f"{path}:{i}: {name} ({m.group(0)!r})")
    return out


def _tracked(root: Path) -> list[str]:
    res = subprocess.run(["git", "ls-files", "-z"], cwd=root, capture_output=True, check=True)
    return [p for p in res.stdout.decode().split("\0") if p]


def check_files(root: Path, paths) -> list[str]:
    out = []
    for rel in paths:
        if rel in SKIP:
            continue
        p = root / rel
        if not p.is_file():
            continue
        data = p.read_bytes()
        if b"\0" in data[:8192]:  # binary (checkpoints, images)
            continue
        out += check_text(rel, data.decode("utf-8", errors="replace"))
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    root = Path(__file__).resolve().parents[1]
    paths = [Path(a).resolve().relative_to(root).as_posix() for a in argv] if argv else _tracked(root)
    found = check_files(root, paths)
    for f in found:
        print(f)
    if found:
        print(f"{len(found)} line(s) describe how the repository was produced, not the software "
              f"(see .ci/check_text.py)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
