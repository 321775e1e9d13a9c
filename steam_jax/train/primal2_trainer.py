"""PRIMAL2 imitation training: per-agent LSTM sequences, truncated BPTT, exact resume.

Data: the plans of ``steam_jax.train.primal2_data`` (map, starts, goals, actions). Observations are
computed here, in JAX, from a replay of the actions in ``steam_jax.env``, with the policy's own code
(``policies.primal2.policy.observe_step``): the same history, next-goal and cost-to-go handling as
at inference.

**Lanes (truncated BPTT).** ``lanes = ((N, L), ...)``: L lanes that each hold one episode with N
agents. A lane walks through its episode in chunks of ``chunk_len`` steps: one optimiser step
processes one chunk of every lane, i.e. ``sum(N * L)`` agent sequences of ``chunk_len`` steps, and
the LSTM carry of every agent is passed from one chunk to the next of the same episode (gradients are
truncated at chunk boundaries). A lane whose episode is exhausted loads the next episode with N
agents at the next step, with a zero carry (PRIMAL2: each agent's episode is one sequence from a
zero state). Steps after an episode's end inside its last chunk are masked out of the loss, and so
are agents that left the map (``replay_on_target='finish'``, the default: an agent's sequence ends
at its first arrival, as in PRIMAL2's one-shot setting and the paper protocol; the plans come from
LaCAM with agents staying on their goals, which stays valid when arrived agents vanish).
Lanes of the same N are vmapped; the groups of different N are a static loop inside one jit.

**Loss.** Mean over valid (agent, step) pairs of the cross-entropy of the softmax over PRIMAL2's 5
logits against the expert action (mapped POGEMA -> PRIMAL2 order). The official Keras loss clips
probabilities at 1e-7; here ``log_softmax`` is used unclipped (equal wherever p > 1e-7). With
``interaction_weight`` w != 1 it is the weighted mean, ``sum(v * nll) / sum(v)``, where ``v = w`` on an
*interaction step* and 1 elsewhere: a step whose expert label does not lower the agent's unit
cost-to-go (a wait, a yield or a detour off every shortest path; on an open map the expert only does
that because of other agents). The share of such steps is logged as ``inter``; the validation loss
stays the plain mean, so runs of different weights compare on it.

**Optimiser.** ``clip_by_global_norm(grad_clip)`` then Nadam (PRIMAL2's) or Adam, learning rate
``lr * min(1, (step + 1) / warmup_steps) / sqrt(1 + lr_decay * step)`` (PRIMAL2's schedule form, with
a linear warm-up).

**Data order.** Group N's episodes (all episodes with N agents in the shards listed at the start of
its epoch, in shard order) are visited in the permutation ``default_rng([data_seed, N, epoch])``.
Shards added to a growing dataset join at the group's next epoch. No other randomness is drawn, so
the data cursor is the whole random state.

**Checkpoints** (``train_state.msgpack``, atomic, every ``ckpt_every_s`` seconds and at the end):
configs, step, params, optimiser state, every group's cursor, every lane's episode and offset, and
the lanes' dynamic state (env state, position histories, LSTM carries); the static per-episode parts
(cost-to-go fields, corridor tables) are recomputed on resume by the same jitted function. A resumed
run is bit-identical to an uninterrupted one (tested). ``policy.msgpack`` is the params-only PRIMAL2
checkpoint that ``--policy primal2 --checkpoint`` loads.

**Validation.** Every ``val_every_s`` seconds: closed-loop success of the current params on
``val_episodes`` held-out PRIMAL2 mazes (world ``val_world``, densities spread over 0.3..0.8,
``val_agents`` agents, ``val_max_steps`` steps, soft collisions, ``val_on_target``), one jitted batch
rollout of the same policy ``--policy primal2`` runs; optionally the teacher-forced loss on a held-out
dataset. ``log.jsonl`` rows carry samples, wall seconds and process CPU seconds, so the learning curve
is success vs samples and vs CPU-hours (``curve.png``).

**On-policy data.** ``steam_jax.train.primal2_recovery`` adds expert episodes that start from the
policy's own failure states, as ordinary shards of a union dataset (no trainer change). A shard may
also carry ``labels`` beside ``actions``: the replay then follows ``actions`` (e.g. the policy's own
moves) and the loss uses ``labels`` (the expert's action in each visited state).

The optimiser, the step skeleton, the train-state file, the loop and the log are ``train.core``'s
(shared with MAPF-GPT); this module holds the lanes, the PRIMAL2 loss and its validation.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import lax

from steam_jax._checks import check_at_least, check_choice, check_positive
from steam_jax.train import core
from steam_jax.train import primal2_data as data_lib
# the run files, the optimiser and its schedule are the core's, re-exported with the error type as this module's API
from steam_jax.train.core import (LOG_FILE, POLICY_FILE, STATE_FILE, CheckpointMismatchError,  # noqa: F401
                                  lr_schedule, make_optimizer, np_tree)

STATE_FORMAT = "steam_jax.primal2_train_state"
STATE_VERSION = 1
#: the replay env (soft collisions, ``replay_on_target``) has no time limit within a plan
REPLAY_ENV_STEPS = 1 << 20

# Fields that may change between a run and its resumption (they do not change the trajectory).
_RESUME_FREE = ("val_every_s", "val_episodes", "val_agents", "val_world", "val_max_steps", "val_on_target",
                "val_seed", *core.CADENCE)


@dataclasses.dataclass(frozen=True)
class Primal2TrainConfig(core.RunConfig, lr=2e-4, grad_clip=10.0):
    """Hyper-parameters (static; stored in every checkpoint).

    Attributes (beyond ``core.RunConfig``'s lr, beta1, beta2, grad_clip, dtype, data_seed, param_seed,
    ckpt_every_s, log_every; grad_clip at PRIMAL2's 10, param_seed for the official initialisers):
      lanes: ``((num_agents, num_lanes), ...)``; one step trains ``sum(N * L)`` agent sequences.
      chunk_len: T, steps per chunk (truncated BPTT length).
      replay_on_target: how the stored plans are replayed: 'finish' (an agent leaves the map at its
        first arrival: it is invisible to the others and has no more samples; PRIMAL2's one-shot
        setting and the paper protocol's) or 'nothing' (agents stay on their goals, occupy them and
        keep a "stay" label, the project's benchmark setting).
      optimizer: 'nadam' (PRIMAL2's) or 'adam', on the schedule of the module docstring.
      max_steps: stop after this many optimiser steps.
      warmup_steps, lr_decay, eps and the closed-loop validation's val_* fields: at their lines.
    """

    lanes: tuple = ((8, 2), (16, 1), (32, 1), (64, 1))
    chunk_len: int = 16
    replay_on_target: str = "finish"
    optimizer: str = "nadam"
    warmup_steps: int = 20  # steps of the linear warm-up, lr * min(1, (step + 1) / warmup_steps); 0 = none
    lr_decay: float = 0.0  # the lr is divided by sqrt(1 + lr_decay * step); 0 = no decay
    eps: float = 1e-8  # the optimiser's epsilon
    max_steps: int = 100_000
    val_every_s: float = 1800.0  # seconds between closed-loop validations; <= 0 = none
    val_episodes: int = 8  # held-out PRIMAL2 mazes, their obstacle densities spread over 0.3..0.8
    val_agents: int = 32  # agents on each maze
    val_world: int = 40  # the mazes' world size (at least 6)
    val_max_steps: int = 256  # episode length
    val_on_target: str = "finish"  # arrived agents leave the map ('finish') or stay on their goals ('nothing')
    val_seed: int = 1_000_000  # maze i is generated from seed val_seed + i; PRNG seed of its task and rollout
    interaction_weight: float = 1.0  # loss weight of an interaction step (module docstring); 1 = the plain mean

    def __post_init__(self):
        super().__post_init__()
        try:
            lanes = tuple((int(n), int(k)) for n, k in self.lanes)
        except (TypeError, ValueError):
            raise ValueError(f"Primal2TrainConfig: lanes must be ((num_agents, num_lanes), ...), got {self.lanes!r}") from None
        object.__setattr__(self, "lanes", lanes)
        if not lanes or any(n < 1 or k < 1 for n, k in lanes):
            raise ValueError(f"Primal2TrainConfig: lanes need positive agent and lane counts, got {lanes}")
        if len({n for n, _ in lanes}) != len(lanes):
            raise ValueError(f"Primal2TrainConfig: each agent count may appear once in lanes, got {lanes}")
        check_at_least(self, 1, ("chunk_len", "max_steps", "val_episodes", "val_agents", "val_max_steps"))
        check_at_least(self, 0, ("warmup_steps", "lr_decay"))
        check_at_least(self, 6, ("val_world",))
        check_positive(self, ("lr", "grad_clip", "interaction_weight"))
        check_choice(self, "replay_on_target", ("finish", "nothing"))
        check_choice(self, "optimizer", ("nadam", "adam"))
        check_choice(self, "val_on_target", ("nothing", "finish"))

    @property
    def sequences_per_step(self) -> int:
        return sum(n * num_lanes for n, num_lanes in self.lanes)

    def optim(self) -> core.Optim:
        """Nadam or Adam, ``lr * min(1, (step + 1) / warmup_steps) / sqrt(1 + lr_decay * step)``."""
        return self._optim(self.optimizer, "rsqrt", self.warmup_steps, eps=self.eps, lr_decay=self.lr_decay)


# ----------------------------------------------------------------------------- lanes (device side)


@struct.dataclass
class LaneState:
    """One lane's device state (a leading lane axis L inside a group).

    Attributes:
      env: the replay's ``EnvState``.
      fields: (N, P, P) unit cost-to-go fields to the episode's goals (static per episode).
      policy: ``Primal2State`` (LSTM carry, position history, corridor tables, next-goal cache).
    """

    env: object
    fields: jax.Array
    policy: object


def _replay_config(on_target: str):
    from steam_jax.env import EnvConfig

    return EnvConfig(collision_system="soft", on_target=on_target, max_episode_steps=REPLAY_ENV_STEPS)


@functools.lru_cache(maxsize=None)
def _lane_init_fn(on_target: str):
    from steam_jax import cost2go, env, runner
    from steam_jax.policies.primal2.policy import init_state
    from steam_jax.types import Task

    cfg = _replay_config(on_target)

    def f(obstacles, starts, goals, map_shape):
        task = Task(obstacles=obstacles, starts=starts, goals=goals[:, None, :], map_shape=map_shape)
        st = env.reset(cfg, task)
        fields = cost2go.distance_fields(obstacles, goals)
        obs = runner.observation(st, fields, jnp.full((starts.shape[0],), -1, jnp.int32))
        return LaneState(env=st, fields=fields, policy=init_state(obs))

    return jax.jit(f)


def lane_init(ep: dict, on_target: str) -> LaneState:
    """A lane at the start of episode ``ep`` (an ``EpisodeSet.episode`` dict)."""
    return _lane_init_fn(on_target)(jnp.asarray(ep["obstacles"]), jnp.asarray(ep["starts"], jnp.int32),
                           jnp.asarray(ep["goals"], jnp.int32), jnp.asarray(ep["map_shape"], jnp.int32))


@jax.jit
def _set_lane(group: LaneState, index, lane: LaneState) -> LaneState:
    return jax.tree_util.tree_map(lambda a, v: a.at[index].set(v), group, lane)


def _chunk_observations(on_target: str, lane: LaneState, actions, labels):
    """Replay ``actions`` (T, N) from the lane's state, observing before each step (as the runner
    does) -> (lane after T steps, maps (T, N, 11, 11, 11), vectors (T, N, 3), active (T, N) before
    each step, interaction (T, N): the label ``labels`` (T, N) does not lower the unit cost-to-go)."""
    from steam_jax import cost2go, env, runner
    from steam_jax.policies.primal2.policy import observe_step

    cfg = _replay_config(on_target)
    n = actions.shape[1]

    def body(c, xs):
        st, ps = c
        a_t, l_t = xs
        obs = runner.observation(st, lane.fields, jnp.zeros((n,), jnp.int32))
        maps, vec, ps = observe_step(obs, ps)
        active = st.active & ~st.done
        j = cost2go.field_at(lane.fields, cost2go.next_cells(st.obstacles, st.positions))  # (N, 5)
        inter = jnp.take_along_axis(j, l_t[:, None], axis=1)[:, 0] >= j[:, 0]
        st, _ = env.step(cfg, st, a_t)
        return (st, ps), (maps, vec, active, inter)

    (st, ps), (maps, vec, active, inter) = lax.scan(body, (lane.env, lane.policy), (actions, labels))
    return lane.replace(env=st, policy=ps), maps, vec, active, inter


def _sequences(on_target, groups, actions, labels, valid):
    """Observe every group's chunk and flatten (lane, agent) into sequences.

    Returns (groups after the chunk, maps (B, T, ...), vectors (B, T, 3), labels (B, T) PRIMAL2 order,
    mask (B, T) bool: a step of the plan and the agent still on the map, carry (c, h) each (B, 512),
    interaction (B, T) bool: the label does not lower the agent's unit cost-to-go)."""
    from steam_jax.policies.primal2.policy import to_primal2_actions

    new_groups, ms, vs, ls, ks, cs, hs, its = [], [], [], [], [], [], [], []
    for g, a, lab, val in zip(groups, actions, labels, valid):
        g2, maps, vec, act, inter = jax.vmap(partial(_chunk_observations, on_target))(g, a, lab)  # (L, T, N, ...)
        l_, t_, n_ = a.shape
        new_groups.append(g2)
        ms.append(jnp.swapaxes(maps, 1, 2).reshape((l_ * n_, t_) + maps.shape[3:]))
        vs.append(jnp.swapaxes(vec, 1, 2).reshape(l_ * n_, t_, 3))
        ls.append(jnp.swapaxes(to_primal2_actions(lab), 1, 2).reshape(l_ * n_, t_))
        ks.append((val[:, None, :] & jnp.swapaxes(act, 1, 2)).reshape(l_ * n_, t_))
        its.append(jnp.swapaxes(inter, 1, 2).reshape(l_ * n_, t_))
        c, h = g.policy.carry  # the state before the chunk
        cs.append(c.reshape(l_ * n_, -1))
        hs.append(h.reshape(l_ * n_, -1))
    cat = lambda xs: jnp.concatenate(xs, axis=0)
    return new_groups, cat(ms), cat(vs), cat(ls), cat(ks), (cat(cs), cat(hs)), cat(its)


def _split_carry(groups, carry):
    out, i = [], 0
    for g in groups:
        l_, n_ = g.policy.positions.shape[:2]
        c, h = carry[0][i:i + l_ * n_], carry[1][i:i + l_ * n_]
        out.append(g.replace(policy=g.policy.replace(carry=(c.reshape(l_, n_, -1), h.reshape(l_, n_, -1)))))
        i += l_ * n_
    return out


def _nll(dtype, params, maps, vecs, labels, mask, carry):
    from steam_jax.policies.primal2.network import network_apply_sequence

    logits, _, carry = network_apply_sequence(params, maps, vecs, carry, dtype=dtype)
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    nll = -jnp.take_along_axis(logp, labels[..., None], axis=-1)[..., 0]
    correct = (jnp.argmax(logits, axis=-1) == labels) & mask
    return jnp.where(mask, nll, 0.0), correct, carry


def make_train_step(cfg: Primal2TrainConfig):
    """Jitted ``step(params, opt_state, groups, actions, labels, valid) -> (params, opt_state, groups,
    metrics)``; ``groups`` a tuple of ``LaneState`` (one per entry of ``cfg.lanes``), ``actions`` /
    ``labels`` tuples of (L, T, N) int32 POGEMA ids, ``valid`` tuples of (L, T) bool."""
    # cadence, validation, seeds and the run length do not change the compiled train step
    return _make_train_step(core.step_key(cfg, (*_RESUME_FREE, "max_steps", "data_seed", "param_seed")))


@functools.lru_cache(maxsize=8)
def _make_train_step(cfg: Primal2TrainConfig):
    opt = make_optimizer(cfg)

    def step(params, opt_state, groups, actions, labels, valid):
        groups, maps, vecs, labs, mask, carry0, inter = _sequences(cfg.replay_on_target, groups, actions, labels, valid)
        count = jnp.maximum(jnp.sum(mask), 1)
        inter = inter & mask
        if cfg.interaction_weight == 1.0:  # static: the plain mean, unchanged
            weights, total = None, count
        else:
            weights = jnp.where(inter, jnp.float32(cfg.interaction_weight), 1.0)
            total = jnp.maximum(jnp.sum(jnp.where(mask, weights, 0.0)), 1.0)

        def loss_fn(p):
            nll, correct, carry = _nll(cfg.dtype, p, maps, vecs, labs, mask, carry0)
            loss = jnp.sum(nll if weights is None else weights * nll) / total
            return loss, ({"acc": jnp.sum(correct) / count}, carry)

        params, opt_state, carry, m = core.optimizer_step(opt, loss_fn, params, opt_state)
        groups = _split_carry(groups, jax.lax.stop_gradient(carry))
        return params, opt_state, tuple(groups), {**m, "valid": jnp.sum(mask), "inter": jnp.sum(inter) / count}

    return jax.jit(step, donate_argnums=(0, 1, 2))


@functools.lru_cache(maxsize=8)
def _make_eval_step(dtype: str, on_target: str):
    def step(params, groups, actions, labels, valid):
        groups, maps, vecs, labs, mask, carry0, _ = _sequences(on_target, groups, actions, labels, valid)
        nll, correct, carry = _nll(dtype, params, maps, vecs, labs, mask, carry0)
        return tuple(_split_carry(groups, carry)), jnp.sum(nll), jnp.sum(correct), jnp.sum(mask)

    return jax.jit(step)


# ----------------------------------------------------------------------------- lanes (host side)


class _Shards:
    """Shards loaded once each, by file name."""

    def __init__(self, data_dir):
        self.data_dir = Path(data_dir)
        self._sets: dict[str, data_lib.EpisodeSet] = {}

    def get(self, name: str) -> data_lib.EpisodeSet:
        if name not in self._sets:
            self._sets[name] = data_lib.load_episodes(self.data_dir, [name])
        return self._sets[name]

    def episode(self, ref) -> dict:
        return self.get(ref[0]).episode(int(ref[1]))


class _Group:
    """The episodes with N agents and the lanes that walk through them."""

    def __init__(self, shards: _Shards, cfg: Primal2TrainConfig, n: int, num_lanes: int, cursor: dict | None):
        self.shards, self.cfg, self.n, self.num_lanes = shards, cfg, n, num_lanes
        if cursor is None:
            self._start_epoch(0)
            self.lanes = [None] * num_lanes  # {"ref": (shard, e), "t0": int, "length": int}
        else:
            self.epoch, self.index = int(cursor["epoch"]), int(cursor["index"])
            self._load(list(cursor["shards"]))
            self.lanes = [None if x is None else {"ref": (str(x["ref"][0]), int(x["ref"][1])), "t0": int(x["t0"]),
                                                  "length": int(x["length"])} for x in cursor["lanes"]]
            if len(self.lanes) != num_lanes:
                raise CheckpointMismatchError(f"checkpoint has {len(self.lanes)} lanes for N={n}, config {num_lanes}")

    def _load(self, shard_files):
        self.shard_files = list(shard_files)
        refs = []
        for name in self.shard_files:
            es = self.shards.get(name)
            refs += [(name, int(e)) for e in np.flatnonzero(es.num_agents == self.n)]
        if not refs:
            raise ValueError(f"{self.shards.data_dir}: no episode with {self.n} agents; lanes {self.cfg.lanes} need "
                             f"one (the dataset's agent counts are set by `data-primal2 --agents`)")
        self.refs = refs
        self.perm = np.random.default_rng([self.cfg.data_seed, self.n, self.epoch]).permutation(len(refs))

    def _start_epoch(self, epoch):
        self.epoch, self.index = epoch, 0
        self._load([s["file"] for s in data_lib.read_manifest(self.shards.data_dir)["shards"]])

    def next_ref(self):
        if self.index >= len(self.perm):
            self._start_epoch(self.epoch + 1)
        ref = self.refs[self.perm[self.index]]
        self.index += 1
        return ref

    def cursor(self) -> dict:
        return {"n": self.n, "epoch": self.epoch, "index": self.index, "shards": list(self.shard_files),
                "lanes": [None if x is None else {"ref": list(x["ref"]), "t0": x["t0"], "length": x["length"]}
                          for x in self.lanes]}


def _empty_group_state(num_lanes: int, ep: dict, on_target: str) -> LaneState:
    lane = lane_init(ep, on_target)
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (num_lanes,) + x.shape), lane)


class _Lanes:
    """Host bookkeeping + device state of all lane groups."""

    def __init__(self, data_dir, cfg: Primal2TrainConfig, cursor: dict | None = None, dynamic: dict | None = None):
        self.cfg = cfg
        self.shards = _Shards(data_dir)
        curs = {int(c["n"]): c for c in cursor["groups"]} if cursor else {}
        if cursor and set(curs) != {n for n, _ in cfg.lanes}:
            raise CheckpointMismatchError(f"checkpoint lane groups {sorted(curs)} differ from the config's {cfg.lanes}")
        self.groups = [_Group(self.shards, cfg, n, num_lanes, curs.get(n)) for n, num_lanes in cfg.lanes]
        self.pad = None
        self.states = []
        for g in self.groups:
            first = self.shards.episode(g.refs[g.perm[0]])
            if self.pad is None:
                self.pad = first["obstacles"].shape
            st = _empty_group_state(g.num_lanes, first, cfg.replay_on_target)
            for i, lane in enumerate(g.lanes):  # resumed lanes: rebuild the static parts
                if lane is not None:
                    st = _set_lane(st, i, lane_init(self.shards.episode(lane["ref"]), cfg.replay_on_target))
            self.states.append(st)
        if dynamic is not None:
            self._restore_dynamic(dynamic)

    # dynamic lane state (what a checkpoint must hold besides the cursor): env state, LSTM carry,
    # history, next-goal cache; the corridor tables and fields are static per episode
    @staticmethod
    def _dynamic_part(s: LaneState):
        return (s.env, s.policy.replace(tables=None))

    def dynamic(self) -> dict:
        return {str(i): [np.asarray(x) for x in jax.tree_util.tree_leaves(self._dynamic_part(s))]
                for i, s in enumerate(self.states)}

    def _restore_dynamic(self, d: dict):
        out = []
        for i, s in enumerate(self.states):
            template, treedef = jax.tree_util.tree_flatten(self._dynamic_part(s))
            got = d.get(str(i))
            if got is None or len(got) != len(template):
                raise CheckpointMismatchError(f"lane state of group {i} does not match the lanes")
            leaves = []
            for t, x in zip(template, got):
                x = np.asarray(x)
                if x.shape != t.shape or x.dtype != t.dtype:
                    raise CheckpointMismatchError(f"lane state of group {i}: {x.shape} {x.dtype} vs {t.shape} {t.dtype}")
                leaves.append(jnp.asarray(x))
            env_state, pol = jax.tree_util.tree_unflatten(treedef, leaves)
            out.append(s.replace(env=env_state, policy=pol.replace(tables=s.policy.tables)))
        self.states = out

    def cursor(self) -> dict:
        return {"groups": [g.cursor() for g in self.groups]}

    def next_batch(self):
        """Refill exhausted lanes, then the chunk inputs: tuples of actions / labels (L, T, N) int32
        and valid (L, T) bool, one entry per group."""
        t_len = self.cfg.chunk_len
        acts, labs, vals = [], [], []
        for gi, g in enumerate(self.groups):
            a = np.zeros((g.num_lanes, t_len, g.n), np.int32)
            lb = np.zeros_like(a)
            v = np.zeros((g.num_lanes, t_len), bool)
            for li in range(g.num_lanes):
                lane = g.lanes[li]
                if lane is None or lane["t0"] >= lane["length"]:
                    ref = g.next_ref()
                    ep = self.shards.episode(ref)
                    g.lanes[li] = lane = {"ref": ref, "t0": 0, "length": int(ep["actions"].shape[0])}
                    self.states[gi] = _set_lane(self.states[gi], li, lane_init(ep, self.cfg.replay_on_target))
                ep = self.shards.episode(lane["ref"])
                t0, t1 = lane["t0"], min(lane["t0"] + t_len, lane["length"])
                a[li, : t1 - t0] = ep["actions"][t0:t1]
                lb[li, : t1 - t0] = ep["labels"][t0:t1]
                v[li, : t1 - t0] = True
            acts.append(a)
            labs.append(lb)
            vals.append(v)
        return tuple(acts), tuple(labs), tuple(vals)

    def advance(self):
        for g in self.groups:
            for lane in g.lanes:
                lane["t0"] += self.cfg.chunk_len

    def next(self) -> tuple:
        """The train step's inputs: ``(groups, actions, labels, valid)`` (see :func:`make_train_step`)."""
        acts, labs, vals = self.next_batch()
        return tuple(self.states), *(tuple(map(jnp.asarray, x)) for x in (acts, labs, vals))

    def update(self, outputs, metrics) -> int:
        """The groups after the step; the step's valid (agent, step) pairs are its samples."""
        self.states = list(outputs[0])
        self.advance()
        return int(metrics.pop("valid"))

    def log_fields(self) -> dict:
        return {}


# ----------------------------------------------------------------------------- validation


def validation_tasks(cfg: Primal2TrainConfig):
    """The closed-loop validation episodes: ``val_episodes`` PRIMAL2 mazes (world ``val_world``, one
    component, obstacle ring kept, densities evenly over 0.3..0.8, PRIMAL2's wall range), seeds
    ``val_seed + i``, ``val_agents`` agents each -> a batched ``Task``."""
    from steam_jax import maps, tasks

    ts = []
    for i, d in enumerate(np.linspace(0.3, 0.8, cfg.val_episodes)):
        spec = maps.parse_map(maps.primal2_maze_map(cfg.val_seed + i, env_size=cfg.val_world, obstacle_density=float(d)))
        ts.append(tasks.sample_task(jax.random.fold_in(jax.random.PRNGKey(cfg.val_seed), i), spec, cfg.val_agents))
    return tasks.batch_tasks(ts)


class _ClosedLoop:
    def __init__(self, cfg: Primal2TrainConfig, params):
        from steam_jax import runner
        from steam_jax.env import EnvConfig
        from steam_jax.policies.primal2.policy import make_primal2_policy

        self.tasks = validation_tasks(cfg)
        self.env_config = EnvConfig(collision_system="soft", on_target=cfg.val_on_target,
                                    max_episode_steps=cfg.val_max_steps)
        self.policy = make_primal2_policy(params, dtype=cfg.dtype)
        self.fn = runner.make_batch_rollout_fn(self.env_config, self.policy)
        self.keys = jax.random.split(jax.random.PRNGKey(cfg.val_seed), cfg.val_episodes)

    def __call__(self, params) -> dict:
        t0 = time.time()
        out = self.fn(params, self.tasks, self.keys)
        m = jax.tree_util.tree_map(np.asarray, out.metrics)
        r = {f"val_{k}": float(np.mean(m[k])) for k in ("CSR", "ISR", "ep_length") if k in m}
        for k in ("SoC", "makespan"):
            if k in m:
                r[f"val_{k}"] = float(np.mean(m[k]))
        r["val_s"] = round(time.time() - t0, 1)
        return r


def teacher_forced_loss(cfg: Primal2TrainConfig, params, episodes: data_lib.EpisodeSet, max_episodes: int = 8) -> dict:
    """Mean cross-entropy and accuracy of ``params`` on whole held-out episodes (zero carry at each
    episode start, chunks of ``chunk_len`` with the carry passed on; the expert's moves drive the replay)."""
    step = _make_eval_step(cfg.dtype, cfg.replay_on_target)
    t_len = cfg.chunk_len
    tot = cor = cnt = 0.0
    for e in range(min(len(episodes), max_episodes)):
        ep = episodes.episode(e)
        lane = jax.tree_util.tree_map(lambda x: x[None], lane_init(ep, cfg.replay_on_target))
        length = ep["actions"].shape[0]
        for t0 in range(0, length, t_len):
            t1 = min(t0 + t_len, length)
            a = np.zeros((1, t_len, ep["actions"].shape[1]), np.int32)
            lb = np.zeros_like(a)
            a[0, : t1 - t0] = ep["actions"][t0:t1]
            lb[0, : t1 - t0] = ep["labels"][t0:t1]
            v = (np.arange(t_len) < t1 - t0)[None]
            (lane,), s_nll, s_cor, s_cnt = step(params, (lane,), (jnp.asarray(a),), (jnp.asarray(lb),), (jnp.asarray(v),))
            tot, cor, cnt = tot + float(s_nll), cor + float(s_cor), cnt + float(s_cnt)
    if cnt == 0:
        raise ValueError("teacher_forced_loss: no validation samples")
    return {"val_loss": tot / cnt, "val_acc": cor / cnt, "val_samples": int(cnt)}


# ----------------------------------------------------------------------------- checkpoints


def save_train_state(path, cfg: Primal2TrainConfig, params, opt_state, *, step: int, lanes: _Lanes,
                     extra: dict | None = None):
    return core.save_state(RECIPE, path, cfg, params, opt_state, step=step, cursor=json.dumps(lanes.cursor()),
                           extra=extra, lanes=lanes.dynamic())


def load_train_state(path, cfg: Primal2TrainConfig | None = None, allow_changes=()):
    """-> ``(cfg, params, opt_state, step, cursor, lanes_dynamic, extra)``; CheckpointMismatchError
    naming the differing fields when ``cfg`` differs in a trajectory-relevant field (cadence and
    validation fields may differ; ``allow_changes`` lists more, e.g. ``max_steps`` or ``lr``)."""
    stored, params, opt_state, step, payload, extra = core.load_state(RECIPE, path, cfg, allow_changes)
    return stored, params, opt_state, step, json.loads(payload["cursor"]), payload["lanes"], extra


def export_policy_checkpoint(path, params, metadata: dict | None = None):
    """Params only, in the project's PRIMAL2 checkpoint format (what ``--checkpoint`` loads)."""
    from steam_jax.policies.primal2.checkpoint import save_checkpoint

    return save_checkpoint(path, np_tree(params), metadata or {})


def _check_params(cfg, params):
    from steam_jax.policies.primal2.network import check_params

    check_params(params)


RECIPE = core.Recipe(
    config=Primal2TrainConfig, state_format=STATE_FORMAT, state_version=STATE_VERSION, state_kind="PRIMAL2 training",
    state_keys=("lanes",), resume_free=_RESUME_FREE, fixed=("lanes", "chunk_len", "optimizer"),
    check_params=_check_params, export=lambda path, cfg, params, meta: export_policy_checkpoint(path, params, meta),
    final_validation=False, plot_file="curve.png",
    plot_labels={"samples": "agent-steps seen", "loss": "cross-entropy", "acc": "expert-action accuracy",
                 "val": "held-out"})


# ----------------------------------------------------------------------------- loop


def train(cfg: Primal2TrainConfig, data_dir, out_dir, *, val_dir=None, resume: bool = False, resume_from=None,
          init_from=None, allow_changes=(), stop_step: int | None = None, time_budget_s: float | None = None,
          progress: bool = True, plot: bool = True) -> dict:
    """Train (or resume) PRIMAL2 by imitation of the expert plans in ``data_dir`` (the loop: ``core.fit``).

    Args:
      cfg: hyper-parameters; on resume they must match the checkpoint (except cadence / validation).
      data_dir: a ``data-primal2`` dataset (new shards join each lane group at its next epoch).
      out_dir: run directory: ``train_state.msgpack``, ``policy.msgpack``, ``log.jsonl``, ``curve.png``.
      val_dir: optional held-out dataset for the teacher-forced validation loss.
      resume: continue from ``out_dir/train_state.msgpack``; resume_from: from this train state.
      init_from: a PRIMAL2 ``policy.msgpack`` to start a *new* run from (warm start: its params, a
        fresh optimiser, step 0, this ``cfg``, so lanes and schedule may differ from the run that
        made it). Not with ``resume`` / ``resume_from``.
      allow_changes: config fields that may differ on resume (e.g. ``max_steps``, ``lr``).
      stop_step: stop after this step (default ``max_steps``); time_budget_s: stop after this much wall
        time in this call (a checkpoint is written either way).
    Returns:
      summary dict (step, samples, wall and CPU seconds, last metrics).
    """
    from steam_jax.policies.primal2.network import init_params

    if init_from is not None and (resume or resume_from is not None):
        raise ValueError("init_from starts a new run; it cannot be combined with resume / resume_from")
    src = core.resume_source(RECIPE, out_dir, resume=resume, resume_from=resume_from)
    data_lib.read_manifest(data_dir)  # clear error before any compute
    if init_from is not None:
        from steam_jax.policies.primal2.checkpoint import load_checkpoint

        init_params_ = jax.tree_util.tree_map(jnp.asarray, load_checkpoint(init_from))  # names a bad file
    if src is not None:
        cfg, params, opt_state, step, cursor, dynamic, extra = load_train_state(src, cfg, allow_changes)
        lanes = _Lanes(data_dir, cfg, cursor, dynamic)
    else:
        lanes = _Lanes(data_dir, cfg)
        params = init_params(jax.random.PRNGKey(cfg.param_seed)) if init_from is None else init_params_
        opt_state = make_optimizer(cfg).init(params)
        step, extra = 0, ({} if init_from is None else {"init_from": str(init_from)})
    val_eps = data_lib.load_episodes(val_dir) if val_dir is not None else None
    closed = _ClosedLoop(cfg, params) if cfg.val_every_s > 0 else None

    def validate(params):
        r = {}
        if closed is not None:
            r.update(closed(params))
        if val_eps is not None:
            r.update(teacher_forced_loss(cfg, params, val_eps))
        return r

    def save(path, cfg, params, opt_state, step, extra):
        save_train_state(path, cfg, params, opt_state, step=step, lanes=lanes, extra=extra)

    return core.fit(RECIPE, cfg, out_dir, params=params, opt_state=opt_state, step=step, extra=extra, stream=lanes,
                    step_fn=make_train_step(cfg), save=save, max_steps=cfg.max_steps, stop_step=stop_step,
                    validate=validate, val_due=lambda step, secs: cfg.val_every_s > 0 and secs > cfg.val_every_s,
                    info={"data_dir": str(data_dir), "val_dir": None if val_dir is None else str(val_dir)},
                    time_budget_s=time_budget_s, progress=progress, plot=plot)
