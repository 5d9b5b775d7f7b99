"""Networks shared by every algorithm script: SimBa residual MLPs, the plain FlowRL stacks, RSNorm.

Parameters are plain pytrees (dicts/lists of float32 arrays, no Python scalars as leaves), so they
pass through jax.jit, jax.vmap, optax and jax.tree.map. `apply` works out the architecture from the
keys present: {"proj", "blocks", "ln", "head"} is SimBa; {"layers", "norms"} is a plain stack
(5 layers: critic, 3 layers: actor); {"layers"} alone is the ReLU MLP.

Notation: Dense(x) = x W + b, LN(x) = g * (x - mu(x)) / sqrt(sigma^2(x) + 1e-6) + beta over the last
axis (learnable g = 1, beta = 0 at init; eps 1e-6 as flax's default, used by FlowRL and SimBa).

kind="simba" (Lee et al. 2024, SimBa, with SiLU):
    h_0     = Dense_proj(x)                                       in -> hidden
    h_{l+1} = h_l + W2_l SiLU(W1_l LN_l(h_l) + b1_l) + b2_l       hidden -> e*hidden -> hidden
    y       = Dense_head(LN(h_L))                                 hidden -> out
  Init: orthogonal weights, zero biases; gain 1 for proj and W1, gain 0.1 for W2 (so each block is
  near the identity: ||h_{l+1} - h_l|| <= 0.1 ||LN(h_l)|| = 0.1 sqrt(hidden) at init, because W1 has
  orthonormal rows, |SiLU(z)| <= |z| and ||W2||_op = 0.1), gain `out_scale` for the head.
kind="plain_critic" (FlowRL critic/value):
    Dense, LN, Dense, LN, GELU, Dense, LN, GELU, Dense, LN, Dense   (GELU: tanh approximation)
kind="plain_actor" (FlowRL policy):
    Dense, LN, ELU, Dense, LN, ELU, Dense
kind="mlp" (jaxrl_m's MLP, HumanoidBench's SAC: two hidden layers, no layer norm):
    Dense, ReLU, Dense, ReLU, Dense
  Plain and MLP init: Xavier-uniform weights (the last one times `out_scale`), zero biases.

Mixed precision: `apply` computes in its parameters' dtype, so `apply(cast(params, bf16), x)` runs bf16 matmuls
and activations (layer-norm statistics in float32, float32 output) on bf16 copies of float32 parameters.

RSNorm (SimBa's running statistics normalisation, as gym's RunningMeanStd): state (mean, var, count)
starts at (0, 1, 1e-4); a batch with mean m_b, population variance v_b, size n merges by Chan et al.:
    d = m_b - mean, N = count + n, mean' = mean + d n / N,
    var' = (var count + v_b n + d^2 count n / N) / N, count' = N,
and normalisation is clip((x - mean) / sqrt(var + eps), -clip, clip).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

LN_EPS = 1e-6
KINDS = ("simba", "plain_critic", "plain_actor", "mlp")
_orthogonal = jax.nn.initializers.orthogonal
_xavier = jax.nn.initializers.xavier_uniform()


def _fold(key, i):
    """Layer i's key (fold_in, so that e.g. proj/head keys do not depend on num_blocks)."""
    return jax.random.fold_in(key, i)


def _dense_init(key, d_in, d_out, w_init, scale=1.0):
    w = w_init(key, (d_in, d_out), jnp.float32)
    w = w if scale == 1.0 else scale * w  # (skips an eager op when unscaled)
    return {"w": w, "b": jnp.zeros((d_out,), jnp.float32)}


def _ln_init(d):
    return {"scale": jnp.ones((d,), jnp.float32), "bias": jnp.zeros((d,), jnp.float32)}


def _dense(p, x):
    return x @ p["w"] + p["b"]


