"""PPO on HumanoidBench's g1-window-v0 (MuJoCo MJX): one self-contained, fully jitted script.

Schulman et al. 2017, "Proximal Policy Optimization Algorithms", arXiv 1707.06347 ("the paper"), with generalised
advantage estimation (Schulman et al. 2016, arXiv 1506.02438), in the style of PureJaxRL (Lu et al.
2022): thousands of parallel MJX envs, and the rollout, GAE and every epoch of minibatch updates
jitted together on the device.

    init; then, iteration after iteration, with all num_envs envs at once:
      rollout                num_steps env steps with a ~ pi_theta(s) (`env_step`), V(s_t) and V(s'_t) recorded
      gae                    advantages A_t and value targets R_t, a reverse scan over the rollout
      update_epochs times, over num_minibatches minibatches of the reshuffled rollout (`update`):
        ppo_loss             L_pi - ent_coef H + vf_coef L_V; one Adam step after clipping the gradient norm
      (with --target-kl, the remaining epochs are skipped once an epoch ends with approx_kl > target_kl)
    evaluate every eval_every env steps (a = mu(s))

Policy: pi_theta(a|s) = N(mu_theta(s), diag(sigma^2)), log sigma a state-independent parameter vector
(`log_std`), no tanh. The env clips actions to [-1, 1]; the rollout stores the UNCLIPPED sample and
its log-probability, so the ratio below is that of the Gaussian policy, and the clipping is part of
the environment's dynamics (as CleanRL and PureJaxRL do; the gradient is unbiased for the clipped
env, at the price of probability mass beyond +-1 that all maps to the bounds). Critic: V_phi(s), a
separate network. Both read RSNorm-normalised observations.

Rollout of T = num_steps steps of N = num_envs envs: s_t, a_t, log pi_old(a_t|s_t), V(s_t), r_t,
V(s'_t) with s'_t = final_obs (the transition's next observation before any auto-reset),
terminated_t and done_t = terminated_t or truncated_t. GAE(lambda), a reverse lax.scan (`gae`):
    delta_t = r_t + gamma (1 - terminated_t) V(s'_t) - V(s_t)
    A_t     = delta_t + gamma lambda (1 - done_t) A_{t+1},   A_T = 0
    R_t     = A_t + V(s_t)                                   (value target)
Time limits: at a truncation s'_t is the pre-reset observation and gamma V(s'_t) IS added (the time
limit is not part of the observed state, so the return goes on beyond it; Pardo et al. 2018); at a
termination nothing is bootstrapped. done_t cuts the recursion at either kind of episode end, as step
t+1 belongs to the next episode. At the rollout's last step (not done) V(s'_{T-1}) = V(s_T) is the
usual bootstrap.

Loss of one minibatch (A normalised to zero mean, unit std per minibatch, `norm_adv`):
    rho   = exp(log pi_theta(a|s) - log pi_old(a|s))
    L_pi  = mean max(-A rho, -A clip(rho, 1 - eps, 1 + eps))                        (clipped surrogate)
    L_V   = 0.5 mean (V_phi(s) - R)^2,  or with --clip-vloss
            0.5 mean max((V_phi(s) - R)^2, (V_old + clip(V_phi(s) - V_old, -eps, eps) - R)^2)
    H     = sum_i (log sigma_i + 0.5 log(2 pi e))                                   (entropy)
    L     = L_pi - ent_coef H + vf_coef L_V
one Adam (eps 1e-5) step on all parameters after clipping the global gradient norm to max_grad_norm;
update_epochs epochs over num_minibatches minibatches, reshuffled every epoch. Diagnostics:
approx_kl = mean((rho - 1) - log rho) (Schulman's k3 estimator, as CleanRL), clipfrac = mean(|rho - 1| > eps).

Choices against PureJaxRL's and CleanRL's ppo_continuous_action.py ("the references"; docs/ALGORITHMS.md 4 has
them in full): truncations bootstrap from V(final_obs) where both references treat them as terminations; SimBa
networks (--network plain: the FlowRL stacks) instead of 2 x 64 tanh MLPs; RSNorm observations, stored
normalised in the rollout; reward scaling by the running return's std (--norm-reward, without CleanRL's clip);
value clipping on (--clip-vloss); logged losses averaged over a chunk's accepted minibatch updates.
How the script runs (scan layout, devices, non-finite guards): the notes below the fence line.
"""

import csv
import dataclasses
import functools
import importlib.util
import json
import math
import os
import socket
import struct
import sys
import time
import zipfile
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import tyro

import simba
from g1_window_env import SUCCESS_RETURN, TERMINATION_CAUSES, split_shared, vmap_mapped


@dataclass
class Args:
    network: Literal["simba", "plain"] = "simba"  # SimBa residual blocks (docs/ALGORITHMS.md 3) or the FlowRL MLPs
    hidden: int = 256  # hidden width of the actor and the critic (the update's cost grows with its square)
    expansion: int = 4  # SimBa block's inner expansion factor (inner width = expansion * hidden)
    critic_blocks: int = 2  # SimBa blocks of the critic V(s) (docs/ALGORITHMS.md 3: 2 for a value network)
    actor_blocks: int = 2  # SimBa blocks of the actor mu(s)
    init_log_std: float = 0.0  # initial log standard deviation of every action dimension (state-independent, learned)
    learning_rate: float = 3e-4  # Adam learning rate of all parameters (both references: 3e-4)
    anneal_lr: bool = False  # anneal the learning rate linearly to 0 over total_timesteps, per iteration (CleanRL)
    gamma: float = 0.99  # discount factor (both references: 0.99)
    gae_lambda: float = 0.95  # lambda of GAE(lambda) (both references: 0.95)
    clip_coef: float = 0.2  # eps of the clipped surrogate and of the value clipping (both references: 0.2)
    clip_vloss: bool = True  # clip the value update to +-clip_coef around the rollout's values (CleanRL)
    norm_adv: bool = True  # normalise advantages to zero mean and unit std per minibatch
    ent_coef: float = 0.0  # coefficient of the entropy bonus (both references: 0)
    vf_coef: float = 0.5  # coefficient of the value loss (both references: 0.5)
    max_grad_norm: float = 0.5  # clip the global gradient norm (actor, log_std and critic together; both: 0.5)
    norm_reward: bool = True  # divide rewards by the running std of a per-env discounted return (PureJaxRL)
    obs_clip: float = 10.0  # RSNorm-normalised observations are clipped to +-obs_clip
    num_envs: int = 2048  # parallel training envs per seed (PureJaxRL: 2048; CleanRL: 1)
    num_steps: int = 32  # rollout steps of every env per iteration (PureJaxRL: 10; CleanRL: 2048)
    update_epochs: int = 4  # passes over each rollout, reshuffled into minibatches every pass (PureJaxRL: 4)
    num_minibatches: int = 32  # minibatches per epoch (2,048 transitions each at the defaults; both references: 32)
    target_kl: float | None = None
    """skip an iteration's remaining epochs once an epoch ends with approx_kl above this (CleanRL's early stop: 0.015)"""
    # --- run and scale -------------------------------------------------------------------------------------
    exp_name: str = os.path.splitext(os.path.basename(__file__))[0]
    """experiment name; each seed logs to runs/<exp_name>__<seed>__<unix time>/"""
    seed: int = 1
    """seed of the first run; --num-seeds K trains seeds seed .. seed+K-1"""
    num_seeds: int = 1
    """seeds trained at once with jax.vmap (each logs and checkpoints to its own run dir)"""
    num_devices: int = 1
    """local devices to split the work over (0: all of them). Several seeds: --num-seeds must be a multiple of it,
    each device trains its own seeds (envs, buffers, parameters; jax.shard_map). One seed: its training envs
    are split over the devices, the rest replicated (--num-envs a multiple of it; impl jax only)"""
    impl: str = "auto"
    """MJX implementation for g1_window_env.EnvConfig: "auto" (warp on GPU when installed, else jax), "jax", "warp" """
    total_timesteps: int = 50_000_000
    """env steps per seed (the last chunk may overshoot by less than one chunk)"""
    iterations_per_chunk: int = 1
    """rollout + update iterations per jitted chunk (one lax.scan); one CSV row and progress line per chunk"""
    num_eval_envs: int = 16
    """parallel evaluation episodes per seed (only each env's first episode counts)"""
    eval_every: int = 1_000_000
    """evaluate every this many env steps, and at the end"""
    eval_max_steps: int = 0
    """evaluation horizon in env steps; 0 means the env's episode length (1000 for g1-window-v0)"""
    eval_deterministic: bool = True
    """evaluate with the mean action mu(s); otherwise with sampled actions like training"""
    checkpoint_every: int = 1_000_000
    """write runs/<run_name>/checkpoint.npz every this many env steps, and at the end"""
    time_limit: float = 0.0
    """stop once this many seconds have passed since the command started (env build, compilation included; 0: no limit),
    after the chunk that crosses it and with a last evaluation and checkpoint, so that a job under a
    wall-clock limit ends cleanly and --resume continues it; also a fixed wall-clock budget per run"""
    resume: str | None = None
    """path of a checkpoint.npz to continue from (same args; total_timesteps, eval_every,
    checkpoint_every and time_limit may change); appends to the same metrics.csv, after dropping its rows
    past the checkpoint's step"""
    tensorboard: bool = True
    """write TensorBoard event files next to metrics.csv (tensorboard --logdir runs); --no-tensorboard skips them"""
    track: bool = False
    """also log to Weights & Biases (pip install wandb; project --wandb-project-name), one W&B run per seed"""
    wandb_project_name: str = "flowrl-g1"
    """the Weights & Biases project of --track"""
    compile_cache: str = dataclasses.field(
        default_factory=lambda: os.environ.get("JAX_COMPILATION_CACHE_DIR", "~/.cache/flowrl-g1/jax"))
    """directory of JAX's persistent compilation cache, shared by the four scripts: a later run with the same
    shapes, versions and device loads its compiled programs from there instead of compiling them again (default:
    $JAX_COMPILATION_CACHE_DIR where set, else ~/.cache/flowrl-g1/jax; "": no cache)"""


