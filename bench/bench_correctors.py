"""Corrector benchmark (not a test): prints the figures of issue 8 against their targets.

Run from the repository root: `.venv/bin/python bench/bench_correctors.py [--quick]`.

- series B (collector/data/ipa-ur10, 1,495 real UR10 poses): the `localcal eval --holdout 200 --neighbours 16
  --corrector all` figures per corrector, seeds 0-4 (--quick: seed 0), over all 200 test poses;
- a synthetic campaign with the paper's structure (UR10, 30 targets x 17 poses): per-corrector errors
  against the known truth at poses inside the target domains and half-way between neighbouring targets;
- build time per corrector (table + corrector state, and the corrector state alone) for 1,500 and 12,000
  synthetic dense poses, the table's size on disk (JSON + .npz) and its load time;
- correction latency: one pose (joint choice with IK) and 200 poses batched, from the 12,000-pose table.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from calib import calibrate, correct, correctors, evaluation, synthetic
from calib import table as tbl
from calib.kinematics import RobotModel
from collector.data import IPA_UR10
from collector.formats import measurements

SERIES_B = IPA_UR10 / "series_B_joint_configurations.csv"


def series_b(seeds: list[int]) -> Table:
    poses, model = measurements.read_poses(SERIES_B, preset="ipa-ur10"), RobotModel.load("ur10")
    runs = [evaluation.holdout_correctors(poses, model, H=200, seed=s, N=16).to_dict(per_pose=False)
            for s in seeds]
    t = Table(title=f"series B, H = 200, N = 16, seeds {seeds}: mean over seeds (min-max)",
              title_justify="left")
    for c in ("corrector", "p median mm", "eta median deg", "p90 mm", "fallback", "worse than global",
              "95% coverage"):
        t.add_column(c, justify="right")
    for name in runs[0]:
        def col(k: str, fmt: str, scale: float = 1.0, name: str = name) -> str:
            v = np.array([r[name][k] for r in runs], dtype=float) * scale
            return f"{v.mean():{fmt}} ({v.min():{fmt}}-{v.max():{fmt}})"
        chosen = ",".join(sorted({r["auto"]["chosen"] for r in runs}))
        label = f"auto → {chosen}" if name == "auto" else name
        t.add_row(label, col("p_median_mm", ".3f"), col("eta_median_deg", ".4f"), col("p_p90_mm", ".3f"),
                  col("n_fallback", ".0f"), col("n_worse_than_global", ".1f", 100 / 200) + " %",
                  col("bound95_coverage", ".1f", 100.0) + " %")
    return t


def campaign_truth() -> Table:
    model = RobotModel.load("ur10")
    c = synthetic.make_campaign(model, n_targets=30, seed=3)
    tab = calibrate.build_table(c.poses, model, c.plate)
    correctors.attach(tab, c.poses, model, "auto")
    ti = np.flatnonzero(c.poses.is_target_pose)
    inside, between = synthetic.probe_joints(c.poses.q_rad[ti])
    t = Table(title="synthetic campaign (UR10, 30 targets x 17 poses) against the truth: median reached "
              "error, mm / deg", title_justify="left")
    for col in ("corrector", "inside target domains", "between neighbouring targets"):
        t.add_column(col, justify="right")
    cells: dict[str, list[str]] = {}
    for q in (inside, between):
        T_S = c.truth.sensor_pose(q)
        for name in correctors.NAMES:
            cr = correct.correct(tab, T_S, model, corrector=name, q_seed=q)
            reached = c.truth.sensor_pose(cr.q_rad)
            p = np.linalg.norm(reached[:, :3, 3] - T_S[:, :3, 3], axis=1)[cr.ik_ok]
            a = np.degrees(np.arccos(np.clip((np.einsum("mij,mij->m", reached[:, :3, :3], T_S[:, :3, :3]) - 1)
                                             / 2, -1, 1)))[cr.ik_ok]
            cells.setdefault(name, []).append(f"{np.median(p):.3f} / {np.median(a):.4f}")
    for name, v in cells.items():
        t.add_row(name, *v)
    return t


def timed(fn, repeat: int = 1) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def scaling(sizes: list[int]) -> Table:
    model = RobotModel.load("ur10")
    t = Table(title="build, table size, load, correct (synthetic dense UR10 data)", title_justify="left")
    for col in ("poses", "corrector", "build s", "of it corrector s", "save s", "JSON + npz", "load ms",
                "correct 1 pose ms", "correct 200 poses s"):
        t.add_column(col, justify="right")
    for J in sizes:
        d = synthetic.make_dense(model, J, seed=1)
        rng = np.random.default_rng(2)
        pick = rng.choice(J, 200, replace=False)
        T_S = d.truth.sensor_pose(d.poses.q_rad[pick] + np.radians(0.2))
        for name in ("nearest-local", "field-idw", "field"):
            attach_s: list[float] = []

            def build(name: str = name, d: synthetic.Campaign = d,
                      attach_s: list[float] = attach_s) -> tbl.CalibrationTable:
                tab = calibrate.build_dense_table(d.poses, model, N=16)
                if name != "nearest-local":  # the corrector's own state (fields, trend, cross-validation)
                    t0 = time.perf_counter()
                    correctors.attach(tab, d.poses, model, name)
                    attach_s.append(time.perf_counter() - t0)
                return tab
            tb, tab = timed(build)
            with tempfile.TemporaryDirectory() as tmp:
                path = Path(tmp) / "t.json"
                ts, _ = timed(lambda tab=tab, path=path: tbl.save(tab, path))
                size = sum(p.stat().st_size for p in Path(tmp).iterdir())
                tl, back = timed(lambda path=path: tbl.load(path), 3)
            correct.correct(back, T_S[:1], model)  # per-table constants
            t1, _ = timed(lambda back=back, T_S=T_S: correct.correct(back, T_S[0], model), 5)
            tm, _ = timed(lambda back=back, T_S=T_S: correct.correct(back, T_S, model), 2)
            ta = f"{attach_s[-1]:.2f}" if attach_s else "–"
            t.add_row(str(J), name, f"{tb:.2f}", ta, f"{ts:.2f}", f"{size / 1e6:.1f} MB", f"{tl * 1000:.0f}",
                      f"{t1 * 1000:.1f}", f"{tm:.2f}")
    return t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="seed 0 only, 1,500 poses only")
    a = ap.parse_args()
    con = Console(width=140)
    con.print(series_b([0] if a.quick else [0, 1, 2, 3, 4]))
    con.print("targets: best median p <= 0.15 mm, eta <= 0.02 deg, <= 5 % worse than global, "
              "95 % coverage 90-99 %")
    con.print(campaign_truth())
    con.print(scaling([1500] if a.quick else [1500, 12000]))
    con.print("targets (12,000 poses): field build <= 2 s, load <= 100 ms, correct of 200 poses <= 0.3 s")


if __name__ == "__main__":
    main()
