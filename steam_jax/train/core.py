"""The training core that MAPF-GPT (``trainer``), PRIMAL2 (``primal2_trainer``) and DDG fine-tuning
(``ddg``) share: config files, the optimiser and its schedule, the train-step skeleton, the
train-state file and its resume contract, the host loop with its log and plots.

A policy's trainer supplies what differs: its config (a :class:`RunConfig`: the fields every trainer
has, plus its own and an ``optim()`` description), its loss, its data stream (batches and a resumable
cursor), its validation and a :class:`Recipe` (state format, resume rules, the params check and the
policy checkpoint export).
One copy of the rest, so a fix to resume, logging or the optimiser reaches every policy.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import resource
import time
from pathlib import Path
from typing import Callable, Protocol

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization
from jax import lax

from steam_jax._checks import check_at_least, check_choice
from steam_jax._io import atomic_write_bytes, read_tagged_msgpack


#: the files of a run directory
STATE_FILE, POLICY_FILE, LOG_FILE = "train_state.msgpack", "policy.msgpack", "log.jsonl"


class CheckpointMismatchError(ValueError):
    """A training checkpoint is corrupt or does not match the requested run."""


# ----------------------------------------------------------------------------- small helpers


def np_tree(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def global_norm(tree):
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in jax.tree_util.tree_leaves(tree)))


def append_jsonl(path: Path, row: dict):
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


def cpu_seconds(children: bool = False) -> float:
    """CPU seconds of this process (all its threads), plus its finished children (worker processes)."""
    who = (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN) if children else (resource.RUSAGE_SELF,)
    return sum(r.ru_utime + r.ru_stime for r in map(resource.getrusage, who))


def config_diff(stored: dict, wanted: dict, free=(), allow=(), label: str = "checkpoint") -> list[str]:
    """Trajectory-relevant fields that differ (``free`` and ``allow`` fields may differ), each as
    ``"<field>: <label> <stored> vs requested <wanted>"``."""
    keys = sorted(set(stored) | set(wanted))
    return [f"{k}: {label} {stored.get(k)!r} vs requested {wanted.get(k)!r}" for k in keys
            if k not in free and k not in allow and stored.get(k) != wanted.get(k)]


def _lists(v):
    return [_lists(x) for x in v] if isinstance(v, (tuple, list)) else v


def _tuples(v):
    return tuple(_tuples(x) for x in v) if isinstance(v, (tuple, list)) else v


class Config:
    """``to_dict`` / ``from_dict`` of a frozen dataclass config, as stored in manifests, run files and
    train states: tuple fields are stored as (nested) lists and read back as tuples; unknown keys are
    refused, naming them.

    A subclass sets the defaults of fields it inherits with class keywords,
    ``class TrainConfig(RunConfig, lr=6e-4, beta2=0.95)``: each field is written once, in its base, and
    keeps its place there (the same as declaring it again, without the copy)."""

    def __init_subclass__(cls, **defaults):
        super().__init_subclass__()
        if not defaults:
            return
        inherited = {}
        for base in reversed(cls.__mro__[1:]):
            inherited.update(getattr(base, "__dataclass_fields__", {}))
        own = cls.__dict__.get("__annotations__", {})
        wrong = sorted(k for k in defaults if k not in inherited or k in own)
        if wrong:
            raise TypeError(f"{cls.__name__}: class keywords set the defaults of inherited fields only, not {wrong}")
        # the dataclass decorator then sees each as a field declared again, at its inherited place
        cls.__annotations__ = {**{k: inherited[k].type for k in defaults}, **own}
        for k, v in defaults.items():
            setattr(cls, k, v)

    def to_dict(self) -> dict:
        return {f.name: _lists(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: dict):
        known = {f.name for f in dataclasses.fields(cls)}
        if set(d) - known:
            raise ValueError(f"{cls.__name__}: unknown keys {sorted(set(d) - known)}")
        return cls(**{k: _tuples(v) for k, v in d.items()})


def step_key(cfg, free):
    """``cfg`` with the ``free`` fields at their defaults: the cache key of a compiled train step (fields
    that do not change the step then share one compilation)."""
    return dataclasses.replace(cfg, **{k: getattr(type(cfg), k) for k in free})


# ----------------------------------------------------------------------------- optimiser


@dataclasses.dataclass(frozen=True)
class Optim:
    """An optimiser and its learning-rate schedule, as a config describes them (``cfg.optim()``).

    ``name``: 'adamw' (weight decay on params of rank >= 2 only: embeddings and kernels, not
    LayerNorm scales), 'nadam' or 'adam'; always after ``clip_by_global_norm(grad_clip)``.
    ``schedule``: 'cosine' (linear warmup 0 -> lr over ``warmup`` steps, cosine to ``lr * end_ratio``
    at ``decay_steps``; optax's) or 'rsqrt' (``lr * min(1, (step + 1) / warmup) / sqrt(1 + lr_decay
    * step)``, PRIMAL2's form with a linear warmup; none when ``warmup`` is 0).
    """

    name: str
    lr: float
    schedule: str
    warmup: int
    b1: float
    b2: float
    grad_clip: float
    eps: float = 1e-8
    weight_decay: float = 0.0
    decay_steps: int = 0
    end_ratio: float = 1.0
    lr_decay: float = 0.0


#: the network compute dtypes a trainer runs
DTYPES = ("bfloat16", "float32")
#: the :class:`RunConfig` fields that never change a trajectory (free on resume in every trainer)
CADENCE = ("ckpt_every_s", "log_every")


@dataclasses.dataclass(frozen=True)
class RunConfig(Config):
    """The fields every trainer's config has, with one meaning. A trainer's config adds its own fields
    and sets its recipe's defaults of these as class keywords (:class:`Config`; these come first).
    Configs are stored and read by field name (:meth:`Config.to_dict`), never by position.

    Attributes:
      lr: peak learning rate (no default here: each recipe has its own).
      beta1, beta2: the optimiser's first and second moment decays.
      grad_clip: global-norm clip of the gradients, before the optimiser.
      dtype: network compute, 'bfloat16' or 'float32' (params and optimiser state stay float32).
      data_seed: seeds the data order. param_seed: seeds the initial params.
      ckpt_every_s: seconds between checkpoints; log_every: steps between train log rows.
    """

    lr: float
    beta1: float = 0.9
    beta2: float = 0.999
    grad_clip: float = 1.0
    dtype: str = "float32"
    data_seed: int = 0
    param_seed: int = 0
    ckpt_every_s: float = 300.0
    log_every: int = 1

    def __post_init__(self):
        check_at_least(self, 1, ("log_every",))
        check_choice(self, "dtype", DTYPES)

    def _optim(self, name: str, schedule: str, warmup: int, **kw) -> Optim:
        """``Optim(name, schedule, warmup, **kw)`` with this config's lr, betas and clip."""
        return Optim(name, self.lr, schedule, warmup, self.beta1, self.beta2, self.grad_clip, **kw)


