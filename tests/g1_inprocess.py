"""A script's command line on the G1 env, run in the test's own process: what its __main__ does before run()
(tyro, the argument checks, a resume's checkpoint check, the env build), so that a run and its resume share one
compile (sac.py's and ppo.py's G1 smoke tests)."""

import pytest


def cli_args(mod, argv: list):
    """The Args of `python <script> argv`, checked as __main__ checks them (a resume's checkpoints too)."""
    import tyro

    args = tyro.cli(mod.Args, args=argv)
    mod.validate_args(args)
    if args.resume:
        mod.check_checkpoints(args.resume, args)
    return args


def g1_envs_and_fns(mod, args):
    """The training and evaluation envs __main__ builds for `args` (one device), and make_train's functions."""
    pytest.importorskip("mujoco.mjx")
    from g1_window_env import EnvConfig, G1WindowEnv

    env = G1WindowEnv(EnvConfig(impl=args.impl), num_envs=args.num_envs)
    eval_env = G1WindowEnv(EnvConfig(impl=args.impl), num_envs=args.num_eval_envs)
    return env, eval_env, mod.make_train(args, env, eval_env)
