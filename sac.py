"""SAC on HumanoidBench's g1-window-v0 (MuJoCo MJX): one self-contained, fully jitted script.

Haarnoja et al. 2018, "Soft Actor-Critic: Off-Policy Maximum Entropy Deep Reinforcement Learning with a Stochastic
Actor", arXiv 1801.01290, and 2018b, "Soft Actor-Critic Algorithms and Applications", arXiv 1812.05905 ("the papers").

    init; then, iteration after iteration, with all num_envs envs at once:
      collect                one env step, a ~ pi(s) (uniform-random in the warm-up), into the buffer
      updates_per_step times, on a fresh minibatch (`update`):
        critic_loss          Adam step on the twin critic Q                                    2018b Eq. 5
        every policy_frequency-th update:
          actor_loss         Adam step on the actor                                            2018b Eq. 7
          alpha_loss         Adam step on log_alpha (--autotune)                               2018b Eq. 18
          Polyak             Q' <- (1 - rate) Q' + rate Q
    evaluate every eval_every env steps (a = tanh(mu))

Policy: a tanh-squashed Gaussian. The actor (SimBa, 2 blocks, input s) outputs mean mu and o; CleanRL's bound
log_std = lo + (hi - lo) (tanh(o) + 1) / 2 keeps log_std in [lo, hi] = [-5, 2] (the reference JAX code: clip(o, -10, 2),
--log-std-clip --log-std-min -10). Reparameterised: x = mu + exp(log_std) eps, eps ~ N(0, I), a = tanh(x), and
    log pi(a|s) = sum_j [ log N(x_j; mu_j, exp(log_std_j)^2) - log(1 - tanh(x_j)^2) ],
    log(1 - tanh(x)^2) = 2 (log 2 - x - softplus(-2x))            (exact, finite for any x).
Critic (twin Q, target Q'):   y = r + gamma (1 - terminated) (min_i Q'_i(s', a') - alpha log pi(a'|s')),
                              a' ~ pi(s');  sum_i MSE(Q_i, y)                                     (2018b Eq. 5)
Actor:                        mean(alpha log pi(a|s) - min_i Q_i(s, a)), a ~ pi(s) reparameterised  (2018b Eq. 7)
Temperature:                  mean(-alpha (log pi(a|s) + H_target)), alpha = exp(log_alpha),
                              H_target = -action_dim (37 on g1-window-v0), log pi gradient-stopped (2018b Eq. 18)

"The reference JAX code" is HumanoidBench's SAC (KshitijBhat/humanoid-bench, jaxrl_m/examples/mujoco/sac.py), the
source study's baseline (docs/TASK.md; its hyperparameters: docs/ALGORITHMS.md 4). How this differs from flowrl.py:
  * A Gaussian policy in place of the flow; the entropy term enters the critic target and the actor loss.
  * SAC's target rate 0.005 (tau) and --policy-frequency 1: actor, temperature and targets after every critic step.
  * The temperature loss reuses log pi of the actor step's sample (as softlearning; CleanRL re-samples).
  * H_target = -action_dim, as the papers; the reference JAX code uses -action_dim / 2 (--target-entropy -18.5).
  * SimBa networks of width 512; the reference JAX code's are ReLU MLPs of two 256-wide layers (--network mlp
    --hidden 256), trained with one update of batch 64 per env step after 10,000 random ones.
What every script shares: docs/ALGORITHMS.md; how the script runs: the notes below the fence line.
"""

import csv
import dataclasses
import functools
import importlib.util
import json
import math
import os
import sys
import time
from typing import Any, Callable, Literal, NamedTuple, get_args, get_origin

STARTED = time.time()  # before the slow imports (JAX, MuJoCo): --time-limit and the start-up line count from here
import jax
import jax.numpy as jnp
import numpy as np
import optax
import safetensors.numpy
import tensorboardX
import tyro

import simba
from g1_window_env import (EVAL_KEYS, EnvConfig, G1WindowEnv, batched, compile_report, episode_metrics, episode_stats,
                           evaluate_policy)