def lr_schedule(cfg):
    """step -> learning rate of ``cfg.optim()``."""
    o = cfg.optim()
    if o.schedule == "cosine":
        return optax.warmup_cosine_decay_schedule(init_value=0.0, peak_value=o.lr, warmup_steps=o.warmup,
                                                  decay_steps=o.decay_steps, end_value=o.lr * o.end_ratio)

    def sched(step):
        step = jnp.asarray(step, jnp.float32)
        warm = jnp.minimum(1.0, (step + 1.0) / max(o.warmup, 1)) if o.warmup else 1.0
        return o.lr * warm / jnp.sqrt(1.0 + o.lr_decay * step)

    return sched


def _matrices(params):
    return jax.tree_util.tree_map(lambda p: p.ndim >= 2, params)


def make_optimizer(cfg) -> optax.GradientTransformation:
    """``clip_by_global_norm(grad_clip)`` then the optimiser of ``cfg.optim()`` on its schedule."""
    o = cfg.optim()
    if o.name == "adamw":
        opt = optax.adamw(lr_schedule(cfg), b1=o.b1, b2=o.b2, eps=o.eps, weight_decay=o.weight_decay, mask=_matrices)
    else:
        opt = {"nadam": optax.nadam, "adam": optax.adam}[o.name](lr_schedule(cfg), b1=o.b1, b2=o.b2, eps=o.eps)
    return optax.chain(optax.clip_by_global_norm(o.grad_clip), opt)