# ---------------------------------------------------------------------------------------------------
# Networks and the distribution: actor mu(s) with a state-independent log_std, critic V(s).
# ---------------------------------------------------------------------------------------------------

NETWORKS = {"simba": ("simba", "simba"), "plain": ("plain_critic", "plain_actor")}  # (critic kind, actor kind)
ACTOR_OUT_SCALE = 0.01  # the actor head's init scale (CleanRL/PureJaxRL: orthogonal gain 0.01)


def init_params(key: jax.Array, args: Args, obs_size: int, action_size: int) -> dict:
    """PPO's parameters: actor mu_theta, its log_std vector and the critic V_phi (separate networks)."""
    critic_kind, actor_kind = NETWORKS[args.network]
    k_actor, k_critic = jax.random.split(key)
    net = dict(hidden=args.hidden, expansion=args.expansion)
    return {
        "actor": simba.init(k_actor, obs_size, action_size, num_blocks=args.actor_blocks, kind=actor_kind,
                            out_scale=ACTOR_OUT_SCALE, **net),
        "log_std": jnp.full((action_size,), args.init_log_std, jnp.float32),
        "critic": simba.init(k_critic, obs_size, 1, num_blocks=args.critic_blocks, kind=critic_kind, **net),
    }


def value_fn(critic_params: dict, obs: jax.Array) -> jax.Array:
    """V_phi(s): (..., obs_size) -> (...)."""
    return simba.apply(critic_params, obs)[..., 0]


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    """log N(action; mean, diag(exp(2 log_std))), summed over the last axis."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * jnp.log(2.0 * jnp.pi), -1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """H = sum_i (log sigma_i + 0.5 log(2 pi e)) of the diagonal Gaussian."""
    return jnp.sum(log_std + 0.5 * jnp.log(2.0 * jnp.pi * jnp.e), -1)


# ---------------------------------------------------------------------------------------------------
# GAE and the losses: pure functions of arrays, a minibatch and `args` (static numbers); equations in the header.
# ---------------------------------------------------------------------------------------------------

def gae(rewards, values, next_values, terminated, done, gamma: float, lam: float):
    """GAE(lambda) over time-major (T, ...) arrays by a reverse lax.scan -> (advantages, returns).

    next_values[t] = V(final_obs_t), the value of the transition's next observation before any auto-reset;
    it is bootstrapped unless terminated[t]; done[t] (terminated or truncated) cuts the trace."""
    def step(next_advantage, x):
        r, v, next_v, term, d = x
        delta = r + gamma * (1.0 - term) * next_v - v
        advantage = delta + gamma * lam * (1.0 - d) * next_advantage
        return advantage, advantage

    xs = (rewards, values, next_values, terminated, done)
    _, advantages = jax.lax.scan(step, jnp.zeros_like(values[0]), xs, reverse=True)
    return advantages, advantages + values


def normalize_advantages(advantages: jax.Array) -> jax.Array:
    return (advantages - jnp.mean(advantages)) / (jnp.std(advantages) + 1e-8)


def policy_loss(log_prob, old_log_prob, advantages, clip_coef: float):
    """Clipped surrogate mean max(-A rho, -A clip(rho, 1 -+ eps)) -> (loss, approx_kl, clipfrac)."""
    log_ratio = log_prob - old_log_prob
    ratio = jnp.exp(log_ratio)
    loss = jnp.mean(jnp.maximum(-advantages * ratio, -advantages * jnp.clip(ratio, 1.0 - clip_coef, 1.0 + clip_coef)))
    approx_kl = jnp.mean((ratio - 1.0) - log_ratio)
    clipfrac = jnp.mean((jnp.abs(ratio - 1.0) > clip_coef).astype(jnp.float32))
    return loss, approx_kl, clipfrac


def value_loss(values, old_values, returns, clip_coef: float, clip: bool):
    """0.5 mean (V - R)^2, or with `clip` 0.5 mean max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2)."""
    unclipped = jnp.square(values - returns)
    if not clip:
        return 0.5 * jnp.mean(unclipped)
    clipped = old_values + jnp.clip(values - old_values, -clip_coef, clip_coef)
    return 0.5 * jnp.mean(jnp.maximum(unclipped, jnp.square(clipped - returns)))


class Batch(NamedTuple):
    obs: jax.Array         # (B, obs_size) normalised observations
    action: jax.Array      # (B, action_size) unclipped sampled actions
    log_prob: jax.Array    # (B,) log pi_old(a|s)
    value: jax.Array       # (B,) V_old(s)
    advantage: jax.Array   # (B,) GAE advantages (unnormalised)
    returns: jax.Array     # (B,) value targets A + V_old


def ppo_loss(params: dict, batch: Batch, args: Args):
    """L = L_pi - ent_coef H + vf_coef L_V on one minibatch -> (loss, metrics)."""
    mean = simba.apply(params["actor"], batch.obs)
    log_prob = gaussian_log_prob(mean, params["log_std"], batch.action)
    advantages = normalize_advantages(batch.advantage) if args.norm_adv else batch.advantage
    pg_loss, approx_kl, clipfrac = policy_loss(log_prob, batch.log_prob, advantages, args.clip_coef)
    v_loss = value_loss(value_fn(params["critic"], batch.obs), batch.value, batch.returns, args.clip_coef,
                        args.clip_vloss)
    entropy = gaussian_entropy(params["log_std"])
    loss = pg_loss - args.ent_coef * entropy + args.vf_coef * v_loss
    return loss, {"losses/policy_loss": pg_loss, "losses/value_loss": v_loss, "losses/entropy": entropy,
                  "losses/approx_kl": approx_kl, "losses/clipfrac": clipfrac}


# ---------------------------------------------------------------------------------------------------
# One gradient update.
# ---------------------------------------------------------------------------------------------------

class Learner(NamedTuple):
    params: dict     # "actor", "log_std", "critic"
    opt_state: Any   # state of the clipped Adam over all of params


def _global_norm(tree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


def make_optimizer(args: Args):
    """Global-norm clipping then Adam's scaling (eps 1e-5, as both references); `update` applies -lr."""
    return optax.flatten(optax.chain(optax.clip_by_global_norm(args.max_grad_norm), optax.scale_by_adam(eps=1e-5)))


def update(args: Args, tx, learner: Learner, batch: Batch, learning_rate: jax.Array):
    """One Adam step on the PPO loss of a minibatch -> (learner, metrics)."""
    (loss, metrics), grads = jax.value_and_grad(ppo_loss, has_aux=True)(learner.params, batch, args)
    updates, opt_state = tx.update(grads, learner.opt_state, learner.params)
    updates = jax.tree.map(lambda step: -learning_rate * step, updates)
    learner = Learner(optax.apply_updates(learner.params, updates), opt_state)
    return learner, {**metrics, "losses/loss": loss, "losses/grad_norm": _global_norm(grads)}


# ---------------------------------------------------------------------------------------------------
# Training: init, env_step, rollout, learn, iteration, chunk, evaluate, train.
# ---------------------------------------------------------------------------------------------------

class Transition(NamedTuple):
    obs: jax.Array         # (N, obs_size) normalised s_t
    action: jax.Array      # (N, action_size) unclipped a_t
    log_prob: jax.Array    # (N,) log pi_old(a_t|s_t)
    value: jax.Array       # (N,) V(s_t)
    reward: jax.Array      # (N,) r_t (scaled when norm_reward)
    next_value: jax.Array  # (N,) V(final_obs_t)
    terminated: jax.Array  # (N,)
    done: jax.Array        # (N,) terminated or truncated


class RunnerState(NamedTuple):
    learner: Learner
    obs_norm: simba.RSNormState
    reward_norm: simba.RSNormState     # statistics of the discounted return G (size 1), for norm_reward
    running_return: jax.Array          # (num_envs,) G of every training env
    env_state: Any                     # batched EnvState of the training envs
    key: jax.Array
    step: jax.Array                    # () int32 batched env steps so far; global step = step * num_envs
    nonfinite_env_steps: jax.Array     # () int32 env steps the env flagged info['nonfinite'] so far
    error_step: jax.Array              # () int32 global step of the first rejected update, -1 if none
    error: dict                        # quantity -> bool: which were non-finite at that update


class TrainFns(NamedTuple):
    init: Callable      # key -> RunnerState
    chunk: Callable     # RunnerState -> (RunnerState, metrics)
    evaluate: Callable  # (RunnerState, key) -> metrics
    train: Callable     # key -> (RunnerState, metrics)
    rollout: Callable   # RunnerState -> (RunnerState, Transition (num_steps, num_envs, ...), episode stats)
    num_chunks: int     # chunks `train` runs to reach total_timesteps