@dataclasses.dataclass
class Args:
    network: Literal["simba", "plain", "mlp"] = "simba"  # SimBa blocks, FlowRL's MLPs or the reference's ReLU MLP
    hidden: int = 512  # hidden width of every network (the reference JAX code: --network mlp --hidden 256)
    expansion: int = 4  # SimBa block's inner expansion factor (inner width = expansion * hidden)
    critic_blocks: int = 3  # SimBa blocks of each critic network
    actor_blocks: int = 2  # SimBa blocks of the actor (outputs the Gaussian's mean and log_std)
    log_std_min: float = -5.0  # lower bound of the pre-tanh Gaussian's log standard deviation (CleanRL)
    log_std_max: float = 2.0  # upper bound of the pre-tanh Gaussian's log standard deviation (CleanRL)
    log_std_clip: bool = False  # clip log_std to its bounds (the reference JAX code) instead of CleanRL's tanh rescale
    init_alpha: float = 1.0  # initial entropy temperature alpha (log_alpha = 0 as Haarnoja et al. and CleanRL)
    autotune: bool = True  # learn alpha towards the target entropy (2018b); --no-autotune keeps alpha = init_alpha
    target_entropy: float | None = None  # target entropy of the temperature loss; None: -action_dim (-37 here)
    learning_rate: float = 3e-4  # Adam learning rate of every network (Haarnoja et al.: 3e-4)
    gamma: float = 0.99  # discount factor (Haarnoja et al. and the reference JAX code: 0.99)
    policy_frequency: int = 1  # critic updates per actor, temperature and target update (CleanRL's delayed: 2)
    target_update_rate: float = 0.005  # Polyak, flowrl.py's convention: target <- (1 - rate) target + rate online
    obs_norm: bool = True  # normalise observations with RSNorm (SimBa); --no-obs-norm: raw, as the reference codes
    obs_clip: float = 10.0  # RSNorm-normalised observations are clipped to +-obs_clip
    num_envs: int = 1024  # parallel training envs per seed (single-env SAC: --num-envs 1 --updates-per-step 1)
    updates_per_step: int = 16  # gradient updates per batched env step (this default: docs/BENCHMARKS.md 4)
    batch_size: int = 1024  # minibatch size of every update (reference: 256)
    compute_dtype: Literal["float32", "bfloat16"] = "float32"  # the updates' (bf16: copies of float32 parameters)
    buffer_size: int = 1_000_000  # replay capacity per seed (circular, on device)
    recent_fraction: float = 0.0  # minibatch share from the newest --recent-window transitions (FlowRL's refs: 0.2)
    recent_window: int = 2048  # number of newest transitions that --recent-fraction draws from
    learning_starts: int = 5000  # env steps of warm-up: random actions, no updates (the reference JAX code: 5000)
    # --- run and scale -------------------------------------------------------------------------------------
    exp_name: str = os.path.splitext(os.path.basename(__file__))[0]  # runs/<exp_name>__<seed>__<unix time>/
    seed: int = 1  # seed of the first run; --num-seeds K trains seeds seed .. seed+K-1
    num_seeds: int = 1  # seeds trained at once with jax.vmap (each logs and checkpoints to its own run dir)
    num_devices: int = 1  # local devices to split the seeds over (0: all; --num-seeds a multiple of it)
    impl: Literal["auto", "jax", "warp"] = "auto"  # MJX implementation; auto: warp on GPU when installed, else jax
    total_timesteps: int = 2_000_000  # env steps per seed, the warm-up included (the last chunk may overshoot)
    steps_per_chunk: int = 50  # batched env steps per jitted chunk (one lax.scan); one CSV row per chunk
    num_eval_envs: int = 16  # parallel evaluation episodes per seed (only each env's first episode counts)
    eval_every: int = 100_000  # evaluate every this many env steps, and at the end
    eval_max_steps: int = 0  # evaluation horizon in env steps; 0: the env's episode length (1000 on g1-window-v0)
    eval_deterministic: bool = True  # evaluate with a = tanh(mu); otherwise with sampled actions as in training
    checkpoint_every: int = 500_000  # write runs/<run>/checkpoint.safetensors every this many env steps, and last
    save_buffer: bool = True  # checkpoint the replay buffer (~1 GB per seed); without, a resume refills it (warm-up)
    time_limit: float = 0.0  # stop after the chunk crossing this many seconds, evaluated and checkpointed (0: none)
    resume: str | None = None  # a checkpoint.safetensors to continue from (same args bar RESUMABLE_CHANGES)
    tensorboard: bool = True  # write TensorBoard event files next to metrics.csv (tensorboard --logdir runs)
    track: bool = False  # also log to Weights & Biases (pip install wandb), one W&B run per seed
    wandb_project_name: str = "flowrl-g1"  # the Weights & Biases project of --track


# --- Networks. Twin critics are one stacked parameter tree (simba.init_ensemble) evaluated under vmap. ------------
NETWORKS = {"simba": ("simba", "simba"), "plain": ("plain_critic", "plain_actor"), "mlp": ("mlp", "mlp")}  # (Q, pi)
TARGET_NETWORKS = ("critic",)  # the networks with a Polyak target


def init_params(key: jax.Array, args: Args, obs_size: int, action_size: int) -> dict:
    """SAC's parameters: the Gaussian actor (mean and log_std heads), twin critic Q and log_alpha."""
    (critic_kind, actor_kind), net = NETWORKS[args.network], dict(hidden=args.hidden, expansion=args.expansion)
    k_actor, k_critic = jax.random.split(key)
    return {
        "actor": simba.init(k_actor, obs_size, 2 * action_size, num_blocks=args.actor_blocks, kind=actor_kind, **net),
        "critic": simba.init_ensemble(k_critic, 2, obs_size + action_size, 1, num_blocks=args.critic_blocks,
                                      kind=critic_kind, **net),
        "alpha": {"log_alpha": jnp.full((), math.log(args.init_alpha), jnp.float32)},
    }


def q_values(critic_params: dict, obs: jax.Array, action: jax.Array) -> jax.Array:
    """Twin values Q_i(s, a): (2, B)."""
    return simba.apply_ensemble(critic_params, jnp.concatenate([obs, action], -1))[..., 0]


def gaussian_params(actor_params: dict, obs, log_std_bounds: tuple, clip: bool = False):
    """Mean and log_std of the pre-tanh Gaussian; log_std bounded by tanh (CleanRL) or with `clip` clipped (jaxrl_m)."""
    mean, o = jnp.split(simba.apply(actor_params, obs), 2, axis=-1)
    lo, hi = log_std_bounds
    return mean, jnp.clip(o, lo, hi) if clip else lo + 0.5 * (hi - lo) * (jnp.tanh(o) + 1.0)


def tanh_gaussian_log_prob(mean: jax.Array, log_std: jax.Array, pre_tanh: jax.Array) -> jax.Array:
    """log pi(tanh(x)) of a pre-tanh sample x ~ N(mean, exp(log_std)^2), summed over the last axis (the header's)."""
    log_normal = -0.5 * jnp.square((pre_tanh - mean) * jnp.exp(-log_std)) - log_std - 0.5 * math.log(2.0 * math.pi)
    log_det = 2.0 * (math.log(2.0) - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh))
    return jnp.sum(log_normal - log_det, -1)


def sample_action(actor_params: dict, obs, noise, log_std_bounds: tuple, clip: bool = False):
    """(a, log pi(a|s)), a = tanh(mean + exp(log_std) noise), noise ~ N(0, I); noise = 0: deterministic tanh(mean)."""
    mean, log_std = gaussian_params(actor_params, obs, log_std_bounds, clip)
    pre_tanh = mean + jnp.exp(log_std) * noise
    return jnp.tanh(pre_tanh), tanh_gaussian_log_prob(mean, log_std, pre_tanh)


# --- Losses: pure functions of the parameters, a minibatch, the random draws and `args` (static numbers). ------------
class Batch(NamedTuple):
    obs: jax.Array         # (B, obs_size); normalised where the losses see it
    action: jax.Array      # (B, action_size) squashed actions in [-1, 1]
    reward: jax.Array      # (B,)
    next_obs: jax.Array    # (B, obs_size) final_obs, the next observation before any auto-reset
    terminated: jax.Array  # (B,)


