"""experiments/RESULTS.md and the pages under experiments/: every relative link resolves, every
script the summary pages name exists, and the headline page is about the checkpoints the package
actually uses by default."""

from __future__ import annotations

import re
from pathlib import Path
from conftest import REPO  # the repository root

EXPERIMENTS = REPO / "experiments"
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
SCRIPT = re.compile(r"\bexperiments/[\w/.-]+\.(?:py|sh)\b")


def test_every_relative_link_under_experiments_resolves():
    broken = []
    for md in sorted(EXPERIMENTS.rglob("*.md")):
        for target in LINK.findall(md.read_text()):
            if not target.startswith(("http://", "https://", "mailto:")) and not (md.parent / target).exists():
                broken.append(f"{md.relative_to(REPO)} -> {target}")
    assert not broken, "broken links:\n" + "\n".join(broken)


def test_scripts_named_by_the_summary_pages_exist():
    missing = [f"{page}: {path}" for page in ("RESULTS.md", "README.md")
               for path in SCRIPT.findall((EXPERIMENTS / page).read_text()) if not (REPO / path).is_file()]
    assert not missing, missing


def test_results_page_is_about_the_default_checkpoints():
    from steam_jax.policies.mapf_gpt.checkpoint import DEFAULT_NAMES
    from steam_jax.policies.primal2 import policy as primal2_policy

    text = (EXPERIMENTS / "RESULTS.md").read_text()
    shipped = [n for n in DEFAULT_NAMES if (REPO / "checkpoints" / n).is_file()]
    assert shipped, "no default MAPF-GPT checkpoint in checkpoints/"
    assert Path(shipped[0]).stem in text  # the first shipped default is the one the page reports
    assert Path(primal2_policy.default_checkpoint()).stem in text
    assert len(text.splitlines()) < 200, "RESULTS.md is the one short page; details belong on the linked pages"
