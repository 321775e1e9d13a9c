"""experiments/studies/expert_label_agreement.py: the agreement measure and the expert's first moves."""

from __future__ import annotations

import types

import numpy as np
import pytest
from conftest import load_experiment


@pytest.fixture(scope="module")
def mod():
    return load_experiment("studies/expert_label_agreement.py", "expert_label_agreement")


def test_agreement_by_hand(mod):
    # 3 seeds, 3 agents: agent 0 always moves right; agent 1 right, right, down (1 of 3 pairs agree);
    # agent 2 waits under every seed but is masked out
    moves = np.array([[[0, 1], [0, 1], [0, 0]],
                      [[0, 1], [0, 1], [0, 0]],
                      [[0, 1], [1, 0], [0, 0]]])
    assert mod.agreement(moves, np.array([True, True, False])) == pytest.approx((1 + 1 / 3) / 2)
    assert mod.agreement(moves, np.array([False, True, False])) == pytest.approx(1 / 3)
    assert np.isnan(mod.agreement(moves, np.zeros(3, bool)))


def test_first_moves_follow_the_experts_plans(mod):
    # one agent in an open 3x3 map, two cells from its goal straight ahead: every seed's plan starts
    # with the same step right; an agent already on its goal waits
    grid = np.zeros((3, 3), bool)
    cfg = types.SimpleNamespace(time_limit=5.0, pad_to=3, label_refine_iters=0)  # DDGConfig's fields
    solve = mod.ddg_first_move(grid, np.array([[1, 0], [2, 2]]), np.array([[1, 2], [2, 2]]), cfg)
    moves, status = mod.first_moves(solve, [0, 1, 2])
    assert status == "solved" and moves.shape == (3, 2, 2)
    np.testing.assert_array_equal(moves[:, 0], [[0, 1]] * 3)
    np.testing.assert_array_equal(moves[:, 1], [[0, 0]] * 3)


def test_primal2_first_moves_and_their_row(mod):
    # PRIMAL2's expert (LaCAM + LNS, as its data): the same open 3x3 scene, its first actions as
    # moves (right, wait). The row counts the agent off its goal only: agreement 1, no waits.
    from steam_jax.train.primal2_data import Primal2DataConfig

    starts, goals = np.array([[1, 0], [2, 2]]), np.array([[1, 2], [2, 2]])
    solve = mod.primal2_first_move(Primal2DataConfig(refine_iters=2), np.zeros((3, 3), bool), starts, goals)
    moves, status = mod.first_moves(solve, [0, 1])
    assert status == "solved" and moves.shape == (2, 2, 2)
    np.testing.assert_array_equal(moves, [[[0, 1], [0, 0]]] * 2)
    row = mod._row_stats({}, moves, starts, goals)
    assert row == {"off_goal": 1, "agree": 1.0, "wait_share": 0.0}
