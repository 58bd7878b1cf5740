"""What tests/test_sharding.py measures, with any number of (host) devices: run in the test's
own process (one device) or as a script in a fresh Python whose ``XLA_FLAGS`` split the CPU
(``python sharded_runs.py``: prints one JSON line, ``{"runs": ..., "per_device": ...}``).

batch_runs needs x64 (the script turns it on; the test session has it on); per_device_check
runs with the default 32-bit types (the script turns x64 off around it)."""

import json

import jax
import jax.numpy as jnp
import numpy as np


def batch_runs() -> dict:
    """258 runs (3 robots x 86 seeds, 0.4 s), padded to 512, through engine.run_configs: ->
    {"devices": local device count, "split": devices a 512-run batch is split over,
    "metrics": each run's metrics}."""
    from calm_jax.config import schema
    from calm_jax.core import sharding
    from calm_jax.run import engine

    cfgs = [schema.replace(schema.Config(), **{"robot.name": r, "seed": s, "sim.horizon": 0.4})
            for r in ("r0", "r1", "r2") for s in range(86)]  # 258 runs, padded to 512
    res = engine.run_configs(cfgs)
    split = len(sharding.shard_runs(np.zeros(512)).sharding.device_set)
    return {"devices": jax.local_device_count(), "split": split,
            "metrics": [r.metrics for r in res]}


def per_device_check() -> dict:
    """sharding.per_device of a vmapped lanes.while_live loop (a Collatz count) over 512 lanes:
    -> {"same": its results equal the unsplit program's, "collectives": collective ops in its
    compiled program, "unsplit_is_fn": a batch too small to split is left as it is}."""
    from calm_jax.core import lanes, sharding

    def live(s):
        return s[0] > 1

    def body(a, s):
        x, n = s
        return jnp.where(x % 2 == 0, x // 2, 3 * x + a), n + 1

    def f(a, x):
        return jax.vmap(lambda x: lanes.while_live(live, body, a, (x, 0 * x)))(x)

    x = sharding.shard_runs(jnp.asarray(np.random.default_rng(0).integers(1, 99, 512)))
    split = jax.jit(sharding.per_device(f, 512, (False, True)))
    text = split.lower(1, x).compile().as_text()
    return {"same": bool(all(np.array_equal(np.asarray(u), np.asarray(v))
                             for u, v in zip(split(1, x), jax.jit(f)(1, x), strict=True))),
            "collectives": sum(text.count(op) for op in ("all-reduce(", "all-gather(",
                                                         "collective-permute(")),
            "unsplit_is_fn": sharding.per_device(f, 8, (False, True)) is f}


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    runs = batch_runs()
    with jax.enable_x64(False):
        per_device = per_device_check()
    print(json.dumps({"runs": runs, "per_device": per_device}))
