"""Multi-process jobs (jax.distributed over gloo CPU collectives): two local processes give the
single-process records episode for episode; bad input stops the job in bounded time with a message.

Every job runs in subprocesses (a process joins a job before its JAX backend starts); ports are free
ports picked at run time; shapes are tiny (8x8 maps, 4 agents, 12 steps)."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import textwrap
import time

import pytest

from conftest import host_devices_env
from steam_jax import distributed

TINY = ["--max-steps", "12", "--quiet", "--agents", "4"]
ENV = dict(os.environ, JAX_PLATFORMS="cpu")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cli(args, cwd, **kw):
    return subprocess.Popen([sys.executable, "-m", "steam_jax.cli", *args], cwd=cwd, env=ENV, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)


def _job(port, n=2, init=20, heartbeat=20):
    return ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n),
            "--init-timeout", str(init), "--heartbeat-timeout", str(heartbeat)]


def _strip(records):  # wall-clock fields differ between runs
    return [{**r, "metrics": {k: v for k, v in r["metrics"].items() if not k.startswith("runtime")}} for r in records]


def test_two_processes_give_the_single_process_records(tmp_path):
    """Sampled greedy + CS-PIBT: 3 episodes (an odd count, padded to 4 over the 2-device mesh), two
    of them the same task, so identical records need each episode's own key (STEAM over two
    processes: the config test below)."""
    from steam_jax import maps

    a, b = maps.random_map(1, 8, 8, 0.3), maps.random_map(2, 8, 8, 0.3)
    (tmp_path / "maps.yaml").write_text(f"A: |-\n{textwrap.indent(a, '  ')}\nB: |-\n{textwrap.indent(b, '  ')}\n"
                                        f"A2: |-\n{textwrap.indent(a, '  ')}\n")
    args = ["eval", "--maps", "../maps.yaml", *TINY, "--action-mode", "sample", "--shield", "cs-pibt",
            "--seed", "3", "--out", "r.json"]
    dirs = [tmp_path / d for d in ("one", "p0", "p1")]
    for d in dirs:
        d.mkdir()
    port = _port()
    procs = [_cli(args, dirs[0])] + [_cli([*args, *_job(port), "--process-id", str(i)], dirs[1 + i]) for i in (0, 1)]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    one = json.loads((dirs[0] / "r.json").read_text())
    two = json.loads((dirs[1] / "r.json").read_text())
    assert os.listdir(dirs[2]) == []  # process 1 writes nothing
    assert "process 1 of 2 done" in outs[2][1]
    assert [r["env_grid_search"]["map_name"] for r in one] == ["A", "B", "A2"]
    assert _strip(two) == _strip(one)
    # the keys are really used: the repeated task ran differently under its own key
    assert one[0]["metrics"] != one[2]["metrics"] and all(r["action_mode"] == "sample" for r in one)


CONFIG = ("maps: {{generator: random, size: 8, count: 3}}\nenvironment: {{max_episode_steps: 12, num_agents: 4, seed: {seed}}}\n"
          "algorithms:\n  g: {{name: greedy, action_mode: sample}}\n"
          "  s: {{name: greedy, steam: {{spatial: false, temporal: false}}, stall_escape: 2, action_mode: sample, seed: 3}}\n")


def test_a_config_over_two_processes_gives_the_single_process_files(tmp_path):
    """``eval --config`` in a 2-process job: every process loads the config and builds the same plan,
    process 0 alone writes DIR/<alias>.json, equal to a one-process run's (3 episodes: padded over the
    2-device mesh). A config whose content differs between the processes (same arguments, same path)
    stops the job before any compute, naming the plan."""
    dirs = [tmp_path / d for d in ("one", "p0", "p1")]
    for d in dirs:
        d.mkdir()
        (d / "c.yaml").write_text(CONFIG.format(seed=0))
    args = ["eval", "--config", "c.yaml", "--out-dir", "out", "--quiet"]
    port = _port()
    procs = [_cli([*args, *_job(port), "--process-id", str(i)], dirs[1 + i]) for i in (0, 1)]
    from steam_jax import cli  # the one-process run, here (this process is no job)

    assert cli.main(["eval", "--config", str(dirs[0] / "c.yaml"), "--out-dir", str(dirs[0] / "out"), "--quiet"]) == 0
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    assert "process 1 of 2 done" in outs[1][1] and not (dirs[2] / "out").exists()  # process 1 writes nothing
    for alias in ("g", "s"):
        one = json.loads((dirs[0] / "out" / f"{alias}.json").read_text())
        two = json.loads((dirs[1] / "out" / f"{alias}.json").read_text())
        assert len(one) == 3 and _strip(two) == _strip(one)
    assert json.loads((dirs[1] / "out" / "config_fingerprint.json").read_text())["plan"] == \
        json.loads((dirs[0] / "out" / "config_fingerprint.json").read_text())["plan"]

    (dirs[2] / "c.yaml").write_text(CONFIG.format(seed=1))
    port = _port()
    procs = [_cli([*args[:-3], "--out-dir", "again", *_job(port), "--process-id", str(i)], dirs[1 + i]) for i in (0, 1)]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 2, err[-2000:]
        assert "differ between processes: process(es) [1] disagree with process 0 in plan" in err, err[-2000:]
    assert not (dirs[1] / "again").exists()


def test_unreachable_coordinator_and_missing_process_stop_with_a_message(tmp_path):
    timeout = 3
    lone1 = _cli(["eval", "--generator", "random", "--size", "8", "--num-maps", "1", *TINY, "--out", "r.json",
                  *_job(_port(), init=timeout), "--process-id", "1"], tmp_path)
    lone0 = _cli(["eval", "--generator", "random", "--size", "8", "--num-maps", "1", *TINY, "--out", "r.json",
                  *_job(_port(), init=timeout), "--process-id", "0"], tmp_path)
    t0 = time.monotonic()
    (_, err1), (_, err0) = lone1.communicate(timeout=120), lone0.communicate(timeout=120)
    assert time.monotonic() - t0 < timeout + 40  # python + jax start, then the join deadline: no hang
    assert lone1.returncode == 2 and re.search(r"process 1 of 2: coordinator 127\.0\.0\.1:\d+ unreachable", err1), err1
    assert lone0.returncode == 2 and "process 0 of 2: the job did not assemble within 3 s" in err0, err0
    assert os.listdir(tmp_path) == []


def test_processes_with_different_arguments_stop_before_compute(tmp_path):
    port = _port()
    base = ["eval", "--generator", "random", "--size", "8", "--num-maps", "2", *TINY, "--out", "r.json", *_job(port)]
    procs = [_cli([*base, "--process-id", "0", "--seeds", "0:2"], tmp_path),
             _cli([*base, "--process-id", "1", "--seeds", "0:3"], tmp_path)]
    errs = [p.communicate(timeout=120)[1] for p in procs]
    for p, err in zip(procs, errs):
        assert p.returncode == 2, err[-2000:]
        assert "differ between processes: process(es) [1] disagree with process 0 in --seeds" in err, err[-2000:]
    assert os.listdir(tmp_path) == []


def test_a_dead_process_stops_the_job_naming_it(tmp_path):
    hb = 3
    port = _port()
    base = ["eval", "--generator", "random", "--size", "8", "--num-maps", "2", *TINY, "--steam", "--out", "r.json",
            *_job(port, heartbeat=hb)]
    p0 = _cli([*base, "--process-id", "0"], tmp_path)
    p1 = _cli([*base, "--process-id", "1"], tmp_path)
    assert "process 1 of 2 joined" in p1.stderr.readline()
    p1.kill()
    t0 = time.monotonic()
    _, err = p0.communicate(timeout=120)
    assert time.monotonic() - t0 < hb + 30
    assert p0.returncode != 0
    # Process 0 names the silent process one of two ways, whichever jax delivers first: the coordination
    # service's abort (jax 0.7: '/job:jax_worker/replica:0/task:1', 0.10: '1') or, when process 0 is
    # waiting at one of our barriers, ProcessFailedError.
    service = re.search(r"unhealthy \(stopped sending heartbeats\):\s*(/job:jax_worker/replica:0/task:)?1\s", err)
    ours = "steam-jax: error: process 0 of 2: process(es) [1] of 2 stopped sending heartbeats" in err
    assert service or ours, err[-3000:]
    if ours:
        assert "Traceback" not in err, err[-3000:]
    assert not (tmp_path / "r.json").exists()
    p1.wait()


def test_a_failed_barrier_names_the_dead_process():
    """The coordination service's texts (jax 0.10 and 0.7), as process 0 receives them at a barrier."""
    j010 = ("INTERNAL: Barrier failed because: task is set to ERROR: UNAVAILABLE: Task 1 heartbeat timeout. "
            "This indicates that the remote task has failed ...\nBarrier Id: steam_jax:check_same:0::0, Task: 1")
    msg = distributed._failed_process_message(j010, "check_same", 0, 2)
    assert msg.startswith("process 0 of 2: process(es) [1] of 2 stopped sending heartbeats (died or hung) "
                          "while this one waited at 'check_same'; the job is stopped"), msg
    j07 = "UNAVAILABLE: heartbeat timeout for /job:jax_worker/replica:0/task:2"
    assert "process(es) [2] of 3 stopped sending heartbeats" in distributed._failed_process_message(j07, "to_host", 0, 3)
    # a barrier that timed out names no task: say so rather than guess
    msg = distributed._failed_process_message("DEADLINE_EXCEEDED: Barrier timed out. Id: steam_jax:to_host:3", "to_host", 1, 2)
    assert msg.startswith("process 1 of 2: another process did not reach the barrier"), msg


