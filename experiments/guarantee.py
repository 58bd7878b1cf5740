"""The guarantee, measured: collisions of R0/R1/R2 in random cluttered worlds.

    python experiments/guarantee.py --out results/guarantee [--worlds 175] [--horizon 40]

Three studies (each robots x random worlds x noise seeds, via calm_jax.run.study):
  1. truncated noise (||x - x_hat|| <= 3 sigma(x), so P1 holds) and beta = 100 at every level:
     the MR-CBF guarantee applies, collisions must be 0;
  2. truncated noise, the default supervisor levels (beta down to 40): R2's violation rate;
  3. untruncated Gaussian noise, default levels: P1 violation rate and collision rate per robot.
Writes guarantee.json and guarantee.md (atomically) and prints the table.
"""

from __future__ import annotations

import argparse
import dataclasses

from calm_jax.config import schema
from calm_jax.io.files import check_output_dir, write_atomic, write_json
from calm_jax.run.study import run_study

CASES = (
    ("truncated, beta = 100", {"perception.noise_trunc": 3.0,
                               "supervisor.betas": [100.0, 100.0, 100.0, 100.0]},
     ["r0", "r1", "r2"], 1.0),
    ("truncated, default levels", {"perception.noise_trunc": 3.0}, ["r2"], 1 / 3),
    ("untruncated Gaussian", {}, ["r0", "r1", "r2"], 1 / 3),
)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="guarantee")
    ap.add_argument("--worlds", type=int, default=175, help="worlds of the beta = 100 study")
    ap.add_argument("--seeds-per-world", type=int, default=4)
    ap.add_argument("--horizon", type=float, default=40.0)
    a = ap.parse_args(argv)
    rows, out = [], check_output_dir(a.out, "guarantee.py")
    for name, changes, robots, frac in CASES:
        cfg = schema.replace(schema.Config(), **{**changes, "sim.horizon": a.horizon,
                                       "world.n_pairs": 16})
        n_worlds = max(1, round(a.worlds * frac))
        sc = dataclasses.replace(schema.StudyConf(), robots=robots,
                                 seeds_per_world=a.seeds_per_world,
                                 n=n_worlds * a.seeds_per_world * len(robots))
        res = run_study(cfg, sc)
        p1 = {}
        for r in res["rows"]:
            p1.setdefault(r["robot"], []).append(r["p1_violation_frac"] or 0.0)
        for robot, e in res["summary"]["robots"].items():
            rows.append({"case": name, "robot": robot, "runs": e["runs"],
                         "collisions": e["collided"]["count"],
                         "collision_rate_ci95": e["collided"]["ci95"],
                         "collision_rate_upper95": e["collided"]["upper95"],
                         "certified": e["certified"]["count"],
                         "certified_ci95": e["certified"]["ci95"],
                         "certified_and_collided": e["certified_and_collided"]["count"],
                         "goal_rate": e["reached_goal"]["rate"],
                         "mean_p1_violation_frac": sum(p1[robot]) / len(p1[robot]),
                         "min_true_h": min(r["min_true_h"] for r in res["rows"]
                                           if r["robot"] == robot)})
    write_json(out / "guarantee.json", rows)
    md = ["| case | robot | runs | collisions (exact one-sided 95 % upper bound) | certified "
          "(exact 95 %) | certified and collided | goal rate | P1 violation (steps) | "
          "min true h [m] |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        clo, chi = r["certified_ci95"]
        md.append(f"| {r['case']} | {r['robot'].upper()} | {r['runs']} | {r['collisions']} "
                  f"(<= {100 * r['collision_rate_upper95']:.2f} %) | {r['certified']} "
                  f"([{100 * clo:.1f}, {100 * chi:.1f}] %) | {r['certified_and_collided']} | "
                  f"{100 * r['goal_rate']:.1f} % | "
                  f"{100 * r['mean_p1_violation_frac']:.2f} % | {r['min_true_h']:.3f} |")
    write_atomic(out / "guarantee.md", ("\n".join(md) + "\n").encode())
    print("\n".join(md))


if __name__ == "__main__":
    main()
