"""Every policy file shipped in checkpoints/ comes with a model card that names its exact sha256."""

from __future__ import annotations

import hashlib
from pathlib import Path

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"


def test_each_shipped_policy_has_a_card_with_its_sha256():
    policies = [p for p in sorted(CHECKPOINTS.glob("*.msgpack")) if not p.name.endswith(".train_state.msgpack")]
    assert policies, "no shipped checkpoint found"
    for p in policies:
        card = p.with_suffix(".md")
        assert card.is_file(), f"{p.name} has no model card {card.name}"
        digest = hashlib.sha256(p.read_bytes()).hexdigest()
        assert digest in card.read_text(), f"{card.name} does not state {p.name}'s sha256 {digest}"