def optimizer_step(opt, loss_fn, params, opt_state, *batch, micro_batches: bool = False):
    """The train-step skeleton (traced inside a policy's jitted step): gradients of ``loss_fn``, one
    optimiser update.

    ``loss_fn(params, *batch) -> (loss, (metrics dict, aux))``. With ``micro_batches`` every leaf of
    ``batch`` has a leading axis A: a ``lax.scan`` sums the A micro-batches' gradients (memory of one
    micro-batch), the update uses their mean, the metrics are means and ``aux`` is None.
    Returns ``(params, opt_state, aux, {"loss", **metrics, "grad_norm"})``.
    """
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    if micro_batches:
        def body(g_sum, xs):
            (loss, (m, _)), g = grad_fn(params, *xs)
            return jax.tree_util.tree_map(jnp.add, g_sum, g), (loss, m)

        zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
        g_sum, (loss, m) = lax.scan(body, zeros, batch)
        grads = jax.tree_util.tree_map(lambda g: g / jax.tree_util.tree_leaves(batch)[0].shape[0], g_sum)
        loss, m, aux = loss.mean(), {k: v.mean() for k, v in m.items()}, None
    else:
        (loss, (m, aux)), grads = grad_fn(params, *batch)
    updates, opt_state = opt.update(grads, opt_state, params)
    params = optax.apply_updates(params, updates)
    return params, opt_state, aux, {"loss": loss, **m, "grad_norm": global_norm(grads)}


# ----------------------------------------------------------------------------- train states


@dataclasses.dataclass(frozen=True)
class Recipe:
    """What the core needs to know about one policy's training besides the per-run pieces.

    Attributes:
      config: the train config class (a :class:`RunConfig`).
      state_format, state_kind: the train state's format tag and its name in error messages.
      state_keys: top-level entries of the train state beyond the common ones (required on load).
      resume_free: config fields that may differ on resume (cadence, validation: no trajectory change).
      fixed: config fields that can never change on resume, not even through ``allow_changes``.
      check_params: ``(cfg, params)``; ValueError naming the problem when params do not fit ``cfg``.
      export: ``(path, cfg, params, metadata)``: the params-only policy checkpoint.
      final_validation: validate once more at the end when the last validation is older.
      plot_file, plot_labels: the learning-curve figure (see :func:`plot_log`).
    """

    config: type
    state_format: str
    state_kind: str
    state_keys: tuple
    resume_free: tuple
    fixed: tuple
    check_params: Callable
    export: Callable
    final_validation: bool
    plot_file: str
    plot_labels: dict
    state_version: int = 1
    state_file: str = STATE_FILE
    policy_file: str = POLICY_FILE
    log_file: str = LOG_FILE


def check_run_dir(out_dir, state_file: str, *, resume: bool, resume_from=None) -> None:
    """Refuse, before any compute, a start that would overwrite the train state already in ``out_dir``.

    A fresh start (neither ``resume`` nor ``resume_from``) on top of ``out_dir/state_file`` is refused,
    and so is ``resume_from`` another file while ``out_dir`` holds its own run (its checkpoints would
    be replaced by the other run's continuation; ``--resume`` alone continues the run in place)."""
    state = Path(out_dir) / state_file
    if not state.exists():
        return
    if resume_from is None:
        if not resume:
            raise ValueError(f"{state} exists: pass resume=True (--resume) to continue that run, or use another out dir")
        return
    if not Path(resume_from).exists() or not state.samefile(resume_from):
        raise ValueError(f"{state} exists and --resume-from {resume_from} would overwrite it with another run's "
                         "continuation: continue it with --resume alone (no --resume-from), or use another out dir")


