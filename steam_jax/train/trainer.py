"""MAPF-GPT imitation training with optax (the official recipe, CPU/GPU agnostic).

* Loss: cross-entropy of the logits at the last position over the **full 67-token vocabulary**
  (no 5-action mask, as the official ``F.cross_entropy``); accuracy = argmax of the 5 action logits.
* Optimiser: ``clip_by_global_norm(grad_clip)`` then AdamW (betas 0.9/0.95, weight decay only on
  params of rank >= 2, i.e. embeddings and Linear kernels, not LayerNorm scales).
* LR: linear warmup from 0 over ``warmup_iters``, cosine decay to ``lr * min_lr_ratio`` (lr/10) at
  ``max_iters``.
* One jitted step: ``lax.scan`` over ``batch_size // micro_batch`` micro-batches sums the gradients
  (bounded memory: attention is materialised for one micro-batch only), then one optimiser update.
* Optional bf16 matmuls (params, LayerNorm, softmax and the residual stream stay float32).
* Data order: epoch ``e`` is a permutation (``numpy default_rng([data_seed, e])``) of the shards
  listed when the epoch starts (new shards of a growing dataset join at the next epoch); the cursor
  ``(epoch, index, epoch_shards)`` is checkpointed, so a resumed run sees exactly the same batches.
* Checkpoints (``train_state.msgpack``, atomic): params, optimiser state, step, cursor, data seed,
  configs. Resuming checks that the stored configs match the requested ones and says what differs.
* Log: ``log.jsonl`` (one JSON object per step, plus ``"kind": "val"`` rows); ``loss.png``.

The optimiser, the step skeleton, the train-state file, the loop and the log are ``train.core``'s
(shared with PRIMAL2 and DDG); this module holds the MAPF-GPT loss, its data stream and its config.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from steam_jax._checks import check_at_least
from steam_jax.policies.mapf_gpt.model import GPTConfig, check_params, init_params, make_module
from steam_jax.train import core
from steam_jax.train import data as data_lib
# the run files, the optimiser and its schedule are the core's, re-exported with the error type as this module's API
from steam_jax.train.core import POLICY_FILE, STATE_FILE, CheckpointMismatchError, lr_schedule, make_optimizer, np_tree  # noqa: F401

STATE_FORMAT = "steam_jax.mapf_gpt_train_state"
STATE_VERSION = 1

# Fields that may change between a run and its resumption (they do not change the trajectory).
_RESUME_FREE = ("eval_every", "eval_samples", "eval_batch", *core.CADENCE)


@dataclasses.dataclass(frozen=True)
class TrainConfig(core.RunConfig, lr=6e-4, beta2=0.95, dtype="bfloat16"):
    """Training hyper-parameters (static; stored in every checkpoint).

    Attributes (beyond ``core.RunConfig``'s lr, beta1, beta2, grad_clip, dtype, data_seed, param_seed,
    ckpt_every_s, log_every, here at the MAPF-GPT recipe's values: AdamW betas 0.9/0.95, bf16 matmuls):
      n_layer, n_head, n_embd: model size (``GPTConfig``).
      batch_size: samples per optimiser step (effective batch); a multiple of ``micro_batch``.
      micro_batch: samples per forward/backward pass inside the accumulation scan.
      lr, min_lr_ratio, warmup_iters, max_iters: schedule (peak, end = lr * ratio at max_iters).
      weight_decay: AdamW's (params of rank >= 2).
      eval_every: steps between validation passes; eval_samples / eval_batch: validation size / chunk.
    """

    n_layer: int = 3
    n_head: int = 4
    n_embd: int = 128
    batch_size: int = 256
    micro_batch: int = 32
    min_lr_ratio: float = 0.1
    warmup_iters: int = 50
    max_iters: int = 2000
    weight_decay: float = 0.1
    eval_every: int = 50
    eval_samples: int = 2048
    eval_batch: int = 128

    def __post_init__(self):
        super().__post_init__()
        check_at_least(self, 1, ("batch_size", "micro_batch", "max_iters"))
        check_at_least(self, 0, ("warmup_iters",))
        if self.batch_size % self.micro_batch:
            raise ValueError(f"TrainConfig: batch_size={self.batch_size} must be a multiple of "
                             f"micro_batch={self.micro_batch}")
        if self.warmup_iters >= self.max_iters:
            raise ValueError("TrainConfig: need warmup_iters < max_iters")
        self.model_config()  # validates the sizes

    def model_config(self) -> GPTConfig:
        return GPTConfig(n_layer=self.n_layer, n_head=self.n_head, n_embd=self.n_embd)

    @property
    def accum_steps(self) -> int:
        return self.batch_size // self.micro_batch

    def optim(self) -> core.Optim:
        """AdamW (decay on rank >= 2 params), warmup 0 -> lr, cosine to lr * min_lr_ratio at max_iters."""
        return self._optim("adamw", "cosine", self.warmup_iters, weight_decay=self.weight_decay,
                           decay_steps=self.max_iters, end_ratio=self.min_lr_ratio)


def _loss_and_acc(module, params, tokens, labels):
    logits = module.apply({"params": params}, tokens.astype(jnp.int32))  # (B, 67) at the last position
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    nll = -jnp.take_along_axis(logp, labels.astype(jnp.int32)[:, None], axis=-1)[:, 0]
    acc = jnp.argmax(logits[:, :5], axis=-1) == labels
    return nll, acc


def make_train_step(cfg: TrainConfig):
    """The jitted ``step(params, opt_state, tokens (A, mb, 256) int8, labels (A, mb) int8)
    -> (params, opt_state, metrics)`` with A = accum_steps micro-batches (cached per configuration:
    cadence fields do not change it)."""
    return _make_train_step(core.step_key(cfg, _RESUME_FREE))


@functools.lru_cache(maxsize=8)
def _make_train_step(cfg: TrainConfig):
    module = make_module(cfg.model_config(), dtype=cfg.dtype)
    opt = make_optimizer(cfg)

    def micro_loss(params, tok, lab):
        nll, acc = _loss_and_acc(module, params, tok, lab)
        return nll.mean(), ({"acc": acc.mean()}, None)

    def step(params, opt_state, tokens, labels):
        params, opt_state, _, m = core.optimizer_step(opt, micro_loss, params, opt_state, tokens, labels,
                                                      micro_batches=True)
        return params, opt_state, m

    return jax.jit(step, donate_argnums=(0, 1))


@functools.lru_cache(maxsize=8)
def _per_sample_fn(config: GPTConfig, dtype: str):
    module = make_module(config, dtype=dtype)
    return jax.jit(lambda params, tokens, labels: _loss_and_acc(module, params, tokens, labels))


def per_sample_loss(config: GPTConfig, params, tokens, labels, *, dtype: str = "float32", batch: int = 128):
    """Per-sample cross-entropy (67-way) and argmax-correctness -> ``(nll (M,) float64, correct (M,) bool)``.

    For a *policy* checkpoint (no TrainConfig needed), so scripts can pair two checkpoints sample by
    sample on one validation set; :func:`evaluate_loss` is the mean of the same quantities.
    """
    n = len(labels)
    if n == 0:
        raise ValueError("per_sample_loss: empty validation set")
    if len(tokens) != n:
        raise ValueError(f"per_sample_loss: {len(tokens)} token rows for {n} labels")
    fn = _per_sample_fn(config, str(dtype))
    nll, ok = [], []
    for i in range(0, n, batch):  # the last, smaller chunk compiles once more
        a, b = fn(params, jnp.asarray(tokens[i:i + batch]), jnp.asarray(labels[i:i + batch]))
        nll.append(np.asarray(a, np.float64))
        ok.append(np.asarray(b))
    return np.concatenate(nll), np.concatenate(ok)


def evaluate_loss(cfg: TrainConfig, params, tokens, labels) -> dict:
    """Mean validation cross-entropy (67-way) and action accuracy over all samples (chunks of eval_batch)."""
    if len(labels) == 0:
        raise ValueError("evaluate_loss: empty validation set")
    nll, ok = per_sample_loss(cfg.model_config(), params, tokens, labels, dtype=cfg.dtype, batch=cfg.eval_batch)
    return {"val_loss": float(nll.mean()), "val_acc": float(ok.mean()), "val_samples": len(labels)}


# ----------------------------------------------------------------------------- checkpoints


def save_train_state(path, cfg: TrainConfig, params, opt_state, *, step: int, cursor: dict, extra: dict | None = None):
    """Write the full training state atomically (msgpack): configs, step, params, optimiser state,
    data cursor ``{epoch, index, shards}`` and bookkeeping ``extra`` (samples seen, wall time, ...)."""
    cursor = {"epoch": int(cursor["epoch"]), "index": int(cursor["index"]), "shards": list(cursor["shards"])}
    return core.save_state(RECIPE, path, cfg, params, opt_state, step=step, cursor=cursor, extra=extra,
                           model_config=cfg.model_config().to_dict())


def load_train_state(path, cfg: TrainConfig | None = None, allow_changes=()):
    """Read a training checkpoint -> ``(cfg, params, opt_state, step, cursor, extra)``.

    ``cfg`` (optional): the requested config; any difference in a trajectory-relevant field raises
    :class:`CheckpointMismatchError` listing the fields. Corrupt or foreign files raise it too.
    ``allow_changes``: fields that may differ and are taken from ``cfg`` (e.g. ``("max_iters",)`` to
    extend the schedule; the continuation is then no longer the original run's trajectory). Model
    sizes and ``batch_size``/``micro_batch`` can never change.
    """
    stored, params, opt_state, step, payload, extra = core.load_state(RECIPE, path, cfg, allow_changes)
    cur = payload["cursor"]
    cursor = {"epoch": int(cur["epoch"]), "index": int(cur["index"]), "shards": [str(s) for s in cur["shards"]]}
    return stored, params, opt_state, step, cursor, extra


def export_policy_checkpoint(path, cfg: TrainConfig, params, metadata: dict | None = None):
    """Params only, in the project's MAPF-GPT checkpoint format (what ``--checkpoint`` loads)."""
    from steam_jax.policies.mapf_gpt.checkpoint import save_checkpoint

    return save_checkpoint(path, cfg.model_config(), np_tree(params), metadata or {})


RECIPE = core.Recipe(
    config=TrainConfig, state_format=STATE_FORMAT, state_version=STATE_VERSION, state_kind="training", state_keys=(),
    resume_free=_RESUME_FREE,
    fixed=("n_layer", "n_head", "n_embd", "batch_size", "micro_batch"),
    check_params=lambda cfg, params: check_params(cfg.model_config(), params), export=export_policy_checkpoint,
    final_validation=True, plot_file="loss.png",
    plot_labels={"loss": "cross-entropy (67-way)", "acc": "action accuracy", "val": "validation"})


# ----------------------------------------------------------------------------- data stream


class _Stream:
    """Deterministic batches from a (possibly growing) shard directory, resumable from a cursor."""

    def __init__(self, data_dir, cfg: TrainConfig, cursor: dict | None):
        self.data_dir = Path(data_dir)
        self.cfg = cfg
        if cursor is None:
            self._start_epoch(0)
        else:
            self.epoch, self.index = cursor["epoch"], cursor["index"]
            self._load(cursor["shards"])

    def _load(self, shards):
        self.tokens, self.labels, self.shards = data_lib.load_dataset(self.data_dir, shards)
        if len(self.labels) < self.cfg.batch_size:
            raise ValueError(f"{self.data_dir}: {len(self.labels)} samples, fewer than one batch ({self.cfg.batch_size})")
        self.perm = np.random.default_rng([self.cfg.data_seed, self.epoch]).permutation(len(self.labels))

    def _start_epoch(self, epoch):
        self.epoch, self.index = epoch, 0
        self._load(None)  # every shard in the manifest now

    def cursor(self) -> dict:
        return {"epoch": self.epoch, "index": self.index, "shards": list(self.shards)}

    def next(self):
        """The next batch: ``(tokens (A, mb, 256), labels (A, mb))``."""
        b = self.cfg.batch_size
        if self.index + b > len(self.perm):
            self._start_epoch(self.epoch + 1)
        idx = self.perm[self.index:self.index + b]
        self.index += b
        a, mb = self.cfg.accum_steps, self.cfg.micro_batch
        return jnp.asarray(self.tokens[idx].reshape(a, mb, -1)), jnp.asarray(self.labels[idx].reshape(a, mb))

    def update(self, outputs, metrics) -> int:
        return self.cfg.batch_size

    def log_fields(self) -> dict:
        return {"epoch": self.epoch}


# ----------------------------------------------------------------------------- loop


def train(cfg: TrainConfig, data_dir, out_dir, *, val_dir=None, resume: bool = False, resume_from=None,
          allow_changes=(), stop_step: int | None = None, time_budget_s: float | None = None,
          progress: bool = True, plot: bool = True) -> dict:
    """Train (or resume) a MAPF-GPT policy by imitation (the loop: ``core.fit``).

    Args:
      cfg: hyper-parameters; on resume they must match the checkpoint (except logging/eval cadence).
      data_dir: training shards (``steam-jax data``); new shards are picked up at epoch boundaries.
      out_dir: run directory: ``train_state.msgpack`` (resume), ``policy.msgpack`` (params only, the
        policy checkpoint), ``log.jsonl``, ``loss.png``.
      val_dir: held-out shards for validation loss / accuracy (first ``eval_samples`` samples), every
        ``eval_every`` steps, at step 0 and at the end.
      resume: continue from ``out_dir/train_state.msgpack`` (error if absent or mismatched).
      resume_from: continue from this training checkpoint instead (e.g. the shipped one in
        checkpoints/); later checkpoints go to ``out_dir``. Implies ``resume``.
      allow_changes: config fields that may differ from the checkpoint (see ``load_train_state``).
      stop_step: stop after this step (default ``max_iters``); the schedule still uses max_iters.
      time_budget_s: stop (and checkpoint) after this much wall time in this call.
    Returns:
      summary dict (step, samples, wall and CPU seconds, last losses).
    """
    src = core.resume_source(RECIPE, out_dir, resume=resume, resume_from=resume_from)
    if src is not None:
        cfg, params, opt_state, step, cursor, extra = load_train_state(src, cfg, allow_changes)
    else:
        params = init_params(cfg.model_config(), jax.random.PRNGKey(cfg.param_seed))
        opt_state = make_optimizer(cfg).init(params)
        step, cursor, extra = 0, None, {}
    stream = _Stream(data_dir, cfg, cursor)
    validate = lambda params: {}  # noqa: E731
    if val_dir is not None:
        val = data_lib.load_dataset(val_dir, max_samples=cfg.eval_samples)[:2]
        validate = lambda params: evaluate_loss(cfg, params, *val)  # noqa: E731

    def save(path, cfg, params, opt_state, step, extra):
        save_train_state(path, cfg, params, opt_state, step=step, cursor=stream.cursor(), extra=extra)

    return core.fit(RECIPE, cfg, out_dir, params=params, opt_state=opt_state, step=step, extra=extra, stream=stream,
                    step_fn=make_train_step(cfg), save=save, max_steps=cfg.max_iters, stop_step=stop_step,
                    validate=validate, val_due=lambda step, _: bool(cfg.eval_every) and step % cfg.eval_every == 0,
                    info={"data_dir": str(data_dir), "val_dir": None if val_dir is None else str(val_dir)},
                    time_budget_s=time_budget_s, progress=progress, plot=plot)
