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
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization
from jax import lax

from steam_jax._io import atomic_write_bytes
from steam_jax.policies.mapf_gpt.model import GPTConfig, check_params, init_params, make_module
from steam_jax.train import data as data_lib
from steam_jax.train._common import (CheckpointMismatchError, append_jsonl, check_run_dir, config_diff, global_norm,
                                     np_tree, read_state_payload, restore_opt_state)

STATE_FORMAT = "steam_jax.mapf_gpt_train_state"
STATE_VERSION = 1
STATE_FILE = "train_state.msgpack"
POLICY_FILE = "policy.msgpack"

# Fields that may change between a run and its resumption (they do not change the trajectory).
_RESUME_FREE = ("eval_every", "eval_samples", "ckpt_every_s", "log_every", "eval_batch")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters (static; stored in every checkpoint).

    Attributes:
      n_layer, n_head, n_embd: model size (``GPTConfig``).
      batch_size: samples per optimiser step (effective batch); a multiple of ``micro_batch``.
      micro_batch: samples per forward/backward pass inside the accumulation scan.
      lr, min_lr_ratio, warmup_iters, max_iters: schedule (peak, end = lr * ratio at max_iters).
      weight_decay, beta1, beta2, grad_clip: AdamW and clipping.
      dtype: 'bfloat16' or 'float32' matmul compute.
      data_seed: seeds the epoch permutations.
      param_seed: seeds the initial params.
      eval_every: steps between validation passes; eval_samples / eval_batch: validation size / chunk.
      ckpt_every_s: seconds between checkpoints; log_every: steps between log rows.
    """

    n_layer: int = 3
    n_head: int = 4
    n_embd: int = 128
    batch_size: int = 256
    micro_batch: int = 32
    lr: float = 6e-4
    min_lr_ratio: float = 0.1
    warmup_iters: int = 50
    max_iters: int = 2000
    weight_decay: float = 0.1
    beta1: float = 0.9
    beta2: float = 0.95
    grad_clip: float = 1.0
    dtype: str = "bfloat16"
    data_seed: int = 0
    param_seed: int = 0
    eval_every: int = 50
    eval_samples: int = 2048
    eval_batch: int = 128
    ckpt_every_s: float = 300.0
    log_every: int = 1

    def __post_init__(self):
        if self.batch_size % self.micro_batch or self.micro_batch < 1:
            raise ValueError(f"TrainConfig: batch_size={self.batch_size} must be a positive multiple of "
                             f"micro_batch={self.micro_batch}")
        if self.dtype not in ("bfloat16", "float32"):
            raise ValueError(f"TrainConfig: dtype must be 'bfloat16' or 'float32', got {self.dtype!r}")
        if self.max_iters < 1 or self.warmup_iters < 0 or self.warmup_iters >= self.max_iters:
            raise ValueError("TrainConfig: need 0 <= warmup_iters < max_iters")
        self.model_config()  # validates the sizes

    def model_config(self) -> GPTConfig:
        return GPTConfig(n_layer=self.n_layer, n_head=self.n_head, n_embd=self.n_embd)

    @property
    def accum_steps(self) -> int:
        return self.batch_size // self.micro_batch

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        if set(d) - known:
            raise ValueError(f"TrainConfig: unknown keys {sorted(set(d) - known)}")
        return cls(**d)


def lr_schedule(cfg: TrainConfig):
    """step -> learning rate: linear warmup 0 -> lr, cosine to lr * min_lr_ratio at max_iters."""
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0, peak_value=cfg.lr, warmup_steps=cfg.warmup_iters,
        decay_steps=cfg.max_iters, end_value=cfg.lr * cfg.min_lr_ratio)


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """clip(grad_clip) -> AdamW(schedule, b1, b2, weight decay on rank >= 2 params only)."""
    decay_mask = lambda params: jax.tree_util.tree_map(lambda p: p.ndim >= 2, params)
    return optax.chain(
        optax.clip_by_global_norm(cfg.grad_clip),
        optax.adamw(lr_schedule(cfg), b1=cfg.beta1, b2=cfg.beta2, weight_decay=cfg.weight_decay,
                    mask=decay_mask),
    )


def _loss_and_acc(module, params, tokens, labels):
    logits = module.apply({"params": params}, tokens.astype(jnp.int32))  # (B, 67) at the last position
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    nll = -jnp.take_along_axis(logp, labels.astype(jnp.int32)[:, None], axis=-1)[:, 0]
    acc = jnp.argmax(logits[:, :5], axis=-1) == labels
    return nll, acc


def _step_key(cfg: TrainConfig) -> TrainConfig:
    # cadence fields do not change the compiled functions: one compilation per model/optimiser
    return dataclasses.replace(cfg, **{k: getattr(TrainConfig, k) for k in _RESUME_FREE})


def make_train_step(cfg: TrainConfig):
    """The jitted ``step(params, opt_state, tokens (A, mb, 256) int8, labels (A, mb) int8)
    -> (params, opt_state, metrics)`` with A = accum_steps micro-batches (cached per configuration)."""
    return _make_train_step(_step_key(cfg))


@functools.lru_cache(maxsize=8)
def _make_train_step(cfg: TrainConfig):
    module = make_module(cfg.model_config(), dtype=cfg.dtype)
    opt = make_optimizer(cfg)

    def micro_loss(params, tok, lab):
        nll, acc = _loss_and_acc(module, params, tok, lab)
        return nll.mean(), acc.mean()

    grad_fn = jax.value_and_grad(micro_loss, has_aux=True)

    def step(params, opt_state, tokens, labels):
        def body(g_sum, xs):
            (loss, acc), g = grad_fn(params, *xs)
            return jax.tree_util.tree_map(jnp.add, g_sum, g), (loss, acc)

        zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
        g_sum, (loss, acc) = lax.scan(body, zeros, (tokens, labels))
        grads = jax.tree_util.tree_map(lambda g: g / tokens.shape[0], g_sum)
        updates, opt_state = opt.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        return params, opt_state, {"loss": loss.mean(), "acc": acc.mean(), "grad_norm": global_norm(grads)}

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
    payload = {
        "format": STATE_FORMAT, "version": STATE_VERSION,
        "train_config": cfg.to_dict(), "model_config": cfg.model_config().to_dict(),
        "step": int(step), "cursor": {"epoch": int(cursor["epoch"]), "index": int(cursor["index"]),
                                      "shards": list(cursor["shards"])},
        "extra": json.dumps(extra or {}),
        "params": np_tree(params),
        "opt_state": np_tree(serialization.to_state_dict(opt_state)),
    }
    atomic_write_bytes(path, serialization.msgpack_serialize(payload))
    return Path(path)


def load_train_state(path, cfg: TrainConfig | None = None, allow_changes=()):
    """Read a training checkpoint -> ``(cfg, params, opt_state, step, cursor, extra)``.

    ``cfg`` (optional): the requested config; any difference in a trajectory-relevant field raises
    :class:`CheckpointMismatchError` listing the fields. Corrupt or foreign files raise it too.
    ``allow_changes``: fields that may differ and are taken from ``cfg`` (e.g. ``("max_iters",)`` to
    extend the schedule; the continuation is then no longer the original run's trajectory). Model
    sizes and ``batch_size``/``micro_batch`` can never change.
    """
    fixed = {"n_layer", "n_head", "n_embd", "batch_size", "micro_batch"} & set(allow_changes)
    if fixed:
        raise CheckpointMismatchError(f"{sorted(fixed)} cannot change when resuming")
    payload = read_state_payload(path, fmt=STATE_FORMAT, version=STATE_VERSION, kind="training",
                                 required=("train_config", "params", "opt_state", "step", "cursor"))
    try:
        stored = TrainConfig.from_dict(dict(payload["train_config"]))
    except (TypeError, ValueError) as e:
        raise CheckpointMismatchError(f"{path}: stored train config is invalid: {e}") from e
    if cfg is not None:
        diff = config_diff(stored.to_dict(), cfg.to_dict(), _RESUME_FREE, allow_changes)
        if diff:
            raise CheckpointMismatchError(f"{path} does not match the requested run: " + "; ".join(diff))
        stored = dataclasses.replace(stored, **{k: getattr(cfg, k) for k in (*_RESUME_FREE, *allow_changes)})
    try:
        check_params(stored.model_config(), payload["params"])
    except ValueError as e:
        raise CheckpointMismatchError(f"{path}: {e}") from e
    params = jax.tree_util.tree_map(jnp.asarray, payload["params"])
    opt_state = restore_opt_state(path, make_optimizer(stored).init(params), payload["opt_state"])
    cur = payload["cursor"]
    cursor = {"epoch": int(cur["epoch"]), "index": int(cur["index"]), "shards": [str(s) for s in cur["shards"]]}
    return stored, params, opt_state, int(payload["step"]), cursor, json.loads(payload.get("extra", "{}"))


def export_policy_checkpoint(path, cfg: TrainConfig, params, metadata: dict | None = None):
    """Params only, in the project's MAPF-GPT checkpoint format (what ``--checkpoint`` loads)."""
    from steam_jax.policies.mapf_gpt.checkpoint import save_checkpoint

    return save_checkpoint(path, cfg.model_config(), np_tree(params), metadata or {})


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
        b = self.cfg.batch_size
        if self.index + b > len(self.perm):
            self._start_epoch(self.epoch + 1)
        idx = self.perm[self.index:self.index + b]
        self.index += b
        a, mb = self.cfg.accum_steps, self.cfg.micro_batch
        return self.tokens[idx].reshape(a, mb, -1), self.labels[idx].reshape(a, mb)


# ----------------------------------------------------------------------------- loop


def plot_log(log_path, png_path) -> None:
    """Loss curve (train per step, smoothed; validation points) and accuracy vs samples seen."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(l) for l in Path(log_path).read_text().splitlines() if l.strip()]
    tr = [r for r in rows if r.get("kind") == "train"]
    va = [r for r in rows if r.get("kind") == "val"]
    if not tr:
        return
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    x = np.array([r["samples"] for r in tr])
    loss = np.array([r["loss"] for r in tr])
    acc = np.array([r["acc"] for r in tr])
    k = max(1, min(25, len(loss) // 10))
    sm = lambda v: np.convolve(v, np.ones(k) / k, mode="valid")
    ax1.plot(x, loss, alpha=0.25, color="C0")
    ax1.plot(x[k - 1:], sm(loss), color="C0", label="train (smoothed)")
    ax2.plot(x[k - 1:], sm(acc), color="C0", label="train (smoothed)")
    if va:
        ax1.plot([r["samples"] for r in va], [r["val_loss"] for r in va], "o-", color="C1", label="validation")
        ax2.plot([r["samples"] for r in va], [r["val_acc"] for r in va], "o-", color="C1", label="validation")
    ax1.set_xlabel("samples seen")
    ax1.set_ylabel("cross-entropy (67-way)")
    ax2.set_xlabel("samples seen")
    ax2.set_ylabel("action accuracy")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


def train(cfg: TrainConfig, data_dir, out_dir, *, val_dir=None, resume: bool = False, resume_from=None,
          allow_changes=(), stop_step: int | None = None, time_budget_s: float | None = None,
          progress: bool = True, plot: bool = True) -> dict:
    """Train (or resume) a MAPF-GPT policy by imitation.

    Args:
      cfg: hyper-parameters; on resume they must match the checkpoint (except logging/eval cadence).
      data_dir: training shards (``steam-jax data``); new shards are picked up at epoch boundaries.
      out_dir: run directory: ``train_state.msgpack`` (resume), ``policy.msgpack`` (params only, the
        policy checkpoint), ``log.jsonl``, ``loss.png``.
      val_dir: held-out shards for validation loss / accuracy (first ``eval_samples`` samples).
      resume: continue from ``out_dir/train_state.msgpack`` (error if absent or mismatched).
      resume_from: continue from this training checkpoint instead (e.g. the shipped one in
        checkpoints/); later checkpoints go to ``out_dir``. Implies ``resume``.
      allow_changes: config fields that may differ from the checkpoint (see ``load_train_state``).
      stop_step: stop after this step (default ``max_iters``); the schedule still uses max_iters.
      time_budget_s: stop (and checkpoint) after this much wall time in this call.
    Returns:
      summary dict (step, samples, last losses, wall time).
    """
    out_dir = Path(out_dir)
    check_run_dir(out_dir, STATE_FILE, resume=resume, resume_from=resume_from)
    out_dir.mkdir(parents=True, exist_ok=True)
    state_path = out_dir / STATE_FILE
    log_path = out_dir / "log.jsonl"
    if resume_from is not None or resume:
        src = Path(resume_from) if resume_from is not None else state_path
        cfg, params, opt_state, step, cursor, extra = load_train_state(src, cfg, allow_changes)
    else:
        params = init_params(cfg.model_config(), jax.random.PRNGKey(cfg.param_seed))
        opt_state = make_optimizer(cfg).init(params)
        step, cursor, extra = 0, None, {}
        if log_path.exists():
            log_path.unlink()
    stop = cfg.max_iters if stop_step is None else min(int(stop_step), cfg.max_iters)
    stream = _Stream(data_dir, cfg, cursor)
    val = None
    if val_dir is not None:
        vt, vl, _ = data_lib.load_dataset(val_dir, max_samples=cfg.eval_samples)
        val = (vt, vl)
    step_fn = make_train_step(cfg)
    sched = lr_schedule(cfg)
    samples = int(extra.get("samples", 0))
    wall_before = float(extra.get("wall_s", 0.0))
    t_start = time.time()
    t_ckpt = t_start
    last = dict(extra.get("last", {}))
    val_step = [None]

    def bookkeeping():
        return {"samples": samples, "wall_s": wall_before + (time.time() - t_start), "last": last,
                "data_dir": str(data_dir), "val_dir": None if val_dir is None else str(val_dir)}

    def checkpoint():
        save_train_state(state_path, cfg, params, opt_state, step=step, cursor=stream.cursor(), extra=bookkeeping())
        export_policy_checkpoint(out_dir / POLICY_FILE, cfg, params,
                                 {"step": step, "samples": samples, **{k: v for k, v in last.items() if isinstance(v, float)}})
        if plot and log_path.exists():
            plot_log(log_path, out_dir / "loss.png")

    def run_val():
        r = evaluate_loss(cfg, params, *val)
        last.update(r)
        val_step[0] = step
        append_jsonl(log_path, {"kind": "val", "step": step, "samples": samples, **r,
                                 "wall_s": round(wall_before + time.time() - t_start, 1)})
        if progress:
            print(f"[val] step {step} samples {samples} loss {r['val_loss']:.4f} acc {r['val_acc']:.4f}", flush=True)

    if val is not None and step == 0:
        run_val()
    while step < stop:
        if time_budget_s is not None and time.time() - t_start > time_budget_s:
            break
        tok, lab = stream.next()
        lr = float(sched(step))
        t0 = time.time()
        params, opt_state, m = step_fn(params, opt_state, jnp.asarray(tok), jnp.asarray(lab))
        m = {k: float(v) for k, v in m.items()}
        step += 1
        samples += cfg.batch_size
        last.update({"loss": m["loss"], "acc": m["acc"]})
        if step % cfg.log_every == 0 or step == stop:
            row = {"kind": "train", "step": step, "samples": samples, "epoch": stream.epoch, "lr": lr, **m,
                   "step_s": round(time.time() - t0, 3), "wall_s": round(wall_before + time.time() - t_start, 1)}
            append_jsonl(log_path, row)
            if progress:
                print(f"step {step} samples {samples} loss {m['loss']:.4f} acc {m['acc']:.3f} lr {lr:.2e} "
                      f"{row['step_s']:.2f}s/step", flush=True)
        if val is not None and cfg.eval_every and step % cfg.eval_every == 0:
            run_val()
        if time.time() - t_ckpt > cfg.ckpt_every_s:
            checkpoint()
            t_ckpt = time.time()
    if val is not None and val_step[0] != step:
        run_val()  # the final checkpoint carries current validation numbers
    checkpoint()
    return {"step": step, "samples": samples, "wall_s": wall_before + time.time() - t_start, **last}