def make_train(args: Args, env, eval_env=None) -> TrainFns:
    """Pure functions for one seed; batch seeds with jax.vmap. `args` is static configuration."""
    eval_env = env if eval_env is None else eval_env
    obs_size, action_size, num_envs = env.observation_size, env.action_size, args.num_envs
    tx = make_optimizer(args)
    steps_per_chunk = args.num_steps * args.iterations_per_chunk
    num_chunks = math.ceil(math.ceil(args.total_timesteps / num_envs) / steps_per_chunk)
    num_iterations = num_chunks * args.iterations_per_chunk
    batch_size = num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches

    def normalize(obs_norm, obs):
        return simba.rsnorm_apply(obs_norm, obs, clip=args.obs_clip)

    @seed_by_seed
    def init_learner(key):
        params = init_params(key, args, obs_size, action_size)
        return Learner(params, tx.init(params))

    # what the non-finite guard checks: the metrics of one abstract update, and every network
    example = Batch(jnp.zeros((2, obs_size)), jnp.zeros((2, action_size)), *[jnp.zeros(2)] * 4)
    guarded = guard_names(functools.partial(update, args, tx), init_learner, example, jnp.float32(1.0))

    def init(key):
        k_params, k_env, k_state = jax.random.split(key, 3)
        return RunnerState(
            learner=init_learner(k_params), obs_norm=simba.rsnorm_init(obs_size), reward_norm=simba.rsnorm_init(1),
            running_return=jnp.zeros(num_envs), env_state=jax.vmap(env.reset)(jax.random.split(k_env, num_envs)),
            key=k_state, step=jnp.zeros((), jnp.int32), **guard_init(guarded))

    def env_step(state: RunnerState, key):
        """One batched env step with the current policy (+ RSNorm updates) -> (state, (transition, episode stats))."""
        params = state.learner.params
        obs = state.env_state.obs
        obs_norm = rsnorm_update_finite(state.obs_norm, obs)
        norm_obs = normalize(obs_norm, obs)
        mean = simba.apply(params["actor"], norm_obs)
        action = mean + jnp.exp(params["log_std"]) * jax.random.normal(key, mean.shape)
        env_state = jax.vmap(env.step)(state.env_state, action)  # the env clips to [-1, 1]
        done = ((env_state.terminated + env_state.truncated) > 0).astype(jnp.float32)
        reward, reward_norm, running_return = env_state.reward, state.reward_norm, state.running_return
        if args.norm_reward:
            running_return = args.gamma * running_return + reward
            reward_norm = rsnorm_update_finite(reward_norm, running_return[:, None])
            reward = reward / jnp.sqrt(reward_norm.var[0] + 1e-8)
            running_return = jnp.where((done > 0) | ~jnp.isfinite(running_return), 0.0, running_return)
        transition = Transition(
            obs=norm_obs, action=action, log_prob=gaussian_log_prob(mean, params["log_std"], action),
            value=value_fn(params["critic"], norm_obs), reward=reward,
            next_value=value_fn(params["critic"], normalize(obs_norm, env_state.final_obs)),
            terminated=env_state.terminated, done=done)
        state = state._replace(obs_norm=obs_norm, reward_norm=reward_norm, running_return=running_return,
                               env_state=env_state, step=state.step + 1)
        return count_nonfinite(state, env_state), (transition, episode_stats(env_state))

    def rollout(state: RunnerState):
        """num_steps batched env steps with the current policy -> (state, time-major Transition, episode stats)."""
        key, k_rollout = jax.random.split(state.key)
        state, (traj, episodes) = jax.lax.scan(env_step, state._replace(key=key),
                                               jax.random.split(k_rollout, args.num_steps))
        return state, traj, episodes

    def learn(carry, batch_and_lr):
        """One minibatch update; skipped once the epochs have stopped (--target-kl)."""
        state, stopped = carry
        batch, learning_rate = batch_and_lr
        learner, metrics = update(args, tx, state.learner, batch, learning_rate)
        if args.target_kl is not None:
            learner = jax.tree.map(lambda new, old: jnp.where(stopped, old, new), learner, state.learner)
        state, accepted, nonfinite = nonfinite_guard(args, state._replace(learner=learner), metrics, ~stopped)
        return (state, stopped), (metrics, accepted, nonfinite)

    def iteration(state: RunnerState, _):
        """Rollout of num_steps steps, GAE, then update_epochs x num_minibatches minibatch updates."""
        iteration_index = state.step // args.num_steps
        if args.anneal_lr:
            learning_rate = args.learning_rate * (1.0 - iteration_index.astype(jnp.float32) / num_iterations)
        else:
            learning_rate = jnp.float32(args.learning_rate)
        state, traj, episodes = rollout(state)
        advantages, returns = gae(traj.reward, traj.value, traj.next_value, traj.terminated, traj.done,
                                  args.gamma, args.gae_lambda)
        flat = lambda x: x.reshape(batch_size, *x.shape[2:])  # noqa: E731
        batch = Batch(flat(traj.obs), flat(traj.action), flat(traj.log_prob), flat(traj.value),
                      flat(advantages), flat(returns))

        def epoch(carry, _):
            state, stopped = carry
            key, k_perm = jax.random.split(state.key)
            perm = jax.random.permutation(k_perm, batch_size)
            minibatches = jax.tree.map(lambda x: x[perm].reshape(args.num_minibatches, minibatch_size, *x.shape[1:]),
                                       batch)
            learning_rates = jnp.full(args.num_minibatches, learning_rate)
            (state, stopped), out = jax.lax.scan(learn, (state._replace(key=key), stopped),
                                                 (minibatches, learning_rates))
            if args.target_kl is not None:  # CleanRL: break after the epoch whose last minibatch exceeds target_kl
                stopped = stopped | (out[0]["losses/approx_kl"][-1] > args.target_kl)
            return (state, stopped), out

        (state, _), (metrics, accepted, nonfinite) = jax.lax.scan(epoch, (state, jnp.bool_(False)), None,
                                                                  length=args.update_epochs)
        unexplained = jnp.var(returns - traj.value)
        explained = jnp.where(jnp.var(returns) > 0, 1.0 - unexplained / jnp.var(returns), jnp.nan)
        extra = {"losses/explained_variance": explained, "charts/learning_rate": learning_rate,
                 "charts/update_epochs": jnp.sum(accepted) / args.num_minibatches,
                 "charts/action_std": jnp.mean(jnp.exp(state.learner.params["log_std"])),
                 "charts/reward_scale": (1.0 / jnp.sqrt(state.reward_norm.var[0] + 1e-8) if args.norm_reward
                                         else jnp.float32(1.0))}
        return state, (episodes, metrics, accepted, nonfinite, extra)

    def chunk(state: RunnerState):
        """iterations_per_chunk iterations -> (state, the chunk's metrics)."""
        learner_at_start = state.learner
        state, (episodes, metrics, accepted, nonfinite, extra) = jax.lax.scan(
            iteration, state, None, length=args.iterations_per_chunk)
        state, kept = params_guard(args, learner_at_start, state, ~nonfinite)
        return state, {**chunk_metrics(state, episodes, nonfinite),
                       **{k: _masked_mean(v, accepted & kept) for k, v in metrics.items()},
                       **{k: jnp.mean(jnp.asarray(v, jnp.float32)) for k, v in extra.items()}}

    def evaluate(state: RunnerState, key: jax.Array) -> dict:
        """num_eval_envs episodes with a = mu(s) (--no-eval-deterministic: sampled); see evaluate_episodes."""
        params, obs_norm = state.learner.params, state.obs_norm

        def policy(obs, key):
            action = simba.apply(params["actor"], normalize(obs_norm, obs))
            if not args.eval_deterministic:
                action = action + jnp.exp(params["log_std"]) * jax.random.normal(key, action.shape)
            return action
        return evaluate_episodes(args, eval_env, policy, key)

    def train(key: jax.Array):
        """init, then num_chunks chunks, then evaluate."""
        k_init, k_eval = jax.random.split(key)
        state, metrics = jax.lax.scan(lambda s, _: chunk(s), init(k_init), None, length=num_chunks)
        return state, {**metrics, **evaluate(state, k_eval)}

    return TrainFns(init, chunk, evaluate, train, rollout, num_chunks)


# ====================== infrastructure: a learner may skip everything below this line ======================
#
# How the four scripts (flowrl.py, snqf.py, sac.py, ppo.py) run; everything below is the same code in each of
# them, bar the arguments' checks (tests/test_layout.py):
#   * One iteration is one batched env step of num_envs envs, its buffer write and updates_per_step updates
#     (ppo.py: a rollout of num_steps steps, GAE and update_epochs x num_minibatches updates). `chunk` is one
#     jitted lax.scan over steps_per_chunk iterations (ppo.py: iterations_per_chunk); `train` composes init,
#     chunks and evaluate in pure JAX (jax.vmap(train) trains seeds in parallel; so does --num-seeds).
#   * The off-policy scripts' warm-up lives inside `chunk`: the first learning_starts env steps act uniformly at
#     random and their updates are undone (one select over the learner per batched step, not per update), so a
#     single compiled program steps the training envs (MJX compiles slowly). The delayed-update schedule is read
#     off the scan indices, not the state, so lax.cond stays a real branch under vmap; hence steps_per_chunk *
#     updates_per_step must be a multiple of policy_frequency.
#   * --num-devices: several seeds are split over local devices with jax.shard_map (each device runs its
#     seeds' whole chunk, no communication); one seed's training envs are split with sharding
#     annotations and XLA partitions the env step (`batched`). Results equal the one-device run's.
#   * Non-finite guards: transitions with a non-finite obs/action/reward/next_obs are not written to a replay
#     buffer (they go to a scratch row) and are counted; RSNorm skips a batch holding a non-finite observation;
#     a chunk in which an update yields a non-finite loss (`nonfinite_guard`, per update: a check of its
#     losses) or that ends with a non-finite parameter is undone as a whole (`params_guard`, once per chunk:
#     the learner, parameters and optimiser state, goes back to the chunk's start), the step and quantity are
#     recorded, and the Python loop stops (exit code 1) without checkpointing, so the last checkpoint holds good
#     parameters.