def test_python_api_over_a_mesh_pads_and_keeps_every_key(tmp_path):
    """``distributed.batch_rollout`` / ``sweep_rollout`` over 2 host devices (B = 3 padded to 4)
    equal ``runner``'s on one device, with sampled actions."""
    script = textwrap.dedent(
        """
        import json, jax, numpy as np
        from steam_jax import distributed, evaluation, maps, runner
        from steam_jax.env import EnvConfig
        from steam_jax.policies.greedy import make_greedy_policy
        assert len(jax.devices()) == 2
        cfg = EnvConfig("soft", "nothing", 8, 5)
        specs = evaluation.make_specs({f"m{s}": maps.random_map(s, 8, 8, 0.3) for s in range(3)}, [4], [0])
        tasks = evaluation.stack_tasks([evaluation.task_for_spec(s, cfg) for s in specs])
        keys = jax.random.split(jax.random.PRNGKey(0), 3)
        pol = make_greedy_policy()
        grid = {"beta": jax.numpy.asarray([1.0, 4.0])}
        mesh = distributed.episode_mesh()
        eq = lambda r, g: all(np.array_equal(np.asarray(r[k]), g[k]) for k in r)
        ref = jax.jit(lambda p: runner.sweep_rollout(cfg, pol, p, tasks, keys, action_mode="sample").metrics)(grid)
        got = distributed.sweep_rollout(cfg, pol, grid, tasks, keys, mesh=mesh, action_mode="sample")
        # one setting of the grid as a plain batch: row 1 of the one-device sweep
        got1 = distributed.batch_rollout(cfg, pol, {"beta": grid["beta"][1]}, tasks, keys, mesh=mesh, action_mode="sample")
        print(json.dumps([eq(ref, got), list(got["SoC"].shape), eq({k: v[1] for k, v in ref.items()}, got1),
                          bool(np.any(np.asarray(ref["SoC"][0]) != np.asarray(ref["SoC"][1])))]))
        """
    )
    env = host_devices_env(2)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    same, shape, batch_same, beta_matters = json.loads(out.stdout.strip().splitlines()[-1])
    assert same and shape == [2, 3] and batch_same and beta_matters


