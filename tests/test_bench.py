"""calm-jax-bench: the command runs end to end and writes every figure it prints."""

import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calm_jax.cli import bench as bench_cli
from calm_jax.run import bench, profiling

PADDED_K, FILTER_BATCH = bench.PAD_BASE + 22, 1024
"""The filter's shapes in this file: the bench's rows and the padded-instance check share
their four compiled programs (K = PAD_BASE and PADDED_K, b = 0 and b > 0)."""


@pytest.mark.slow  # (about 50 s: a cold rollout compile and six filter programs; CI runs it)
def test_bench_writes_json(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # main() may extend it
    out = tmp_path / "bench.json"
    bench_cli.main(["--batches", "8", "--robots", "r0", "--steps", "4", "--filter-k",
                    str(PADDED_K), "--filter-batch", str(FILTER_BATCH), "--repeats", "1",
                    "--profile", "--obstacles", "--lanes", str(FILTER_BATCH), "--json",
                    str(out)])
    data = json.loads(out.read_text())
    (row,) = data["rollout"]
    assert row["batch"] == 8 and row["steps"] == 4 and row["robot_steps_per_s"] > 0
    assert row["compile_s"] > 0 and row["peak_rss_mib"] > 0
    parts = row["profile"]["parts"]  # every kernel charged to a part of the step
    assert set(parts) <= set(profiling.PARTS) | {"other"}
    assert {"perception", "filter", "statistics"} <= set(parts)
    assert abs(sum(parts.values()) - 1.0) < 1e-9 and row["profile"]["kernel_ms"] > 0
    assert all(k["part"] in parts and k["count"] >= 1 for k in row["profile"]["kernels"])
    (f,) = data["filter"]
    assert f["K"] == PADDED_K
    for name in ("b0", "b_pos"):  # K rows, and PAD_BASE rows alone and padded to K
        assert all(f[f"{p}{name}_solves_per_s"] > 0 for p in ("", "base_", "padded_"))
        assert f[f"padded_{name}_cost_ratio"] == pytest.approx(
            f[f"base_{name}_solves_per_s"] / f[f"padded_{name}_solves_per_s"])
        # (the padded rows are inactive: the same problems, about the same rounds)
        assert abs(f[f"padded_{name}_mean_rounds"] - f[f"base_{name}_mean_rounds"]) <= 0.25
        # one compile per shape: the padded set is the K-row set's program
        assert f"{name}_compile_s" in f and f"base_{name}_compile_s" in f
        assert f"padded_{name}_compile_s" not in f
    (o,) = data["obstacles"]  # the filter alone on obstacle instances, its own program
    assert o["K"] == PADDED_K and o["batch"] == FILTER_BATCH and o["compile_s"] > 0
    assert o["call_ms"] > 0 and o["solves_per_s"] == pytest.approx(
        FILTER_BATCH / (o["call_ms"] / 1e3))
    assert o["mean_rounds"] >= 0 and 0 <= o["feasible_share"] <= 1 and o["dtype"]
    (n,) = data["lanes"]  # both paths of the loops; the compacted one is the obstacles' program
    assert n["K"] == PADDED_K and n["lanes"] == FILTER_BATCH and n["default_path"] == "compacted"
    assert "compacted_compile_s" not in n and n["masked_compile_s"] > 0
    assert n["compacted_solves_per_s"] > 0 and n["masked_solves_per_s"] > 0
    assert n["flags_identical"] and n["max_abs_du"] <= 1e-5
    assert data["backend"] and data["jax"] and data["compare"] == []
    assert data["tables"] == [] and data["machine"]["cpu_count"] == os.cpu_count()
    printed = capsys.readouterr().out
    assert "M steps/s" in printed and "parts: " in printed and "obstacle instances" in printed


def test_obstacle_instances_are_near_or_provably_inert():
    """At most OBSTACLES_NEAR rows of each instance can be active anywhere in its box: the
    others' slack lower bound over the box, -sqrt(2) v (1 + b) - c, is positive."""
    u_nom, G, c, b, v = bench.obstacle_instances(30, 256)
    assert G.shape == (256, 30, 2) and c.shape == b.shape == (256, 30) and v.shape == (256,)
    np.testing.assert_allclose(np.linalg.norm(G, axis=-1), 1.0)
    assert (b >= 0).all() and (v > 0).all()
    may_bind = (-math.sqrt(2) * v[:, None] * (1 + b) - c) < 0
    assert may_bind.sum(1).max() <= bench.OBSTACLES_NEAR and may_bind.any(1).mean() > 0.5


def test_profile_charges_each_instruction_to_its_innermost_part():
    """Scope paths as XLA writes them (vmap(...) around names, jit(...) of library calls);
    an instruction without metadata counts for its first operand's part."""
    hlo = """
  %a = f32[8]{0} fusion(%p), metadata={op_name="jit(f)/vmap(filter)/qp_round/jit(_where)/select_n"}
  %b = f32[8]{0} fusion(%a), kind=kLoop, metadata={op_name="jit(f)/vmap(filter)/compaction/gather"}
  %c = f32[8]{0} fusion(%b), metadata={op_name="jit(f)/checkpoint/vmap(envelope)/reduce_max"}
  %wrapped_reduce-window.3 = pred[8,2]{1,0} fusion(%constant.1, %c), kind=kLoop
  ROOT %d = f32[8]{0} add(%c, %c), metadata={op_name="jit(f)/while/body/add"}
  %e = f32[8]{0} copy(%d)
"""
    assert profiling.instruction_parts(hlo) == {
        "a": "qp_round", "b": "compaction", "c": "envelope", "wrapped_reduce-window.3": "envelope",
        "d": "other", "e": "other"}


def test_cbfpy_comparison_agrees():
    pytest.importorskip("cbfpy")
    with jax.numpy_rank_promotion("allow"):  # qpax relies on implicit rank promotion
        row = bench.bench_cbfpy(batch=64, repeats=1)
    assert row["cone_max_abs_diff"] <= 1e-5 and row["calm_jax_cone_solves_per_s"] > 0
    for backend in bench.CBFPY_BACKENDS:  # (cbfpy's solver_tol is 1e-3)
        if f"cbfpy_{backend}_error" not in row:
            assert row[f"cbfpy_{backend}_compared"] > 0
            assert row[f"cbfpy_{backend}_max_abs_diff"] < 0.05


@pytest.mark.slow  # (about 7 s after test_bench_writes_json, whose four filter programs it shares)
def test_padded_instances_are_the_same_problems():
    """The padded rows (the bench's cost per row at a fixed difficulty) never enter the
    solution: the same input and flags as on the base instances, with b = 0 and b > 0, and
    about the same rounds (an added row can enter a first working set)."""
    n = FILTER_BATCH
    base = [jnp.asarray(x) for x in bench.filter_instances(bench.PAD_BASE, n)]
    padded = [jnp.asarray(x) for x in bench.padded_instances(PADDED_K, n)]
    assert padded[1].shape == (n, PADDED_K, 2)

    def solve(*args):  # (the bench's programs: loaded from the session's cache)
        return bench.filter_program({}, bench.solve, args, n)[0](*args)

    for n_args in (3, 4):  # b = 0 (no b), b > 0
        r, r_pad = solve(*base[:n_args]), solve(*padded[:n_args])
        np.testing.assert_array_equal(r_pad.feasible, r.feasible)
        np.testing.assert_allclose(r_pad.u, r.u, rtol=0, atol=1e-5)
        assert 0.1 < float(jnp.mean(r.feasible)) < 0.9  # both feasible and infeasible problems
        assert np.mean(r_pad.rounds != r.rounds) < 0.03
        assert abs(float(jnp.mean(r_pad.rounds)) / float(jnp.mean(r.rounds)) - 1) < 0.02