def critic_loss(critic_params, target_critic_params, actor_params, alpha, batch: Batch, next_noise, args: Args):
    """sum_i mean (Q_i(s, a) - y)^2, y = r + gamma (1 - terminated) (min_i Q'_i(s', a') - alpha log pi(a'|s'))."""
    bounds = (args.log_std_min, args.log_std_max)
    next_action, next_log_pi = sample_action(actor_params, batch.next_obs, next_noise, bounds, clip=args.log_std_clip)
    next_q = jnp.min(q_values(target_critic_params, batch.next_obs, next_action), 0) - alpha * next_log_pi
    target_q = jax.lax.stop_gradient(batch.reward + args.gamma * (1.0 - batch.terminated) * next_q)
    q = q_values(critic_params, batch.obs, batch.action)
    return jnp.sum(jnp.mean(jnp.square(q - target_q), -1)), jnp.mean(q)


def actor_loss(actor_params, critic_params, alpha, batch: Batch, noise, args: Args):
    """mean(alpha log pi(a|s) - min_i Q_i(s, a)), a ~ pi(s) reparameterised with `noise`; aux: log pi (B,)."""
    action, log_pi = sample_action(actor_params, batch.obs, noise, (args.log_std_min, args.log_std_max),
                                   clip=args.log_std_clip)
    q_pi = jnp.min(q_values(critic_params, batch.obs, action), 0)
    return jnp.mean(alpha * log_pi - q_pi), log_pi


def alpha_loss(alpha_params, log_pi, target_entropy: float):
    """mean(-alpha (log pi + target_entropy)), alpha = exp(log_alpha), log pi gradient-stopped (2018b Eq. 18)."""
    return jnp.mean(-jnp.exp(alpha_params["log_alpha"]) * (jax.lax.stop_gradient(log_pi) + target_entropy))


# --- Replay buffer (on device, circular, per seed). Row `capacity` is a scratch row for rejected writes. -------------
class Buffer(NamedTuple):
    obs: jax.Array         # (capacity + 1, obs_size) raw observations
    action: jax.Array      # (capacity + 1, action_size) squashed actions in [-1, 1]
    reward: jax.Array      # (capacity + 1,)
    next_obs: jax.Array    # (capacity + 1, obs_size) raw final_obs
    terminated: jax.Array  # (capacity + 1,)
    ptr: jax.Array         # () int32 next row to write
    size: jax.Array        # () int32 rows filled


def buffer_init(capacity: int, obs_size: int, action_size: int) -> Buffer:
    rows = capacity + 1
    return Buffer(jnp.zeros((rows, obs_size)), jnp.zeros((rows, action_size)), jnp.zeros((rows,)),
                  jnp.zeros((rows, obs_size)), jnp.zeros((rows,)), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def buffer_add(buffer: Buffer, obs, action, reward, next_obs, terminated):
    """Write the finite rows of a batch at ptr.. (wrapping); others go to the scratch row. -> (buffer, n_dropped)."""
    capacity = buffer.reward.shape[0] - 1
    valid = (jnp.all(jnp.isfinite(obs), -1) & jnp.all(jnp.isfinite(action), -1) & jnp.isfinite(reward)
             & jnp.all(jnp.isfinite(next_obs), -1))
    idx = jnp.where(valid, (buffer.ptr + jnp.cumsum(valid) - 1) % capacity, capacity)  # ptr + rank among the valid
    n_valid = jnp.sum(valid).astype(jnp.int32)
    new = Buffer(buffer.obs.at[idx].set(obs), buffer.action.at[idx].set(action), buffer.reward.at[idx].set(reward),
                 buffer.next_obs.at[idx].set(next_obs), buffer.terminated.at[idx].set(terminated),
                 (buffer.ptr + n_valid) % capacity, jnp.minimum(buffer.size + n_valid, capacity))
    return new, valid.shape[0] - n_valid


def buffer_sample(buffer: Buffer, key: jax.Array, batch_size: int, recent_fraction: float = 0.0,
                  recent_window: int = 2048) -> Batch:
    """int((1 - recent_fraction) batch_size) rows uniform among the filled ones, the rest among the newest
    min(recent_window, size) ones (the reference's int(0.8 B) and B - int(0.8 B): 204 and 52 of 256)."""
    n_recent = batch_size - int((1.0 - recent_fraction) * batch_size + 1e-9)  # + 1e-9: (1 - 0.9) * 10 is 0.999...
    if n_recent == 0:
        idx = jax.random.randint(key, (batch_size,), 0, buffer.size)
    else:
        k_uniform, k_recent = jax.random.split(key)
        uniform = jax.random.randint(k_uniform, (batch_size - n_recent,), 0, buffer.size)
        back = jax.random.randint(k_recent, (n_recent,), 0, jnp.minimum(recent_window, buffer.size))
        capacity = buffer.reward.shape[0] - 1
        idx = jnp.concatenate([uniform, (buffer.ptr - 1 - back) % capacity])  # row ptr - 1 is the newest
    return Batch(buffer.obs[idx], buffer.action[idx], buffer.reward[idx], buffer.next_obs[idx], buffer.terminated[idx])


# --- One gradient update. --------------------------------------------------------------------------------------------
class Learner(NamedTuple):
    params: dict         # name -> parameters
    target_params: dict  # name -> target parameters (TARGET_NETWORKS)
    opt_state: dict      # name -> Adam state


def adam_step(tx, learner: Learner, name: str, grads) -> Learner:
    grads = simba.cast(grads, jnp.float32)  # gradients of bf16 copies (--compute-dtype) into the float32 Adam
    updates, opt = tx.update(grads, learner.opt_state[name], learner.params[name])
    return learner._replace(params={**learner.params, name: optax.apply_updates(learner.params[name], updates)},
                            opt_state={**learner.opt_state, name: opt})


def update(args: Args, tx, learner: Learner, batch: Batch, key: jax.Array, do_policy: jax.Array):
    """Critic step every call; actor, temperature and Polyak steps where do_policy (elsewhere policy_metrics are 0).
    Obs in `batch` are normalised. Returns (learner, metrics, policy_metrics)."""
    k_next, k_pi = jax.random.split(key)
    low = functools.partial(simba.cast, dtype=jnp.dtype(args.compute_dtype))  # float32: the identity
    params, targets, shape = low(learner.params), low(learner.target_params), batch.action.shape
    target_entropy = -shape[-1] if args.target_entropy is None else args.target_entropy
    alpha = jnp.exp(learner.params["alpha"]["log_alpha"])  # float32 whatever --compute-dtype
    (qf_loss, qf_values), grads = jax.value_and_grad(critic_loss, has_aux=True)(
        params["critic"], targets["critic"], params["actor"], alpha, batch, jax.random.normal(k_next, shape), args)
    learner = adam_step(tx, learner, "critic", grads)
    metrics = {"losses/qf_loss": qf_loss, "losses/qf_values": qf_values}

    def policy_step(learner):
        params = low(learner.params)
        (loss, log_pi), grads = jax.value_and_grad(actor_loss, has_aux=True)(
            params["actor"], params["critic"], alpha, batch, jax.random.normal(k_pi, shape), args)
        learner = adam_step(tx, learner, "actor", grads)
        a_loss, grads = jax.value_and_grad(alpha_loss)(learner.params["alpha"], log_pi, target_entropy)
        learner = adam_step(tx, learner, "alpha", grads) if args.autotune else learner  # --no-autotune: alpha fixed
        rate, online = args.target_update_rate, {name: learner.params[name] for name in learner.target_params}
        targets = jax.tree.map(lambda target, new: (1.0 - rate) * target + rate * new, learner.target_params, online)
        return learner._replace(target_params=targets), {
            "losses/actor_loss": loss, "losses/alpha_loss": a_loss, "losses/alpha": alpha,
            "losses/entropy": -jnp.mean(log_pi)}

    def skip(learner):
        return learner, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(policy_step, learner)[1])
    learner, policy_metrics = jax.lax.cond(do_policy, policy_step, skip, learner)
    return learner, metrics, policy_metrics


