"""experiments/shielded_policy.py end to end with tiny settings.

Cost: about a minute on two CPU cores, hence ``slow``: building the task's world and tables
twice (~8 s each: the script's and the check's), the script's one rollout compile (~20 s), and
one more compile for the shield on / off check; the runs themselves take well under a second.
"""

import importlib.util
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import calm_jax

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "shielded_policy.py"


def _script():
    spec = importlib.util.spec_from_file_location("shielded_policy", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_shielded_policy_runs_and_the_layer_on_never_collides(tmp_path, capsys):
    """2 ES iterations of 4 members x 4 envs, then 16 held-out runs with the layer ON and OFF.
    The task sets the guarantee's preconditions (noise truncated at 3 sigma, beta = 100 at
    every level), so with the layer ON no run may collide; the script's local step (the layer
    on or off) must match CalmEnv.step exactly with the layer on."""
    sp = _script()
    assert sp.TASK["perception.noise_trunc"] == 3.0
    assert sp.TASK["supervisor.betas"] == [100.0] * 4

    result = sp.main(["--iterations", "2", "--pairs", "2", "--envs", "4",
                      "--out", str(tmp_path)])
    printed = capsys.readouterr().out
    assert "| layer | runs | mean return [m] |" in printed and "| OFF | 16 |" in printed
    on, off = result["evaluation"]
    assert (on["layer"], off["layer"]) == ("on", "off") and on["runs"] == off["runs"] == 16
    for row in (on, off):
        for k in ("mean_return", "min_true_h", "reached_goal", "collisions"):
            assert math.isfinite(row[k]), (row["layer"], k, row[k])
    assert on["collisions"] == 0 and on["certified_and_collided"] == 0
    assert on["certified"] > 0 and on["min_true_h"] >= 0
    assert 0 <= on["cbf_active_frac"] <= 1
    assert len(result["curve"]) == 2 and all(math.isfinite(c["mean_return"])
                                             for c in result["curve"])
    assert result["timings"]["rollout_compiles"] == 1  # training and both evaluations
    saved = json.loads((tmp_path / "shielded_policy.json").read_text())
    assert saved["evaluation"] == result["evaluation"]

    # shield=False applies the action itself; shield=True the layer's filtered input
    env, params = calm_jax.make_env(**sp.TASK, **{"sim.horizon": 0.6})

    def both(key):
        state, obs = env.reset(key, params)
        action = 2.0 * obs.v_max * jnp.asarray([1.0, -1.0])
        on = env.step(key, state, action, params, True)[4]
        off = env.step(key, state, action, params, False)[4]
        return action, on["u"], on["layer"].active, off["u"]

    action, u_on, active, u_off = jax.jit(jax.vmap(both))(
        jax.vmap(calm_jax.run_key)(jnp.arange(4)))
    np.testing.assert_array_equal(np.asarray(u_off), np.asarray(action))
    assert np.all(np.asarray(active)) and not np.allclose(np.asarray(u_on), np.asarray(action))
