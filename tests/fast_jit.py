"""Compile a test's own programs at XLA's lowest CPU optimisation level (the in-process counterpart of
subprocess_env.FAST_COMPILE): on 2 cores FlowRL's update compiles in 3.1 s instead of 7.8 s and runs 1.5x
slower, the right trade for tests that train for seconds; like FAST_COMPILE, with XLA's older loop emitters,
which compile faster still. Only the XLA backend's code generation changes, not the program: the results are
those of the same computation (tests compare them with tolerances or with runs compiled the same way, never
bit-for-bit against a default-compiled run)."""

import jax
import numpy as np

FAST_OPTIONS = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True,
                "xla_cpu_use_fusion_emitters": False}


class fast_jit:
    """fast_jit(f)(*args): f jitted (f may be a jax.jit result already), compiled with FAST_OPTIONS once per
    signature of the arguments (tree structure, shapes, dtypes, weak types)."""

    def __init__(self, fn, **jit_kwargs):
        self.jitted = fn if hasattr(fn, "lower") else jax.jit(fn, **jit_kwargs)
        self.compiled = {}

    def __call__(self, *args):
        def sig(x):
            return np.shape(x), str(getattr(x, "dtype", type(x))), bool(getattr(x, "weak_type", False))
        key = (jax.tree.structure(args), tuple(sig(x) for x in jax.tree.leaves(args)))
        if key not in self.compiled:
            self.compiled[key] = self.jitted.lower(*args).compile(compiler_options=FAST_OPTIONS)
        return self.compiled[key](*args)