EVAL_KEYS = ("eval/episodic_return", "eval/episodic_length", "eval/success_rate")


# ---------------------------------------------------------------------------------------------------
# Arguments: this script's checks, then those every script shares. They raise ValueError naming the flag.
# ---------------------------------------------------------------------------------------------------

# Fields a resumed run may change; every other field must match the checkpoint's.
RESUMABLE_CHANGES = ("num_devices", "total_timesteps", "eval_every", "checkpoint_every",
                     "time_limit", "resume", "tensorboard", "track", "wandb_project_name",
                     "compile_cache")
# A configuration that runs in minutes on a 2-core CPU (docs/BENCHMARKS.md 7); printed at start on a CPU.
CPU_DEMO = "--num-envs 16 --num-steps 32 --num-minibatches 4 --hidden 64 --total-timesteps 20480 --eval-every 10240"


def validate_args(args: Args) -> None:
    """Raise ValueError naming the offending flag, before any env is built or anything compiled."""
    validate_shared_args(args, ("num_steps", "iterations_per_chunk", "update_epochs", "num_minibatches"))
    _need(0.0 <= args.gae_lambda <= 1.0, f"--gae-lambda must lie in [0, 1], got {args.gae_lambda!r}")
    _need(math.isfinite(args.clip_coef) and args.clip_coef > 0,
          f"--clip-coef must be a positive finite number, got {args.clip_coef!r}")
    _need(math.isfinite(args.ent_coef) and args.ent_coef >= 0,
          f"--ent-coef must be a finite number >= 0, got {args.ent_coef!r}")
    _need(math.isfinite(args.vf_coef) and args.vf_coef > 0,
          f"--vf-coef must be a positive finite number, got {args.vf_coef!r}")
    _need(math.isfinite(args.max_grad_norm) and args.max_grad_norm > 0,
          f"--max-grad-norm must be a positive finite number, got {args.max_grad_norm!r}")
    _need(math.isfinite(args.init_log_std), f"--init-log-std must be finite, got {args.init_log_std!r}")
    _need(args.target_kl is None or (math.isfinite(args.target_kl) and args.target_kl > 0),
          f"--target-kl must be a positive finite number (or left out: no early stop), got {args.target_kl!r}")
    batch = args.num_envs * args.num_steps
    _need(batch % args.num_minibatches == 0,
          f"--num-envs * --num-steps ({args.num_envs} * {args.num_steps} = {batch}) must be divisible by "
          f"--num-minibatches ({args.num_minibatches}): change --num-minibatches or --num-steps")
    _need(not args.norm_adv or batch // args.num_minibatches >= 2,
          f"--num-minibatches ({args.num_minibatches}) leaves minibatches of {batch // args.num_minibatches} "
          "transition(s): --norm-adv needs at least 2 per minibatch")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _need(ok, message: str) -> None:
    if not ok:
        raise ValueError(message)


def validate_shared_args(args: Args, positive: tuple = ()) -> None:
    """The checks of the fields every script has, and that the fields `positive` are positive integers."""
    positive = ("num_seeds", "total_timesteps", "num_envs") + tuple(positive) + (
        "hidden", "expansion", "critic_blocks", "actor_blocks", "num_eval_envs", "eval_every", "checkpoint_every")
    for name in positive:
        value = getattr(args, name)
        _need(isinstance(value, int) and value > 0, f"{_flag(name)} must be a positive integer, got {value!r}")
    _need(args.impl in ("auto", "jax", "warp"), f"--impl must be 'auto', 'jax' or 'warp', got {args.impl!r}")
    _need(args.impl != "warp" or importlib.util.find_spec("warp") is not None,
          "--impl warp needs MuJoCo Warp, which is not installed: pip install -e '.[warp]' (or pass --impl jax)")
    _need(isinstance(args.num_devices, int) and 0 <= args.num_devices <= jax.local_device_count(),
          f"--num-devices must lie in [0, {jax.local_device_count()}] (the local devices; 0: all), "
          f"got {args.num_devices!r}")
    if args.num_seeds > 1:
        _need(args.num_seeds % num_devices(args) == 0,
              f"--num-seeds ({args.num_seeds}) must be a multiple of the number of devices ({num_devices(args)}): "
              "every device trains the same number of seeds")
    else:
        _need(args.num_envs % num_devices(args) == 0,
              f"--num-envs ({args.num_envs}) must be a multiple of the number of devices ({num_devices(args)}): "
              "with one seed, every device steps the same number of its envs")
    _need(args.eval_max_steps >= 0, f"--eval-max-steps must be >= 0, got {args.eval_max_steps!r}")
    _need(isinstance(args.time_limit, (int, float)) and math.isfinite(args.time_limit) and args.time_limit >= 0,
          f"--time-limit must be a finite number of seconds >= 0 (0: no limit), got {args.time_limit!r}")
    if args.track:  # here, before any env is built or anything compiled; run() imports it again to log
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise ValueError("--track needs Weights & Biases, which is not installed: pip install wandb "
                             "(or leave out --track)") from None
    _need(math.isfinite(args.learning_rate) and args.learning_rate > 0,
          f"--learning-rate must be a positive finite number, got {args.learning_rate!r}")
    _need(0.0 <= args.gamma <= 1.0, f"--gamma must lie in [0, 1], got {args.gamma!r}")
    _need(args.network in NETWORKS, f"--network must be one of {sorted(NETWORKS)}, got {args.network!r}")
    _need(args.obs_clip > 0, f"--obs-clip must be positive, got {args.obs_clip!r}")


# ---------------------------------------------------------------------------------------------------
# The non-finite guard, and the names of what it checks.
# ---------------------------------------------------------------------------------------------------

def _all_finite(tree) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def _masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of values where mask; NaN (a blank CSV cell) where there is none."""
    count = jnp.sum(mask)
    return jnp.sum(jnp.where(mask, values, 0.0)) / jnp.where(count > 0, count, jnp.nan)


def guard_names(update_fn: Callable, init_learner: Callable, *inputs) -> list:
    """What nonfinite_guard checks, read off one abstract update_fn(learner, *inputs) -> (learner, metrics, ...):
    every metric's name, then params/<name> of every network."""
    learner = jax.eval_shape(init_learner, jax.random.PRNGKey(0))
    metrics = jax.eval_shape(update_fn, learner, *inputs)[1:]
    names = sorted({name for returned in metrics for name in returned})
    return names + [f"params/{name}" for name in sorted(learner.params)]


def guard_init(names: list) -> dict:
    """The guard's fields of a fresh RunnerState: nothing non-finite yet."""
    zero = jnp.zeros((), jnp.int32)
    return dict(nonfinite_env_steps=zero, error_step=zero - 1, error={name: jnp.zeros((), bool) for name in names})


def nonfinite_guard(args: Args, state, metrics: dict, counted=True):
    """Check one update's `metrics` (its losses, computed before the step) where it is `counted` (after the
    warm-up; ppo.py: before the epochs stop); the first non-finite one's global step and quantities are recorded
    (error_step, error). Nothing is undone here, so that no update selects over every parameter: params_guard
    undoes the chunk that holds it.

    Returns (state, accepted, nonfinite): whether the update counts and is finite, and whether it is non-finite."""
    bad = {name: ~jnp.isfinite(v) for name, v in metrics.items()}
    nonfinite = jnp.any(jnp.stack(list(bad.values()))) & counted
    first = nonfinite & (state.error_step < 0)
    state = state._replace(
        error_step=jnp.where(first, state.step * args.num_envs, state.error_step),
        error={name: jnp.where(first, bad[name], v) if name in bad else v for name, v in state.error.items()})
    return state, ~nonfinite & counted, nonfinite


def params_guard(args: Args, learner_at_start, state, keep: jax.Array):
    """At the end of a chunk, once: the learner goes back to `learner_at_start`, the chunk's input, unless every
    update's `keep` flag holds (its losses were finite, nonfinite_guard) and every parameter is finite (an update
    with finite losses can still step to inf or NaN), so a chunk with a non-finite update is undone as a whole. A
    non-finite parameter is recorded as nonfinite_guard records a loss (at the chunk's last global step unless an
    earlier update of the chunk was recorded). The Python loop stops after a record without checkpointing, so no
    non-finite value is kept or saved.

    Returns (state, kept): kept is whether the chunk's updates stayed."""
    keep = jnp.all(keep)
    bad = {f"params/{name}": keep & ~_all_finite(p) for name, p in state.learner.params.items()}
    failed = jnp.any(jnp.stack(list(bad.values())))
    kept = keep & ~failed
    learner = jax.tree.map(lambda start, end: jnp.where(kept, end, start), learner_at_start, state.learner)
    first = failed & (state.error_step < 0)
    return state._replace(
        learner=learner,
        error_step=jnp.where(first, state.step * args.num_envs, state.error_step),
        error={name: v | bad[name] if name in bad else v for name, v in state.error.items()}), kept


def rsnorm_update_finite(norm: simba.RSNormState, x: jax.Array) -> simba.RSNormState:
    """simba.rsnorm_update with the batch x, skipped if x holds a non-finite value."""
    ok = jnp.all(jnp.isfinite(x))
    return jax.tree.map(lambda new, old: jnp.where(ok, new, old), simba.rsnorm_update(norm, x), norm)


