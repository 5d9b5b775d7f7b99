"""benchmarks/update_bench.py's matmul FLOP count (the numerator of its achieved TFLOP/s), against counts by hand:
2 x rows x fan-in x fan-out per dense layer, the backward pass's two products per layer, scan and cond bodies."""

import importlib.util
import pathlib
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import simba
from test_simba import weight_leaves

_spec = importlib.util.spec_from_file_location(
    "update_bench", pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "update_bench.py")
update_bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(update_bench)
matmul_flops = update_bench.matmul_flops


def count(fn, *args):
    return matmul_flops(jax.make_jaxpr(fn)(*args))


def test_products_vmap_scan_cond_and_while():
    a, b = jnp.ones((3, 4)), jnp.ones((4, 5))
    assert count(jnp.matmul, a, b) == 2 * 3 * 4 * 5
    assert count(lambda x, y: jnp.einsum("bij,bjk->bik", x, y), jnp.ones((7, 3, 4)), jnp.ones((7, 4, 5))) == 7 * 120
    assert count(jax.vmap(jnp.matmul, (0, None)), jnp.ones((6, 3, 4)), b) == 6 * 120
    assert count(lambda x: jax.lax.scan(lambda c, _: (c @ b @ b.T, None), x, None, length=9)[0], a) == 9 * 2 * 120
    for pred, flops in ((True, 120), (False, 0)):  # a Python bool: a literal index, the branch taken
        assert count(lambda x: jax.lax.cond(pred, lambda x: x @ b, lambda x: x[:, :1] + jnp.zeros((3, 5)), x),
                     a) == flops
    assert count(lambda p, x: jax.lax.cond(p, lambda x: x @ b, lambda x: x[:, :1] + jnp.zeros((3, 5)), x),
                 True, a) == 120  # a traced index: the largest branch
    assert count(lambda x: jax.lax.while_loop(lambda c: c[0, 0] < 3, lambda c: c + 1, x), a) == 0
    with pytest.raises(ValueError, match="while_loop"):
        count(lambda x: jax.lax.while_loop(lambda c: c[0, 0] < 3, lambda c: c @ jnp.eye(4), x), a)


@pytest.mark.parametrize("kind", simba.KINDS)
def test_network_forward_and_gradient_match_the_layer_shapes(kind):
    """Forward: 2 N sum(fan-in x fan-out) over the weight matrices. Gradient with respect to the parameters only:
    the forward, dW = h^T dy for every layer, and dh = dy W^T for every layer but the first (x needs none)."""
    rows, in_dim = 8, 6
    params = simba.init(jax.random.PRNGKey(0), in_dim, 3, hidden=16, num_blocks=2, expansion=2, kind=kind)
    weights = weight_leaves(params)
    (first,) = [w.size for w in weights if w.shape[0] == in_dim]  # the input layer (SimBa's proj, the stacks' first)
    per_row = 2 * sum(w.size for w in weights)
    x = jnp.ones((rows, in_dim))
    assert count(simba.apply, params, x) == rows * per_row
    assert count(jax.grad(lambda p: simba.apply(p, x).sum()), params) == rows * (3 * per_row - 2 * first)
    ensemble = simba.init_ensemble(jax.random.PRNGKey(1), 2, in_dim, 3, hidden=16, num_blocks=2, expansion=2,
                                   kind=kind)
    assert count(simba.apply_ensemble, ensemble, x) == 2 * rows * per_row  # twin networks under vmap


def test_flowrl_update_count_is_linear_in_the_batch():
    """Every product of the update is per sample, so doubling the batch doubles the count exactly (XLA's cost
    analysis, which the benchmark used before, did not: docs/BENCHMARKS.md 4.12)."""
    counts = [update_bench.bench("flowrl", b, scan=1, repeats=1, rows=64, time_it=False, hidden=16, expansion=1,
                                 critic_blocks=1, actor_blocks=1, value_blocks=1)["matmul_flop_per_update"]
              for b in (8, 16)]
    assert counts[0] > 100_000 and counts[1] == 2 * counts[0]


def _leaves_close(a, b, **kw):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), **kw)