def resume_source(recipe: Recipe, out_dir, *, resume: bool, resume_from=None) -> Path | None:
    """The train state a run continues from (None: a fresh start), after :func:`check_run_dir`."""
    check_run_dir(out_dir, recipe.state_file, resume=resume, resume_from=resume_from)
    if resume_from is not None:
        return Path(resume_from)
    return Path(out_dir) / recipe.state_file if resume else None


def save_state(recipe: Recipe, path, cfg, params, opt_state, *, step: int, cursor, extra: dict | None = None,
               **entries) -> Path:
    """Write a train state atomically (msgpack): format tag, configs, ``entries`` (the policy's own,
    e.g. the model config or the lanes' dynamic state), step, data cursor, bookkeeping ``extra``
    (JSON), params and optimiser state."""
    payload = {"format": recipe.state_format, "version": recipe.state_version, "train_config": cfg.to_dict(),
               **entries, "step": int(step), "cursor": cursor, "extra": json.dumps(extra or {}),
               "params": np_tree(params), "opt_state": np_tree(serialization.to_state_dict(opt_state))}
    atomic_write_bytes(path, serialization.msgpack_serialize(payload))
    return Path(path)


def restore_opt_state(path, template, raw):
    """Optimiser state from its stored state dict, checked leaf by leaf against ``template``."""
    try:
        opt_state = serialization.from_state_dict(template, raw)
        want = jax.tree_util.tree_map(lambda x: (tuple(np.shape(x)), np.asarray(x).dtype.name), template)
        got = jax.tree_util.tree_map(lambda x: (tuple(np.shape(x)), np.asarray(x).dtype.name), opt_state)
        if want != got:
            raise ValueError("optimizer state shapes/dtypes differ from the model's")
    except Exception as e:
        raise CheckpointMismatchError(f"{path}: optimizer state does not match the model/optimiser: {e}") from e
    return jax.tree_util.tree_map(jnp.asarray, opt_state)


def load_state(recipe: Recipe, path, cfg=None, allow_changes=()):
    """Read a train state -> ``(cfg, params, opt_state, step, payload, extra)``.

    ``cfg`` (optional): the requested config; a difference in a trajectory-relevant field raises
    :class:`CheckpointMismatchError` naming the fields (``resume_free`` fields may differ and are taken
    from ``cfg``). ``allow_changes``: more fields that may differ and are taken from ``cfg`` (the
    continuation is then no longer the original trajectory); ``recipe.fixed`` fields never may.
    Corrupt, foreign or mismatched files (params, optimiser state) raise it too. ``payload`` holds the
    policy's own entries (the raw cursor, ``state_keys``).
    """
    fixed = set(recipe.fixed) & set(allow_changes)
    if fixed:
        raise CheckpointMismatchError(f"{sorted(fixed)} cannot change when resuming")
    payload = read_tagged_msgpack(path, fmt=recipe.state_format, version=recipe.state_version,
                                  kind=f"steam_jax {recipe.state_kind} checkpoint", noun="training checkpoint",
                                  required=("train_config", "params", "opt_state", "step", "cursor", *recipe.state_keys),
                                  error=CheckpointMismatchError)
    try:
        stored = recipe.config.from_dict(dict(payload["train_config"]))
    except (TypeError, ValueError) as e:
        raise CheckpointMismatchError(f"{path}: stored train config is invalid: {e}") from e
    if cfg is not None:
        diff = config_diff(stored.to_dict(), cfg.to_dict(), recipe.resume_free, allow_changes)
        if diff:
            raise CheckpointMismatchError(f"{path} does not match the requested run: " + "; ".join(diff))
        stored = dataclasses.replace(stored, **{k: getattr(cfg, k) for k in (*recipe.resume_free, *allow_changes)})
    try:
        recipe.check_params(stored, payload["params"])
    except ValueError as e:
        raise CheckpointMismatchError(f"{path}: {e}") from e
    params = jax.tree_util.tree_map(jnp.asarray, payload["params"])
    opt_state = restore_opt_state(path, make_optimizer(stored).init(params), payload["opt_state"])
    return stored, params, opt_state, int(payload["step"]), payload, json.loads(payload.get("extra", "{}"))


