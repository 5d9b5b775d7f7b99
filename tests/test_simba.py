"""Tests for simba.py: init behaviour, gradient flow with depth, shapes, RSNorm, ensembles, jit/vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import simba

KINDS = ("simba", "plain_critic", "plain_actor", "mlp")
IN, OUT, H = 6, 3, 32  # the small config all tests share, so that few kernels are compiled
apply_jit = jax.jit(simba.apply)
apply_ensemble_jit = jax.jit(simba.apply_ensemble)
SHAPE = (2, 4, IN)  # the input shape most tests share (two batch dims)


def batch(seed, shape=SHAPE, scale=1.0):
    return (scale * np.random.default_rng(seed).standard_normal(shape)).astype(np.float32)


def member(params, i):
    return jax.tree.map(lambda a: np.asarray(a)[i], params)


def weight_leaves(params):
    """The weight matrices ('w' leaves); biases and LN parameters are constants at init."""
    flat = jax.tree.flatten_with_path(params)[0]
    return [leaf for path, leaf in flat if getattr(path[-1], "key", None) == "w"]


# ---------------------------------------------------------------- numpy reference forward passes

def np_ln(p, x):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + 1e-6) * np.asarray(p["scale"]) + np.asarray(p["bias"])


def np_dense(p, x):
    return x @ np.asarray(p["w"], np.float64) + np.asarray(p["b"], np.float64)


def np_forward(params, x, kind):
    silu = lambda z: z / (1 + np.exp(-z))
    gelu = lambda z: 0.5 * z * (1 + np.tanh(np.sqrt(2 / np.pi) * (z + 0.044715 * z**3)))
    elu = lambda z: np.where(z > 0, z, np.expm1(np.minimum(z, 0)))
    x = np.asarray(x, np.float64)
    if kind == "simba":
        h = np_dense(params["proj"], x)
        for b in params["blocks"]:
            h = h + np_dense(b["w2"], silu(np_dense(b["w1"], np_ln(b["ln"], h))))
        return np_dense(params["head"], np_ln(params["ln"], h))
    if kind == "mlp":
        L = params["layers"]
        assert set(params) == {"layers"} and len(L) == 3
        h = np.maximum(np_dense(L[0], x), 0.0)
        h = np.maximum(np_dense(L[1], h), 0.0)
        return np_dense(L[2], h)
    L, N = params["layers"], params["norms"]
    if kind == "plain_critic":
        h = np_ln(N[0], np_dense(L[0], x))
        h = gelu(np_ln(N[1], np_dense(L[1], h)))
        h = gelu(np_ln(N[2], np_dense(L[2], h)))
        h = np_ln(N[3], np_dense(L[3], h))
        return np_dense(L[4], h)
    h = elu(np_ln(N[0], np_dense(L[0], x)))
    h = elu(np_ln(N[1], np_dense(L[1], h)))
    return np_dense(L[2], h)


@pytest.mark.parametrize("kind", KINDS)
def test_forward_matches_numpy_reference(kind):
    rng = np.random.default_rng(0)
    p = simba.init(jax.random.key(0), IN, OUT, hidden=H, kind=kind)
    # Non-trivial LN parameters and biases so that their placement is tested too.
    p = jax.tree.map(lambda a: np.asarray(a) + 0.1 * rng.standard_normal(a.shape).astype(np.float32), p)
    x = batch(1, scale=2.0)
    np.testing.assert_allclose(apply_jit(p, x), np_forward(p, x, kind), rtol=1e-4, atol=1e-5)


# ---------------------------------------------------------------- init behaviour

block_jit = jax.jit(simba.simba_block)


def test_blocks_near_identity_at_init():
    p = simba.init(jax.random.key(0), IN, OUT, hidden=H, num_blocks=4)
    x = batch(1, (1024, H))
    norm = lambda a: np.linalg.norm(np.asarray(a, np.float64), axis=-1)
    for block in p["blocks"]:
        ratio = norm(block_jit(block, x) - x) / norm(x)
        # Bound: ||W2 SiLU(W1 LN x)|| <= 0.1 ||LN x|| (W1 has orthonormal rows, |SiLU z| <= |z|,
        # ||W2||_op = 0.1), and ||LN x|| = sqrt(H) ~ ||x|| for unit-variance x; measured ~0.03.
        bound = 0.1 * norm(np_ln(block["ln"], x)) / norm(x)
        assert np.all(ratio <= bound * (1 + 1e-4))
        assert ratio.max() < 0.12
        assert ratio.mean() > 0.005  # the block is not dead (W2 is not zero)


def test_block_bound_holds_along_forward_pass():
    # The same bound on the hidden stream the network actually sees (not unit variance).
    p = simba.init(jax.random.key(2), IN, OUT, hidden=H, num_blocks=6)
    h = np_dense(p["proj"], batch(3, (128, IN))).astype(np.float32)
    for block in p["blocks"]:
        out = np.asarray(block_jit(block, h))
        bound = 0.1 * np.linalg.norm(np_ln(block["ln"], h), axis=-1)
        assert np.all(np.linalg.norm(out - h, axis=-1) <= bound * (1 + 1e-4))
        h = out


def test_out_scale_scales_only_the_head():
    for kind in KINDS:
        a = simba.init(jax.random.key(0), IN, OUT, hidden=H, kind=kind)
        b = simba.init(jax.random.key(0), IN, OUT, hidden=H, kind=kind, out_scale=0.01)
        head = (lambda q: q["head"]["w"]) if kind == "simba" else (lambda q: q["layers"][-1]["w"])
        np.testing.assert_allclose(head(b), 0.01 * head(a), rtol=1e-6)
        np.testing.assert_array_equal(weight_leaves(a)[0], weight_leaves(b)[0])


# ---------------------------------------------------------------- gradient flow with depth

def _plain_mlp_init(key, in_dim, out_dim, hidden, depth):
    dims = [in_dim] + [hidden] * (depth + 1) + [out_dim]
    keys = jax.random.split(key, len(dims) - 1)
    xavier = jax.nn.initializers.xavier_uniform()  # variance 1/H on the H x H layers, like lecun
    return [{"w": xavier(k, (a, b)), "b": jnp.zeros((b,))} for k, a, b in zip(keys, dims[:-1], dims[1:])]


def _plain_mlp(ps, x):  # projection, `depth` x (Dense, SiLU), head: no residual, no normalisation
    h = x @ ps[0]["w"] + ps[0]["b"]
    for p in ps[1:-1]:
        h = jax.nn.silu(h @ p["w"] + p["b"])
    return h @ ps[-1]["w"] + ps[-1]["b"]


def test_gradient_reaches_first_layer_at_depth():
    x, g = batch(1, (256, IN)), batch(2, (OUT,))

    simba_p = {d: simba.init(jax.random.key(0), IN, OUT, hidden=H, num_blocks=d) for d in (1, 2, 8, 16)}
    plain_p = {d: _plain_mlp_init(jax.random.key(0), IN, OUT, H, d) for d in (1, 8, 16)}

    @jax.jit  # one program for all depths: cheaper to compile than many eager ops or one per depth
    def first_layer_grad_norms(simba_p, plain_p):
        s = {d: jax.grad(lambda q: jnp.mean(simba.apply(q, x) @ g))(p)["proj"]["w"] for d, p in simba_p.items()}
        pl = {d: jax.grad(lambda q: jnp.mean(_plain_mlp(q, x) @ g))(p)[0]["w"] for d, p in plain_p.items()}
        return jax.tree.map(jnp.linalg.norm, (s, pl))

    s, pl = jax.tree.map(float, first_layer_grad_norms(simba_p, plain_p))
    for d in (8, 16):
        for shallow in (1, 2):
            assert 0.5 < s[d] / s[shallow] < 2.0, s  # measured 1.1-1.5 over seeds
    assert pl[8] / pl[1] < 0.1 and pl[16] / pl[1] < 1e-2, pl  # measured ~1e-2 and ~3e-5
    assert s[8] / pl[8] > 20 and s[16] / pl[16] > 1e3, (s, pl)


# ---------------------------------------------------------------- shapes, dtypes, keys, counts

@pytest.mark.parametrize("kind", KINDS)
def test_shapes_and_dtypes(kind):
    p = simba.init(jax.random.key(0), IN, OUT, hidden=H, kind=kind)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(p))
    for lead in [(), (5,), (2, 4), (2, 3, 4)]:
        y = jax.eval_shape(simba.apply, p, jax.ShapeDtypeStruct(lead + (IN,), jnp.float32))
        assert y.shape == lead + (OUT,) and y.dtype == jnp.float32
    x = batch(0)
    y = apply_jit(p, x)
    assert y.shape == SHAPE[:-1] + (OUT,) and y.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(y)))
    # Leading dims are batch dims: the same as applying to the flattened rows.
    np.testing.assert_allclose(y.reshape(-1, OUT), apply_jit(p, x.reshape(-1, IN)), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("kind", KINDS)
def test_same_key_same_params_different_key_different(kind):
    a = simba.init(jax.random.key(0), IN, OUT, hidden=H, kind=kind)
    b = simba.init(jax.random.key(0), IN, OUT, hidden=H, kind=kind)
    c = simba.init(jax.random.key(1), IN, OUT, hidden=H, kind=kind)
    assert jax.tree.structure(a) == jax.tree.structure(c)
    jax.tree.map(np.testing.assert_array_equal, a, b)
    for wa, wc in zip(weight_leaves(a), weight_leaves(c)):
        assert not np.allclose(wa, wc)


def test_num_params_hand_count():
    # Shapes only (eval_shape), so no kernels are compiled for this config.
    count = lambda **kw: simba.num_params(jax.eval_shape(lambda k: simba.init(k, 3, 2, hidden=8, **kw),
                                                         jax.random.key(0)))
    # simba: proj 3*8+8 | block: LN 2*8, W1 8*32+32, W2 32*8+8 | final LN 2*8 | head 8*2+2
    assert count(num_blocks=1, expansion=4) == 32 + (16 + 288 + 264) + 16 + 18 == 634
    assert count(num_blocks=3) == 634 + 2 * 568
    assert count(num_blocks=1, expansion=2) == 634 - 2 * (8 * 16 + 8)
    # plain_critic: 32 + 3 * (8*8+8) + 18 + 4 LNs * 16; plain_actor: 32 + 72 + 18 + 2 LNs * 16
    assert count(kind="plain_critic") == 330
    assert count(kind="plain_actor") == 154
    # mlp (no LNs): 3*8+8 | 8*8+8 | 8*2+2
    assert count(kind="mlp") == 32 + 72 + 18 == 122
    # On real arrays, the shared config: proj 6*32+32 | 2 x (64 + 32*128+128 + 128*32+32) | 64 | 32*3+3
    p = simba.init(jax.random.key(0), IN, OUT, hidden=H)
    assert simba.num_params(p) == 224 + 2 * (64 + 4224 + 4128) + 64 + 99 == 17219


def test_unknown_kind_raises():
    with pytest.raises(ValueError):
        simba.init(jax.random.key(0), 3, 2, kind="resnet")


# ---------------------------------------------------------------- ensembles, jit, vmap

@pytest.mark.parametrize("kind", ["simba", "plain_critic"])
def test_ensemble_equals_per_member(kind):
    key = jax.random.key(3)
    ens = simba.init_ensemble(key, 2, IN, OUT, hidden=H, kind=kind)
    x = batch(4)
    y = apply_ensemble_jit(ens, x)
    assert y.shape == (2,) + SHAPE[:-1] + (OUT,)
    for i, k in enumerate(jax.random.split(key, 2)):
        ref = simba.init(k, IN, OUT, hidden=H, kind=kind)
        jax.tree.map(lambda u, v: np.testing.assert_allclose(u, v, rtol=1e-6, atol=1e-7), member(ens, i), ref)
        np.testing.assert_allclose(y[i], apply_jit(member(ens, i), x), rtol=1e-5, atol=1e-6)


def test_ensemble_members_differ():
    ens = simba.init_ensemble(jax.random.key(0), 2, IN, OUT, hidden=H)
    for w in weight_leaves(ens):
        assert not np.allclose(w[0], w[1])
    y = apply_ensemble_jit(ens, batch(0))
    assert not np.allclose(y[0], y[1])


@pytest.mark.parametrize("kind", KINDS)
def test_jit_and_vmap_match_eager(kind):
    p = simba.init(jax.random.key(0), IN, OUT, hidden=H, kind=kind)
    x = batch(1)
    eager = simba.apply(p, x)
    np.testing.assert_allclose(apply_jit(p, x), eager, rtol=1e-5, atol=1e-5)
    # vmap over the leading batch axis (under jit: one program rather than many batched eager ops).
    vmapped = jax.jit(jax.vmap(simba.apply, in_axes=(None, 0)))(p, x)
    np.testing.assert_allclose(vmapped, eager, rtol=1e-5, atol=1e-5)
    if kind == "simba":  # eager ensemble apply, once
        ens = simba.init_ensemble(jax.random.key(2), 2, IN, OUT, hidden=H, kind=kind)
        np.testing.assert_allclose(apply_ensemble_jit(ens, x), simba.apply_ensemble(ens, x), rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------- RSNorm

def test_rsnorm_matches_numpy_over_uneven_stream():
    rng = np.random.default_rng(0)
    size, eps0 = 5, 1e-4
    loc, scale = np.array([3.0, -5.0, 0.5, 10.0, -2.0]), np.array([2.0, 0.5, 1.0, 3.0, 0.1])
    batches = [rng.normal(loc, scale, (n, size)).astype(np.float32) for n in (1, 7, 100, 3)]
    state, update = simba.rsnorm_init(size), jax.jit(simba.rsnorm_update)
    np.testing.assert_array_equal(state.mean, 0.0)
    np.testing.assert_array_equal(state.var, 1.0)
    np.testing.assert_allclose(state.count, eps0)
    seen = []
    for b in batches:
        state = update(state, b)
        seen.append(b)
        data = np.concatenate(seen).astype(np.float64)
        n = len(data)
        # Pooled statistics of the prior (eps0 pseudo-samples, mean 0, var 1) and the data seen.
        mean = data.sum(0) / (eps0 + n)
        var = (eps0 * (1.0 + mean**2) + ((data - mean) ** 2).sum(0)) / (eps0 + n)
        np.testing.assert_allclose(state.mean, mean, rtol=1e-5)
        np.testing.assert_allclose(state.var, var, rtol=1e-5)
        np.testing.assert_allclose(state.count, eps0 + n, rtol=1e-6)
    # Without the prior this is numpy's mean/var; the prior shifts them by O(eps0 * (1 + mean^2) / n).
    np.testing.assert_allclose(state.mean, data.mean(0), rtol=1e-5)
    np.testing.assert_allclose(state.var, data.var(0), rtol=1e-5, atol=2 * eps0 * (1 + loc.max() ** 2) / n)


def test_rsnorm_update_flattens_leading_dims():
    b = batch(0, (4, 25, 3)) + 2.0
    s0 = simba.rsnorm_init(3)
    a, c = simba.rsnorm_update(s0, b), simba.rsnorm_update(s0, b.reshape(100, 3))
    jax.tree.map(lambda u, v: np.testing.assert_allclose(u, v, rtol=1e-6), a, c)


def test_rsnorm_apply_formula_and_clipping():
    state = simba.RSNormState(jnp.array([1.0, -2.0, 0.0]), jnp.array([4.0, 0.25, 1e-6]), jnp.array(10.0))
    x = jnp.array([[1.0, -2.0, 0.0], [41.0, -1.0, 1e-3], [-39.0, -3.0, -1.0]])
    y = simba.rsnorm_apply(state, x, clip=5.0)
    m, v = np.asarray(state.mean, np.float64), np.asarray(state.var, np.float64)
    expected = np.clip((np.asarray(x, np.float64) - m) / np.sqrt(v + 1e-8), -5.0, 5.0)
    np.testing.assert_allclose(y, expected, rtol=1e-5)
    assert np.any(np.abs(expected) == 5.0) and np.any(np.abs(expected) < 5.0)
    np.testing.assert_allclose(y[2, 0], -5.0)  # (-39 - 1) / 2 = -20, clipped
    np.testing.assert_allclose(y[1, 1], 2.0)   # (-1 + 2) / 0.5, inside the clip
    np.testing.assert_allclose(simba.rsnorm_apply(state, x)[2, 2], -10.0)  # default clip 10


# ---------------------------------------------------------------- bf16 copies (--compute-dtype bfloat16)

@pytest.mark.parametrize("kind", KINDS)
def test_bfloat16_copies_compute_in_bf16_close_to_float32(kind):
    """apply on simba.cast(params, bf16) runs its matmuls in bf16 and returns float32 within bf16's rounding of
    the float32 network; gradients with respect to the copies follow the float32 gradients; casting float32 to
    float32 changes nothing."""
    p = simba.init(jax.random.key(0), IN, OUT, hidden=H, kind=kind)
    low = simba.cast(p, jnp.bfloat16)
    assert {leaf.dtype for leaf in jax.tree.leaves(low)} == {jnp.dtype(jnp.bfloat16)}
    for a, b in zip(jax.tree.leaves(simba.cast(p, jnp.float32)), jax.tree.leaves(p), strict=True):
        np.testing.assert_array_equal(a, b)
    x = batch(1, scale=2.0)
    y32, y16 = apply_jit(p, x), apply_jit(low, x)
    assert y16.dtype == jnp.float32 and y16.shape == y32.shape
    err = float(jnp.max(jnp.abs(y16 - y32)) / jnp.max(jnp.abs(y32)))
    assert 1e-4 < err < 3e-2, err  # bf16 keeps 8 significant bits (2^-8 = 0.4 %), and it is not float32
    dots = [e for e in jax.make_jaxpr(simba.apply)(low, x).jaxpr.eqns if e.primitive.name == "dot_general"]
    assert dots and all(v.aval.dtype == jnp.bfloat16 for e in dots for v in e.invars)
    loss = lambda q: jnp.sum(jnp.square(simba.apply(q, x)))  # noqa: E731
    g32, g16 = jax.grad(loss)(p), jax.grad(loss)(low)
    flat32 = np.concatenate([np.ravel(g) for g in jax.tree.leaves(g32)])
    flat16 = np.concatenate([np.ravel(np.asarray(g, np.float32)) for g in jax.tree.leaves(g16)])
    cosine = flat32 @ flat16 / np.linalg.norm(flat32) / np.linalg.norm(flat16)
    assert cosine > 0.999, cosine


def test_mlp_init_is_jaxrl_m_default_init():
    """kind="mlp" as jaxrl_m's MLP: variance_scaling(1, fan_avg, uniform) weights, i.e. uniform on
    +-sqrt(6 / (fan_in + fan_out)), and zero biases, on every layer (head scale 1 here)."""
    p = simba.init(jax.random.key(3), 40, 24, hidden=64, kind="mlp")
    for layer, (a, b) in zip(p["layers"], [(40, 64), (64, 64), (64, 24)]):
        w, limit = np.asarray(layer["w"]), np.sqrt(6.0 / (a + b))
        assert w.shape == (a, b) and np.abs(w).max() <= limit and np.abs(w).max() > 0.95 * limit
        np.testing.assert_allclose(w.var(), limit**2 / 3, rtol=0.15)  # uniform(-l, l) has variance l^2 / 3
        np.testing.assert_array_equal(np.asarray(layer["b"]), 0.0)


def test_all_finite_is_false_for_one_nan_or_inf_anywhere_in_the_tree():
    params = simba.init(jax.random.PRNGKey(0), 5, 2, hidden=8, num_blocks=1)
    assert bool(simba.all_finite(params))
    for bad in (np.nan, np.inf, -np.inf):
        leaves, treedef = jax.tree.flatten(params)
        leaves[-1] = leaves[-1].at[(0,) * leaves[-1].ndim].set(bad)  # one element of the last leaf
        assert not bool(simba.all_finite(jax.tree.unflatten(treedef, leaves))), bad
    assert not bool(jax.jit(simba.all_finite)({"a": jnp.ones(3), "b": jnp.array([1.0, np.nan])}))