def _ln(p, x):
    """Computed in float32 whatever x's dtype (bf16 statistics lose too much), returned in x's dtype."""
    h = x.astype(jnp.float32)
    mu = jnp.mean(h, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(h - mu), axis=-1, keepdims=True)
    return ((h - mu) * jax.lax.rsqrt(var + LN_EPS) * p["scale"] + p["bias"]).astype(x.dtype)


def init(key, in_dim: int, out_dim: int, hidden: int = 512, num_blocks: int = 2, expansion: int = 4,
         kind: str = "simba", out_scale: float = 1.0) -> dict:
    """Parameters of one network mapping (..., in_dim) -> (..., out_dim); see the module docstring."""
    if kind not in KINDS:
        raise ValueError(f"unknown kind {kind!r}; expected one of {KINDS}")
    if kind == "simba":
        blocks = [{
            "ln": _ln_init(hidden),
            "w1": _dense_init(_fold(key, 2 + 2 * i), hidden, expansion * hidden, _orthogonal(1.0)),
            "w2": _dense_init(_fold(key, 3 + 2 * i), expansion * hidden, hidden, _orthogonal(1.0), 0.1),
        } for i in range(num_blocks)]
        return {
            "proj": _dense_init(_fold(key, 0), in_dim, hidden, _orthogonal(1.0)),
            "blocks": blocks,
            "ln": _ln_init(hidden),
            "head": _dense_init(_fold(key, 1), hidden, out_dim, _orthogonal(1.0), out_scale),
        }
    n_layers = 5 if kind == "plain_critic" else 3
    dims = [in_dim] + [hidden] * (n_layers - 1) + [out_dim]
    layers = [_dense_init(_fold(key, i), dims[i], dims[i + 1], _xavier, out_scale if i == n_layers - 1 else 1.0)
              for i in range(n_layers)]
    if kind == "mlp":
        return {"layers": layers}
    return {"layers": layers, "norms": [_ln_init(hidden) for _ in range(n_layers - 1)]}


def simba_block(block: dict, x: jax.Array) -> jax.Array:
    """One residual block: x + W2 SiLU(W1 LN(x))."""
    return x + _dense(block["w2"], jax.nn.silu(_dense(block["w1"], _ln(block["ln"], x))))


def apply(params: dict, x: jax.Array) -> jax.Array:
    """(..., in_dim) -> (..., out_dim) float32, any leading batch dims; the kind is read off params' keys.

    Computes in the parameters' dtype: float32 parameters give the float32 network; bf16 copies (`cast`) give
    bf16 matmuls and activations, with layer norms in float32 and a float32 output."""
    x = jnp.asarray(x, jax.tree.leaves(params)[0].dtype)
    return _apply(params, x).astype(jnp.float32)


def _apply(params: dict, x: jax.Array) -> jax.Array:
    if "blocks" in params:
        h = _dense(params["proj"], x)
        for block in params["blocks"]:
            h = simba_block(block, h)
        return _dense(params["head"], _ln(params["ln"], h))
    if "norms" not in params:  # mlp: Dense, ReLU, Dense, ReLU, Dense
        h = x
        for layer in params["layers"][:-1]:
            h = jax.nn.relu(_dense(layer, h))
        return _dense(params["layers"][-1], h)
    layers, norms = params["layers"], params["norms"]
    if len(layers) == 5:  # plain_critic: Dense, LN, Dense, LN, GELU, Dense, LN, GELU, Dense, LN, Dense
        h = _ln(norms[0], _dense(layers[0], x))
        for i in (1, 2):
            h = jax.nn.gelu(_ln(norms[i], _dense(layers[i], h)))
        h = _ln(norms[3], _dense(layers[3], h))
        return _dense(layers[4], h)
    if len(layers) == 3:  # plain_actor: Dense, LN, ELU, Dense, LN, ELU, Dense
        h = x
        for i in (0, 1):
            h = jax.nn.elu(_ln(norms[i], _dense(layers[i], h)))
        return _dense(layers[2], h)
    raise ValueError(f"unrecognised params structure with {len(layers)} plain layers")


