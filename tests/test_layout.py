"""The layout of the four scripts (issue 21): a header that is the algorithm only, `Args` with the algorithm's
fields first, the algorithm (networks, losses, buffer, update, make_train) above one fence line, and below it
the infrastructure, byte-identical in all four scripts bar each script's own argument checks."""

import ast
import importlib
import sys

import pytest

from layout import FENCE, ROOT, SCRIPTS, shared_infrastructure, split

sys.path.insert(0, str(ROOT))

RUN_FIELDS = {"exp_name", "seed", "num_seeds", "num_devices", "impl", "total_timesteps", "steps_per_chunk",
              "iterations_per_chunk", "num_eval_envs", "eval_every", "eval_max_steps", "eval_deterministic",
              "checkpoint_every", "save_buffer", "time_limit", "resume", "tensorboard", "track", "wandb_project_name"}
# Defined above the fence, in this order, in every script (the skeleton).
SKELETON = ["Args", "init_params", "Batch", "Learner", "update", "RunnerState", "TrainFns", "make_train"]
# Defined below it: the infrastructure a learner may skip, which only `run` and `__main__` call.
INFRASTRUCTURE = ["validate_args", "validate_shared_args", "save_checkpoints", "read_checkpoint", "load_checkpoints",
                  "truncate_csv", "run"]



def texts() -> dict:
    return {name: (ROOT / f"{name}.py").read_text() for name in SCRIPTS}


def top_level_names(source: str) -> list:
    names = []
    for node in ast.parse(source).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            names.append(node.name)
        elif isinstance(node, ast.Assign):
            names += [t.id for t in node.targets if isinstance(t, ast.Name)]
    return names


def test_the_infrastructure_is_identical_in_the_four_scripts():
    shared = {name: shared_infrastructure(text) for name, text in texts().items()}
    for name in SCRIPTS[1:]:
        assert shared[name] == shared["flowrl"], name
    assert '\nif __name__ == "__main__":' in shared["flowrl"] and "\ndef run(" in shared["flowrl"]


def test_algorithm_above_the_fence_infrastructure_below():
    for name, text in texts().items():
        above, below = split(text)
        above_names, below_names = top_level_names(above), top_level_names(below)
        assert [n for n in above_names if n in SKELETON] == SKELETON, name
        assert all(n in below_names for n in INFRASTRUCTURE), (name, set(INFRASTRUCTURE) - set(below_names))
        assert not set(above_names) & set(below_names), name
        # The fence's notes hold the mechanics that the header leaves out.
        assert "jax.shard_map" in below and "lax.scan" in below and "Non-finite guards" in below, name


def test_everything_make_train_calls_is_defined_above_the_fence():
    """A reader who stops at the fence has read all that the algorithm and its loop do: every top-level name of the
    script that make_train's body uses is defined above the fence (imports aside), and none below it."""
    for name, text in texts().items():
        above, below = split(text)
        tree = ast.parse(text)
        (make_train,) = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "make_train"]
        used = {n.id for n in ast.walk(make_train) if isinstance(n, ast.Name)}
        assert {"init_params", "update", "RunnerState"} <= used & set(top_level_names(above)), name
        assert not used & set(top_level_names(below)), (name, used & set(top_level_names(below)))


def test_header_is_the_algorithm_box_then_equations_and_deviations():
    for name, text in texts().items():
        mod = importlib.import_module(name)
        header = mod.__doc__
        for mechanics in ("shard_map", "custom_vmap", "scratch row", "lax.scan over"):  # (test_docs: no SPEC)
            assert mechanics not in header, (name, mechanics)
        assert "docs/ALGORITHMS.md" in header and "below the fence" in header, name
        # The box: the first indented block, 6-10 lines, naming functions of the script in the order they run.
        blocks = header.split("\n\n")
        box = next(b for b in blocks if b.startswith("    "))
        assert 6 <= len(box.splitlines()) <= 10, (name, box)
        called = [word for line in box.splitlines() for word in line.replace(",", " ").split()
                  if word.endswith("_loss") or word in ("collect", "rollout", "gae", "evaluate", "update")]
        assert called and all(f"def {word}(" in text or f"`{word}`" in box for word in called), (name, called)


@pytest.mark.parametrize("name", SCRIPTS)
def test_args_put_the_algorithm_first(name):
    source = (ROOT / f"{name}.py").read_text()
    (args,) = [n for n in ast.parse(source).body if isinstance(n, ast.ClassDef) and n.name == "Args"]
    fields = [(node.lineno, node.target.id) for node in args.body if isinstance(node, ast.AnnAssign)]
    lines = source.splitlines()
    (marker,) = [i + 1 for i in range(args.lineno, args.end_lineno) if lines[i].startswith("    # --- run and scale")]
    algorithm = [f for line, f in fields if line < marker]
    run = [f for line, f in fields if line > marker]
    assert algorithm and not set(algorithm) & RUN_FIELDS, name
    assert set(run) <= RUN_FIELDS and {"seed", "total_timesteps", "resume"} <= set(run), name
    # The order changes tyro's --help only: every field is still there, under its name.
    mod = importlib.import_module(name)
    assert sorted(algorithm + run) == sorted(f.name for f in mod.dataclasses.fields(mod.Args))


def test_one_fence_line_and_the_same_names():
    for name, text in texts().items():
        assert text.count(FENCE) == 1, name
        for old in ("TrainState", "random_until", "guarded_update", '"value":', 'params["value"]'):
            assert old not in text, (name, old)
