"""The batch axis sharded across several (host) devices gives the unsharded results (up to the
last bit of rounding: XLA's CPU code may contract a * b + c differently for another per-device
batch shape; seen only in final_progress)."""

import json
import math
import os
import subprocess
import sys

import pytest

SCRIPT = """
import json, jax, numpy as np
jax.config.update("jax_enable_x64", True)
from calm_jax.config import schema
from calm_jax.core import sharding
from calm_jax.run import engine
cfgs = [schema.replace(schema.Config(), **{"robot.name": r, "seed": s, "sim.horizon": 0.4})
        for r in ("r0", "r1", "r2") for s in range(86)]  # 258 runs, padded to 512
res = engine.run_configs(cfgs)
split = len(sharding.shard_runs(np.zeros(512)).sharding.device_set)
print(json.dumps({"devices": jax.local_device_count(), "split": split,
                  "metrics": [r.metrics for r in res]}))
"""


def _run(devices):
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
               CALM_JAX_CACHE="off", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                         text=True, timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_four_host_devices_match_one():
    one, four = _run(1), _run(4)
    assert one["devices"] == 1 and four["devices"] == 4 and four["split"] == 4
    for a, b in zip(one["metrics"], four["metrics"], strict=True):
        assert a.keys() == b.keys()
        for k in a:
            if isinstance(a[k], float):
                assert math.isclose(a[k], b[k], rel_tol=1e-13), (k, a[k], b[k])
            else:
                assert a[k] == b[k], k


def test_enable_host_devices_sets_xla_flags_once(monkeypatch):
    from calm_jax.run import runtime

    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_foo=1")
    monkeypatch.delenv("CALM_JAX_HOST_DEVICES", raising=False)
    assert runtime.enable_host_devices(6) == 4  # a power of two divides the padded batches
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_foo=1 --xla_force_host_platform_device_count=4"
    runtime.enable_host_devices(8)  # a count already set is left alone
    assert os.environ["XLA_FLAGS"].count("device_count") == 1
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setenv("CALM_JAX_HOST_DEVICES", "off")
    assert runtime.enable_host_devices() == 1 and os.environ["XLA_FLAGS"] == ""
    monkeypatch.setenv("CALM_JAX_HOST_DEVICES", "many")
    with pytest.raises(ValueError, match="CALM_JAX_HOST_DEVICES = 'many'"):
        runtime.enable_host_devices()


PER_DEVICE = """
import json, jax, jax.numpy as jnp, numpy as np
from calm_jax.core import lanes
from calm_jax.core import sharding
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
print(json.dumps({"same": bool(all(np.array_equal(np.asarray(u), np.asarray(v))
                                   for u, v in zip(split(1, x), jax.jit(f)(1, x)))),
                  "collectives": sum(text.count(op) for op in ("all-reduce(", "all-gather(",
                                                               "collective-permute(")),
                  "unsplit_is_fn": sharding.per_device(f, 8, (False, True)) is f}))
"""


def test_per_device_runs_each_block_alone():
    """sharding.per_device: each device loops over its own block (no collective in the
    program), with the results of the one-program batch; a batch too small to split is left
    as it is."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               CALM_JAX_CACHE="off", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", PER_DEVICE], env=env, capture_output=True,
                         text=True, timeout=300, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res == {"same": True, "collectives": 0, "unsplit_is_fn": True}