def init_ensemble(key, n: int, *args, **kwargs) -> dict:
    """n independent copies stacked on a leading axis; member i is init(jax.random.split(key, n)[i], ...).

    Built member by member rather than under jax.vmap: jax 0.10's CPU backend can deadlock on machines with
    few cores when one jitted program runs several batched QRs, which the orthogonal initialiser uses."""
    members = [init(k, *args, **kwargs) for k in jax.random.split(key, n)]
    return jax.tree.map(lambda *m: jnp.stack(m), *members)


def seed_by_seed(init_fn):
    """init_fn(key), but vmapped over seeds it builds one seed after another (lax.map) instead of batching them,
    for the same deadlock as init_ensemble's (several batched QRs in one jitted program on few CPU cores): the
    training scripts' parameter init goes through it, so that jax.vmap(train) over seeds runs."""
    init_fn = jax.custom_batching.custom_vmap(init_fn)

    @init_fn.def_vmap
    def _(axis_size, in_batched, keys):
        out = jax.lax.map(init_fn, keys)
        return out, jax.tree.map(lambda _: True, out)
    return init_fn


def apply_ensemble(params: dict, x: jax.Array) -> jax.Array:
    """The same x through every member: (..., in_dim) -> (n, ..., out_dim)."""
    return jax.vmap(apply, in_axes=(0, None))(params, x)


def cast(params, dtype):
    """Every leaf of a parameter tree in `dtype`, e.g. bf16 copies of float32 parameters for mixed precision:
    apply then computes in bf16, and gradients taken with respect to the copies are the float32 parameters'
    gradients rounded to bf16 (cast them back before the optimiser). Float32 to float32 is the identity."""
    return jax.tree.map(lambda p: p.astype(dtype), params)


def num_params(params) -> int:
    return int(sum(leaf.size for leaf in jax.tree.leaves(params)))


class RSNormState(NamedTuple):
    mean: jax.Array   # (size,)
    var: jax.Array    # (size,) population variance
    count: jax.Array  # () float32 number of samples seen (plus the initial epsilon)


def rsnorm_init(size: int, epsilon: float = 1e-4) -> RSNormState:
    return RSNormState(jnp.zeros((size,), jnp.float32), jnp.ones((size,), jnp.float32),
                       jnp.asarray(epsilon, jnp.float32))


def rsnorm_update(state: RSNormState, batch: jax.Array) -> RSNormState:
    """Merge a batch (N, size) or (..., size), flattened to rows, by Chan et al.'s parallel update."""
    batch = jnp.asarray(batch, jnp.float32).reshape(-1, state.mean.shape[-1])
    n = batch.shape[0]
    if n == 0:
        return state
    b_mean = jnp.mean(batch, axis=0)
    b_var = jnp.mean(jnp.square(batch - b_mean), axis=0)
    delta = b_mean - state.mean
    total = state.count + n
    mean = state.mean + delta * (n / total)
    m2 = state.var * state.count + b_var * n + jnp.square(delta) * (state.count * n / total)
    return RSNormState(mean, m2 / total, total)


def all_finite(tree) -> jax.Array:
    """() bool: every element of every leaf of `tree` (e.g. a network's parameters) is finite."""
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def rsnorm_update_finite(state: RSNormState, batch: jax.Array) -> RSNormState:
    """rsnorm_update with `batch`, skipped (the state unchanged) if the batch holds a non-finite value."""
    ok = jnp.all(jnp.isfinite(batch))
    return jax.tree.map(lambda new, old: jnp.where(ok, new, old), rsnorm_update(state, batch), state)


def rsnorm_apply(state: RSNormState, x: jax.Array, clip: float = 10.0, eps: float = 1e-8) -> jax.Array:
    return jnp.clip((x - state.mean) / jnp.sqrt(state.var + eps), -clip, clip)
