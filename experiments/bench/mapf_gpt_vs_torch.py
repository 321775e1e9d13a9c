"""MAPF-GPT on CPU: steam_jax against the official MAPF-GPT code, the same tasks and weights.

    python experiments/bench/mapf_gpt_vs_torch.py forward  [--config 2M] [--batches 32 256] [--official-src DIR]
    python experiments/bench/mapf_gpt_vs_torch.py pipeline [--config 2M] [--episodes 8] [--agents 32]
                                                           [--steps 8] [--official-src DIR] [--steam]

``forward``: the network alone on one batch of random tokens. steam_jax (``model.apply``, each
``--chunks`` size and ``--dtypes``) against torch: the official ``mapf_gpt/model.py`` when
``--official-src`` names a checkout of github.com/CognitiveAISystems/MAPF-GPT (Andreychuk et al.
2025), else tests/torch_reference.py (the same architecture), under ``torch.no_grad`` on the whole
batch in one call, as the official inference runs it, once per ``--torch-threads`` count.

``pipeline``: a whole evaluation. The official pipeline is pogema (``pogema_v0``, the installed
pogema) plus the official ``MAPFGPTInference`` (its C++ tokenizer, torch forward and sampling),
every episode stepped in lockstep through one ``act_batch`` per step (its batched form), and one
episode after another with one ``act`` per step (as pogema-toolbox's ``run_episode`` plays them); it needs
``--official-src`` and the checkout's own requirements (pybind11, cppimport, huggingface_hub)
importable. steam_jax is one jitted ``runner.batch_rollout`` (BFS fields, tokenizer, network,
sampling, env) over the same tasks (``pogema_bridge.task_from_grid_config``), and again over
``--batched-episodes`` episodes in one batch; ``--steam`` adds steam_jax + STEAM. Tasks: the first
maps of the MAPF-GPT 02-mazes set (``validation-mazes-seed-000...``), pogema seed 0, soft
collisions, ``on_target='nothing'``, ``--steps`` steps. Rates are agent-steps (episodes x agents x
steps executed) per second.

Where the time of one policy step goes: ``mapf_gpt_profile.py`` (XLA's profiler).

Weights are random (official init, ``model.init_params``; weights do not change the time), handed
to torch through the project's exporter, so both sides compute the same logits: every mode checks
that first. Timings: ``_timing.measure``, every arm once per round in turn (a torch arm sets its
thread count first), compile and warm-up calls apart; medians over ``--rounds``, wall and process
CPU time (all threads). The ratio is steam_jax over the best official thread count.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
from pathlib import Path

import _timing

REPO = Path(__file__).resolve().parents[2]


def forward_flops(cfg, batch: int = 1) -> dict:
    """Multiply-add FLOPs (2 per MAC) of one 256-token sequence in a forward of ``batch`` sequences,
    by part, as model.py computes it: the last block only for position 255, its key and value
    projections folded into the query and the probabilities (``model._attend_last``: q, ``W_k q`` and
    the scores under q.k; ``sum_j p_j h_j`` and ``W_v`` under p.v); layer 0's qkv from the (position,
    token) table when the batch takes it (its cost shared by the batch)."""
    from steam_jax.policies.mapf_gpt.model import _uses_qkv0_table

    t, d, v, n, nh = cfg.block_size, cfg.n_embd, cfg.vocab_size, cfg.n_layer, cfg.n_head
    full = {"qkv": 2 * t * d * 3 * d, "q.k": 2 * t * t * d, "p.v": 2 * t * t * d, "c_proj": 2 * t * d * d,
            "mlp_fc": 2 * t * d * 4 * d, "mlp_proj": 2 * t * d * 4 * d}
    last = {"qkv": 0, "q.k": 2 * d * d * 2 + 2 * t * d * nh, "p.v": 2 * t * d * nh + 2 * d * d, "c_proj": 2 * d * d,
            "mlp_fc": 2 * d * 4 * d, "mlp_proj": 2 * d * 4 * d}
    out = {k: (n - 1) * full[k] + last[k] for k in full}
    if _uses_qkv0_table(cfg, batch):
        out["qkv"] += 2 * t * v * d * 3 * d / batch - full["qkv"]
    out["head"] = 2 * d * v
    out["total"] = sum(out.values())
    return out


# ----------------------------------------------------------------------------------------------------
# weights on both sides
# ----------------------------------------------------------------------------------------------------
def _torch():
    try:
        import torch
    except ImportError:  # pragma: no cover
        raise SystemExit("torch is not installed (pip install -e '.[convert]')") from None
    return torch


def _official_path(src):
    src = Path(src).resolve()
    if not (src / "mapf_gpt" / "model.py").is_file():
        raise SystemExit(f"--official-src {src}: no mapf_gpt/model.py (a checkout of CognitiveAISystems/MAPF-GPT?)")
    if str(src) not in sys.path:
        sys.path.insert(0, str(src))
    return src


def make_weights(cfg, seed=0):
    """Random flax params (official init) and the same weights as an official .pt payload."""
    import jax

    from steam_jax.policies.mapf_gpt import init_params
    from steam_jax.policies.mapf_gpt.export import export_payload

    params = init_params(cfg, jax.random.PRNGKey(seed))
    return params, export_payload(cfg, params)


def torch_model(payload, official_src):
    """The torch network with ``payload``'s weights: the official ``GPT`` or tests/torch_reference."""
    torch = _torch()
    sd = {k: torch.as_tensor(v) if not isinstance(v, torch.Tensor) else v for k, v in payload["model"].items()}
    a = payload["model_args"]
    if official_src:
        _official_path(official_src)
        from mapf_gpt.model import GPT, GPTConfig

        net = GPT(GPTConfig(**a))
        net.load_state_dict(sd, strict=True)
        return net.eval(), "official mapf_gpt/model.py"
    sys.path.insert(0, str(REPO / "tests"))
    import torch_reference as tr

    net = tr.TorchMapfGPT(a["n_layer"], a["n_head"], a["n_embd"], a["vocab_size"], a["block_size"])
    net.load_state_dict(sd, strict=True)
    return net.eval(), "tests/torch_reference.py"


