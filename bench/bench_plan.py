"""Planning figures: joint travel saved by ordering, and how long building and checking a plan takes.

    .venv/bin/python bench/bench_plan.py

Targets are sampled in the shipped simulated cell (reachable, every SMR of every fiducial seen by the
tracker: what `localcal plan --sample-targets N` draws), 17 poses each (pattern ur6), from the cell's
home joints. Travel is the sum over moves of the largest joint change (what a synchronized move's time
follows); "given order" is the order the targets were drawn in, fiducials in pattern order. "checks ms"
is every check of the ordered plan (poses, and every joint path sampled every 1 deg: planes and
self-collision); "verify ms" is planning.verify_plan, the re-check before motion, on the same plan.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from calib import plan as cplan
from calib import plan_checks, se3, visibility
from calib.kinematics import RobotModel
from collector.campaign import planning
from drivers.sim.cell import Cell, CellConfig


def best_of(fn: Callable[..., object], *args: object, repeat: int = 3, **kw: object) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn(*args, **kw)
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    cfg = CellConfig.default()
    home = np.radians(cfg.home_deg)
    setup = planning.setup_from_cell(cfg)
    offs = cplan.pattern_offsets("ur6", 6)
    model = RobotModel.load(cfg.model)
    cs = planning.CheckSetup.of(setup, planning.Options(start_deg=list(cfg.home_deg)))
    print("joint travel (deg, sum of the largest joint change per move) and duration estimate, 3 seeds each")
    print(f"{'targets':>7} {'order':>6} {'given':>8} {'ordered':>8} {'saved':>6} {'time given':>10} "
          f"{'time ordered':>12} {'build ms':>8} {'checks ms':>9} {'samples':>7} {'verify ms':>9}")
    for n in (12, 50, 100):
        for order in cplan.ORDERS:
            rows = []
            for seed in range(3):
                plan = planning.sample_plan(cfg, n, seed, order=order, smrs=3)
                t = plan.target_q_rad
                kw = dict(start_rad=home, speed_rad_s=np.radians(20.0), accel_rad_s2=np.radians(40.0),
                          smr_move_s=0.0)
                t_build, p = best_of(cplan.build_plan, model, t, plan.target_id, offs, order, **kw)
                p0 = cplan.build_plan(model, t, plan.target_id, offs, order, optimize=False, **kw)
                t_check, res = best_of(planning.plan_checks_of, model, p, cs)
                p.checks, p.check_setup = plan_checks.checks_json(res), cs.to_json()
                t_verify, _ = best_of(planning.verify_plan, p, model)
                samples = next(r.values["samples"] for r in res if r.name == "paths")
                rows.append((p0.estimate["travel_deg"], p.estimate["travel_deg"], p0.estimate["duration_s"],
                             p.estimate["duration_s"], t_build, t_check, samples, t_verify))
            g, o, dg, do, tb, tc, ns, tv = np.mean(rows, axis=0)
            print(f"{n:7d} {order:>6} {g:8.0f} {o:8.0f} {100 * (g - o) / g:5.0f}% {dg / 60:9.1f}m "
                  f"{do / 60:11.1f}m {1e3 * tb:8.1f} {1e3 * tc:9.1f} {ns:7.0f} {1e3 * tv:9.1f}")
    full = np.concatenate([np.zeros((1, 6)), offs])
    given, ordered = cplan.travel_rad(full), cplan.travel_rad(full[cplan.group_order(offs)])
    print(f"within one target's group (ur6, 17 poses): {np.degrees(given):.0f} deg in pattern order, "
          f"{np.degrees(ordered):.0f} deg ordered")
    # the exact beam test against the simulated cell's sampled one, on the cell's true arm
    cell = Cell(cfg)
    q = np.random.default_rng(0).uniform(-np.pi, np.pi, (20000, 6))
    T = cell.true_flange(q)
    t_cell, ref = best_of(cell._beam_states, q, T, repeat=1)
    frames, _ = cell.arm.joint_frames(q)
    smr = se3.apply(T[:, None], cell.holders_mm)
    facing = T[:, :3, :3] @ (np.asarray(cfg.smr_facing) / np.linalg.norm(cfg.smr_facing))
    t_vis, rep = best_of(visibility.beam_report, setup.view, smr, facing, frames[..., :3, 3], repeat=1)
    agree = (rep.code == ref).mean()
    print(f"beam states of {ref.size} SMR beams: calib.visibility agrees with the cell on "
          f"{100 * agree:.3f} % "
          f"({int((rep.code != ref).sum())} differ); {t_vis:.2f} s against the cell's {t_cell:.2f} s")
    # sampling a whole checked plan (what the demo does)
    for n in (12, 50):
        t_s, p = best_of(planning.sample_plan, cfg, n, 0, repeat=2)
        print(f"sample_plan({n} targets, all checks): {t_s:.2f} s ({p.extra['sampled']['replaced']} targets "
              "replaced for their moves)")


if __name__ == "__main__":
    main()
