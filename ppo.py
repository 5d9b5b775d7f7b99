"""PPO on HumanoidBench's g1-window-v0 (MuJoCo MJX): one self-contained, fully jitted script.

Schulman et al. 2017, "Proximal Policy Optimization Algorithms", arXiv 1707.06347 ("the paper"), with generalised
advantage estimation (Schulman et al. 2016, arXiv 1506.02438), in the style of PureJaxRL (Lu et al. 2022): thousands
of parallel MJX envs, and the rollout, GAE and every epoch of minibatch updates jitted together on the device.

    init; then, iteration after iteration, with all num_envs envs at once:
      rollout                num_steps env steps with a ~ pi_theta(s) (`env_step`), V(s_t) and V(s'_t) recorded
      gae                    advantages A_t and value targets R_t, a reverse scan over the rollout
      update_epochs times, over num_minibatches minibatches of the reshuffled rollout (`update`):
        ppo_loss             L_pi - ent_coef H + vf_coef L_V; one Adam step after clipping the gradient norm
      (with --target-kl, the remaining epochs are skipped once an epoch ends with approx_kl > target_kl)
    evaluate every eval_every env steps (a = mu(s))

Policy: pi_theta(a|s) = N(mu_theta(s), diag(sigma^2)), log sigma a state-independent vector (`log_std`), no tanh. The
env clips actions to [-1, 1]; the rollout stores the UNCLIPPED sample and its log-probability, so the ratio is that of
the Gaussian and the clipping part of the env's dynamics (as CleanRL and PureJaxRL; unbiased for the clipped env, at the
price of mass beyond +-1). Critic: V_phi(s), a separate network. Both read RSNorm-normalised observations.

Rollout of T = num_steps steps of N = num_envs envs: s_t, a_t, log pi_old(a_t|s_t), V(s_t), r_t, V(s'_t) (s'_t =
final_obs, the next observation before any auto-reset), terminated_t, done_t = terminated_t or truncated_t. GAE (`gae`):
    delta_t = r_t + gamma (1 - terminated_t) V(s'_t) - V(s_t)
    A_t     = delta_t + gamma lambda (1 - done_t) A_{t+1},   A_T = 0
    R_t     = A_t + V(s_t)                                   (value target)
At a truncation s'_t is the pre-reset observation and gamma V(s'_t) IS added (the time limit is not part of the state;
Pardo et al. 2018); at a termination nothing is bootstrapped. done_t cuts the recursion at either kind of episode end
(step t+1 is the next episode's); at the rollout's last step (not done) V(s'_{T-1}) = V(s_T) is the usual bootstrap.

Loss of one minibatch (A normalised to zero mean, unit std per minibatch, `norm_adv`):
    rho   = exp(log pi_theta(a|s) - log pi_old(a|s))
    L_pi  = mean max(-A rho, -A clip(rho, 1 - eps, 1 + eps))                        (clipped surrogate)
    L_V   = 0.5 mean (V_phi(s) - R)^2,  or with --clip-vloss
            0.5 mean max((V_phi(s) - R)^2, (V_old + clip(V_phi(s) - V_old, -eps, eps) - R)^2)
    H     = sum_i (log sigma_i + 0.5 log(2 pi e))                                   (entropy)
    L     = L_pi - ent_coef H + vf_coef L_V
one Adam (eps 1e-5) step on all parameters after clipping the global gradient norm to max_grad_norm. Diagnostics:
approx_kl = mean((rho - 1) - log rho) (Schulman's k3 estimator, as CleanRL), clipfrac = mean(|rho - 1| > eps).

Choices against PureJaxRL's and CleanRL's ppo_continuous_action.py ("the references"; docs/ALGORITHMS.md 4 has them in
full): truncations bootstrap from V(final_obs) where both references treat them as terminations; SimBa networks
(--network plain: the FlowRL stacks) instead of 2 x 64 tanh MLPs; RSNorm observations, stored normalised in the
rollout; reward scaling by the running return's std (--norm-reward, without CleanRL's clip); value clipping on
(--clip-vloss); losses logged as means over a chunk's counted updates. How the script runs: below the fence line.
"""