def count_nonfinite(state, env_state, dropped=None):
    """`state` with the env steps that the env flagged info['nonfinite'] counted, and the transitions a replay
    buffer rejected (`dropped`, the off-policy scripts)."""
    state = state._replace(
        nonfinite_env_steps=state.nonfinite_env_steps + jnp.sum(env_state.info["nonfinite"] > 0).astype(jnp.int32))
    return state if dropped is None else state._replace(nonfinite_transitions=state.nonfinite_transitions + dropped)


# ---------------------------------------------------------------------------------------------------
# Seeds one at a time, episode statistics, and evaluation with Warp's shared buffers.
# ---------------------------------------------------------------------------------------------------

def seed_by_seed(init_fn: Callable) -> Callable:
    """init_fn(key), but vmapped over seeds it builds one seed after another (lax.map) instead of batching them:
    jax 0.10's CPU backend can deadlock on machines with few cores when one jitted program runs several batched
    QRs, which the orthogonal initialiser uses (see simba.init_ensemble); `batched` initialises seeds one at a
    time too."""
    init_fn = jax.custom_batching.custom_vmap(init_fn)

    @init_fn.def_vmap
    def _(axis_size, in_batched, keys):
        out = jax.lax.map(init_fn, keys)
        return out, jax.tree.map(lambda _: True, out)
    return init_fn


def episode_stats(env_state) -> dict:
    """Sums over the training envs of one batched env step: returns and lengths of the episodes that ended,
    their number, how many of them ended by each termination cause, and the mean of every reward term."""
    info = env_state.info
    done = (env_state.terminated + env_state.truncated) > 0
    return {
        "return_sum": jnp.sum(jnp.where(done, info["episode_return"], 0.0)),
        "length_sum": jnp.sum(jnp.where(done, info["episode_length"], 0.0)),
        "episodes": jnp.sum(done),
        **{f"{cause}_sum": jnp.sum(done & (info[cause] > 0)) for cause in TERMINATION_CAUSES},
        **{f"reward_terms/{k}": jnp.mean(v) for k, v in info["terms"].items()},
    }


def chunk_metrics(state, stats: dict, nonfinite: jax.Array) -> dict:
    """charts/* and reward_terms/* of a chunk from its stacked episode_stats, the state's non-finite counters and
    the guard's per-update `nonfinite` flags."""
    stats = dict(stats)
    episodes = jnp.sum(stats.pop("episodes"))
    per_episode = jnp.where(episodes > 0, episodes, jnp.nan)
    counters = [name for name in ("nonfinite_transitions", "nonfinite_env_steps") if name in state._fields]
    return {
        "charts/episodic_return": jnp.sum(stats.pop("return_sum")) / per_episode,
        "charts/episodic_length": jnp.sum(stats.pop("length_sum")) / per_episode,
        "charts/episodes": episodes.astype(jnp.float32),
        **{f"charts/{cause}_fraction": jnp.sum(stats.pop(f"{cause}_sum")) / per_episode
           for cause in TERMINATION_CAUSES},
        **{f"charts/{name}": getattr(state, name).astype(jnp.float32) for name in counters},
        "charts/rejected_updates": jnp.sum(nonfinite).astype(jnp.float32),
        **{k: jnp.mean(v) for k, v in stats.items()},
    }


def evaluate_episodes(args: Args, eval_env, policy: Callable, key: jax.Array) -> dict:
    """num_eval_envs episodes of at most eval_max_steps steps (0: the env's episode length) with
    policy(obs, key) -> action; only each env's first episode counts. Steps until all of them have ended."""
    num_eval, eval_steps = args.num_eval_envs, args.eval_max_steps or eval_env.episode_length
    k_reset, k_noise = jax.random.split(key)

    def body(carry, k):
        env_leaves, ret, length, success, finished = carry
        env_state = with_shared(env_leaves)
        env_state = jax.vmap(eval_env.step)(env_state, policy(env_state.obs, k))
        live = ~finished
        done = (env_state.terminated + env_state.truncated) > 0
        ret = ret + jnp.where(live, env_state.reward, 0.0)
        success = jnp.where(live & done, env_state.info["success"] > 0, success)
        return (split_shared(env_state)[0], ret, length + live, success, finished | done), None

    env_state = jax.vmap(eval_env.reset)(jax.random.split(k_reset, num_eval))
    # Under a vmap over seeds the loop's predicate differs per seed, so jax.lax.while_loop batches its whole
    # carry; the buffers that MJX's Warp Data shares among envs must not gain a seed axis (vmap_mapped), so
    # they stay out of the carry: scratch space and constants, which every step rewrites or only reads.
    env_leaves, with_shared = split_shared(env_state)
    zeros = jnp.zeros(num_eval)
    carry = (env_leaves, zeros, zeros, jnp.zeros(num_eval, bool), jnp.zeros(num_eval, bool))
    keys = jax.random.split(k_noise, eval_steps)
    # Stop once every env's first episode has ended: MJX steps are latency-bound at a few envs, and early
    # in training episodes last tens of steps, not eval_steps.
    _, (_, ret, length, success, finished) = jax.lax.while_loop(
        lambda c: (c[0] < eval_steps) & ~jnp.all(c[1][-1]),
        lambda c: (c[0] + 1, body(c[1], keys[c[0]])[0]), (jnp.zeros((), jnp.int32), carry))
    success = jnp.where(finished, success, ret >= SUCCESS_RETURN)  # rewards are >= 0 on g1-window-v0
    return dict(zip(EVAL_KEYS, (jnp.mean(ret), jnp.mean(length), jnp.mean(success.astype(jnp.float32)))))


# ---------------------------------------------------------------------------------------------------
# Checkpoints: one .npz per seed, numpy arrays and a JSON header (no pickle: loading one runs no code), written
# atomically and checked against the RunnerState template (names, shapes, dtypes, finite values) before anything
# is compiled. Identical in flowrl.py, snqf.py, sac.py and ppo.py (tests/test_checkpoint.py).
# ---------------------------------------------------------------------------------------------------

CHECKPOINT_FORMAT = "g1-checkpoint-2"  # g1-checkpoint-1 (ppo-g1-checkpoint-1) was a pickle, checkpoint.pkl
CHECKPOINT_FILE = "checkpoint.npz"
HEADER = "__header__"  # the member holding the JSON header (a 0-d str array); state arrays are named by key path


class CheckpointError(ValueError):
    """A checkpoint that is refused; the message is one line naming the file and the problem."""


