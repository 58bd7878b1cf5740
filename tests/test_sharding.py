"""The batch axis sharded across several (host) devices gives the unsharded results (up to the
last bit of rounding: XLA's CPU code may contract a * b + c differently for another per-device
batch shape; seen only in final_progress).

Four host devices need a fresh Python (XLA_FLAGS is read when JAX starts): one, shared by both
tests that need it (tests/helpers/sharded_runs.py); the one-device reference runs in this
process (the CPU, one device, x64 on; a fresh Python otherwise).

Cost (2 cores): about 50 s, all in the ``slow`` tier (CI runs it): the 4-device process
~30 s, the one-device runs ~20 s (a compile of the 512-run batch each).
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest
from helpers import sharded_runs

SCRIPT = Path(sharded_runs.__file__)


@pytest.fixture(scope="module")
def four_devices():
    """One fresh Python with 4 host devices (XLA_FLAGS must be set before JAX starts): ->
    {"runs": sharded_runs.batch_runs(), "per_device": sharded_runs.per_device_check()}."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               CALM_JAX_CACHE="off", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, str(SCRIPT)], env=env, capture_output=True,
                         text=True, timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _one_device() -> dict:
    """The runs on one device: in this process when it is what the subprocess would be (the
    CPU, one device, x64 on), else in a fresh Python with one device."""
    if jax.default_backend() == "cpu" and jax.local_device_count() == 1 and \
            jax.config.jax_enable_x64:
        return sharded_runs.batch_runs()
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1",
               CALM_JAX_CACHE="off", JAX_PLATFORMS="cpu")
    code = (f"import sys, json, jax; sys.path.insert(0, {str(SCRIPT.parent)!r}); "
            "jax.config.update('jax_enable_x64', True); import sharded_runs; "
            "print(json.dumps(sharded_runs.batch_runs()))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # (about 50 s with the next: a 4-device and a 1-device process; CI runs -m slow)
@pytest.mark.subprocess
def test_four_host_devices_match_one(four_devices):
    one, four = _one_device(), four_devices["runs"]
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


@pytest.mark.slow  # (the 4-device process of the test above; CI runs -m slow)
@pytest.mark.subprocess
def test_per_device_runs_each_block_alone(four_devices):
    """sharding.per_device: each device loops over its own block (no collective in the
    program), with the results of the one-program batch; a batch too small to split is left
    as it is (4 host devices, the process of test_four_host_devices_match_one)."""
    assert four_devices["per_device"] == {"same": True, "collectives": 0, "unsplit_is_fn": True}