# ----------------------------------------------------------------------------- the loop


class Stream(Protocol):
    """A policy's data side of the loop: deterministic batches, resumable from what ``save`` stores."""

    def next(self) -> tuple:
        """The step's inputs after ``(params, opt_state)``."""

    def update(self, outputs: tuple, metrics: dict) -> int:
        """Take the step's outputs between the optimiser state and the metrics; -> samples in the step."""

    def log_fields(self) -> dict:
        """Extra fields of a train log row (e.g. the epoch)."""


def fit(recipe: Recipe, cfg, out_dir, *, params, opt_state, step: int, extra: dict, stream: Stream, step_fn,
        save: Callable, max_steps: int, stop_step: int | None, validate: Callable[[object], dict],
        val_due: Callable[[int, float], bool], info: dict, time_budget_s: float | None = None, progress: bool = True,
        plot: bool = True) -> dict:
    """Run the optimiser steps ``step + 1 .. min(stop_step, max_steps)`` and keep ``out_dir`` resumable.

    ``step_fn(params, opt_state, *stream.next()) -> (params, opt_state, *outputs, metrics)``;
    ``save(path, cfg, params, opt_state, step, extra)`` writes the train state (with the stream's
    cursor); ``validate(params) -> {val_*: float}`` ({} = nothing to validate) runs at step 0, when
    ``val_due(step, seconds since the last validation)`` and, with ``recipe.final_validation``, at
    the end. ``info`` (e.g. the data directories) and the carried entries of ``extra`` go into the
    state's bookkeeping. ``out_dir`` holds ``log.jsonl`` (a new one for a run at step 0; one row per
    ``log_every`` steps and one per validation, each with samples, wall and process CPU seconds), the
    params-only policy checkpoint and the train state (written in that order every ``ckpt_every_s``
    seconds and at the end: a state is never newer than the policy beside it) and the plot. A call
    that neither stepped nor validated rewrites nothing. Stops after ``time_budget_s`` seconds.
    Returns ``{"step", "samples", "wall_s", "cpu_s", **last metrics}``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    state_path, log_path = out_dir / recipe.state_file, out_dir / recipe.log_file
    stop = max_steps if stop_step is None else min(int(stop_step), max_steps)
    if step == 0 and log_path.exists():
        log_path.unlink()
    sched = lr_schedule(cfg)
    samples = int(extra.get("samples", 0))
    wall0, cpu0 = float(extra.get("wall_s", 0.0)), float(extra.get("cpu_s", 0.0))
    t_start, c_start = time.time(), cpu_seconds()
    t_ckpt = t_val = t_start
    last = dict(extra.get("last", {}))
    carried = {k: v for k, v in extra.items() if k not in ("samples", "wall_s", "cpu_s", "last", *info)}
    val_step, changed = None, False  # the step of the last validation; whether this call stepped or validated

    def clock():
        return {"wall_s": round(wall0 + time.time() - t_start, 1), "cpu_s": round(cpu0 + cpu_seconds() - c_start, 1)}

    def checkpoint():
        c = clock()
        recipe.export(out_dir / recipe.policy_file, cfg, params, {
            "step": step, "samples": samples, **c, **{k: v for k, v in last.items() if isinstance(v, (int, float))}})
        save(state_path, cfg, params, opt_state, step, {"samples": samples, **c, "last": last, **info, **carried})
        if plot and log_path.exists():
            plot_log(log_path, out_dir / recipe.plot_file, **recipe.plot_labels)

    def run_validation():
        nonlocal val_step, t_val, changed
        r = validate(params)
        t_val = time.time()
        if r:
            val_step, changed = step, True
            last.update(r)
            append_jsonl(log_path, {"kind": "val", "step": step, "samples": samples, **clock(), **r})
            if progress:
                print(f"[val] step {step} samples {samples} " + " ".join(f"{k} {v:.4g}" for k, v in r.items()), flush=True)

    if step == 0:
        run_validation()
    while step < stop:
        if time_budget_s is not None and time.time() - t_start > time_budget_s:
            break
        inputs = stream.next()
        lr = float(sched(step))
        t0 = time.time()
        params, opt_state, *outputs, m = step_fn(params, opt_state, *inputs)
        m = {k: float(v) for k, v in m.items()}
        samples += stream.update(tuple(outputs), m)
        step, changed = step + 1, True
        last.update({"loss": m["loss"], "acc": m["acc"]})
        if step % cfg.log_every == 0 or step == stop:
            row = {"kind": "train", "step": step, "samples": samples, **stream.log_fields(), "lr": lr, **m,
                   "step_s": round(time.time() - t0, 3), **clock()}
            append_jsonl(log_path, row)
            if progress:
                print(f"step {step} samples {samples} loss {m['loss']:.4f} acc {m['acc']:.3f} "
                      f"|g| {m['grad_norm']:.3f} lr {lr:.2e} {row['step_s']:.2f}s/step", flush=True)
        if val_due(step, time.time() - t_val):
            run_validation()
        if time.time() - t_ckpt > cfg.ckpt_every_s:
            checkpoint()
            t_ckpt = time.time()
    if recipe.final_validation and val_step != step:
        run_validation()  # the final checkpoint carries current validation numbers
    if changed or not state_path.exists():
        checkpoint()
    return {"step": step, "samples": samples, **clock(), **last}


# ----------------------------------------------------------------------------- plots


def plot_log(log_path, png_path, *, samples: str = "samples seen", loss: str = "cross-entropy",
             acc: str = "accuracy", val: str = "validation") -> None:
    """Training loss and accuracy (per step, smoothed; ``val_loss`` / ``val_acc`` rows as points) vs
    samples seen, and, when the log has closed-loop validation rows (``val_CSR``), success vs CPU-hours."""
    rows = [json.loads(line) for line in Path(log_path).read_text().splitlines() if line.strip()]
    tr = [r for r in rows if r.get("kind") == "train"]
    closed = [r for r in rows if r.get("kind") == "val" and "val_CSR" in r]
    if not tr:
        return
    with figure(2 + bool(closed), png_path, width=5 if closed else 5.5) as axes:
        x = np.array([r["samples"] for r in tr])
        for ax, key, label in ((axes[0], "loss", loss), (axes[1], "acc", acc)):
            y = np.array([r[key] for r in tr])
            k = max(1, min(25, len(y) // 10))
            ax.plot(x, y, alpha=0.25, color="C0")
            ax.plot(x[k - 1:], np.convolve(y, np.ones(k) / k, mode="valid"), color="C0", label="train (smoothed)")
            held = [r for r in rows if r.get("kind") == "val" and f"val_{key}" in r]
            if held:
                ax.plot([r["samples"] for r in held], [r[f"val_{key}"] for r in held], "o-", color="C1", label=val)
            ax.set_xlabel(samples)
            ax.set_ylabel(label)
        if closed:
            ax = axes[2]
            ax.plot([r["cpu_s"] / 3600 for r in closed], [r["val_CSR"] for r in closed], "o-", label="success (CSR)")
            ax.plot([r["cpu_s"] / 3600 for r in closed], [r["val_ISR"] for r in closed], "s--", label="ISR")
            ax.set_xlabel("CPU-hours")
            ax.set_ylabel("closed-loop validation")
            ax.set_ylim(-0.02, 1.02)
        for a in axes:
            a.grid(alpha=0.3)
            a.legend()


@contextlib.contextmanager
def figure(ncols: int, path, *, width: float = 5.0, height: float = 4.0):
    """``with figure(n, path) as axes:`` a row of ``n`` matplotlib axes (Agg backend), saved to ``path``
    (100 dpi, tight layout) when the block ends without an error, and closed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, ncols, figsize=(width * ncols, height))
    try:
        yield list(np.atleast_1d(axes))
        fig.tight_layout()
        fig.savefig(path, dpi=100)
    finally:
        plt.close(fig)