# --- Training: init, collect, learn, chunk (with the non-finite guard), evaluate, train. ----------------------------
class RunnerState(NamedTuple):
    learner: Learner
    obs_norm: simba.RSNormState
    buffer: Buffer
    env_state: Any           # batched EnvState of the training envs
    key: jax.Array
    step: jax.Array          # () int32 batched env steps so far; global step = step * num_envs
    warmup_until: jax.Array  # () int32 batched env steps of warm-up: uniform-random actions, no updates


class TrainFns(NamedTuple):
    init: Callable      # key -> RunnerState
    chunk: Callable     # RunnerState -> (RunnerState, (metrics, nonfinite: quantity -> bool, the chunk undone if any))
    evaluate: Callable  # (RunnerState, key) -> metrics
    train: Callable     # key -> (RunnerState, metrics of every chunk and the final evaluation, nonfinite per chunk)
    num_chunks: int     # chunks to reach total_timesteps, warm-up included
    warmup_steps: int   # batched env steps of warm-up


def make_train(args: Args, env, eval_env=None) -> TrainFns:
    """Pure functions for one seed; batch seeds with jax.vmap. `args` is static configuration."""
    eval_env = env if eval_env is None else eval_env
    obs_size, action_size, num_envs = env.observation_size, env.action_size, args.num_envs
    tx = optax.flatten(optax.adam(args.learning_rate))
    warmup_steps = math.ceil(args.learning_starts / num_envs)
    num_chunks = math.ceil(math.ceil(args.total_timesteps / num_envs) / args.steps_per_chunk)
    log_std_bounds = (args.log_std_min, args.log_std_max)

    def normalize(obs_norm, obs):
        return simba.rsnorm_apply(obs_norm, obs, clip=args.obs_clip) if args.obs_norm else obs

    @simba.seed_by_seed  # under a vmap over seeds, one seed after another (a CPU deadlock otherwise)
    def init_learner(key):
        params = init_params(key, args, obs_size, action_size)
        return Learner(params, {name: params[name] for name in TARGET_NETWORKS},
                       {name: tx.init(p) for name, p in params.items()})

    def init(key):
        k_params, k_env, k_state = jax.random.split(key, 3)
        return RunnerState(learner=init_learner(k_params), obs_norm=simba.rsnorm_init(obs_size),
                           buffer=buffer_init(args.buffer_size, obs_size, action_size),
                           env_state=jax.vmap(env.reset)(jax.random.split(k_env, num_envs)), key=k_state,
                           step=jnp.zeros((), jnp.int32), warmup_until=jnp.asarray(warmup_steps, jnp.int32))

    def collect(state: RunnerState, key):
        """One batched env step (uniform-random actions in the warm-up) into the buffer; RSNorm updated."""
        obs, (k_random, k_noise) = state.env_state.obs, jax.random.split(key)
        obs_norm = simba.rsnorm_update_finite(state.obs_norm, obs)
        action = jnp.where(state.step < state.warmup_until,
                           jax.random.uniform(k_random, (num_envs, action_size), minval=-1.0, maxval=1.0),
                           sample_action(state.learner.params["actor"], normalize(obs_norm, obs),
                                         jax.random.normal(k_noise, (num_envs, action_size)), log_std_bounds,
                                         clip=args.log_std_clip)[0])
        env_state = jax.vmap(env.step)(state.env_state, action)
        buffer, dropped = buffer_add(state.buffer, obs, action, env_state.reward, env_state.final_obs,
                                     env_state.terminated)
        state = state._replace(obs_norm=obs_norm, buffer=buffer, env_state=env_state, step=state.step + 1)
        return state, (episode_stats(env_state), dropped)

    def learn(state: RunnerState, index):
        """Update number `index` of the chunk on a fresh minibatch (the warm-up's are undone in `chunk`)."""
        key, k_batch, k_update = jax.random.split(state.key, 3)
        batch = buffer_sample(state.buffer, k_batch, args.batch_size, args.recent_fraction, args.recent_window)
        batch = batch._replace(obs=normalize(state.obs_norm, batch.obs),
                               next_obs=normalize(state.obs_norm, batch.next_obs))
        do_policy = index % args.policy_frequency == 0  # from the scan index, so unbatched under vmap
        learner, metrics, policy_metrics = update(args, tx, state.learner, batch, k_update, do_policy)
        return state._replace(key=key, learner=learner), (metrics, policy_metrics, do_policy)

    def chunk(state: RunnerState):
        """steps_per_chunk iterations of collect + updates_per_step updates -> (state, (metrics, nonfinite)). The guard:
        a loss non-finite after the warm-up or a non-finite parameter puts the learner back to the chunk's start."""
        def iteration(state, i):
            key, k_collect = jax.random.split(state.key)
            state, stats = collect(state._replace(key=key), k_collect)
            learner = state.learner  # put back after the warm-up's updates, once per iteration (one state.step for all)
            state, updates = jax.lax.scan(learn, state, i * args.updates_per_step + jnp.arange(args.updates_per_step))
            counted = state.step >= state.warmup_until  # then the buffer holds >= learning_starts transitions
            state = state._replace(learner=jax.tree.map(lambda new, old: jnp.where(counted, new, old),
                                                        state.learner, learner))
            return state, (stats, updates, counted)
        start = state.learner
        state, ((episodes, dropped), (metrics, policy_metrics, do_policy), counted) = jax.lax.scan(
            iteration, state, jnp.arange(args.steps_per_chunk))
        counted = jnp.broadcast_to(counted[:, None], do_policy.shape)  # per update (policy_metrics: 0 if not do_policy)
        nonfinite = {k: jnp.any(~jnp.isfinite(v) & counted) for k, v in {**metrics, **policy_metrics}.items()}
        nonfinite |= {f"params/{k}": ~simba.all_finite(p) for k, p in state.learner.params.items()}
        undo = jnp.any(jnp.stack(list(nonfinite.values())))
        state = state._replace(learner=jax.tree.map(lambda old, new: jnp.where(undo, old, new), start, state.learner))
        return state, ({**episode_metrics(episodes), "charts/nonfinite_transitions": jnp.sum(dropped).astype(float),
                        **{k: jnp.mean(v, where=counted) for k, v in metrics.items()},  # NaN where none counted
                        **{k: jnp.mean(v, where=counted & do_policy) for k, v in policy_metrics.items()}}, nonfinite)

    def evaluate(state: RunnerState, key: jax.Array) -> dict:
        """num_eval_envs episodes with a = tanh(mu) (--no-eval-deterministic: sampled); see evaluate_policy."""
        actor, obs_norm = state.learner.params["actor"], state.obs_norm

        def policy(obs, key):
            shape = obs.shape[:-1] + (action_size,)
            noise = jnp.zeros(shape) if args.eval_deterministic else jax.random.normal(key, shape)
            return sample_action(actor, normalize(obs_norm, obs), noise, log_std_bounds, clip=args.log_std_clip)[0]
        return evaluate_policy(eval_env, policy, key, args.num_eval_envs, args.eval_max_steps)

    def train(key: jax.Array):
        """init, then num_chunks chunks (the warm-up's first), then evaluate; jax.vmap(train) trains seeds at once."""
        k_init, k_eval = jax.random.split(key)
        state, (metrics, nonfinite) = jax.lax.scan(lambda s, _: chunk(s), init(k_init), None, length=num_chunks)
        return state, {**metrics, **evaluate(state, k_eval)}, nonfinite
    return TrainFns(init, chunk, evaluate, train, num_chunks, warmup_steps)