import csv
import dataclasses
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
    target_kl: float | None = None  # stop an iteration's epochs after one ending with approx_kl above it (CleanRL)
    # --- run and scale -------------------------------------------------------------------------------------
    exp_name: str = os.path.splitext(os.path.basename(__file__))[0]  # runs/<exp_name>__<seed>__<unix time>/
    seed: int = 1  # seed of the first run; --num-seeds K trains seeds seed .. seed+K-1
    num_seeds: int = 1  # seeds trained at once with jax.vmap (each logs and checkpoints to its own run dir)
    num_devices: int = 1  # local devices to split the seeds over (0: all; --num-seeds a multiple of it)
    impl: Literal["auto", "jax", "warp"] = "auto"  # MJX implementation; auto: warp on GPU when installed, else jax
    total_timesteps: int = 50_000_000  # env steps per seed (the last chunk may overshoot)
    iterations_per_chunk: int = 1  # rollout + update iterations per jitted chunk (one lax.scan); one CSV row per chunk
    num_eval_envs: int = 16  # parallel evaluation episodes per seed (only each env's first episode counts)
    eval_every: int = 1_000_000  # evaluate every this many env steps, and at the end
    eval_max_steps: int = 0  # evaluation horizon in env steps; 0: the env's episode length (1000 on g1-window-v0)
    eval_deterministic: bool = True  # evaluate with the mean action mu(s); otherwise with sampled actions
    checkpoint_every: int = 1_000_000  # write runs/<run>/checkpoint.safetensors every this many env steps, and last
    time_limit: float = 0.0  # stop after the chunk crossing this many seconds, evaluated and checkpointed (0: none)
    resume: str | None = None  # a checkpoint.safetensors to continue from (same args bar RESUMABLE_CHANGES)
    tensorboard: bool = True  # write TensorBoard event files next to metrics.csv (tensorboard --logdir runs)
    track: bool = False  # also log to Weights & Biases (pip install wandb), one W&B run per seed
    wandb_project_name: str = "flowrl-g1"  # the Weights & Biases project of --track


# --- Networks and the distribution: actor mu(s) with a state-independent log_std, critic V(s). ----------------------
NETWORKS = {"simba": ("simba", "simba"), "plain": ("plain_critic", "plain_actor")}  # (critic kind, actor kind)


