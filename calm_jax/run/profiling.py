"""Where a compiled program's time goes, by the parts of the step (``calm-jax-bench --profile``).

The step's parts run under :func:`jax.named_scope` names (:data:`PARTS`); XLA keeps the scope
path of every instruction in its ``op_name`` metadata. A :func:`jax.profiler.trace` of a
call records one event per executed kernel, named after its HLO instruction. Each kernel's
time is charged to the innermost part on its scope path; container events (``while``,
``conditional``, ``call``: their time is their kernels') are skipped. What no part claims is
reported as ``other`` (the rollout's loops and early exit, the random draws, copies).

Times are summed over every device's thread, so shares, not seconds, compare across runs. The
profiler's own cost per kernel inflates the share of thousands of tiny kernels (the rolled
threefry loop's copies, for one: unrolling it gained nothing).
"""

from __future__ import annotations

import collections
import gzip
import json
import re
import tempfile
from pathlib import Path

import jax

PARTS = ("qp_round", "minmax_round", "compaction", "filter", "perception", "envelope",
         "barrier", "nominal", "dynamics", "supervisor", "outcome", "statistics")
"""Scope names, innermost first: a kernel counts for the first of these on its scope path
(the filter's rounds and lane compaction inside ``filter``)."""

_CONTAINERS = ("while", "conditional", "call")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = (.*)$", re.M)
_OP_NAME = re.compile(r'op_name="([^"]*)"')
_OPERAND = re.compile(r"%([\w.\-]+)")


def instruction_parts(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> the part of :data:`PARTS` it belongs to (``other`` if none),
    from a compiled module's text (``compiled.as_text()``). An instruction that XLA made
    without metadata (the first stage of a reduction it split, a copy) counts for the first of
    its operands that is charged to a part of :data:`PARTS` (operands precede their users in
    the text)."""
    out = {}
    for name, rest in _INSTRUCTION.findall(hlo_text):
        op_name = _OP_NAME.search(rest)
        if op_name:
            path = set(re.split(r"[/()]", op_name.group(1)))
            out[name] = next((p for p in PARTS if p in path), "other")
        else:
            operands = (out.get(o) for o in _OPERAND.findall(rest))
            out[name] = next((p for p in operands if p not in (None, "other")), "other")
    return out


def _kernel_events(trace_dir: Path):
    """(name, microseconds) of every complete event in the trace that :func:`jax.profiler.trace`
    wrote under ``trace_dir`` (its ``*.trace.json.gz``: Chrome trace-event format)."""
    files = sorted(trace_dir.rglob("*.trace.json.gz"))
    if not files:
        raise RuntimeError(f"jax.profiler wrote no trace under {trace_dir}")
    with gzip.open(files[-1], "rt") as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    return [(e["name"], e.get("dur", 0.0)) for e in events if e.get("ph") == "X"]


def profile(compiled, args, calls: int = 1, top: int = 12) -> dict:
    """Profile ``calls`` calls of ``compiled(*args)`` (a ``jax.stages.Compiled``) -> a dict:
    ``kernel_ms`` the kernels' time summed over devices, ``parts`` each part's share of it
    (largest first) and ``kernels`` the ``top`` costliest kernels (name, part, share, count)."""
    parts_of = instruction_parts(compiled.as_text())
    jax.block_until_ready(compiled(*args))
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp):
            for _ in range(calls):
                jax.block_until_ready(compiled(*args))
        events = _kernel_events(Path(tmp))
    per_part, per_kernel, count = (collections.Counter() for _ in range(3))
    for name, dur in events:  # (host-side events bear no instruction's name)
        if name in parts_of and not name.startswith(_CONTAINERS):
            per_part[parts_of[name]] += dur
            per_kernel[name] += dur
            count[name] += 1
    total = sum(per_part.values())
    if total <= 0:
        raise RuntimeError("the profile matched no kernel to the compiled program's "
                           "instructions (has jax.profiler's trace format changed?)")
    return {"calls": calls, "kernel_ms": total / 1e3,
            "parts": {p: t / total for p, t in per_part.most_common()},
            "kernels": [{"name": n, "part": parts_of[n], "share": t / total, "count": count[n]}
                        for n, t in per_kernel.most_common(top)]}
