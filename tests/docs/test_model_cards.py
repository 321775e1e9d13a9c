"""Every policy file shipped in checkpoints/ comes with a model card that names its exact sha256 and has
the Hugging Face model-card sections."""

from __future__ import annotations

import hashlib
from conftest import REPO  # the repository root

CHECKPOINTS = REPO / "checkpoints"


def test_each_shipped_policy_has_a_card_with_its_sha256():
    policies = [p for p in sorted(CHECKPOINTS.glob("*.msgpack")) if not p.name.endswith(".train_state.msgpack")]
    assert policies, "no shipped checkpoint found"
    for p in policies:
        card = p.with_suffix(".md")
        assert card.is_file(), f"{p.name} has no model card {card.name}"
        digest = hashlib.sha256(p.read_bytes()).hexdigest()
        assert digest in card.read_text(), f"{card.name} does not state {p.name}'s sha256 {digest}"


# the Hugging Face model-card sections (huggingface.co/docs/hub/model-cards), as '## ' headings
SECTIONS = ("Intended use", "Training data", "Training procedure", "Evaluation", "Limitations")


def test_each_card_has_the_model_card_sections_in_order():
    for card in sorted(CHECKPOINTS.glob("*.md")):
        headings = [line[3:].strip() for line in card.read_text().splitlines() if line.startswith("## ")]
        found = [h for h in headings if h in SECTIONS]
        assert found == list(SECTIONS), f"{card.name}: sections {found}, expected {list(SECTIONS)}"