# ====================== infrastructure: a learner may skip everything below this line ======================
# What only `run` and `__main__` call (argument checks, checkpoints, logging, devices, the Python loop), the same in
# the four scripts bar each one's own checks (tests/test_layout.py; the long notes: docs/ALGORITHMS.md 7). `chunk` is
# one jitted lax.scan; --num-devices splits the seeds over local devices with jax.shard_map. Non-finite guards: above.

RESUMABLE_CHANGES = ("num_devices", "total_timesteps", "eval_every", "checkpoint_every", "time_limit", "save_buffer",
                     "resume", "tensorboard", "track", "wandb_project_name")  # all other fields must stay on resume
NOT_POSITIVE = ("seed", "num_devices", "eval_max_steps")  # the int fields that need not be positive


def validate_args(args: Args) -> None:
    """Raise ValueError naming the offending flag, before any env is built or anything compiled."""
    validate_shared_args(args)
    _need(0 < args.target_update_rate <= 1, f"--target-update-rate must lie in (0, 1], got {args.target_update_rate}")
    _need(0 <= args.recent_fraction <= 1, f"--recent-fraction must lie in [0, 1], got {args.recent_fraction}")
    _need(args.batch_size <= args.buffer_size >= args.num_envs, "--batch-size and --num-envs must be <= --buffer-size")
    _need(args.learning_starts >= args.batch_size, "--learning-starts must be >= --batch-size (the first minibatch)")
    _need(args.total_timesteps >= args.learning_starts, "--total-timesteps must be >= --learning-starts")
    _need(args.steps_per_chunk * args.updates_per_step % args.policy_frequency == 0,
          "--steps-per-chunk * --updates-per-step must be a multiple of --policy-frequency (change --steps-per-chunk)")
    _need(-math.inf < args.log_std_min < args.log_std_max < math.inf, "--log-std-min < --log-std-max, both finite")
    _need(0 < args.init_alpha < math.inf, f"--init-alpha must be a positive finite number, got {args.init_alpha}")
    _need(args.target_entropy is None or math.isfinite(args.target_entropy),
          f"--target-entropy must be a finite number (None: -action_dim), got {args.target_entropy}")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _need(ok, message: str) -> None:
    if not ok:
        raise ValueError(message)