def torch_logits(net, toks):
    torch = _torch()
    with torch.no_grad():
        out = net(torch.from_numpy(toks).long())
    out = out[0] if isinstance(out, tuple) else out  # the official GPT returns (logits (B, 1, V), loss)
    return out.reshape(out.shape[0], -1).numpy()


def _threads_fn(n, fn):
    torch = _torch()

    def run():
        torch.set_num_threads(n)
        return fn()

    return run


def _print_table(title, rows, t, unit_count, unit, base):
    print(f"\n{title}")
    print(f"| arm | {unit}/s (wall, median) | best round | {unit} per CPU-s | vs official |")
    print("|---|---|---|---|---|")
    for name in rows:
        x = t[name]
        rate, best, cpu = unit_count[name] / x.wall, unit_count[name] / x.wall_min, unit_count[name] / x.cpu
        ratio = _timing.ratio(rate, base) if base else "n/a"
        print(f"| {name} | {rate:.1f} | {best:.1f} | {cpu:.1f} | {ratio} |", flush=True)


# ----------------------------------------------------------------------------------------------------
# forward
# ----------------------------------------------------------------------------------------------------
def cmd_forward(a):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from steam_jax.policies.mapf_gpt import get_config
    from steam_jax.policies.mapf_gpt import model as gpt

    cfg = get_config(a.config)
    params, payload = make_weights(cfg)
    net, torch_src = torch_model(payload, a.official_src)
    print(_timing.provenance("mapf_gpt_vs_torch forward", f"MAPF-GPT-{a.config}, batches {a.batches}, torch "
                             f"{_torch().__version__} ({torch_src}), {a.rounds} rounds"), flush=True)
    rng = np.random.default_rng(0)
    for b in a.batches:
        toks = rng.integers(0, cfg.vocab_size, (b, cfg.block_size)).astype(np.int32)
        toks[: b // 2, 251:] = 66  # the pad tail of real observations on half the rows
        want = torch_logits(net, toks[:16])
        got = np.asarray(gpt.apply(cfg, params, toks[:16]))
        print(f"# parity (16 sequences, float32): max |steam_jax - torch| = {np.abs(got - want).max():.1e}",
              flush=True)
        xt = jnp.asarray(toks)
        fns = {}
        for n in a.torch_threads:
            fns[f"official torch, {n} thread(s)"] = _threads_fn(n, lambda toks=toks: torch_logits(net, toks))
        for dt in a.dtypes:
            for c in a.chunks:
                f = jax.jit(lambda p, x, c=c, dt=dt: gpt.apply(cfg, p, x, chunk_size=c, dtype=dt))
                f = f.lower(params, xt).compile()
                fns[f"steam_jax {dt}, chunk {c}"] = lambda f=f, xt=xt: f(params, xt)
        t = _timing.measure(fns, a.rounds, warmup=1)
        base = max(b / t[k].wall for k in fns if k.startswith("official"))
        _print_table(f"forward, MAPF-GPT-{a.config}, {b} sequences, {_timing.describe()}", fns, t,
                     dict.fromkeys(fns, b), "sequences", base)
    print("# GFLOP per sequence: " + ", ".join(f"{forward_flops(cfg, b)['total'] / 1e9:.3f} at {b} sequences"
                                                for b in a.batches))
    return 0


# ----------------------------------------------------------------------------------------------------
# pipeline
# ----------------------------------------------------------------------------------------------------
def grid_configs(n_episodes, agents, steps):
    import pogema

    from steam_jax import maps

    mz = maps.benchmark_maps("mazes")
    names = [f"validation-mazes-seed-{s:03d}" for s in range(n_episodes)]
    return [pogema.GridConfig(map=mz[nm], num_agents=agents, seed=0, on_target="nothing", collision_system="soft",
                              obs_radius=5, max_episode_steps=steps, observation_type="MAPF") for nm in names]


class OfficialPipeline:
    """pogema envs in lockstep + the official ``MAPFGPTInference`` (one ``act_batch`` per step)."""

    def __init__(self, official_src, weights_path, gcs):
        _official_path(official_src)
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            from mapf_gpt.inference import MAPFGPTInference, MAPFGPTInferenceConfig

            MAPFGPTInference.build()  # its C++ tokenizer (cppimport), once
        self.algo = MAPFGPTInference(MAPFGPTInferenceConfig(path_to_weights=str(weights_path), device="cpu"))
        self.gcs = gcs
        self.envs = self.obs = None

    def reset(self):
        import copy
        import warnings

        import pogema

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.envs = [pogema.pogema_v0(grid_config=copy.deepcopy(gc)) for gc in self.gcs]
            self.obs = [env.reset()[0] for env in self.envs]
        self.algo.reset_states()

    def run(self, lockstep=True):
        """Play every episode to its end, all in lockstep or one after another; -> agent-steps."""
        groups = [list(range(len(self.envs)))] if lockstep else [[i] for i in range(len(self.envs))]
        return sum(self._play(g) for g in groups)

    def _play(self, live):
        agent_steps = 0
        while live:
            actions = self.algo.act_batch([self.obs[i] for i in live], positions=live)
            still = []
            for i, act in zip(live, actions):
                obs, _, term, trunc, _ = self.envs[i].step(act)
                self.obs[i] = obs
                agent_steps += len(act)
                if not (all(term) or all(trunc)):
                    still.append(i)
            live = still
        return agent_steps


def cmd_pipeline(a):
    import jax

    from steam_jax import pogema_bridge, runner, steam, tasks
    from steam_jax.policies.mapf_gpt import get_config, make_mapf_gpt_policy

    cfg = get_config(a.config)
    params, payload = make_weights(cfg)
    gcs = grid_configs(max(a.episodes, a.batched_episodes), a.agents, a.steps)
    env_cfg = pogema_bridge.env_config_from_grid_config(gcs[0])
    all_tasks = [pogema_bridge.task_from_grid_config(gc) for gc in gcs]
    print(_timing.provenance("mapf_gpt_vs_torch pipeline", f"MAPF-GPT-{a.config}, 02-mazes maps 0..{a.episodes - 1} x "
                             f"{a.agents} agents x {a.steps} steps (batched: {a.batched_episodes} episodes), "
                             f"{a.rounds} rounds"), flush=True)
    fns, prepare = {}, {}
    tmp = tempfile.TemporaryDirectory()
    if a.official_src:
        pt = Path(tmp.name) / "mapf-gpt-random.pt"  # not a hub name, so nothing is downloaded
        _torch().save(payload, pt)
        off = OfficialPipeline(a.official_src, pt, gcs[: a.episodes])
        for mode in a.official_modes:
            for n in a.torch_threads:
                name = f"official pipeline, {mode}, {n} thread(s)"
                fns[name] = _threads_fn(n, lambda lockstep=mode == "lockstep": off.run(lockstep))
                prepare[name] = off.reset
    else:
        print("# no --official-src: steam_jax arms only (the official pipeline needs its checkout)")

    def arm(name, pol, n_eps):
        batch = tasks.batch_tasks(all_tasks[:n_eps])
        keys = jax.random.split(jax.random.PRNGKey(0), n_eps)
        fn = runner.make_batch_rollout_fn(env_cfg, pol)
        # agent-steps executed: steps per episode x agents
        fns[name] = lambda: fn(pol.params, batch, keys).metrics["steps"].sum() * a.agents

    for dt in a.dtypes:
        pol = make_mapf_gpt_policy(cfg, params, dtype=dt, chunk_size=a.chunk)
        arm(f"steam_jax {dt}, {a.episodes} episodes", pol, a.episodes)
        if a.batched_episodes != a.episodes:
            arm(f"steam_jax {dt}, {a.batched_episodes} episodes in one batch", pol, a.batched_episodes)
        if a.steam:
            arm(f"steam_jax {dt} + STEAM, {a.episodes} episodes",
                steam.wrap(pol, steam.SteamConfig(episode_steps=a.steps, **_timing.STEAM_WORK)), a.episodes)

    counts = {}

    def counted(name, fn):
        def run():
            out = fn()
            counts[name] = float(jax.block_until_ready(out))
            return None
        return run

    t = _timing.measure({k: counted(k, f) for k, f in fns.items()}, a.rounds,
                        prepare=lambda k: prepare.get(k, lambda: None)(),
                        on_round=lambda r, _: print(f"  round {r + 1}/{a.rounds} done", flush=True))
    off_rates = [counts[k] / t[k].wall for k in fns if k.startswith("official")]
    _print_table(f"pipeline, MAPF-GPT-{a.config}, {_timing.describe()}", fns, t, counts, "agent-steps",
                 max(off_rates) if off_rates else None)
    for k in fns:
        print(f"# {k}: compile + first call {t[k].compile_s:.1f} s, {counts[k]:.0f} agent-steps per call")
    tmp.cleanup()
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--rounds", type=int, default=3)
    common.add_argument("--official-src", default=None, help="a checkout of CognitiveAISystems/MAPF-GPT")
    common.add_argument("--torch-threads", type=int, nargs="+", default=[1, 2])
    common.add_argument("--dtypes", nargs="+", default=["float32"], choices=["float32", "bfloat16"])
    f = sub.add_parser("forward", parents=[common])
    f.add_argument("--config", default="2M")
    f.add_argument("--batches", type=int, nargs="+", default=[32, 256])
    f.add_argument("--chunks", type=int, nargs="+", default=[16])
    p = sub.add_parser("pipeline", parents=[common])
    p.add_argument("--config", default="2M")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--batched-episodes", type=int, default=64)
    p.add_argument("--agents", type=int, default=32)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--chunk", type=int, default=None, help="sequences per forward chunk (default: the policy's)")
    p.add_argument("--steam", action="store_true", help="also time steam_jax + STEAM")
    p.add_argument("--official-modes", nargs="+", default=["lockstep", "sequential"],
                   choices=["lockstep", "sequential"],
                   help="the official episodes in lockstep (one act_batch per step) and/or one at a time "
                        "(one act per step, as pogema-toolbox's run_episode plays them)")
    a = ap.parse_args(argv)
    for k in ("rounds", "batches", "chunks", "episodes", "batched_episodes", "agents", "steps",
              "chunk"):
        v = getattr(a, k, None)
        if v is not None and min(v if isinstance(v, list) else [v]) < 1:
            ap.error(f"--{k.replace('_', '-')} must be >= 1, got {v}")
    if any(n < 1 for n in a.torch_threads):
        ap.error("--torch-threads must be >= 1")
    if a.official_src:
        _official_path(a.official_src)
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    return {"forward": cmd_forward, "pipeline": cmd_pipeline}[a.cmd](a)


if __name__ == "__main__":
    sys.exit(main())
