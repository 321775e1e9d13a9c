"""experiments/bench/steam_roofline.py (the H100 estimate on paper): its arguments are checked before any
work, the stage iterations it derives from live counts follow ``cost2go.staged_while``'s rule, and its
loop counters count what the real loops run; the HLO text parser it shares with
``mapf_gpt_profile`` (``_hlo``) reads a hand-written module."""

from __future__ import annotations

import pytest
from conftest import assert_refused, load_experiment


@pytest.fixture(scope="module")
def rl():
    return load_experiment("bench/steam_roofline.py", "steam_roofline")


@pytest.mark.parametrize("argv, message", [
    (["--cells", "random64,mazes"], "unknown cells"),
    (["--arms", "greedy,astar"], "unknown arms"),
    (["--episodes", "100", "--trip-episodes", "8"], "multiple of --trip-episodes"),
    (["--trip-episodes", "0"], "--trip-episodes must be >= 1"),
    (["--gpt-trip-model", "n_layer=1"], "--gpt-trip-model needs"),
    (["--gpt-trip-model", "wide"], "--gpt-trip-model takes"),
])
def test_bad_arguments_stop_before_any_work(rl, argv, message, capsys):
    assert_refused(rl.parse_args, argv, message, capsys)


def test_stage_iterations_by_hand(rl):
    # buffers of 16, 4 and 1 items: stage 0 while > 4 alive, stage 1 while > 1, stage 2 until none
    assert rl.stage_iterations([10, 10, 6, 3, 3, 1], [16, 4, 1]) == [3, 2, 1]
    assert rl.stage_iterations([3, 1], [16, 4, 1]) == [0, 1, 1]  # a stage may run no iteration
    assert rl.stage_iterations([], [8, 2]) == [0, 0]
    with pytest.raises(ValueError, match="increase"):
        rl.stage_iterations([3, 4], [16, 4])
    with pytest.raises(ValueError, match="exceed"):
        rl.stage_iterations([20], [16, 4])


def test_counted_staged_loop_matches_the_rule_and_the_real_buffers(rl):
    import jax
    import jax.numpy as jnp

    from steam_jax import cost2go

    def step(items, alive, shared):  # item i lives i + 1 iterations
        left = jnp.where(alive, items - 1, items)
        return left, left > 0, shared

    orig = cost2go._staged_while
    with rl.Loops("count") as loops:
        out = jax.jit(lambda c: cost2go.staged_while(step, c, c > 0, (), shrink=4, stages=3)[0])(
            jnp.arange(1, 65, dtype=jnp.int32))
        jax.block_until_ready(out)
        jax.effects_barrier()
    assert cost2go._staged_while is orig  # restored on exit
    (name,) = loops.staged
    (alive,) = loops.invocations(name)
    assert alive == list(range(64, 0, -1))
    # buffers of 64, 16 and 4 items: 48 iterations on 64 (alive 64..17), 12 on 16, 4 on 4
    assert rl.stage_iterations(alive, [64, 16, 4]) == [48, 12, 4]
    buffers = [b for b, _, _ in loops.staged[name]]
    assert [buffers.count(s) for s in (64, 16, 4)] == [48, 12, 4]


def test_a_vmapped_loop_counts_its_batched_iterations(rl):
    import jax
    import jax.numpy as jnp
    from jax import lax

    def f(n):
        return lax.while_loop(lambda c: c < n, lambda c: c + 1, jnp.int32(0))

    orig = lax.while_loop
    with rl.Loops("count") as loops:
        assert lax.while_loop is not orig
        jax.block_until_ready(jax.jit(jax.vmap(f))(jnp.array([3, 5, 2], jnp.int32)))
        jax.effects_barrier()
    assert list(loops.iterations.values()) == [5] and list(loops.executions.values()) == [1]
    assert lax.while_loop is orig  # restored on exit


HLO = """HloModule jit_f, entry_computation_layout={(f32[4]{0}, s32[2]{0})->(f32[4]{0}, s32[])}

%fused_add (param_0: f32[4], param_1: f32[4]) -> f32[4] {
  %param_0 = f32[4]{0} parameter(0)
  %param_1 = f32[4]{0} parameter(1)
  ROOT %add.1 = f32[4]{0} add(f32[4]{0} %param_0, f32[4]{0} %param_1), metadata={op_name="jit(f)/add"}
}

%pick (p: bf16[2,3]) -> bf16[2,3] {
  ROOT %p = bf16[2,3]{1,0} parameter(0)
}

ENTRY %main.9 (x: f32[4], i: s32[2]) -> (f32[4], s32[]) {
  %x = f32[4]{0} parameter(0)
  %i = s32[2]{0} parameter(1)
  %fusion = f32[4]{0} fusion(f32[4]{0} %x, f32[4]{0} %x), kind=kLoop, calls=%fused_add, metadata={op_name="jit(f)/add"}
  %c = s32[] constant(3)
  %cond = pred[] compare(s32[] %c, s32[] %c), direction=LT
  %sel = bf16[2,3]{1,0} conditional(pred[] %cond), branch_computations={%pick, %pick.1}
  ROOT %tuple.2 = (f32[4]{0}, s32[]) tuple(f32[4]{0} %fusion, s32[] %c)
}
"""


def test_hlo_parser_reads_a_hand_written_module(rl):
    import _hlo  # beside the script, on sys.path once it is loaded

    comps, entry = _hlo.parse(HLO)
    assert list(comps) == ["fused_add", "pick", "main.9"] and entry == "main.9"
    assert [x.name for x in comps["fused_add"]] == ["param_0", "param_1", "add.1"]
    fusion = comps["main.9"][2]
    assert (fusion.name, fusion.op, fusion.shape, fusion.operands) == ("fusion", "fusion", "f32[4]{0}", ["x", "x"])
    assert _hlo.called(fusion.attrs, "calls") == ["fused_add"] and 'op_name="jit(f)/add"' in fusion.attrs
    assert _hlo.called(comps["main.9"][5].attrs, "branch_computations") == ["pick", "pick.1"]
    assert _hlo.called(fusion.attrs, "body") == []
    root = comps["main.9"][-1]
    assert (root.op, root.shape, root.operands) == ("tuple", "(f32[4]{0}, s32[])", ["fusion", "c"])
    assert root.line.startswith("  ROOT %tuple.2 = ")
    # f32[4] + s32[] = 16 + 4 bytes; bf16[2,3] = 12; pred[] = 1; a token holds none
    assert [_hlo.shape_bytes(s) for s in (root.shape, "bf16[2,3]{1,0}", "pred[]", "token[]")] == [20, 12, 1, 0]


def test_traffic_reads_what_a_kernel_touches(rl):
    import jax
    import jax.numpy as jnp

    x = jax.ShapeDtypeStruct((1000, 1000), jnp.float32)
    idx = jax.ShapeDtypeStruct((10,), jnp.int32)

    def both(fn, *args):
        compiled = jax.jit(fn).lower(*args).compile()
        return rl.traffic(compiled), compiled.cost_analysis()["bytes accessed"]

    # an elementwise kernel reads x once and writes its output, as XLA counts
    (touched, kernels), xla = both(lambda x: x * 2 + x * 3, x)
    assert touched == xla == 2 * 4_000_000 and kernels == 1
    # a gather of 10 rows reads those rows and the indices; XLA counts the whole operand
    (touched, _), xla = both(lambda x, i: x[i], x, idx)
    assert touched == 40_000 + 40 + 40_000 and xla > 4_000_000
