"""PRIMAL2 in JAX: observation, network, checkpoints, official-checkpoint converter and the policy.

See docs/primal2.md. ``convert_tf_checkpoint`` imports TensorFlow lazily (only when called).
"""

# Network and checkpoints (network.py, checkpoint.py, convert.py).
from steam_jax.policies.primal2.checkpoint import load_checkpoint, load_metadata, save_checkpoint
from steam_jax.policies.primal2.convert import convert_tf_checkpoint, load_tf_checkpoint
from steam_jax.policies.primal2.network import (
    NUM_PARAMS,
    Primal2LSTMCell,
    Primal2Net,
    check_params,
    init_params,
    network_apply,
    network_apply_sequence,
    network_trunk,
    num_params,
    param_shapes,
    zero_carry,
)

# Observation (corridors.py, observe.py).
from steam_jax.policies.primal2.corridors import (
    CorridorTables,
    corridor_tables,
    corridor_tables_jit,
    corridor_tables_reference,
)
from steam_jax.policies.primal2.observe import (
    History,
    history_init,
    history_last,
    history_update,
    observe,
    observe_from_tables,
    observe_from_tables_jit,
)

# Policy (policy.py).
from steam_jax.policies.primal2.policy import (
    Primal2State,
    default_checkpoint,
    load_primal2_policy,
    make_primal2_policy,
)