def validate_shared_args(args: Args) -> None:
    """The checks every script shares: int fields positive (but NOT_POSITIVE), every Literal field one of its choices
    (tyro checks the command line; this, Args made in code), the ranges of the shared fields."""
    for field in dataclasses.fields(args):
        value, choices = getattr(args, field.name), get_args(field.type) if get_origin(field.type) is Literal else None
        _need(field.type is not int or field.name in NOT_POSITIVE or isinstance(value, int) and value > 0,
              f"{_flag(field.name)} must be a positive integer, got {value!r}")
        _need(choices is None or value in choices, f"{_flag(field.name)} must be one of {choices}, got {value!r}")
    _need(args.impl != "warp" or importlib.util.find_spec("warp"), "--impl warp needs MuJoCo Warp: pip install .[warp]")
    _need(0 <= args.num_devices <= jax.local_device_count(),
          f"--num-devices must lie in [0, {jax.local_device_count()}] (0: all), got {args.num_devices}")
    _need(args.num_seeds % num_devices(args) == 0,
          f"--num-seeds ({args.num_seeds}) must be a multiple of the number of devices ({num_devices(args)})")
    _need(args.eval_max_steps >= 0, f"--eval-max-steps must be >= 0, got {args.eval_max_steps}")
    _need(0 <= args.time_limit < math.inf, f"--time-limit must be finite seconds >= 0 (0: none), got {args.time_limit}")
    _need(0 < args.learning_rate < math.inf, f"--learning-rate must be positive and finite, got {args.learning_rate}")
    _need(0 <= args.gamma <= 1, f"--gamma must lie in [0, 1], got {args.gamma}")
    _need(args.obs_clip > 0, f"--obs-clip must be positive, got {args.obs_clip}")
    _need(not args.track or importlib.util.find_spec("wandb"),
          "--track needs Weights & Biases, which is not installed: pip install wandb (or leave out --track)")


# --- Checkpoints: a safetensors file per seed; loading one runs no code and checks it before anything compiles. ---
CHECKPOINT_FORMAT, CHECKPOINT_FILE = "g1-checkpoint-3", "checkpoint.safetensors"  # 2: checkpoint.npz; 1: a pickle
BUFFER = ".buffer."  # the replay buffer's tensors, which a checkpoint holds all or none of (--save-buffer)


class CheckpointError(ValueError):
    """A checkpoint that is refused; the message is one line naming the file and the problem."""