def init_params(key: jax.Array, args: Args, obs_size: int, action_size: int) -> dict:
    """PPO's parameters: actor mu_theta (its head starts at scale 0.01, the references' orthogonal gain), its log_std
    vector and the critic V_phi (separate networks)."""
    (critic_kind, actor_kind), net = NETWORKS[args.network], dict(hidden=args.hidden, expansion=args.expansion)
    k_actor, k_critic = jax.random.split(key)
    return {
        "actor": simba.init(k_actor, obs_size, action_size, num_blocks=args.actor_blocks, kind=actor_kind,
                            out_scale=0.01, **net),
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


# --- GAE and the losses: pure functions of arrays, a minibatch and `args` (static numbers); equations in the header. -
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
    adv = batch.advantage
    adv = (adv - jnp.mean(adv)) / (jnp.std(adv) + 1e-8) if args.norm_adv else adv  # per minibatch
    pg_loss, approx_kl, clipfrac = policy_loss(log_prob, batch.log_prob, adv, args.clip_coef)
    v_loss = value_loss(value_fn(params["critic"], batch.obs), batch.value, batch.returns, args.clip_coef,
                        args.clip_vloss)
    entropy = gaussian_entropy(params["log_std"])
    loss = pg_loss - args.ent_coef * entropy + args.vf_coef * v_loss
    return loss, {"losses/policy_loss": pg_loss, "losses/value_loss": v_loss, "losses/entropy": entropy,
                  "losses/approx_kl": approx_kl, "losses/clipfrac": clipfrac}


# --- One gradient update. --------------------------------------------------------------------------------------------
class Learner(NamedTuple):
    params: dict     # "actor", "log_std", "critic"
    opt_state: Any   # state of the clipped Adam over all of params


def update(args: Args, tx, learner: Learner, batch: Batch, learning_rate: jax.Array):
    """One Adam step on the PPO loss of a minibatch -> (learner, metrics)."""
    (loss, metrics), grads = jax.value_and_grad(ppo_loss, has_aux=True)(learner.params, batch, args)
    updates, opt_state = tx.update(grads, learner.opt_state, learner.params)
    updates = jax.tree.map(lambda step: -learning_rate * step, updates)
    learner = Learner(optax.apply_updates(learner.params, updates), opt_state)
    return learner, {**metrics, "losses/loss": loss, "losses/grad_norm": optax.tree.norm(grads)}


# --- Training: init, env_step, iteration (rollout, GAE, epochs), chunk (with the non-finite guard), evaluate, train. -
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
    reward_norm: simba.RSNormState  # statistics of the discounted return G (size 1), for norm_reward
    running_return: jax.Array       # (num_envs,) G of every training env
    env_state: Any                  # batched EnvState of the training envs
    key: jax.Array
    step: jax.Array                 # () int32 batched env steps so far; global step = step * num_envs


class TrainFns(NamedTuple):
    init: Callable      # key -> RunnerState
    chunk: Callable     # RunnerState -> (RunnerState, (metrics, nonfinite: quantity -> bool, the chunk undone if any))
    evaluate: Callable  # (RunnerState, key) -> metrics
    train: Callable     # key -> (RunnerState, metrics of every chunk and the final evaluation, nonfinite per chunk)
    num_chunks: int     # chunks to reach total_timesteps
    warmup_steps: int   # batched env steps of warm-up: none in PPO


def make_train(args: Args, env, eval_env=None) -> TrainFns:
    """Pure functions for one seed; batch seeds with jax.vmap. `args` is static configuration."""
    eval_env = env if eval_env is None else eval_env
    obs_size, action_size, num_envs = env.observation_size, env.action_size, args.num_envs
    # global-norm clipping then Adam's scaling (eps 1e-5, as both references); `update` applies -lr
    tx = optax.flatten(optax.chain(optax.clip_by_global_norm(args.max_grad_norm), optax.scale_by_adam(eps=1e-5)))
    num_chunks = math.ceil(math.ceil(args.total_timesteps / num_envs) / (args.num_steps * args.iterations_per_chunk))
    num_iterations, batch_size = num_chunks * args.iterations_per_chunk, num_envs * args.num_steps

    def normalize(obs_norm, obs):
        return simba.rsnorm_apply(obs_norm, obs, clip=args.obs_clip)

    @simba.seed_by_seed  # under a vmap over seeds, one seed after another (a CPU deadlock otherwise)
    def init_learner(key):
        params = init_params(key, args, obs_size, action_size)
        return Learner(params, tx.init(params))

    def init(key):
        k_params, k_env, k_state = jax.random.split(key, 3)
        return RunnerState(
            learner=init_learner(k_params), obs_norm=simba.rsnorm_init(obs_size), reward_norm=simba.rsnorm_init(1),
            running_return=jnp.zeros(num_envs), env_state=jax.vmap(env.reset)(jax.random.split(k_env, num_envs)),
            key=k_state, step=jnp.zeros((), jnp.int32))

    def env_step(state: RunnerState, key):
        """One batched env step with the current policy (+ RSNorm updates) -> (state, (transition, episode stats))."""
        params, obs = state.learner.params, state.env_state.obs
        obs_norm = simba.rsnorm_update_finite(state.obs_norm, obs)
        norm_obs = normalize(obs_norm, obs)
        mean = simba.apply(params["actor"], norm_obs)
        action = mean + jnp.exp(params["log_std"]) * jax.random.normal(key, mean.shape)
        env_state = jax.vmap(env.step)(state.env_state, action)  # the env clips to [-1, 1]
        done = ((env_state.terminated + env_state.truncated) > 0).astype(jnp.float32)
        reward, reward_norm, running_return = env_state.reward, state.reward_norm, state.running_return
        if args.norm_reward:
            running_return = args.gamma * running_return + reward
            reward_norm = simba.rsnorm_update_finite(reward_norm, running_return[:, None])
            reward = reward / jnp.sqrt(reward_norm.var[0] + 1e-8)
            running_return = jnp.where((done > 0) | ~jnp.isfinite(running_return), 0.0, running_return)
        transition = Transition(
            obs=norm_obs, action=action, log_prob=gaussian_log_prob(mean, params["log_std"], action),
            value=value_fn(params["critic"], norm_obs), reward=reward,
            next_value=value_fn(params["critic"], normalize(obs_norm, env_state.final_obs)),
            terminated=env_state.terminated, done=done)
        state = state._replace(obs_norm=obs_norm, reward_norm=reward_norm, running_return=running_return,
                               env_state=env_state, step=state.step + 1)
        return state, (transition, episode_stats(env_state))

    def rollout(state: RunnerState):
        """num_steps batched env steps -> (state, (time-major Transition, episode stats))."""
        key, k_rollout = jax.random.split(state.key)
        return jax.lax.scan(env_step, state._replace(key=key), jax.random.split(k_rollout, args.num_steps))

    def iteration(state: RunnerState, _):
        """Rollout of num_steps steps, GAE, then update_epochs x num_minibatches minibatch updates."""
        fraction_done = (state.step // args.num_steps).astype(jnp.float32) / num_iterations
        learning_rate = args.learning_rate * (1.0 - fraction_done if args.anneal_lr else 1.0)
        state, (traj, episodes) = rollout(state)
        advantages, returns = gae(traj.reward, traj.value, traj.next_value, traj.terminated, traj.done,
                                  args.gamma, args.gae_lambda)
        flat = lambda x: x.reshape(batch_size, *x.shape[2:])  # noqa: E731
        batch = Batch(flat(traj.obs), flat(traj.action), flat(traj.log_prob), flat(traj.value),
                      flat(advantages), flat(returns))

        def epoch(carry, _):
            """One pass over the reshuffled batch; undone once --target-kl has stopped the epochs (`stopped`)."""
            state, stopped = carry
            key, k_perm = jax.random.split(state.key)
            perm = jax.random.permutation(k_perm, batch_size)
            minibatches = jax.tree.map(lambda x: x[perm].reshape(args.num_minibatches, -1, *x.shape[1:]), batch)
            learner, metrics = jax.lax.scan(lambda learner, batch: update(args, tx, learner, batch, learning_rate),
                                            state.learner, minibatches)
            learner = jax.tree.map(lambda new, old: jnp.where(stopped, old, new), learner, state.learner)
            counted = jnp.full(args.num_minibatches, ~stopped)
            if args.target_kl is not None:  # CleanRL: break after the epoch whose last minibatch exceeds target_kl
                stopped = stopped | (metrics["losses/approx_kl"][-1] > args.target_kl)
            return (state._replace(learner=learner, key=key), stopped), (metrics, counted)

        (state, _), (metrics, counted) = jax.lax.scan(epoch, (state, jnp.bool_(False)), length=args.update_epochs)
        explained = jnp.where(jnp.var(returns) > 0, 1.0 - jnp.var(returns - traj.value) / jnp.var(returns), jnp.nan)
        extra = {"losses/explained_variance": explained, "charts/learning_rate": learning_rate,
                 "charts/update_epochs": jnp.sum(counted) / args.num_minibatches,
                 "charts/action_std": jnp.mean(jnp.exp(state.learner.params["log_std"])),
                 "charts/reward_scale": 1.0 / jnp.sqrt(state.reward_norm.var[0] + 1e-8) if args.norm_reward else 1.0}
        return state, (episodes, metrics, counted, extra)

    def chunk(state: RunnerState):
        """iterations_per_chunk iterations -> (state, (metrics, nonfinite)). The guard: a non-finite loss of a counted
        update (before --target-kl stops the epochs) or a non-finite parameter puts the learner back to its start."""
        start = state.learner
        state, (episodes, metrics, counted, extra) = jax.lax.scan(iteration, state, length=args.iterations_per_chunk)
        nonfinite = {k: jnp.any(~jnp.isfinite(v) & counted) for k, v in metrics.items()}
        nonfinite |= {f"params/{k}": ~simba.all_finite(p) for k, p in state.learner.params.items()}
        undo = jnp.any(jnp.stack(list(nonfinite.values())))
        state = state._replace(learner=jax.tree.map(lambda old, new: jnp.where(undo, old, new), start, state.learner))
        return state, ({**episode_metrics(episodes), **{k: jnp.mean(v, where=counted) for k, v in metrics.items()},
                        **{k: jnp.mean(jnp.asarray(v, jnp.float32)) for k, v in extra.items()}}, nonfinite)

    def evaluate(state: RunnerState, key: jax.Array) -> dict:
        """num_eval_envs episodes with a = mu(s) (--no-eval-deterministic: sampled); see evaluate_policy."""
        actor, std, obs_norm = state.learner.params["actor"], jnp.exp(state.learner.params["log_std"]), state.obs_norm

        def policy(obs, key):
            mean = simba.apply(actor, normalize(obs_norm, obs))
            return mean if args.eval_deterministic else mean + std * jax.random.normal(key, mean.shape)
        return evaluate_policy(eval_env, policy, key, args.num_eval_envs, args.eval_max_steps)

    def train(key: jax.Array):
        """init, then num_chunks chunks, then evaluate; jax.vmap(train) trains seeds at once."""
        k_init, k_eval = jax.random.split(key)
        state, (metrics, nonfinite) = jax.lax.scan(lambda s, _: chunk(s), init(k_init), None, length=num_chunks)
        return state, {**metrics, **evaluate(state, k_eval)}, nonfinite
    return TrainFns(init, chunk, evaluate, train, num_chunks, 0)


# ====================== infrastructure: a learner may skip everything below this line ======================
# What only `run` and `__main__` call (argument checks, checkpoints, logging, devices, the Python loop), the same in
# the four scripts bar each one's own checks (tests/test_layout.py; the long notes: docs/ALGORITHMS.md 7). `chunk` is
# one jitted lax.scan; --num-devices splits the seeds over local devices with jax.shard_map. Non-finite guards: above.

RESUMABLE_CHANGES = ("num_devices", "total_timesteps", "eval_every", "checkpoint_every", "time_limit", "resume",
                     "tensorboard", "track", "wandb_project_name")  # all other fields must stay on resume
NOT_POSITIVE = ("seed", "num_devices", "eval_max_steps")  # the int fields that need not be positive


def validate_args(args: Args) -> None:
    """Raise ValueError naming the offending flag, before any env is built or anything compiled."""
    validate_shared_args(args)
    _need(0 <= args.gae_lambda <= 1, f"--gae-lambda must lie in [0, 1], got {args.gae_lambda}")
    for name in ("clip_coef", "vf_coef", "max_grad_norm"):
        value = getattr(args, name)
        _need(0 < value < math.inf, f"{_flag(name)} must be positive and finite, got {value}")
    _need(0 <= args.ent_coef < math.inf, f"--ent-coef must be finite and >= 0, got {args.ent_coef}")
    _need(math.isfinite(args.init_log_std), f"--init-log-std must be finite, got {args.init_log_std}")
    _need(args.target_kl is None or 0 < args.target_kl < math.inf,
          f"--target-kl must be positive and finite (or left out: no early stop), got {args.target_kl}")
    batch = args.num_envs * args.num_steps
    _need(batch % args.num_minibatches == 0, f"--num-envs * --num-steps ({args.num_envs} * {args.num_steps} = {batch})"
          f" must be divisible by --num-minibatches ({args.num_minibatches})")
    _need(not args.norm_adv or batch // args.num_minibatches >= 2,
          f"--norm-adv needs minibatches of >= 2 transitions; --num-minibatches {args.num_minibatches} leaves "
          f"{batch // args.num_minibatches}")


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
