"""``steam-jax`` command line: host edge only (argument parsing, loading, printing, writing files)."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path


def _parse_seeds(text: str) -> list[int]:
    """'A:B' -> range(A, B) (B exclusive); 'A' -> [A]; 'A,B,C' -> list."""
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            a, b = int(a), int(b)
            if b <= a:
                raise ValueError
            return list(range(a, b))
        return [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds expects A:B with B > A (B exclusive), A, or A,B,C; got {text!r}")


def _select_maps(args) -> dict[str, str]:
    from steam_jax import maps

    sources = [x for x in (args.maps, args.benchmark, args.generator) if x]
    if len(sources) != 1:
        raise ValueError("give exactly one map source: --maps FILE, --benchmark NAME or --generator NAME")
    if args.maps:
        path = Path(args.maps)
        if not path.exists():
            raise ValueError(f"map file not found: {path}")
        if path.suffix == ".map":
            found = {path.stem: maps.load_movingai_map(str(path))}
        else:
            found = maps.load_maps_yaml(str(path))
    elif args.benchmark:
        found = maps.benchmark_maps(args.benchmark)
    else:
        h = args.height or args.size
        w = args.width or args.size
        if args.generator == "primal2-maze" and (args.height or args.width):
            raise ValueError("--generator primal2-maze makes square maps: give --size (PRIMAL2's world size), not --height/--width")
        found = {}
        for s in range(args.num_maps):
            if args.generator == "primal2-maze":  # side 2*(size//2)+3 with PRIMAL2's obstacle border
                found[f"primal2-maze-{args.size}-d{args.density}-seed-{s:03d}"] = maps.primal2_maze_map(
                    s, env_size=args.size, obstacle_density=args.density)
                continue
            if args.generator == "random":
                m = maps.random_map(s, h, w, args.density)
            elif args.generator == "maze":
                m = maps.maze_map(s, h, w, density=args.density)
            elif args.generator == "warehouse":
                m = maps.warehouse_map()
            else:
                raise ValueError(f"unknown generator {args.generator!r}; expected random, maze, primal2-maze or warehouse")
            found[f"{args.generator}-{h}x{w}-seed-{s:03d}"] = m
            if args.generator == "warehouse":
                break
    if args.map_names:
        pat = re.compile(args.map_names)
        found = {k: v for k, v in found.items() if pat.fullmatch(k)}
        if not found:
            raise ValueError(f"--map-names {args.map_names!r} matches no map")
    return found


def _int_or(word: str):
    """An argparse type: an int, or the literal ``word`` (STEAM's 'auto' buffer sizes, see
    SteamConfig.sizes; its 'full' horizon, the paper's whole shortest path)."""
    def parse(text: str):
        if text == word:
            return text
        try:
            return int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an int or {word!r}, got {text!r}") from None

    parse.__name__ = f"int or {word!r}"
    return parse


_size_arg, _horizon_arg = _int_or("auto"), _int_or("full")


#: the valued STEAM flags (default None: SteamConfig's own): dest -> (SteamConfig field, argparse
#: keywords, help without its default, which the parser reads from SteamConfig)
_STEAM_VALUE_FLAGS = {
    "steam_alpha": ("alpha", dict(type=float), "emergent (crowding) correction strength alpha"),
    "steam_gamma_time": ("gamma_time", dict(type=float), "temporal correction coefficient gamma_time"),
    "steam_gamma_dist": ("gamma_dist", dict(type=float), "temporal correction coefficient gamma_dist"),
    "steam_interval": ("update_interval", dict(type=int), "steps between congestion-aware updates"),
    "steam_horizon": ("horizon", dict(type=_horizon_arg), "prediction horizon H (static): an int or 'full' "
                      "(whole path, bounded by --max-steps)"),
    "steam_parked": ("parked_agents", dict(choices=["include", "exclude"]), "agents on their goal: in points but "
                     "never delayed (include) or in no point (exclude)"),
    "steam_field": ("corrected_field", dict(choices=["enter", "exit"]), "form of the corrected cost-to-go, "
                    "docs/steam.md"),
    "steam_pair_group": ("pair_group", dict(type=_size_arg), "agents sharing a (cell, h) paired by the window "
                         "scan, or auto (static)"),
    "steam_max_points": ("max_points", dict(type=_size_arg), "congestion-point buffer K, or auto = 16 per agent "
                         "(static)"),
    "steam_max_rerouted": ("max_rerouted", dict(type=_size_arg), "re-routed fields per update, or auto = every "
                           "agent (static)"),
    "steam_max_delayed": ("max_delayed", dict(type=_size_arg), "delay slots per update, or auto = every agent "
                          "(static)"),
    "steam_window": ("window", dict(type=int), "emergent neighbourhood radius, Chebyshev"),
    "steam_tie_margin": ("tie_margin", dict(type=float), "added to every spatial penalty (0 is the paper's)"),
    "steam_conflict_cost": ("conflict_cost", dict(type=float), "for the re-route check: the steps one "
                            "predicted congestion point is taken to cost"),
}
#: the valued STEAM flags -> SteamConfig field
_STEAM_VALUES = {dest: field for dest, (field, _, _) in _STEAM_VALUE_FLAGS.items()}
#: the STEAM switches (store_true) -> (SteamConfig field, its value when given)
_STEAM_SWITCHES = {"no_spatial": ("spatial", False), "no_temporal": ("temporal", False),
                   "no_emergent": ("emergent", False), "steam_swaps": ("detect_swaps", True),
                   "steam_paper_rule": ("reroute_check", False)}


def _flag(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def _steam_flags_given(args) -> list[str]:
    """The STEAM flags given on the command line (every one defaults to None / off)."""
    return [_flag(d) for d in [*_STEAM_VALUES, *_STEAM_SWITCHES] if getattr(args, d, None) not in (None, False)]


def _steam_config(args):
    """The ``SteamConfig`` of the STEAM flags, or of ``--steam-config FILE`` (which sets every field, so
    it refuses any STEAM flag given with it); its ``episode_steps`` and ``on_target`` are the env's."""
    import dataclasses

    from steam_jax.steam import SteamConfig

    given = {f: getattr(args, d) for d, f in _STEAM_VALUES.items() if getattr(args, d, None) is not None}
    given.update(v for d, v in _STEAM_SWITCHES.items() if getattr(args, d, False))
    # horizon 'full' is bounded by the episode; 'finish' removes predicted arrivals as the env does
    env = dict(episode_steps=getattr(args, "max_steps", 128), on_target=getattr(args, "on_target", "nothing"))
    path = getattr(args, "steam_config", None)
    if path is None:
        return SteamConfig(**given, **env)
    flags = _steam_flags_given(args)
    if flags:
        raise ValueError(f"--steam-config {path} sets every STEAM field; it conflicts with {', '.join(flags)}: "
                         "drop those flags (or write the setting into the file), or drop --steam-config")
    from steam_jax import tune

    return dataclasses.replace(tune.load_steam_config(path), **env)




def _policy_option(text: str):
    """``--policy-option KEY=VALUE``: the value read as a YAML scalar (2.0, true, null, a string)."""
    import yaml

    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key.strip(), yaml.safe_load(value)
    except yaml.YAMLError as e:
        raise argparse.ArgumentTypeError(f"{text!r}: the value is not a YAML scalar ({e})") from None


def _arm(args, alias: str, steam_cfg=None, sweep=()):
    """One arm from the policy, filter and action flags (``--policy``, ``--policy-option``, ...). A network
    policy without ``--dtype`` gets 'auto' (``registry.resolve_dtype``: bf16 on a CPU with bf16 arithmetic)."""
    from steam_jax.eval_plan import Arm
    from steam_jax.policies import registry

    dtype = args.dtype
    if dtype is None and registry.get(args.policy).dtypes:
        dtype = registry.AUTO
    return Arm(alias, policy=args.policy, options=dict(args.policy_option or ()), checkpoint=args.checkpoint,
               dtype=dtype, steam=steam_cfg, sweep=sweep, shield=args.shield, stall_escape=args.stall_escape,
               action_mode=args.action_mode, temperature=args.temperature, seed=args.seed)


def _plan(args, arms):
    """The plan of the flags: env, maps x ``--agents`` x ``--seeds``, ``arms``, ``--chunk-size``."""
    from steam_jax.env import EnvConfig
    from steam_jax.eval_plan import EvalPlan, make_specs

    env_config = EnvConfig(args.collision, args.on_target, args.max_steps, args.obs_radius)
    specs = make_specs(_select_maps(args), args.agents or [16], args.seeds)
    return EvalPlan(env_config, specs, tuple(arms), chunk_size=args.chunk_size)


def cmd_eval_config(args) -> int:
    """``steam-jax eval --config FILE.yaml``: every algorithm of a toolbox-style config. In a multi-process
    job every process loads the config and builds the same plan; process 0 alone writes ``--out-dir``."""
    from steam_jax import distributed, eval_config, evaluation, resumable

    if args.out:
        raise ValueError("with --config, results go to --out-dir (one <alias>.json per algorithm), not --out")
    if getattr(args, "dtype", None) is not None:  # not silently dropped: a config sets it per algorithm
        raise ValueError("--dtype applies to a single-policy eval; with --config give each network policy's "
                         "compute dtype in the YAML (algorithms.<alias>.dtype: bfloat16)")
    if args.policy_option:
        raise ValueError("--policy-option applies to a single-policy eval; with --config give each algorithm's "
                         "builder options in the YAML (algorithms.<alias>.options: {key: value})")
    steam_flags = _steam_flags_given(args) + [_flag(d) for d in ("steam_config", "steam", "compare_steam") if getattr(args, d)]
    if steam_flags:  # not silently dropped: a config gives each algorithm its own STEAM setting
        raise ValueError(f"{', '.join(steam_flags)} appl{'ies' if len(steam_flags) == 1 else 'y'} to a single-policy "
                         "eval; with --config give each algorithm's STEAM setting in the YAML "
                         "(algorithms.<alias>.steam: {alpha: 0.5, ...} or a file 'steam-jax tune' wrote)")
    if args.resume and not args.out_dir:
        raise ValueError("--resume needs --out-dir (the interrupted run's directory)")
    main_proc = distributed.is_main()  # in a multi-process job only process 0 prints and writes
    if main_proc:
        _check_out(args.out_dir, directory=True, what="--out-dir")
    plan = eval_config.load_plan(args.config, chunk_size=args.chunk_size)
    prepared = evaluation.prepare(plan)  # everything validated and built before any compute
    _agree(args, plan, prepared.record)  # a multi-process job: the same config on every process
    run = None
    if args.out_dir and main_proc:  # toolbox layout: out_dir/<alias>.json, each complete or absent (chunks in .partial)
        run = resumable.RunDir.open(args.out_dir, prepared.record, resume=args.resume, source=args.config)
    results = evaluation.evaluate(prepared, run=run, progress=not args.quiet and main_proc, devices=_devices(args))
    if not main_proc:
        return _worker_done()
    keys = evaluation.table_keys(plan.env.on_target, [a.policy for a in plan.arms])
    print(f"{len(plan.specs)} episodes per algorithm; mean ± 95% CI")
    print(evaluation.format_table(evaluation.summarize(results, keys=keys), keys=keys))
    return 0


def _devices(args):
    from steam_jax import distributed

    if distributed.is_multi_process():  # one job: the global mesh, every device of every process
        if getattr(args, "devices", None) not in (None, "all"):
            raise ValueError(f"--devices {args.devices}: a multi-process job shards over every device of every "
                             "process; give --devices all or leave it out")
        import jax

        return jax.devices()
    if getattr(args, "devices", None) in (None, "default", "1"):
        return None
    import jax

    if args.devices == "all":
        return jax.devices()
    try:
        k = int(args.devices)
    except ValueError:
        raise ValueError(f"--devices expects 'all' or a number, got {args.devices!r}")
    if k < 1 or k > len(jax.devices()):
        raise ValueError(f"--devices {k}: only {len(jax.devices())} device(s) visible")
    return jax.devices()[:k]


def _check_out(path, directory: bool = False, what: str = "--out") -> None:
    """Refuse an unwritable output path in seconds, before maps are built or anything is compiled."""
    if path:
        from steam_jax._io import check_writable

        check_writable(path, directory=directory, what=what)


def _agree(args, plan, record=None) -> None:
    """In a multi-process job, stop every process (JobMismatchError) unless all parsed the same
    arguments and built the same episodes (maps by content) and checkpoints; a no-op on one process.
    ``record``: the plan's record (``eval --config``: every arm, each checkpoint by content), compared too."""
    from steam_jax import distributed
    from steam_jax.eval_plan import checkpoint_record, episodes_record

    if not distributed.is_multi_process():
        return
    named = {"--" + k.replace("_", "-"): v for k, v in vars(args).items() if k not in ("process_id", "func")}
    named["maps"] = episodes_record(plan.specs)["maps"]
    if record is None:
        named["checkpoint"] = checkpoint_record(args.policy, args.checkpoint)
    else:
        named["plan"] = record
    distributed.check_same(named)


def _worker_done() -> int:
    import jax

    print(f"steam-jax: process {jax.process_index()} of {jax.process_count()} done (process 0 prints and "
          "writes the results)", file=sys.stderr)
    return 0


def _filter_suffix(args) -> str:
    """The filters in an arm's alias: '+cs-pibt', '+stall3'."""
    return ("+" + args.shield if args.shield not in (None, "none") else "") + (
        f"+stall{args.stall_escape}" if args.stall_escape else "")


def cmd_eval(args) -> int:
    if args.config:
        return cmd_eval_config(args)
    _steam_config(args)  # the STEAM flags are validated even when --steam is off, never silently ignored
    if args.steam_config and not args.compare_steam:
        args.steam = True  # a STEAM setting given as a file: the STEAM arm runs
    from steam_jax import distributed, evaluation, resumable

    if args.resume and not args.out:
        raise ValueError("--resume needs --out (the interrupted run's results file)")
    main_proc = distributed.is_main()  # in a multi-process job only process 0 prints and writes
    if main_proc:
        _check_out(args.out)
    suffix = _filter_suffix(args)
    arms = []
    if not args.steam or args.compare_steam:
        arms.append(_arm(args, args.policy + suffix))
    if args.steam or args.compare_steam:
        arms.append(_arm(args, args.policy + "-STEAM" + suffix, _steam_config(args)))
    plan = _plan(args, arms)
    _agree(args, plan)  # a multi-process job: same settings on every process, before any compile
    prepared = evaluation.prepare(plan)  # everything validated and built before any compute
    run = None
    if args.out and main_proc:  # finished chunks go to OUT.partial; --resume continues from it
        run = resumable.PartialRun.open(args.out, prepared.record, resume=args.resume)
        if run.num_done:
            print(f"resuming: {run.num_done} finished episode records in {run.path}")
    results = evaluation.evaluate(prepared, run=run, progress=not args.quiet and main_proc, devices=_devices(args))
    if not main_proc:
        return _worker_done()
    env_config = plan.env
    keys = evaluation.table_keys(env_config.on_target, [args.policy])
    rows = evaluation.summarize(results, keys=keys)
    print(
        f"{len(plan.specs)} episodes per algorithm; {env_config.collision_system} collisions, on_target="
        f"{env_config.on_target}, {env_config.max_episode_steps} steps; {results[0]['action_mode']} actions; "
        + (f"{results[0]['dtype']} compute; " if "dtype" in results[0] else "") + "mean ± 95% CI"
    )
    print(evaluation.format_table(rows, keys=keys))
    if run is not None:
        print(f"wrote {len(results)} episode records to {args.out}")
    return 0


def _floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}")


def _sweep_grid(args) -> dict:
    """``--alpha`` / ``--gamma-time`` / ``--gamma-dist`` (the last only when given) as a sweep grid."""
    grid = {"alpha": args.alpha, "gamma_time": args.gamma_time}
    if args.gamma_dist is not None:
        grid["gamma_dist"] = args.gamma_dist
    return grid


def cmd_sweep(args) -> int:
    import os

    from steam_jax import distributed, evaluation, resumable, sweep

    if args.resume and not args.out_dir:
        raise ValueError("--resume needs --out-dir (the interrupted sweep's directory)")
    main_proc = distributed.is_main()  # in a multi-process job only process 0 prints and writes
    if main_proc:
        _check_out(args.out_dir, directory=True, what="--out-dir")
    grid = _sweep_grid(args)
    labels, settings = sweep.grid_settings(grid)
    alias = args.policy + "-STEAM"
    plan = _plan(args, [_arm(args, alias, _steam_config(args), sweep=grid)])
    specs = plan.specs
    _agree(args, plan)
    prepared = evaluation.prepare(plan)  # everything validated and built before any compute
    run = None
    if args.out_dir and main_proc:  # finished chunks in DIR/sweep_results.json.partial, keyed on the plan (grid included)
        run = resumable.PartialRun.open(os.path.join(args.out_dir, "sweep_results.json"), prepared.record,
                                        resume=args.resume)
        if run.num_done:
            print(f"resuming: {run.num_done} finished episode records in {run.path}")
    results = evaluation.evaluate(prepared, run=run, progress=not args.quiet and main_proc, devices=_devices(args))
    if not main_proc:
        return _worker_done()
    rows = sweep.summarize_settings(results, labels, settings, alias)
    print(f"{len(settings)} settings x {len(specs)} episodes in one compiled function; mean ± 95% CI")
    print("| setting | episodes | CSR | ISR | SoC | makespan |\n|---|---|---|---|---|---|")
    for r in rows:
        cells = " | ".join(evaluation._fmt(k, r[k]) for k in ("CSR", "ISR", "SoC", "makespan"))
        print(f"| {r['label']} | {r['episodes']} | {cells} |")
    from steam_jax import report

    for line in report.steam_warnings(results):  # a setting whose STEAM dropped congestion points or corrections
        print(line)
    best = sweep.best_setting(rows)
    scores = "  ".join(f"{k} {evaluation._fmt(k, best[k])}" for k in ("CSR", "ISR", "SoC"))
    print(f"best: {best['label']}  {scores}")
    if args.out_dir:  # sweep_results.json is written by the run (run.finish), the summary after it
        summary = [{k: v for k, v in r.items()} for r in rows]
        evaluation.write_json_atomic(os.path.join(args.out_dir, "sweep_summary.json"),
                                     {"rows": summary, "best": best, "action_mode": results[0]["action_mode"]})
        sweep.plot_heatmaps(rows, "alpha", "gamma_time", os.path.join(args.out_dir, "sweep_heatmap.png"),
                            title=f"{alias}: {len(specs)} episodes per cell")
        print(f"wrote {args.out_dir}/sweep_results.json, sweep_summary.json, sweep_heatmap.png")
    return 0


def cmd_tune(args) -> int:
    """``steam-jax tune``: tuning split -> the pick by tune.RULE -> held-out validation -> ``--out``."""
    from steam_jax import tune
    from steam_jax.env import EnvConfig

    _check_out(args.out)
    grid = _sweep_grid(args)
    for field, values in args.grid or ():
        if field in ("alpha", "gamma_time", "gamma_dist"):
            raise ValueError(f"--grid {field}=...: sweep {field} with --{field.replace('_', '-')}")
        if field in grid:
            raise ValueError(f"--grid {field} is given twice")
        grid[field] = values
    suffix = _filter_suffix(args)
    setup = tune.TuneSetup(
        env=EnvConfig(args.collision, args.on_target, args.max_steps, args.obs_radius),
        family=tune.family(args.family, size=args.size, height=args.height, width=args.width, density=args.density),
        tuning=tune.Split(args.tune_first_seed, args.tune_maps), held_out=tune.Split(args.held_out_first_seed, args.held_out_maps),
        agents=tuple(args.agents or [16]), task_seeds=tuple(args.seeds), arm=_arm(args, args.policy + suffix),
        default=_steam_config(args), grid=grid, modules=tune.parse_modules(args.modules) if args.modules else (),
        chunk_size=args.chunk_size)
    doc = tune.run(setup, progress=not args.quiet, devices=_devices(args))
    tune.write(args.out, doc)
    print(tune.table_text(doc))
    print(f"wrote {args.out} (steam-jax eval --steam-config {args.out})")
    return 0


def cmd_render(args) -> int:
    import jax

    from steam_jax import evaluation, viz
    from steam_jax.env import EnvConfig

    _check_out(args.out)
    _check_out(args.gif, what="--gif")
    _steam_config(args)  # the STEAM flags are validated even when --steam is off
    args.steam = args.steam or bool(args.steam_config)  # a STEAM setting given as a file: STEAM plays
    env_config = EnvConfig(args.collision, args.on_target, args.max_steps, args.obs_radius)
    maps_ = _select_maps(args)
    name = next(iter(maps_))
    spec = evaluation.EpisodeSpec(name, maps_[name], (args.agents or [16])[0], args.seeds[0])
    task = evaluation.task_for_spec(spec, env_config)
    arm = evaluation.build_arm(_arm(args, args.policy, _steam_config(args) if args.steam else None), env_config)
    pol, filters, mode = arm.policy, arm.filters, arm.action_mode
    shield = "+" + args.shield if args.shield not in (None, "none") else ""
    title = (f"{name}, {spec.num_agents} agents, seed {spec.seed}, {args.policy}{'-STEAM' if args.steam else ''}"
             f"{shield}, {mode} actions")
    m = viz.render_episode(env_config, pol, task, jax.random.PRNGKey(args.seed), args.out, gif_path=args.gif,
                           title=title, action_mode=mode, temperature=args.temperature, filters=filters)
    print(f"{title}: CSR {m['CSR']:.0f} ISR {m['ISR']:.3f} SoC {m['SoC']:.0f} makespan {m['makespan']:.0f}")
    print(f"wrote {args.out}" + (f" and {args.gif}" if args.gif else ""))
    return 0


def cmd_demo(args) -> int:
    """The README's main job: a small real comparison with and without STEAM, plus one picture.

    With a MAPF-GPT checkpoint available (the shipped one, or $STEAM_JAX_MAPF_GPT_CHECKPOINT): MAPF-GPT
    with sampled actions (as the official policy acts) on 8 benchmark mazes with 16 agents; otherwise
    the greedy baseline on the same mazes with 16 and 32 agents.
    """
    import os

    try:
        from steam_jax.policies import mapf_gpt

        checkpoint = mapf_gpt.default_checkpoint()
    except FileNotFoundError:
        checkpoint = None  # e.g. a non-editable install without checkpoints/: the greedy baseline
    _check_out(args.out_dir, directory=True, what="--out-dir")
    if not 1 <= args.num_maps <= 128:
        raise ValueError(f"demo --num-maps must be in 1..128 (benchmark mazes), got {args.num_maps}")
    os.makedirs(args.out_dir, exist_ok=True)
    names = "|".join(f"validation-mazes-seed-{i:03d}" for i in range(args.num_maps))
    common = ["--benchmark", "mazes", "--map-names", names, "--max-steps", str(args.max_steps)]
    if checkpoint:
        # no --action-mode: MAPF-GPT's default is to sample, as the official inference does
        policy = ["--policy", "mapf-gpt", "--checkpoint", checkpoint]
        agents = args.agents or [16]
        print(f"demo: MAPF-GPT checkpoint {checkpoint} (sampled actions), with and without STEAM")
    else:
        policy = ["--policy", "greedy"]
        agents = args.agents or [16, 32]
        print("demo: no MAPF-GPT checkpoint found; greedy baseline with and without STEAM")
    agent_flags = [x for n in agents for x in ("--agents", str(n))]
    # --resume: a rerun after an interruption continues from results.json.partial
    argv = ["eval", *common, *agent_flags, *policy, "--compare-steam", "--resume",
            "--out", os.path.join(args.out_dir, "results.json")]
    if args.quiet:
        argv.append("--quiet")
    rc = main(argv)
    if rc:
        return rc
    rargs = ["render", *common[:2], "--map-names", "validation-mazes-seed-000", *common[4:], "--agents", str(agents[0]),
             *policy, "--steam", "--out", os.path.join(args.out_dir, "episode.svg")]
    return main(rargs)


def cmd_convert(args) -> int:
    _check_out(args.output, what="output")
    if args.source == "primal2":
        # input: an official PRIMAL2 TF1 checkpoint prefix (model-N.cptk), one of its files, or its dir
        from steam_jax.policies.primal2.convert import convert_tf_checkpoint

        convert_tf_checkpoint(args.input, args.output)
    else:
        from steam_jax.policies.mapf_gpt import convert_torch_checkpoint

        convert_torch_checkpoint(args.input, args.output)
    print(f"converted {args.input} -> {args.output}")
    return 0


def cmd_export(args) -> int:
    from steam_jax.policies.mapf_gpt.export import export_torch_checkpoint

    _check_out(args.output, what="output")  # before the input is read or torch is imported
    cfg, out = export_torch_checkpoint(args.input, args.output, to=args.to)
    print(f"exported {args.input} -> {out} ({args.to}: {cfg.n_layer} layers, {cfg.n_head} heads, {cfg.n_embd} wide)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="steam-jax", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    e = sub.add_parser("eval", help="evaluate a policy (optionally with STEAM) on a batch of episodes")
    e.add_argument("--config", help="a pogema-toolbox style YAML eval config (see steam_jax/eval_config.py)")
    e.add_argument("--out-dir", help="with --config: write <alias>.json per algorithm here")
    _add_common(e)
    _add_distributed(e)
    e.add_argument("--out", help="write per-episode results (pogema-toolbox JSON layout); finished chunks are "
                   "kept in OUT.partial until the run completes")
    e.add_argument("--resume", action="store_true", help="continue an interrupted run from OUT.partial (same settings)")
    e.add_argument("--compare-steam", action="store_true", help="run with and without STEAM side by side")
    e.add_argument("--steam", action="store_true", help="wrap the policy with STEAM")
    e.set_defaults(func=cmd_eval)

    sw = sub.add_parser("sweep", help="STEAM hyper-parameter grid in one compiled function (vmap over params)")
    _add_common(sw)
    _add_distributed(sw)
    _add_grid(sw)
    sw.add_argument("--out-dir", help="write results JSON, summary and heatmap PNG here; finished chunks are kept in "
                    "DIR/sweep_results.json.partial until the sweep completes")
    sw.add_argument("--resume", action="store_true",
                    help="continue an interrupted sweep from DIR/sweep_results.json.partial (same settings and grid)")
    sw.set_defaults(func=cmd_sweep)

    tu = sub.add_parser("tune", help="tune STEAM's params and modules on generated maps, validate the pick on held-out "
                        "maps, write a --steam-config file")
    fam = tu.add_argument_group("map family (generated; never the benchmark sets)")
    fam.add_argument("--family", required=True, metavar="NAME",
                     help="random, maze or primal2-maze (the generators of --generator with a seed)")
    fam.add_argument("--size", type=int, default=20, help="side length (primal2-maze: PRIMAL2's world size) (default: %(default)s)")
    fam.add_argument("--height", type=int, default=None, help="map height (default: --size)")
    fam.add_argument("--width", type=int, default=None, help="map width (default: --size)")
    fam.add_argument("--density", type=float, default=0.3, help="obstacle density (default: %(default)s)")
    fam.add_argument("--tune-maps", type=int, default=8, help="maps of the tuning split (default: %(default)s)")
    fam.add_argument("--tune-first-seed", type=int, default=10000,
                     help="the tuning split's maps have seeds S.. (>= 128; default: %(default)s)")
    fam.add_argument("--held-out-maps", type=int, default=8, help="maps of the held-out split (default: %(default)s)")
    fam.add_argument("--held-out-first-seed", type=int, default=20000,
                     help="the held-out split's maps have seeds S.., disjoint from the tuning seeds (default: %(default)s)")
    _add_common(tu, maps=False)
    _add_grid(tu)
    tu.add_argument("--grid", type=_grid_entry, action="append", default=None, metavar="FIELD=A,B,...",
                    help="sweep another traced STEAM param too: penalty, phi_scale, tie_margin, eps or conflict_cost (repeatable)")
    tu.add_argument("--modules", default=None, metavar="SETS",
                    help="module sets to try, comma-separated, each 'all' or '+'-joined spatial/temporal/emergent, e.g. "
                         "all,spatial+emergent (one compiled arm each; default: the default setting's)")
    tu.add_argument("--out", required=True, help="the tuned setting and how it was found (JSON; eval --steam-config FILE)")
    tu.set_defaults(func=cmd_tune)

    r = sub.add_parser("render", help="animated SVG (and GIF) of one episode, with STEAM overlays")
    _add_common(r)
    r.add_argument("--steam", action="store_true", help="wrap the policy with STEAM (draws its diagnostics)")
    r.add_argument("--out", default="episode.svg", help="SVG path (default: %(default)s)")
    r.add_argument("--gif", default=None, help="also write a GIF here")
    r.set_defaults(func=cmd_render)

    d = sub.add_parser("demo", help="the shipped MAPF-GPT checkpoint with and without STEAM on 8 benchmark mazes, "
                       "plus one rendered episode")
    d.add_argument("--out-dir", default="steam_jax_demo",
                   help="where results.json and episode.svg go (default: %(default)s)")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    # size knobs for smoke tests (tests/test_cli_e2e.py); the demo's documented size is the default
    d.add_argument("--num-maps", type=int, default=8, help=argparse.SUPPRESS)
    d.add_argument("--agents", type=int, action="append", default=None, help=argparse.SUPPRESS)
    d.add_argument("--max-steps", type=int, default=128, help=argparse.SUPPRESS)
    d.set_defaults(func=cmd_demo)

    from steam_jax.train.cli import add_parsers

    add_parsers(sub)  # data, train, finetune, data-primal2, data-primal2-recovery, train-primal2

    c = sub.add_parser("convert", help="convert an official MAPF-GPT .pt (or, with --from primal2, a PRIMAL2 "
                       "TF1 checkpoint) to the project format")
    c.add_argument("--from", dest="source", choices=["mapf-gpt", "primal2"], default="mapf-gpt",
                   help="mapf-gpt: IN is a PyTorch .pt (needs [convert]); primal2: IN is a TF1 checkpoint "
                   "prefix such as model-31300.cptk (needs [tf])")
    c.add_argument("input", help="the official checkpoint (.pt, or the TF1 prefix with --from primal2)")
    c.add_argument("output", help="the project checkpoint to write (.msgpack)")
    c.set_defaults(func=cmd_convert)

    x = sub.add_parser("export", help="export a project MAPF-GPT checkpoint to the official PyTorch format")
    x.add_argument("--to", required=True, choices=["mapf-gpt-torch"],
                   help="mapf-gpt-torch: {'model': state_dict, 'model_args'} as the official inference loads it")
    x.add_argument("input", help="project checkpoint (.msgpack)")
    x.add_argument("output", help="output .pt (not MAPF-GPT-2M/6M/85M/DDG-2M.pt: the official code downloads those)")
    x.set_defaults(func=cmd_export)
    return p


def _add_grid(e) -> None:
    """The swept STEAM params of ``sweep`` and ``tune``."""
    e.add_argument("--alpha", type=_floats, default=[0.0, 0.3, 1.0], help="comma-separated values (default: 0,0.3,1)")
    e.add_argument("--gamma-time", type=_floats, default=[0.0, 4.0, 8.0], help="comma-separated values (default: 0,4,8)")
    e.add_argument("--gamma-dist", type=_floats, default=None, help="comma-separated values (default: fixed)")


def _grid_entry(text: str):
    """``--grid FIELD=A,B,...`` -> (field, [A, B, ...])."""
    field, sep, values = text.partition("=")
    if not sep or not field.strip():
        raise argparse.ArgumentTypeError(f"expected FIELD=A,B,..., got {text!r}")
    return field.strip(), _floats(values)


def _add_distributed(e) -> None:
    """One job over P processes (jax.distributed; docs/distributed.md). Unset values come from the
    cluster environment (SLURM under srun, Open MPI, Kubernetes, TPU) or JAX_COORDINATOR_ADDRESS."""
    g = e.add_argument_group("multi-process job (docs/distributed.md)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="process 0's address and a free port")
    g.add_argument("--num-processes", type=int, default=None, metavar="P", help="number of processes in the job")
    g.add_argument("--process-id", type=int, default=None, metavar="I", help="0..P-1; process 0 writes the results")
    g.add_argument("--distributed", action="store_true",
                   help="join a job whose unset parameters come from the cluster environment (srun, mpirun)")
    g.add_argument("--init-timeout", type=int, default=300, metavar="S",
                   help="seconds for all processes to join before the job stops (default 300)")
    g.add_argument("--heartbeat-timeout", type=int, default=100, metavar="S",
                   help="seconds after which a silent process is declared dead and the job stops (default 100)")


def _add_common(e, maps: bool = True) -> None:
    """The episode, policy, STEAM and filter flags; ``maps``: the map source flags too (tune has its own)."""
    if maps:
        _add_maps(e)
    _add_policy(e)


def _add_maps(e) -> None:
    src = e.add_argument_group("maps (exactly one source)")
    src.add_argument("--maps", help="a pogema-toolbox maps.yaml file or a MovingAI .map file")
    src.add_argument("--benchmark", choices=["random", "mazes", "warehouse"], help="regenerated POGEMA benchmark set")
    src.add_argument("--generator", choices=["random", "maze", "primal2-maze", "warehouse"], help="generate maps with seeds 0..K-1")
    src.add_argument("--size", type=int, default=20, help="generator side length (default: %(default)s)")
    src.add_argument("--height", type=int, default=None, help="generator map height (default: --size)")
    src.add_argument("--width", type=int, default=None, help="generator map width (default: --size)")
    src.add_argument("--density", type=float, default=0.3, help="generator obstacle density (default: %(default)s)")
    src.add_argument("--num-maps", type=int, default=8, help="generator: number of maps K (default: %(default)s)")
    src.add_argument("--map-names", help="regular expression the whole map name must match")


def _add_policy(e) -> None:
    e.add_argument("--agents", type=int, action="append", help="number of agents (repeatable; default: 16)")
    e.add_argument("--seeds", type=_parse_seeds, default=[0], help="task seeds: A:B (B exclusive), A or A,B,C (default: 0)")
    e.add_argument("--policy", default="greedy", choices=_policy_names(),
                   help="the policy to run (default: %(default)s)")
    e.add_argument("--checkpoint", help="MAPF-GPT or PRIMAL2 checkpoint (project format); default: the shipped one")
    e.add_argument("--policy-option", type=_policy_option, action="append", default=None, metavar="KEY=VALUE",
                   help="a keyword of the policy's builder, e.g. beta=1.5 for greedy (repeatable; the value is read "
                        "as YAML)")
    e.add_argument("--dtype", default=None, choices=["float32", "bfloat16", "auto"],
                   help="MAPF-GPT / PRIMAL2 network compute dtype (default auto: MAPF-GPT in bfloat16 = bf16 x bf16 "
                        "-> f32 matmuls on a CPU with AVX512-BF16 / AMX-BF16, float32 otherwise and for PRIMAL2; "
                        "docs/cpu_stack.md); refused for greedy / lacam")
    e.add_argument("--max-steps", type=int, default=128, help="episode length limit (default: %(default)s)")
    e.add_argument("--collision", default="soft", choices=["soft", "priority", "block_both"],
                   help="POGEMA collision system (default: %(default)s)")
    e.add_argument("--on-target", default="nothing", choices=["nothing", "finish", "restart"],
                   help="what an agent on its goal does: stays (nothing), leaves the map (finish) or gets its "
                        "next goal (restart, lifelong) (default: %(default)s)")
    e.add_argument("--obs-radius", type=int, default=5, help="observation radius (default: %(default)s)")
    e.add_argument("--action-mode", default=None, choices=["argmax", "sample"],
                   help="default: the policy's own (mapf-gpt samples, as the official inference; greedy/lacam argmax)")
    e.add_argument("--temperature", type=float, default=1.0,
                   help="softmax temperature with --action-mode sample (default: %(default)s)")
    e.add_argument("--seed", type=int, default=0, help="PRNG seed for sampling policies / filters (default: %(default)s)")
    e.add_argument("--chunk-size", type=int, default=64, help="episodes per jitted call (default: %(default)s)")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.add_argument("--devices", default=None, help="'all' (or a count): shard episodes over devices")
    st = e.add_argument_group("STEAM (unset: SteamConfig's default)")
    st.add_argument("--steam-config", default=None, metavar="FILE",
                    help="the whole STEAM setting from a file 'steam-jax tune --out' wrote (every SteamConfig field; "
                         "its episode length and on_target follow the env); refused together with any other STEAM flag")
    from steam_jax.steam.config import SteamConfig

    defaults = SteamConfig()
    for dest, (field, kw, text) in _STEAM_VALUE_FLAGS.items():  # default None: SteamConfig's own, stated here
        st.add_argument(_flag(dest), default=None, **kw, help=f"{text} (default: {getattr(defaults, field)})")
    st.add_argument("--steam-swaps", action="store_true", help="also predict edge-swap conflicts (default: off, as the paper)")
    st.add_argument("--no-spatial", action="store_true", help="switch off STEAM's spatial re-routing (default: on)")
    st.add_argument("--steam-paper-rule", action="store_true",
                    help="keep every re-route, as the paper (default: keep a re-route only if it pays in the predicted "
                         "paths, docs/steam.md)")
    st.add_argument("--no-temporal", action="store_true", help="switch off STEAM's temporal delays (default: on)")
    st.add_argument("--no-emergent", action="store_true",
                    help="switch off STEAM's emergent (crowding) correction (default: on)")
    sh = e.add_argument_group("action filters")
    sh.add_argument("--shield", default=None, choices=["none", *_filter_names()], help="CS-PIBT collision shield (default: none)")
    sh.add_argument("--stall-escape", type=int, default=0, metavar="K",
                    help="random valid move after K stalled steps (default: %(default)s = off)")


def _policy_names() -> list[str]:
    """``--policy`` choices: the registered policies (``steam_jax.policies.registry.register``)."""
    from steam_jax.policies import registry

    return list(registry.names())


def _filter_names() -> list[str]:
    """``--shield`` choices besides 'none': the registered filters (``shields.register_filter``)."""
    from steam_jax.shields import filter_names

    return list(filter_names())


def _join_job(argv):
    """``eval`` / ``sweep`` with multi-process flags: join the ``jax.distributed`` job now, before the
    full parser is built (its imports start a JAX backend, after which no job can be joined)."""
    if not argv or argv[0] not in ("eval", "sweep"):
        return None
    early = argparse.ArgumentParser(prog=f"steam-jax {argv[0]}", add_help=False, allow_abbrev=False)
    _add_distributed(early)
    ns, _ = early.parse_known_args(argv[1:])
    if not (ns.distributed or ns.coordinator or ns.num_processes is not None or ns.process_id is not None):
        return None
    from steam_jax import distributed

    return distributed.initialize(ns.coordinator, ns.num_processes, ns.process_id,
                                  init_timeout=ns.init_timeout, heartbeat_timeout=ns.heartbeat_timeout)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        job = _join_job(argv)
    except ValueError as e:
        print(f"steam-jax: error: {e}", file=sys.stderr)
        return 2
    args = build_parser().parse_args(argv)
    if job is None and (getattr(args, "coordinator", None) or getattr(args, "num_processes", None) is not None
                        or getattr(args, "process_id", None) is not None):
        print("steam-jax: error: write --coordinator / --num-processes / --process-id in full", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except ValueError as e:
        print(f"steam-jax: error: {e}", file=sys.stderr)
        if job is not None and job.num_processes > 1 and not getattr(e, "collective", False):
            _abandon_job(2)  # an error of this process alone: the others stop on the missed heartbeats
        return 2
    except BaseException as e:
        if job is not None and job.num_processes > 1:
            from steam_jax import distributed

            if isinstance(e, distributed.ProcessFailedError):  # another process failed: say which, no traceback
                print(f"steam-jax: error: {e}", file=sys.stderr)
                _abandon_job(1)
            import traceback

            traceback.print_exc()
            _abandon_job(1)
        raise


def _abandon_job(code: int):
    """Leave a multi-process job at once. A normal exit would wait in jax's shutdown barrier for
    processes that wait in a collective for this one; without heartbeats they stop within
    --heartbeat-timeout s, naming this process."""
    import os

    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    sys.exit(main())