def test_bad_job_arguments_are_refused_before_joining():
    for args, msg in [(("nohost", 2, 0), "expects HOST:PORT"), (("h:99999", 2, 0), "port must be in 1..65535"),
                      (("h:1", 0, 0), "--num-processes must be >= 1"), (("h:1", 2, 2), "--process-id 2 is not below"),
                      (("h:1", 2, -1), "--process-id must be >= 0")]:
        with pytest.raises(ValueError, match=re.escape(msg)):
            distributed.validate_args(*args, 10, 10)
    with pytest.raises(ValueError, match="--init-timeout must be >= 1"):
        distributed.validate_args("h:1", 2, 0, 0, 10)
    # a started backend (this test process has one) can no longer join a job
    import jax

    jax.devices()
    with pytest.raises(ValueError, match="before any JAX backend starts"):
        distributed.initialize("127.0.0.1:1", 2, 0)


LATE_GATHER = textwrap.dedent(
    """
    import sys, time, json
    from steam_jax import distributed
    pid = int(sys.argv[2])
    distributed.initialize(sys.argv[1], 2, pid, init_timeout=90, heartbeat_timeout=20, announce=False)
    import jax, numpy as np
    mesh = distributed.episode_mesh()
    x = distributed.put(np.arange(4, dtype=np.int32), distributed.episode_sharding(mesh))
    if pid == 1:
        time.sleep(40)  # > gloo's 30 s rendezvous timeout
    print(json.dumps(distributed.to_host(x).tolist()), flush=True)
    """
)


@pytest.fixture(scope="module", autouse=True)
def late_gather_job(tmp_path_factory):
    """The job of the last test, started when the module starts: it mostly sleeps, so its 40 s run
    beside this module's other tests instead of after them (the suite's wall time is its budget)."""
    port, cwd = _port(), tmp_path_factory.mktemp("late_gather")
    ps = [subprocess.Popen([sys.executable, "-c", LATE_GATHER, f"127.0.0.1:{port}", str(i)], env=ENV, text=True,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=cwd) for i in range(2)]
    yield ps
    for p in ps:
        if p.poll() is None:
            p.kill()
            p.communicate()


def test_processes_reaching_the_gather_far_apart_still_gather(late_gather_job):
    """A process that finishes its episodes minutes after the others (uneven STEAM work) must not
    fail the job: gloo's own rendezvous gives up after ~30 s, so ``to_host`` waits at a
    coordination-service barrier first. Here process 1 arrives 40 s late; both get the whole array."""
    outs = [p.communicate(timeout=240) for p in late_gather_job]
    for p, (out, err) in zip(late_gather_job, outs):
        assert p.returncode == 0, err[-3000:]
        assert json.loads(out.strip().splitlines()[-1]) == [0, 1, 2, 3]
