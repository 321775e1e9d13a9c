"""docs/cli.md documents exactly the ``steam-jax`` parser: every subcommand, every flag, every default.

The page is split at its ``## `` headings; a heading applies to the subcommands it names in backticks
(```steam-jax eval``` or ```eval```), and its tables' rows (first cell a backticked flag or positional
name, second cell the default) are that subcommand's documented arguments.
"""

from __future__ import annotations

import argparse
import re

import pytest

from steam_jax.cli import build_parser
from conftest import REPO  # the repository root

DOC = REPO / "docs" / "cli.md"


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def _arguments(sub: argparse.ArgumentParser) -> list[argparse.Action]:
    """The documented arguments: everything but --help and the hidden (SUPPRESS) test knobs."""
    return [a for a in sub._actions if not isinstance(a, argparse._HelpAction) and a.help != argparse.SUPPRESS]


def _documented(text: str) -> tuple[dict[str, dict[str, str]], set[str], list[str]]:
    """-> ({subcommand: {flag or positional: default cell}}, subcommands with their own section, problems)."""
    docs: dict[str, dict[str, str]] = {}
    own: set[str] = set()
    problems = []
    for block in re.split(r"^## ", text, flags=re.M)[1:]:
        heading, _, body = block.partition("\n")
        names = [n.removeprefix("steam-jax ") for n in re.findall(r"`([^`]+)`", heading)]
        own.update(n.removeprefix("steam-jax ") for n in re.findall(r"`(steam-jax [^`]+)`", heading))
        for line in body.splitlines():
            if not line.startswith("| `"):
                continue
            cells = [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]
            name = re.match(r"`([^` ]+)", cells[0]).group(1)
            for sub in names:
                if name in docs.setdefault(sub, {}):
                    problems.append(f"{sub}: {name} documented twice")
                docs[sub][name] = cells[1]
    return docs, own, problems


def mismatches(text: str, parser: argparse.ArgumentParser) -> list[str]:
    docs, own, problems = _documented(text)
    subs = _subparsers(parser)
    problems += [f"subcommand {s} has no '## `steam-jax {s}`' section" for s in subs if s not in own]
    problems += [f"section for a subcommand that does not exist: {s}" for s in sorted(own - set(subs))]
    problems += [f"flags documented for a subcommand that does not exist: {s}" for s in sorted(set(docs) - set(subs))]
    for name, sub in subs.items():
        doc = docs.get(name, {})
        seen = set()
        for a in _arguments(sub):
            names = [o for o in a.option_strings if o.startswith("--")] or [a.dest]
            hit = [n for n in names if n in doc]
            if not hit:
                problems.append(f"{name}: {names[0]} is not documented")
                continue
            seen.update(hit)
            cell = doc[hit[0]]
            if a.required:
                want = "required"
            elif isinstance(a.default, (int, float, str)) and not isinstance(a.default, bool):
                want = str(a.default)
            else:
                continue  # None / flags / lists: the page says what the default means
            if cell != want:
                problems.append(f"{name}: {hit[0]} documented with default {cell!r}, the parser has {want!r}")
        problems += [f"{name}: {f} is documented but does not exist" for f in sorted(set(doc) - seen)]
    return problems


def test_cli_doc_matches_the_parser():
    assert mismatches(DOC.read_text(), build_parser()) == []


def test_the_check_sees_a_missing_an_unknown_and_a_wrong_default():
    text = DOC.read_text()
    assert "| `--steam-alpha X` | 0.3 |" in text and "| `--rounds N` | required |" in text
    broken = text.replace("| `--steam-alpha X` | 0.3 |", "| `--steam-alfa X` | 0.3 |")
    broken = broken.replace("| `--rounds N` | required |", "| `--rounds N` | 10 |")
    broken = broken.replace("## `steam-jax export`", "## `steam-jax exports`")
    got = mismatches(broken, build_parser())
    for sub in ("eval", "sweep", "render"):
        assert f"{sub}: --steam-alpha is not documented" in got
        assert f"{sub}: --steam-alfa is documented but does not exist" in got
    assert "finetune: --rounds documented with default '10', the parser has 'required'" in got
    assert "subcommand export has no '## `steam-jax export`' section" in got
    assert "section for a subcommand that does not exist: exports" in got


def test_every_eval_flag_has_help_and_shows_its_default():
    (ev,) = [s for n, s in _subparsers(build_parser()).items() if n == "eval"]
    for a in _arguments(ev):
        assert a.help, a.option_strings
        if a.default not in (None, False) and not a.required:
            assert "default" in a.help, (a.option_strings, a.help)


@pytest.mark.parametrize("words", ["main job", "the lead", "session"])  # check-text: allow (the words it checks for)
def test_subcommand_help_speaks_about_the_software(words):
    p = build_parser()
    (sub,) = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
    for choice in sub._choices_actions:
        assert words not in choice.help, (choice.dest, choice.help)
    assert words not in p.format_help()