def _named_leaves(tree) -> list:
    """(key path, leaf) of every leaf, e.g. (".learner.params['actor']['head']['w']", array): the array names."""
    return [(jax.tree_util.keystr(path), leaf) for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _optional(name: str) -> bool:
    """The replay buffer's arrays, which a checkpoint holds all or none of (--save-buffer)."""
    return name.startswith(".buffer.")


def _finite(name: str, x: np.ndarray) -> bool:
    """Whether x holds finite numbers only where a run never writes others: everywhere but the env state (the
    simulator's own arrays) and the replay buffer's last row (the scratch row of rejected transitions)."""
    if x.dtype.kind not in "fc" or name.startswith(".env_state"):
        return True
    return bool(np.all(np.isfinite(x[:-1] if _optional(name) and x.ndim else x)))


def _write_npz(path: str, arrays: dict) -> None:
    """An uncompressed .npz of `arrays` at `path`, as np.savez writes it but refusing object arrays; fsynced."""
    with open(path, "wb") as f:
        with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name, x in arrays.items():
                with zf.open(f"{name}.npy", "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, np.asarray(x), allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())


def save_checkpoint(path: str, args: Args, state: RunnerState, seed_index: int, run_names: list, global_step: int,
                    replace: bool = True) -> str:
    """Write seed `seed_index` of `state` (a leading seed axis on every leaf) to `path`: an .npz of its arrays,
    named by key path, and a JSON header: format, script, args, seed_index, run_names, global_step and every
    array's name, shape and dtype. The replay buffer's arrays only with --save-buffer. The file is written to
    path + ".tmp" and fsynced, then renamed onto `path`; with replace=False the caller renames the returned
    temporary path (save_checkpoints, once every seed's is written)."""
    keep_buffer = getattr(args, "save_buffer", True)
    arrays = {name: np.asarray(np.asarray(x)[seed_index]) for name, x in _named_leaves(jax.device_get(state))
              if keep_buffer or not _optional(name)}
    header = {"format": CHECKPOINT_FORMAT, "script": os.path.basename(__file__), "args": dataclasses.asdict(args),
              "seed_index": int(seed_index), "run_names": list(run_names), "global_step": int(global_step),
              "arrays": [[name, list(x.shape), x.dtype.str] for name, x in arrays.items()]}
    tmp = f"{path}.tmp"
    try:
        _write_npz(tmp, {HEADER: np.array(json.dumps(header)), **arrays})
        if replace:
            os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return tmp


def save_checkpoints(paths: list, args: Args, state: RunnerState, run_names: list, global_step: int) -> None:
    """Every seed's checkpoint (paths[i] for seed i): all written and fsynced first, then all renamed, so that a
    run killed while writing them leaves the previous set whole (a kill between two renames, microseconds apart,
    would leave seeds at two steps, which check_checkpoints refuses naming both)."""
    host, tmps = jax.device_get(state), []
    try:
        for i, path in enumerate(paths):
            tmps.append(save_checkpoint(path, args, host, i, run_names, global_step, replace=False))
    except BaseException:
        for tmp in tmps:
            os.remove(tmp)
        raise
    for tmp, path in zip(tmps, paths):
        os.replace(tmp, path)


def _read_array(path: str, zf: zipfile.ZipFile, name: str, want=None) -> np.ndarray:
    """Member `name` of the open .npz `zf` of file `path`, read without pickle: its npy header is parsed first
    and, with `want` = (shape, dtype), checked before the data is read."""
    try:
        with zf.open(f"{name}.npy") as f:
            version = np.lib.format.read_magic(f)
            if version not in ((1, 0), (2, 0)):
                raise ValueError(f"npy format version {version}")
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                np.lib.format.read_array_header_2_0
            shape, fortran_order, dtype = read_header(f)
            if dtype.hasobject:
                raise CheckpointError(f"{path}: {name} is an array of Python objects, which only pickle reads; "
                                      "refused")
            if want is not None and (tuple(shape), dtype) != (tuple(want[0]), want[1]):
                raise CheckpointError(f"{path}: {name} is {dtype} {tuple(shape)}, but {os.path.basename(__file__)} "
                                      f"with the checkpoint's args expects {want[1]} {tuple(want[0])}")
            size = math.prod(shape) * dtype.itemsize
            data = f.read(size)
            if len(data) != size:
                raise ValueError("its data is cut short")
    except CheckpointError:
        raise
    except KeyError:
        raise CheckpointError(f"{path}: no array {name}") from None
    except Exception as e:  # noqa: BLE001 - zipfile, zlib and npy header errors alike mean a damaged file
        raise CheckpointError(f"{path} is truncated or damaged ({name}: {type(e).__name__}: {e})") from None
    array = np.frombuffer(data, dtype)
    return array.reshape(shape[::-1]).T if fortran_order else array.reshape(shape)


def read_checkpoint(path: str) -> dict:
    """The JSON header of one checkpoint of this script (see save_checkpoint), checked; no state array is read.
    A pickle (checkpoint.pkl of an older version, or anything else) is refused unread."""
    script = os.path.basename(__file__)
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
        if magic[:1] == b"\x80":
            raise CheckpointError(f"{path} is a pickle (a checkpoint.pkl of an older version?): unpickling can run "
                                  f"any code the file carries, so {script} does not read it; resume from a "
                                  f"{CHECKPOINT_FILE}")
        if magic != b"PK\x03\x04":
            raise CheckpointError(f"{path} is not a checkpoint of {script} (not an .npz file)")
        with zipfile.ZipFile(path) as zf:
            if f"{HEADER}.npy" not in zf.namelist():
                raise CheckpointError(f"{path} is not a checkpoint of {script} (an .npz without {HEADER})")
            text = _read_array(path, zf, HEADER)
            members = [n[:-4] for n in zf.namelist() if n.endswith(".npy") and n != f"{HEADER}.npy"]
    except CheckpointError:
        raise
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such file") from None
    except OSError as e:
        raise CheckpointError(f"{path}: cannot be read ({type(e).__name__}: {e})") from None
    except Exception as e:  # noqa: BLE001 - whatever zipfile raises on a damaged archive
        raise CheckpointError(f"{path} is truncated or damaged ({type(e).__name__}: {e})") from None
    try:
        header = json.loads(str(text)) if text.dtype.kind == "U" and text.shape == () else None
    except ValueError:
        header = None
    if not isinstance(header, dict):
        raise CheckpointError(f"{path} is not a checkpoint of {script} (its {HEADER} is not a JSON object)")
    if header.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} has format {header.get('format')!r}; {script} reads {CHECKPOINT_FORMAT!r}")
    if header.get("script") != script:
        raise CheckpointError(f"{path} is a checkpoint of {header.get('script')!r}, not of {script!r}")
    types = {"args": dict, "seed_index": int, "run_names": list, "global_step": int, "arrays": list}
    bad = [k for k, t in types.items() if not isinstance(header.get(k), t) or isinstance(header.get(k), bool)]
    names = header.get("run_names")
    if not bad and not (names and all(isinstance(n, str) and n not in ("", ".", "..") and os.path.basename(n) == n
                                      for n in names)):
        bad.append("run_names (directory names)")
    if not bad and not (0 <= header["seed_index"] < len(names) and header["global_step"] >= 0):
        bad.append("seed_index or global_step")
    for entry in header["arrays"] if not bad else []:
        try:
            name, shape, dtype = entry
            if not (isinstance(name, str) and isinstance(shape, list) and isinstance(dtype, str)
                    and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)):
                raise TypeError
            np.dtype(dtype)
        except Exception:  # noqa: BLE001 - not [name, shape, dtype]
            bad.append(f"arrays (entry {str(entry)[:60]})")
            break
    if bad:
        raise CheckpointError(f"{path}: its header lacks or mistypes {', '.join(bad)}")
    if sorted(a[0] for a in header["arrays"]) != sorted(members):
        raise CheckpointError(f"{path} is damaged: its header does not list the arrays it holds")
    return header


def check_resume_args(args: Args, saved: dict) -> None:
    """Every field outside RESUMABLE_CHANGES must match; a field this script lacks (another script's
    checkpoint) counts as a difference."""
    missing = object()
    diff = [f"{_flag(k)} (checkpoint {saved[k]!r}, now {getattr(args, k, 'absent')!r})"
            for k in saved if k not in RESUMABLE_CHANGES and saved[k] != getattr(args, k, missing)]
    diff += [f"{_flag(k)} (absent from the checkpoint)" for k in vars(args)
             if k not in saved and k not in RESUMABLE_CHANGES]
    if diff:
        raise CheckpointError("--resume needs the checkpoint's arguments; these differ: " + ", ".join(diff))


def check_checkpoints(path: str, args: Args | None = None) -> list:
    """[(file, header)] of `path` and of its sibling seeds' checkpoints (<runs>/<run_name>/checkpoint.npz), in
    seed order, checked to be one run's at one step, and `args` (unless None) against theirs (check_resume_args).
    Reads headers only: __main__ calls it before building the env."""
    first = read_checkpoint(path)
    if args is not None:
        check_resume_args(args, first["args"])
    root = os.path.dirname(os.path.dirname(os.path.abspath(path)))
    found = []
    for i, name in enumerate(first["run_names"]):
        sibling = os.path.join(root, name, CHECKPOINT_FILE)
        file, header = (path, first) if i == first["seed_index"] else (sibling, read_checkpoint(sibling))
        differ = [k for k in ("args", "run_names", "global_step") if header[k] != first[k]]
        if differ or header["seed_index"] != i:
            raise CheckpointError(f"{file} (seed {i} of {len(first['run_names'])}, global step "
                                  f"{header['global_step']:,}) is not of the run and step of {path} (global step "
                                  f"{first['global_step']:,}): {', '.join(differ or ['seed_index'])} not the same")
        found.append((file, header))
    return found


def load_checkpoints(path: str, template: RunnerState, args: Args | None = None):
    """Load `path` and its sibling seeds' checkpoints (check_checkpoints) and stack them on the template's
    structure (jax.eval_shape of the vmapped init: a leading seed axis). Every array must have the template's name,
    shape and dtype and finite values (_finite); the replay buffer may be absent (zeros then). Headers are all
    checked before any array is read, and arrays before anything is returned: a CheckpointError, and nothing
    written, otherwise.

    Returns (state, header of `path`, buffer_restored)."""
    found = check_checkpoints(path, args)
    expected = [(name, (tuple(s.shape[1:]), np.dtype(s.dtype))) for name, s in _named_leaves(template)]
    want = dict(expected)
    seeds = jax.tree.leaves(template)[0].shape[0]
    if len(found) != seeds:
        raise CheckpointError(f"{path} is one of {len(found)} seeds' checkpoints; {seeds} expected (--num-seeds)")
    buffer = [name for name in want if _optional(name)]
    has_buffer = True
    for file, header in found:
        listed = {a[0]: (tuple(a[1]), np.dtype(a[2])) for a in header["arrays"]}
        with_buffer = any(name in listed for name in buffer)
        missing = [name for name in want if name not in listed and (with_buffer or not _optional(name))]
        unexpected = [name for name in listed if name not in want]
        if missing or unexpected:
            raise CheckpointError(f"{file} does not hold the arrays {os.path.basename(__file__)} with its args expects "
                                  f"(missing: {', '.join(missing[:3]) or 'none'}; unexpected: "
                                  f"{', '.join(unexpected[:3]) or 'none'})")
        for name, (shape, dtype) in listed.items():
            if (shape, dtype) != want[name]:
                raise CheckpointError(f"{file}: {name} is {dtype} {shape}, but {os.path.basename(__file__)} with the "
                                      f"checkpoint's args expects {want[name][1]} {want[name][0]}")
        has_buffer = has_buffer and with_buffer
    stacks = {}
    for file, _ in found:
        try:
            with zipfile.ZipFile(file) as zf:
                for name, shape_dtype in expected:
                    if has_buffer or not _optional(name):
                        x = _read_array(file, zf, name, shape_dtype)
                        if not _finite(name, x):
                            raise CheckpointError(f"{file}: {name} holds a non-finite value (NaN or inf), which a "
                                                  "run never checkpoints")
                        stacks.setdefault(name, []).append(x)
        except (OSError, zipfile.BadZipFile) as e:
            raise CheckpointError(f"{file} is truncated or damaged ({type(e).__name__}: {e})") from None
    stacked = {name: np.stack(xs) if len(xs) > 1 else xs[0][None] for name, xs in stacks.items()}
    leaves = [jnp.asarray(stacked[name]) if name in stacked else jnp.zeros(s.shape, s.dtype)
              for (name, _), s in zip(expected, jax.tree.leaves(template))]
    return jax.tree.unflatten(jax.tree.structure(template), leaves), found[0][1], has_buffer


