"""Process-level runtime: host devices, the persistent compilation cache, progress messages
and peak memory. The command-line tools call :func:`setup_process` first (before JAX's backend
starts)."""

from __future__ import annotations

import os
import resource
import sys

import jax


def peak_rss_mib() -> float:
    """Peak resident memory of this process so far [MiB] (Linux ru_maxrss is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Turn on JAX's persistent compilation cache (``$CALM_JAX_CACHE`` or
    ``~/.cache/calm_jax/xla``; ``CALM_JAX_CACHE=off`` disables it), so a second process with
    the same shapes loads compiled rollouts instead of recompiling; -> the folder or None."""
    path = path or os.environ.get("CALM_JAX_CACHE") or os.path.expanduser("~/.cache/calm_jax/xla")
    if path == "off":
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


HOST_DEVICES_FLAG = "--xla_force_host_platform_device_count"


def enable_host_devices(n: int | None = None) -> int:
    """Split the CPU into ``n`` host devices (``$CALM_JAX_HOST_DEVICES``, default one per core;
    ``off`` or 1 keeps one; rounded down to a power of two, which divides the sweeps' padded
    batch sizes), so :func:`.sharding.shard_runs` spreads every batch over the cores: XLA's
    CPU backend runs most of a batched rollout on one thread otherwise (docs/design.md,
    "Performance choices"). Results agree with one device up to last-bit rounding
    (``tests/test_sharding.py``).

    It sets ``XLA_FLAGS``, so it must run before JAX's backend starts (the command-line tools
    call it first) and it leaves an ``XLA_FLAGS`` that already sets the count alone. Only the
    CPU platform is split; GPU runs are unaffected. -> the device count requested."""
    want = os.environ.get("CALM_JAX_HOST_DEVICES", "")
    if want == "off":
        return 1
    if want and not want.isdigit():
        raise ValueError(f"CALM_JAX_HOST_DEVICES = {want!r}: must be a positive integer or 'off'")
    n = n or (int(want) if want else (os.cpu_count() or 1))
    n = 1 << (max(n, 1).bit_length() - 1)
    flags = os.environ.get("XLA_FLAGS", "")
    if n > 1 and HOST_DEVICES_FLAG not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {HOST_DEVICES_FLAG}={n}".strip()
    return n


def setup_process() -> None:
    """What every command-line tool does first: :func:`enable_host_devices` and
    :func:`enable_compilation_cache`."""
    enable_host_devices()
    enable_compilation_cache()


def default_progress(msg: str) -> None:
    """Progress printer for long runs (stderr)."""
    print(f"[calm-jax] {msg}", file=sys.stderr, flush=True)
