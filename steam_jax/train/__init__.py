"""Imitation learning: expert data and training for MAPF-GPT (``data``, ``trainer``) and PRIMAL2
(``primal2_data``, ``primal2_trainer``, ``primal2_recovery``), and MAPF-GPT's active fine-tuning
(``ddg``), on one training core (``core``: optimiser, train step, train states, loop, log) and one
shard layer (``shards``).

See docs/training.md. Host-side orchestration; the hot paths (tokenisation of a whole trajectory,
the train step with gradient accumulation) are single jitted functions.
"""

from steam_jax.train.data import (
    DataConfig,
    build_history,
    build_labels,
    cap_goal_waits,
    dedup_samples,
    filter_map_samples,
    generate_dataset,
    instance_for,
    load_dataset,
    solve_instance,
    trajectory_samples,
)
from steam_jax.train.trainer import (
    CheckpointMismatchError,
    TrainConfig,
    evaluate_loss,
    export_policy_checkpoint,
    load_train_state,
    make_optimizer,
    make_train_step,
    per_sample_loss,
    save_train_state,
    train,
)

__all__ = [
    "CheckpointMismatchError", "DataConfig", "TrainConfig", "build_history", "build_labels",
    "cap_goal_waits", "dedup_samples", "evaluate_loss", "per_sample_loss", "export_policy_checkpoint",
    "filter_map_samples", "generate_dataset", "instance_for", "load_dataset", "load_train_state", "make_optimizer",
    "make_train_step", "save_train_state", "solve_instance", "train", "trajectory_samples",
]