def truncate_csv(path: str, global_step: int) -> int:
    """Drop the rows of the CSV at `path` past `global_step` (a resumed run's checkpoint step): those a process
    logged after its last checkpoint before it was stopped, which the resumed run logs again, and a row cut short.
    Rewritten atomically, and only if a row goes. Returns the number of rows dropped."""
    if not os.path.exists(path):
        return 0
    with open(path, newline="") as f:
        text = f.read()
    rows = list(csv.reader(text.splitlines()))
    if not rows or "global_step" not in rows[0]:
        return 0
    column = rows[0].index("global_step")
    keep = [r for r in rows[1:] if len(r) == len(rows[0]) and r[column].isdigit() and int(r[column]) <= global_step]
    if len(keep) == len(rows) - 1 and text.endswith("\n"):
        return 0
    tmp = f"{path}.tmp"
    with open(tmp, "w", newline="") as f:
        csv.writer(f).writerows([rows[0]] + keep)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return len(rows) - 1 - len(keep)


# ---------------------------------------------------------------------------------------------------
# TensorBoard event files, written without TensorBoard or TensorFlow: runs/<run_name>/events.out.tfevents.<unix
# time>.<hostname> (CleanRL's SummaryWriter layout), one Event per metrics.csv row. Identical in flowrl.py,
# snqf.py, sac.py and ppo.py (tests/test_tensorboard.py).
# ---------------------------------------------------------------------------------------------------

_CRC32C_TABLE = [functools.reduce(lambda c, _: (c >> 1) ^ (0x82F63B78 if c & 1 else 0), range(8), n)
                 for n in range(256)]
_FLOAT32_MAX = float(np.finfo(np.float32).max)


