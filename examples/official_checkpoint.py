"""Convert an official MAPF-GPT checkpoint (PyTorch .pt, Andreychuk et al. 2025,
github.com/CognitiveAISystems/MAPF-GPT) to the project format once, then run it with and without STEAM.

    python examples/official_checkpoint.py --pt MAPF-GPT-2M.pt    # the official weights
    python examples/official_checkpoint.py --tiny                 # no download: a stand-in .pt

Without ``--pt`` the stand-in is the shipped checkpoint exported to the official format, as
``steam-jax export --to mapf-gpt-torch`` writes it; converting it back must give the same weights.
Needs torch for the conversion only (``pip install -e ".[convert]"``); the converted file loads without it.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import jax
import numpy as np

import steam_jax as sj
from steam_jax.policies import mapf_gpt
from steam_jax.policies.mapf_gpt.export import export_torch_checkpoint


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pt", help="an official MAPF-GPT .pt (default: a stand-in exported from the shipped checkpoint)")
    p.add_argument("--out-dir", help="where the converted .msgpack goes (default: a temporary directory)")
    p.add_argument("--tiny", action="store_true", help="the smallest size (tests run it)")
    a = p.parse_args(argv)
    num_maps, agents, steps = (2, 4, 32) if a.tiny else (8, 32, 128)
    out_dir = Path(a.out_dir or tempfile.mkdtemp(prefix="mapf-gpt-"))

    pt = a.pt
    if pt is None:  # the stand-in for official weights: `steam-jax export --to mapf-gpt-torch SHIPPED OUT.pt`
        shipped = mapf_gpt.default_checkpoint()
        _, pt = export_torch_checkpoint(shipped, out_dir / "stand-in.pt", to="mapf-gpt-torch")
    # `steam-jax convert IN.pt OUT.msgpack` does the same
    config, converted = mapf_gpt.convert_torch_checkpoint(pt, out_dir / "converted.msgpack")
    print(f"converted {pt} -> {converted}: {config.n_layer} layers, {config.n_head} heads, {config.n_embd} wide")
    if a.pt is None:  # the round trip is exact
        _, ours = mapf_gpt.load_checkpoint(shipped)
        _, back = mapf_gpt.load_checkpoint(converted)
        assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(ours), jax.tree.leaves(back)))

    cfg = sj.EnvConfig(max_episode_steps=steps)
    specs = sj.make_specs(dict(list(sj.benchmark_maps("mazes").items())[:num_maps]), agents=[agents], seeds=[0])
    gpt = sj.make_policy("mapf-gpt", checkpoint=str(converted))  # samples its actions, as the official inference
    records = []
    for policy in (gpt, sj.wrap(gpt, sj.SteamConfig(episode_steps=steps))):
        records += sj.evaluate_policy(cfg, policy, policy.params, specs, algorithm=policy.name, progress=False)
    keys = ("CSR", "ISR", "SoC")
    print(sj.format_table(sj.summarize(records, keys=keys), keys=keys))


if __name__ == "__main__":
    main()