def _named_leaves(tree) -> list:
    """(key path, leaf) of every leaf, e.g. (".learner.params['actor']['head']['w']", array): the tensor names."""
    return [(jax.tree_util.keystr(path), leaf) for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _finite(name: str, x: np.ndarray) -> bool:
    """Finite where a run never writes a non-finite value: all but the env state and the buffer's (scratch) last row."""
    x = x[:-1] if name.startswith(BUFFER) and x.ndim else x
    return x.dtype.kind not in "fc" or name.startswith(".env_state") or bool(np.all(np.isfinite(x)))


def save_checkpoints(paths: list, args: Args, state, run_names: list, global_step: int) -> None:
    """Seed i of `state` (a leading seed axis on every leaf) to paths[i]: its tensors by key path (the buffer's only
    with --save-buffer) and a JSON header; all to fsynced .tmp files, then renamed: a kill leaves the last set whole."""
    state = jax.device_get(state)
    for i, path in enumerate(paths):
        header = {"format": CHECKPOINT_FORMAT, "script": os.path.basename(__file__), "args": dataclasses.asdict(args),
                  "seed_index": i, "run_names": list(run_names), "global_step": int(global_step)}
        tensors = {k: np.asarray(np.asarray(x)[i]) for k, x in _named_leaves(state)
                   if getattr(args, "save_buffer", True) or not k.startswith(BUFFER)}
        safetensors.numpy.save_file(tensors, f"{path}.tmp", metadata={"header": json.dumps(header)})
        with open(f"{path}.tmp", "rb") as f:
            os.fsync(f.fileno())
    for path in paths:
        os.replace(f"{path}.tmp", path)


def read_checkpoint(path: str) -> dict:
    """The JSON header of one checkpoint (a safetensors file) of this script, checked; no tensor is read."""
    script = os.path.basename(__file__)
    try:
        with safetensors.safe_open(path, "np") as f:
            header = json.loads((f.metadata() or {}).get("header", "{}"))
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such file") from None
    except Exception as e:  # noqa: BLE001 - safetensors', JSON's and the file system's errors alike
        raise CheckpointError(f"{path} is not a checkpoint of {script} ({e}; an .npz or .pkl of an older version is "
                              "never opened)") from None
    header = header if isinstance(header, dict) else {}
    if (header.get("format"), header.get("script")) != (CHECKPOINT_FORMAT, script):
        raise CheckpointError(f"{path} is a checkpoint of {header.get('script')!r} in format {header.get('format')!r}"
                              f", not of {script!r} in {CHECKPOINT_FORMAT!r}")
    names, seed, step = header.get("run_names"), header.get("seed_index"), header.get("global_step")
    if not (type(header.get("args")) is dict and type(names) is list and names and all(
            type(n) is str and n not in ("", ".", "..") and os.path.basename(n) == n for n in names)
            and type(seed) is int and 0 <= seed < len(names) and type(step) is int and step >= 0):
        raise CheckpointError(f"{path}: its header lacks or mistypes args, run_names (directory names), seed_index or "
                              "global_step")
    return header


def check_resume_args(args: Args, saved: dict) -> None:
    """Every field outside RESUMABLE_CHANGES must match the checkpoint's (one absent on either side differs)."""
    if differ := [k for k in {**saved, **vars(args)}
                  if k not in RESUMABLE_CHANGES and saved.get(k, KeyError) != getattr(args, k, KeyError)]:
        raise CheckpointError("--resume needs the checkpoint's arguments; these differ: " + ", ".join(
            f"{_flag(k)} (checkpoint {saved.get(k, 'absent')!r}, now {getattr(args, k, 'absent')!r})" for k in differ))


def check_checkpoints(path: str, args: Args | None = None) -> list:
    """[(file, header)] of `path` and its sibling seeds' checkpoints (<runs>/<run_name>/CHECKPOINT_FILE) in seed order,
    checked to be one run's at one step, and `args` (unless None) against theirs. Reads headers only (no tensor)."""
    first, root = read_checkpoint(path), os.path.dirname(os.path.dirname(os.path.abspath(path)))
    if args is not None:
        check_resume_args(args, first["args"])
    found = []
    for i, name in enumerate(first["run_names"]):
        file = path if i == first["seed_index"] else os.path.join(root, name, CHECKPOINT_FILE)
        header = first if file == path else read_checkpoint(file)
        if differ := [k for k in ("args", "run_names", "global_step", "seed_index") if header[k] != (
                i if k == "seed_index" else first[k])]:
            raise CheckpointError(f"{file} (seed {i}, global step {header['global_step']:,}) is not of the run and "
                                  f"step of {path} (global step {first['global_step']:,}): other {', '.join(differ)}")
        found.append((file, header))
    return found


def load_checkpoints(path: str, template, args: Args | None = None):
    """`path` and its sibling seeds' checkpoints stacked on `template` (the vmapped init's eval_shape) -> (state, its
    header, has_buffer); names and shapes checked before any tensor is read (no buffer: zeros), then dtypes, _finite."""
    found, script = check_checkpoints(path, args), os.path.basename(__file__)
    files = [safetensors.safe_open(file, "np") for file, _ in found]
    has_buffer = all(any(name.startswith(BUFFER) for name in f.keys()) for f in files)
    for (file, _), f in zip(found, files):
        held = {name: tuple(f.get_slice(name).get_shape()) for name in f.keys()}
        want = {k: s.shape[1:] for k, s in _named_leaves(template)
                if not k.startswith(BUFFER) or any(name.startswith(BUFFER) for name in held)}
        if held != want:
            name = min(set(held.items()) ^ set(want.items()))[0]  # the first tensor that differs
            raise CheckpointError(f"{file}: {name} has shape {held.get(name, 'none (absent)')}, but {script} with the "
                                  f"checkpoint's args expects {want.get(name, 'no such tensor')}")
    leaves = []
    for name, s in _named_leaves(template):
        xs = [f.get_tensor(name) for f in files] if has_buffer or not name.startswith(BUFFER) else []
        for (file, _), x in zip(found, xs):
            if x.dtype != s.dtype:
                raise CheckpointError(f"{file}: {name} is {x.dtype}, but {script} with the checkpoint's args expects "
                                      f"{s.dtype}")
            if not _finite(name, x):
                raise CheckpointError(f"{file}: {name} holds a non-finite value (NaN or inf), which a run never saves")
        leaves.append(jnp.asarray(np.stack(xs)) if xs else jnp.zeros(s.shape, s.dtype))
    return jax.tree.unflatten(jax.tree.structure(template), leaves), found[0][1], has_buffer


def truncate_csv(path: str, global_step: int) -> int:
    """Drop the rows of the CSV at `path` past `global_step` (a resumed run's checkpoint step), which the resumed run
    logs again, and a row cut short; rewritten atomically. Returns the number of rows dropped."""
    if not os.path.exists(path):
        return 0
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    keep = rows[:1] + [r for r in rows[1:] if len(r) == len(rows[0]) and r[0].isdigit() and int(r[0]) <= global_step]
    with open(f"{path}.tmp", "w", newline="") as f:
        csv.writer(f).writerows(keep)
        f.flush()
        os.fsync(f.fileno())
    os.replace(f"{path}.tmp", path)
    return len(rows) - len(keep)


def num_devices(args: Args) -> int:  # --num-devices resolved: 0 means every local device
    return args.num_devices or jax.local_device_count()


def _nanmean(x) -> float:
    x = np.asarray(x, np.float64)
    return float(np.mean(x[np.isfinite(x)])) if np.isfinite(x).any() else float("nan")


def run(args: Args, env, eval_env=None, fns: TrainFns | None = None, started: float | None = None,
        startup: dict | None = None) -> int:
    """Train args.num_seeds seeds; returns the exit code (1 after a non-finite chunk). `fns`: a make_train result of
    the same env and args (bar the loop's fields) to reuse (tests); `started`: when --time-limit's clock started
    (STARTED); `startup`: the seconds of the start-up's earlier parts, printed with the first row."""
    started, startup, t_init = time.time() if started is None else started, dict(startup or {}), time.time()
    validate_args(args)
    fns = make_train(args, env, eval_env) if fns is None else fns
    seeds, (init, chunk, evaluate) = np.arange(args.seed, args.seed + args.num_seeds), batched(fns, num_devices(args))
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))
    if args.resume:  # every tensor checked against the template before anything is compiled or written
        state, saved, has_buffer = load_checkpoints(args.resume, jax.eval_shape(jax.vmap(fns.init), keys), args)
        run_names, start = saved["run_names"], saved["global_step"]
        print(f"resumed {', '.join(run_names)} at global step {start:,}")
        if not has_buffer and "warmup_until" in state._fields:  # refill the buffer in a warm-up; these steps count
            state = state._replace(warmup_until=state.step + fns.warmup_steps)
    else:
        state, run_names, start = init(keys), [f"{args.exp_name}__{s}__{int(time.time())}" for s in seeds], 0
    jax.block_until_ready(state)
    startup["init"] = time.time() - t_init  # init, its compile included, or the checkpoint's load
    root = os.path.dirname(os.path.dirname(os.path.abspath(args.resume))) if args.resume else "runs"
    run_dirs = [os.path.join(root, name) for name in run_names]
    for d in run_dirs:
        os.makedirs(d, exist_ok=True)
    params = jax.tree.map(lambda x: x[0], state.learner.params)
    print("parameters: " + ", ".join(f"{name} {simba.num_params(p):,}" for name, p in params.items())
          + f" (total {simba.num_params(params):,})")
    if "warmup_until" in state._fields and int(state.warmup_until[0]) > int(state.step[0]):
        print(f"warm-up: uniform-random actions until global step {int(state.warmup_until[0]) * args.num_envs:,}")
    csv_paths, ckpt_paths = ([os.path.join(d, name) for d in run_dirs] for name in ("metrics.csv", CHECKPOINT_FILE))
    if dropped := max(truncate_csv(path, start) for path in csv_paths):  # the stopped process's rows past it
        print(f"dropped {dropped} row(s) past global step {start:,} from metrics.csv")
    writers = [tensorboardX.SummaryWriter(d, purge_step=start + 1 if args.resume else None, flush_secs=5)
               for d in run_dirs if args.tensorboard]  # on resume, TensorBoard drops the old points past start
    wandb = importlib.import_module("wandb") if args.track else None  # validate_args checked that it is installed
    trackers = [wandb.init(project=args.wandb_project_name, name=name, config=dataclasses.asdict(args), dir=d,
                           reinit="create_new") for name, d in zip(run_names, run_dirs) if args.track]
    next_eval, next_ckpt = ((start // n + 1) * n for n in (args.eval_every, args.checkpoint_every))
    evals = {k: np.full(args.num_seeds, np.nan) for k in EVAL_KEYS}
    step, timed_steps, timed_seconds, code, last_good, first_eval = start, 0, 0.0, 0, args.resume, True
    deadline, finished = started + (args.time_limit or math.inf), start >= args.total_timesteps  # (nothing to do)
    print("compiling the training chunk (a GPU: 1-3 minutes, seconds from a warm cache; a CPU: 3-10 minutes)")
    t_first = time.time()
    while not finished:
        t0, before = time.time(), step
        state, out = chunk(state)
        (metrics, nonfinite), step = jax.device_get(out), int(state.step[0]) * args.num_envs
        if before > start:  # charts/SPS: env steps per second of chunk time, but the first chunk's (compilation)
            timed_steps, timed_seconds = timed_steps + step - before, timed_seconds + time.time() - t0
        metrics["charts/SPS"] = np.full(args.num_seeds, sps := timed_steps / timed_seconds if timed_seconds else np.nan)
        finished = step >= args.total_timesteps or time.time() >= deadline
        if evaluated := step >= next_eval or finished:
            t_eval = time.time()
            eval_keys = jax.vmap(jax.random.fold_in)(jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds + 10**6)),
                                                     jnp.full(args.num_seeds, step, jnp.uint32))
            evals = jax.device_get(evaluate(state, eval_keys))
            next_eval = (step // args.eval_every + 1) * args.eval_every
            if first_eval:  # its program compiles (or comes from the cache) here, not in the start-up
                print(f"first evaluation after {time.time() - t_eval:.0f} s: {compile_report(t_eval)[2]}")
                first_eval = False
        columns = ["global_step", "wall_time"] + sorted(metrics) + list(EVAL_KEYS)  # of metrics.csv
        metrics |= {k: v if evaluated else np.full(args.num_seeds, np.nan) for k, v in evals.items()}
        wall_time = time.time()
        for i, path in enumerate(csv_paths):
            values = {k: float(metrics[k][i]) for k in columns[2:] if np.isfinite(metrics[k][i])}
            cells = [repr(values[k]) if k in values else "" for k in columns[2:]]  # blank: non-finite or not measured
            with open(path, "a", newline="") as f:
                if f.tell() == 0:  # a new file
                    csv.writer(f).writerow(columns)
                csv.writer(f).writerow([step, repr(wall_time), *cells])
            if writers:
                for k, v in values.items():
                    writers[i].add_scalar(k, v, step, walltime=wall_time)
                writers[i].flush()
            if trackers:
                trackers[i].log(values, step=step)
        print(f"step {step:>10,} | {sps:8,.0f} SPS | ETA {(args.total_timesteps - step) / sps / 60:6.1f} min | train "
              f"return {_nanmean(metrics['charts/episodic_return']):7.2f} | eval return "
              f"{_nanmean(evals[EVAL_KEYS[0]]):7.2f} | success {_nanmean(evals[EVAL_KEYS[2]]):4.0%}", flush=True)
        if "compile" not in startup:  # from `started` to the first row; compile: tracing, lowering and XLA's
            startup["compile"], hits, _ = compile_report(t_first)  # compile or cache read, after init
            startup["first chunk"] = time.time() - t_first - startup["compile"]
            print(f"start-up: first row after {time.time() - started:.0f} s (" + ", ".join(
                f"{k} {v:.0f} s" for k, v in startup.items()) + f"; {hits} programs from the compile cache)")
            print(f"start-up compiles: {compile_report(t_init)[2]}")  # init's included
        for i in np.flatnonzero(np.any(list(nonfinite.values()), 0)):
            print(f"error: non-finite {', '.join(k for k in sorted(nonfinite) if nonfinite[k][i])} in the chunk ending "
                  f"at global step {step:,} (seed {seeds[i]}); the chunk was undone, training stops here without "
                  f"checkpointing. Last good checkpoint: {last_good or 'none'}", file=sys.stderr, flush=True)
            finished, code = True, 1
        if not code and (step >= next_ckpt or finished):
            save_checkpoints(ckpt_paths, args, state, run_names, step)
            last_good, next_ckpt = ckpt_paths[0], (step // args.checkpoint_every + 1) * args.checkpoint_every
    for close in [w.close for w in writers] + [t.finish for t in trackers]:
        close()
    if not code and step < args.total_timesteps:
        print(f"--time-limit of {args.time_limit:g} s reached at global step {step:,} of {args.total_timesteps:,}; "
              f"continue with --resume {ckpt_paths[0]}")
    elif not code:
        print(f"done: {step - start:,} env steps per seed; runs in {', '.join(run_dirs)}")
    return code


if __name__ == "__main__":
    t_main = time.time()  # JAX's persistent compilation cache, shared by the scripts:
    jax.config.update("jax_compilation_cache_dir",
                      os.path.expanduser(os.environ.get("JAX_COMPILATION_CACHE_DIR", "~/.cache/flowrl-g1/jax")))
    args = tyro.cli(Args)
    try:
        validate_args(args)
        if args.resume:  # the checkpoints' headers and args, before the env build (tensors: in run, before compiling)
            check_checkpoints(args.resume, args)
    except ValueError as e:
        sys.exit(f"{os.path.basename(__file__)}: {e}")
    seeds_per_device, t_env = args.num_seeds // num_devices(args), time.time()  # a device's seeds: one env batch
    env = G1WindowEnv(EnvConfig(impl=args.impl), num_envs=args.num_envs * seeds_per_device)
    eval_env = G1WindowEnv(EnvConfig(impl=args.impl), num_envs=args.num_eval_envs * seeds_per_device)
    startup = {"imports": t_main - STARTED, "args": t_env - t_main, "env": time.time() - t_env}
    try:
        sys.exit(run(args, env, eval_env, started=STARTED, startup=startup))
    except CheckpointError as e:
        sys.exit(f"{os.path.basename(__file__)}: {e}")