def crc32c(data: bytes) -> int:
    """CRC-32C (Castagnoli: polynomial 0x82F63B78 reflected), table-driven; TFRecord's checksum."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc = _CRC32C_TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def _varint(n: int) -> bytes:
    out = bytearray()
    while n > 0x7F:
        out.append(n & 0x7F | 0x80)
        n >>= 7
    return bytes(out + bytes([n]))


def _field(number: int, wire_type: int, payload: bytes) -> bytes:
    """One protobuf field: its key, then the payload (length-prefixed for wire type 2)."""
    return _varint(number << 3 | wire_type) + (_varint(len(payload)) if wire_type == 2 else b"") + payload


def write_events(path: str, step: int, wall_time: float, scalars: dict, start_step: int = 0) -> None:
    """Append one Event holding `scalars` (tag -> value; NaN, inf and values beyond float32 left out) at `step`
    to the TensorBoard event file `path`. A new file starts with the file_version Event and a SessionLog START
    at start_step + 1 (start_step: 0, or the checkpoint's step on --resume): TensorBoard's Python loaders then drop
    the points past the checkpoint that an older file in the directory holds, as truncate_csv drops their rows
    (its Rust loader drops those of a tag when the tag is logged again, at a step not past them).
    The format (TensorFlow's core/util/event.proto, core/framework/summary.proto, core/lib/io/record_writer.cc):
    TFRecords, each a uint64 little-endian length, the uint32 masked CRC-32C of those 8 bytes, the data, the
    masked CRC-32C of the data (masked: ((crc >> 15) | (crc << 17)) + 0xa282ead8 mod 2^32), of serialised Event
    protobufs: wall_time (field 1, double), step (2, int64) and one of file_version (3, string), summary (5,
    Summary: repeated value (1) of Summary.Value: tag (1, string), simple_value (2, float)), session_log (7,
    SessionLog: status (1, enum; START = 1))."""
    def record(data: bytes) -> bytes:
        masked = lambda b: (((c := crc32c(b)) >> 15 | c << 17) + 0xA282EAD8) & 0xFFFFFFFF
        length = struct.pack("<Q", len(data))
        return length + struct.pack("<I", masked(length)) + data + struct.pack("<I", masked(data))

    wall = _field(1, 1, struct.pack("<d", wall_time))
    values = b"".join(_field(1, 2, _field(1, 2, tag.encode()) + _field(2, 5, struct.pack("<f", value)))
                      for tag, value in scalars.items() if abs(value) <= _FLOAT32_MAX)
    events = [wall + _field(2, 0, _varint(step)) + _field(5, 2, values)]
    if not os.path.exists(path) or os.path.getsize(path) == 0:
        start = wall + _field(2, 0, _varint(start_step + 1)) + _field(7, 2, _field(1, 0, _varint(1)))
        events = [wall + _field(3, 2, b"brain.Event:2"), start] + events
    with open(path, "ab") as f:
        f.write(b"".join(map(record, events)))


# ---------------------------------------------------------------------------------------------------
# The Python loop: logging, evaluation, checkpoints, the non-finite stop.
# ---------------------------------------------------------------------------------------------------

def _fmt(value) -> str:
    value = float(value)
    return "" if not math.isfinite(value) else repr(value)


def _nanmean(x) -> float:
    x = np.asarray(x, np.float64)
    return float(np.mean(x[np.isfinite(x)])) if np.isfinite(x).any() else float("nan")


def num_devices(args: Args) -> int:
    """--num-devices resolved: 0 means every local device."""
    return args.num_devices or jax.local_device_count()


def seed_mesh(args: Args):
    """A one-axis mesh of the first num_devices local devices: "seeds" with several seeds, "envs" with one;
    None for one device."""
    n = num_devices(args)
    return None if n == 1 else jax.sharding.Mesh(np.array(jax.local_devices()[:n]),
                                                 ("seeds",) if args.num_seeds > 1 else ("envs",))


def state_shardings(tree, mesh):
    """Where each leaf of `tree` lives: on a "seeds" mesh split along the leading seed axis; on an "envs"
    mesh the training envs (env_state's axis 1, after the seed axis) split and everything else replicated."""
    named = lambda *spec: jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(*spec))
    if mesh.axis_names == ("seeds",):
        return jax.tree.map(lambda _: named("seeds"), tree)
    shardings = jax.tree.map(lambda _: named(), tree)
    if hasattr(tree, "env_state"):
        shardings = shardings._replace(env_state=jax.tree.map(lambda _: named(None, "envs"), tree.env_state))
    return shardings


def place_seeds(tree, mesh):
    """Put `tree` (leading seed axis) on the mesh's devices as state_shardings says (no-op without a mesh)."""
    return tree if mesh is None else jax.device_put(tree, state_shardings(tree, mesh))


@functools.cache
def batched(fns: TrainFns, mesh=None):
    """init, chunk and evaluate over a leading seed axis, jitted (cached per make_train result). The Python
    loop of an off-policy script warms up through `chunk` (its first iterations act randomly): one compiled
    program steps the envs.

    With a "seeds" mesh, jax.shard_map gives every device the whole chunk (envs, buffer, updates) of its own
    seeds, with no communication. With an "envs" mesh (one seed), the training envs are split over the devices
    and the rest replicated; XLA partitions the env step (impl "jax" only). Results match one device."""
    donate = () if jax.default_backend() == "cpu" else (0,)  # donation saves a copy of the state on GPU
    init_one = jax.jit(fns.init)

    def init(keys):  # seed by seed, not vmapped: see seed_by_seed
        return place_seeds(jax.tree.map(lambda *x: jnp.stack(x), *[init_one(k) for k in keys]), mesh)

    def split(f):
        if mesh is None:
            return f
        if mesh.axis_names == ("seeds",):  # check_vma off: loop carries start unsharded; nothing communicates
            spec = jax.sharding.PartitionSpec("seeds")
            return jax.shard_map(f, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)

        def g(*args):  # keep a returned state split like the input, so the next call reuses this program
            out = f(*args)
            if isinstance(out, tuple) and hasattr(out[0], "env_state"):
                out = (jax.lax.with_sharding_constraint(out[0], state_shardings(out[0], mesh)),) + out[1:]
            return out
        return g

    return (init, jax.jit(split(over_seeds(fns.chunk)), donate_argnums=donate),
            jax.jit(split(over_seeds(fns.evaluate))))


def over_seeds(f):
    """jax.vmap over the leading seed axis, which every leaf of the state carries; with one seed, index it away
    instead. Under two vmaps (seeds x envs) MJX's Warp backend flattens both axes into one batch for its kernels;
    benchmarks/warp_seeds_check.py checks that this gives the physics of one flat batch (docs/BENCHMARKS.md 4.4).
    Warp's contact buffers, counters and index constants, shared by every env of that batch, are fields jax.vmap
    never maps (g1_window_env.vmap_mapped): they go in as one copy (all seeds hold the same) and come back copied
    to every seed."""
    def g(*args):
        n = jax.tree.leaves(args)[0].shape[0]
        if n == 1:
            return jax.tree.map(lambda x: x[None], f(*jax.tree.map(lambda x: x[0], args)))
        args = jax.tree.map(lambda x, mapped: x if mapped else x[0], args, vmap_mapped(args))
        out = jax.vmap(f)(*args)
        return jax.tree.map(lambda x, mapped: x if mapped else jnp.broadcast_to(x, (n,) + x.shape),
                            out, vmap_mapped(out))
    return g


def use_compile_cache(path: str) -> None:
    """Store every program that takes XLA over a second (JAX's default threshold) to compile in `path`, and load it
    from there in later runs; nothing if path is "". Called before the env is built, since its programs count too."""
    if path:
        jax.config.update("jax_compilation_cache_dir", os.path.expanduser(path))


def run(args: Args, env, eval_env=None, fns: TrainFns | None = None, started: float | None = None) -> int:
    """Train args.num_seeds seeds; returns the process exit code (1 after a non-finite update). charts/SPS
    counts env steps per second of chunk time only (no evaluation or checkpoints), from the second chunk on.

    `fns` may pass a make_train result to reuse its compiled code (tests); it must come from the same
    env and args up to the loop-level fields (total_timesteps, eval/checkpoint cadence, resume). `started` is
    the time.time() that --time-limit counts from (default: now); __main__ passes its own start, so that the
    env build, checkpoint loading and compilation all count."""
    validate_args(args)
    fns = make_train(args, env, eval_env) if fns is None else fns
    seeds = np.arange(args.seed, args.seed + args.num_seeds)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds))
    mesh = seed_mesh(args)
    init, chunk, evaluate = batched(fns, mesh)

    if args.resume:
        # Every array checked against the template before anything is compiled or written.
        state, saved, has_buffer = load_checkpoints(args.resume, jax.eval_shape(jax.vmap(fns.init), keys), args)
        state = place_seeds(state, mesh)
        run_names, global_step = saved["run_names"], saved["global_step"]
        print(f"resumed {', '.join(run_names)} at global step {global_step:,}")
        if not has_buffer and "warmup_until" in state._fields:  # refill the buffer in a warm-up; these steps count
            state = state._replace(warmup_until=state.step + fns.warmup_steps)
    else:
        stamp = int(time.time())
        run_names = [f"{args.exp_name}__{s}__{stamp}" for s in seeds]
        state = init(keys)
        global_step = 0
    runs_root = os.path.dirname(os.path.dirname(os.path.abspath(args.resume))) if args.resume else "runs"
    run_dirs = [os.path.join(runs_root, name) for name in run_names]
    for d in run_dirs:
        os.makedirs(d, exist_ok=True)
    params = jax.tree.map(lambda x: x[0], state.learner.params)
    print("parameters: " + ", ".join(f"{name} {simba.num_params(p):,}" for name, p in params.items())
          + f" (total {simba.num_params(params):,})")
    if "warmup_until" in state._fields and int(state.warmup_until[0]) > int(state.step[0]):
        print(f"warm-up: uniform-random actions until global step {int(state.warmup_until[0]) * args.num_envs:,}")
    if global_step >= args.total_timesteps:
        print(f"nothing to do: the checkpoint is at {global_step:,} >= --total-timesteps {args.total_timesteps:,}")
        return 0

    csv_paths = [os.path.join(d, "metrics.csv") for d in run_dirs]
    ckpt_paths = [os.path.join(d, CHECKPOINT_FILE) for d in run_dirs]
    event_paths = [os.path.join(d, f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}")
                   for d in run_dirs]  # a new file per process; TensorBoard reads a directory's files in order
    trackers = []
    if args.track:  # one W&B run per seed, logging what metrics.csv gets (validate_args checked that wandb imports)
        import wandb
        trackers = [wandb.init(project=args.wandb_project_name, name=name, config=dataclasses.asdict(args), dir=d,
                               reinit="create_new") for name, d in zip(run_names, run_dirs)]
    fieldnames = None
    if args.resume:  # rows logged after the checkpoint by the process that stopped: this run logs them again
        dropped = [truncate_csv(path, global_step) for path in csv_paths]
        if any(dropped):
            print(f"dropped {max(dropped)} row(s) past global step {global_step:,} from metrics.csv")
    if args.resume and os.path.exists(csv_paths[0]):
        with open(csv_paths[0], newline="") as f:
            fieldnames = next(csv.reader(f), None)
    next_eval = (global_step // args.eval_every + 1) * args.eval_every
    next_ckpt = (global_step // args.checkpoint_every + 1) * args.checkpoint_every
    last_good = ckpt_paths[0] if args.resume else None
    eval_metrics = {k: np.full(args.num_seeds, np.nan) for k in EVAL_KEYS}
    last_return = np.full(args.num_seeds, np.nan)
    timed_steps, timed_seconds, compiled = 0, 0.0, False
    started = time.time() if started is None else started
    deadline, finished = (started + args.time_limit if args.time_limit > 0 else math.inf), False
    start_step = global_step

    if jax.default_backend() == "cpu" and args.num_envs > 64:
        print(f"note: jax runs on the CPU (no GPU found): at --num-envs {args.num_envs} every chunk takes many minutes "
              f"here (2 cores step the G1 about 70 times a second). A run that ends in about 10 minutes:\n"
              f"  python {os.path.basename(__file__)} {CPU_DEMO}")
    print("compiling the training chunk, then running the first one (a GPU: 1-4 minutes; a CPU: 3-10 minutes)",
          flush=True)
    while not finished:
        t0 = time.time()
        state, metrics = chunk(state)
        metrics = jax.device_get(metrics)
        seconds = time.time() - t0
        step = int(state.step[0]) * args.num_envs
        if not compiled:
            print(f"first chunk: {seconds:.0f} s, compilation included ({step - global_step:,} env steps per seed); "
                  "one line per chunk from here", flush=True)
        if compiled:  # SPS excludes the first chunk, which includes compilation
            timed_steps, timed_seconds = timed_steps + step - global_step, timed_seconds + seconds
        compiled, global_step = True, step
        sps = timed_steps / timed_seconds if timed_seconds > 0 else float("nan")
        metrics["charts/SPS"] = np.full(args.num_seeds, sps)
        error_step = np.asarray(state.error_step)
        finished = global_step >= args.total_timesteps or time.time() >= deadline
        evaluated = global_step >= next_eval or finished
        if evaluated:
            eval_keys = jax.vmap(jax.random.fold_in)(jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds + 10**6)),
                                                     jnp.full(args.num_seeds, global_step, jnp.uint32))
            eval_metrics = jax.device_get(evaluate(state, place_seeds(eval_keys, mesh)))
            while next_eval <= global_step:
                next_eval += args.eval_every
        if fieldnames is None:
            fieldnames = ["global_step", "wall_time"] + sorted(metrics) + list(EVAL_KEYS)
        for i, path in enumerate(csv_paths):
            row = {"global_step": global_step, "wall_time": repr(time.time())}
            row.update({k: _fmt(v[i]) for k, v in metrics.items()})
            row.update({k: _fmt(eval_metrics[k][i]) if evaluated else "" for k in EVAL_KEYS})
            new_file = not os.path.exists(path)
            with open(path, "a", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=fieldnames, extrasaction="ignore")
                if new_file:
                    writer.writeheader()
                writer.writerow(row)
            scalars = {k: float(row[k]) for k in fieldnames
                       if k not in ("global_step", "wall_time") and row.get(k, "") != ""}  # the CSV's values
            if args.tensorboard:
                write_events(event_paths[i], global_step, float(row["wall_time"]), scalars, start_step)
            if trackers:
                trackers[i].log(scalars, step=global_step)
        last_return = np.where(np.isfinite(metrics["charts/episodic_return"]), metrics["charts/episodic_return"],
                               last_return)
        eta = (args.total_timesteps - global_step) / sps if sps > 0 else float("nan")
        print(f"step {global_step:>10,} | {sps:8,.0f} SPS | ETA {eta / 60:6.1f} min | "
              f"train return {_nanmean(last_return):7.2f} | eval return {_nanmean(eval_metrics[EVAL_KEYS[0]]):7.2f} | "
              f"success {_nanmean(eval_metrics[EVAL_KEYS[2]]):4.0%}", flush=True)

        if (error_step >= 0).any():
            errors = jax.device_get(state.error)
            for i in np.flatnonzero(error_step >= 0):
                names = [k for k in sorted(errors) if errors[k][i]]
                print(f"error: non-finite {', '.join(names)} in the update at global step {int(error_step[i]):,} "
                      f"(seed {seeds[i]}); the chunk that held it was undone, training stops here without "
                      f"checkpointing. Last good checkpoint: {last_good or 'none'}", file=sys.stderr, flush=True)
            return 1
        if global_step >= next_ckpt or finished:
            save_checkpoints(ckpt_paths, args, state, run_names, global_step)
            last_good = ckpt_paths[0]
            while next_ckpt <= global_step:
                next_ckpt += args.checkpoint_every
    if global_step < args.total_timesteps:
        print(f"--time-limit of {args.time_limit:g} s reached at global step {global_step:,} of "
              f"{args.total_timesteps:,}; continue with --resume {ckpt_paths[0]}")
    for tracker in trackers:
        tracker.finish()
    print(f"done: {global_step - start_step:,} env steps per seed; runs in {', '.join(run_dirs)}")
    return 0


if __name__ == "__main__":
    started = time.time()
    args = tyro.cli(Args)
    try:
        validate_args(args)
        if args.resume:  # the checkpoints' headers and args, before the env build (arrays: in run, before compiling)
            check_checkpoints(args.resume, args)
    except ValueError as e:
        sys.exit(f"{os.path.basename(__file__)}: {e}")
    use_compile_cache(args.compile_cache)
    from g1_window_env import EnvConfig, G1WindowEnv

    seeds_per_device = max(1, args.num_seeds // num_devices(args))
    env = G1WindowEnv(EnvConfig(impl=args.impl), num_envs=args.num_envs * seeds_per_device)
    eval_env = G1WindowEnv(EnvConfig(impl=args.impl), num_envs=args.num_eval_envs * seeds_per_device)
    if env.impl == "warp" and num_devices(args) > 1 and args.num_seeds == 1:
        sys.exit(f"{os.path.basename(__file__)}: splitting one seed's envs over devices needs --impl jax (XLA "
                 "cannot partition the Warp backend's kernels); with Warp, give each device whole seeds "
                 "(--num-seeds a multiple of --num-devices)")
    try:
        code = run(args, env, eval_env, started=started)
    except CheckpointError as e:
        sys.exit(f"{os.path.basename(__file__)}: {e}")
    sys.exit(code)