def test_guarded_timing_runs_the_chunk_guard_and_checks_the_scan():
    """--guard 1 times the updates as the script's chunk runs them (timed_program: updates_per_step at a time, the
    warm-up's select after each such batch, the chunk's non-finite guard at the end). On a tiny SAC the guarded
    program ends where the unguarded one does (finite updates after the warm-up: nothing undone) and, with the
    warm-up lasting past the call, at its start (every batch undone by the warm-up's select). With a NaN learning
    rate, whose Adam steps make the parameters NaN, the guard puts the whole learner back to the call's start, where
    the unguarded program ends non-finite. bench times it; a scan that is not a multiple of updates_per_step is
    refused before anything is compiled."""
    tiny = dict(hidden=8, expansion=1, critic_blocks=1, actor_blocks=1, updates_per_step=2)
    key = jax.random.PRNGKey(3)
    args, learner, one_update = update_bench.make_update("sac", 8, rows=64, **tiny)
    guarded, plain = (update_bench.timed_program(args, one_update, 4, guard) for guard in (True, False))
    (out, loss), (ref, ref_loss) = guarded(learner, key, 0), plain(learner, key, 0)
    assert loss.shape == (4,) and np.all(np.isfinite(loss))
    np.testing.assert_allclose(loss, ref_loss, rtol=1e-5)
    _leaves_close(out, ref, rtol=1e-5, atol=1e-6)
    assert int(out.opt_state["critic"][0].count) == 4 and int(out.opt_state["actor"][0].count) == 4  # frequency 1
    warm, _ = guarded(learner, key, 10)  # warmup_until past the call's 2 batched steps
    _leaves_close(warm, learner, rtol=0, atol=0)

    args, learner, one_update = update_bench.make_update("sac", 8, rows=64, learning_rate=float("nan"), **tiny)
    guarded, plain = (update_bench.timed_program(args, one_update, 4, guard) for guard in (True, False))
    (undone, loss), (poisoned, _) = guarded(learner, key, 0), plain(learner, key, 0)
    assert np.isfinite(loss[0]) and not np.all(np.isfinite(loss))  # the first update's loss, then NaN parameters
    assert not all(np.all(np.isfinite(x)) for x in jax.tree.leaves(poisoned.params))
    _leaves_close(undone, learner, rtol=0, atol=0)

    result = update_bench.bench("sac", 8, scan=4, repeats=1, guard=True, rows=64, **tiny)
    assert result["guard"] and result["finite"] and result["ms_per_update"] > 0
    with pytest.raises(ValueError, match="multiple of updates_per_step"):
        update_bench.bench("sac", 8, scan=3, repeats=1, guard=True, rows=64, **tiny)


def _plane(name, lines):
    return SimpleNamespace(name=name, lines=[SimpleNamespace(name=n, events=[SimpleNamespace(
        name=k, start_ns=s, duration_ns=d) for k, s, d in events]) for n, events in lines])


def test_trace_summary_counts_device_stream_kernels_once():
    """Per update: kernel time summed, busy time as the union of intervals (two streams overlapping count once),
    span first start to last end; matmul kernels recognised by name; host planes and derived lines left out."""
    gpu = _plane("/device:GPU:0", [
        ("Stream #13(Compute)", [("sm90_xmma_gemm_bf16", 0, 4_000_000), ("loop_fusion_3", 5_000_000, 2_000_000)]),
        ("Stream #14(Compute)", [("input_reduce_fusion", 1_000_000, 2_000_000)]),  # inside the gemm's interval
        ("XLA Ops", [("dot.1", 0, 9_000_000)])])  # a derived line: the same time again, not counted
    host = _plane("/host:CPU", [("python", [("PjitFunction", 0, 50_000_000)])])
    q = update_bench.trace_summary([host, gpu], updates=2)
    assert q["kernel_ms_per_update"] == 4.0 and q["busy_ms_per_update"] == 3.0 and q["span_ms_per_update"] == 3.5
    assert q["matmul_share_of_kernel_time"] == 0.5 and q["kernels_per_update"] == 1.5
    assert q["top_kernels_ms_per_update"][0] == ["sm90_xmma_gemm_bf16", 2.0]
    assert q["lines"] == ["Stream #13(Compute)", "Stream #14(Compute)"]
    assert update_bench.trace_summary([host], updates=1) is None  # a CPU trace has no device plane
    only = _plane("/device:GPU:0", [("kernels", [("cutlass_80_tensorop", 0, 1_000_000)])])  # no "Stream" line
    assert update_bench.trace_summary([only], updates=1)["matmul_share_of_kernel_time"] == 1.0


def test_profile_traces_the_timed_program(tmp_path):
    """--profile writes a trace of the timed program and reports its summary (None on a CPU, no device plane)."""
    tiny = dict(rows=64, hidden=8, expansion=1, critic_blocks=1, actor_blocks=1)
    result = update_bench.bench("sac", 8, scan=2, repeats=1, profile_dir=str(tmp_path), **tiny)
    assert pathlib.Path(result["trace"]).is_file() and str(tmp_path) in result["trace"]
    assert result["profile"] is None and result["finite"]
