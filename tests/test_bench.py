"""calm-jax-bench: the command runs end to end and writes every figure it prints."""

import json
import os

import jax
import pytest

from calm_jax import bench


def test_bench_writes_json(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # main() may extend it
    out = tmp_path / "bench.json"
    bench.main(["--batches", "2", "--robots", "r0", "--steps", "4", "--filter-k", "2",
                "--filter-batch", "8", "--repeats", "1", "--json", str(out)])
    data = json.loads(out.read_text())
    (row,) = data["rollout"]
    assert row["batch"] == 2 and row["steps"] == 4 and row["robot_steps_per_s"] > 0
    assert row["compile_s"] > 0 and row["peak_rss_mib"] > 0
    (f,) = data["filter"]
    assert f["K"] == 2 and f["b0_solves_per_s"] > 0 and f["b_pos_solves_per_s"] > 0
    assert data["backend"] and data["jax"] and data["compare"] == []
    assert "M steps/s" in capsys.readouterr().out


def test_cbfpy_comparison_agrees():
    pytest.importorskip("cbfpy")
    with jax.numpy_rank_promotion("allow"):  # qpax relies on implicit rank promotion
        row = bench.bench_cbfpy(batch=64, repeats=1)
    for backend in bench.CBFPY_BACKENDS:  # (cbfpy's solver_tol is 1e-3)
        if f"cbfpy_{backend}_error" not in row:
            assert row[f"cbfpy_{backend}_compared"] > 0
            assert row[f"cbfpy_{backend}_max_abs_diff"] < 0.05
