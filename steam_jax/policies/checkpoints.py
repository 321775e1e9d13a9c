"""Where a policy's default checkpoint comes from: one lookup for every policy that has weights.

MAPF-GPT and PRIMAL2 both take ``$<ENV_VAR>`` when it is set (it must then name a file), else the
first of their default names found in the repository's ``checkpoints/``. Both raise the same
:class:`MissingCheckpointError` when there is none. No jax import here, so the CLI can resolve (and
digest) a default checkpoint before anything heavy is loaded.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

#: ``checkpoints/`` of a source checkout (a non-editable install does not carry it).
REPO_CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"


class MissingCheckpointError(FileNotFoundError, ValueError):
    """No checkpoint file where one was expected.

    A FileNotFoundError (a file is missing) and a ValueError (bad input: ``steam-jax`` prints one
    clear error line for it, not a traceback), so callers catching either keep working."""


def find_default_checkpoint(policy: str, env_var: str, names: Sequence[str], *, how: str,
                            repo_dir: str | Path = REPO_CHECKPOINTS) -> str:
    """``$env_var`` if set, else the first of ``names`` present in ``repo_dir``.

    Args:
      policy: the policy's display name, for messages ("MAPF-GPT", "PRIMAL2").
      env_var: environment variable that overrides the lookup.
      names: default file names in ``repo_dir``, first found wins.
      how: how to get a checkpoint (a sentence fragment shown when none is found).
    Raises:
      MissingCheckpointError naming the missing file(s), the variable and ``how``.
    """
    env = os.environ.get(env_var)
    if env:
        if not Path(env).is_file():
            raise MissingCheckpointError(f"${env_var}={env} does not exist (it must name a {policy} checkpoint "
                                         f"file; unset it to use {Path(repo_dir) / names[0]})")
        return env
    for name in names:
        p = Path(repo_dir) / name
        if p.is_file():
            return str(p)
    tried = " or ".join(str(Path(repo_dir) / n) for n in names)
    raise MissingCheckpointError(f"no {policy} checkpoint: {tried} does not exist. Pass --checkpoint FILE, "
                                 f"set ${env_var}, or {how}")
