"""Corrector benchmark (not a test): prints the figures of issue 8 against their targets.

Run from the repository root: `.venv/bin/python bench/bench_correctors.py [--quick]`; the build alone:
`.venv/bin/python bench/bench_correctors.py --scaling 12000` (the field corrector at 12,000 poses).

- series B (collector/data/ipa-ur10, 1,495 real UR10 poses): the `localcal eval --holdout 200 --neighbours 16
  --corrector all` figures per corrector, seeds 0-4 (--quick: seed 0), over all 200 test poses;
- a synthetic campaign with the paper's structure (UR10, 30 targets x 17 poses): per-corrector errors
  against the known truth at poses inside the target domains and half-way between neighbouring targets;
- build time per corrector (calib.correctors.state.build_dense: the nearest-local table in a thread
  beside the corrector state; its parts: the table's thread, the corrector state (the build's CPU but
  the table's), in it the arm trend and the two GP fits), wall and CPU (the field's: the median of
  --repeat builds), for 1,500 and 12,000 synthetic dense poses, the table's size on disk (JSON + .npz)
  and its load time;
- correction latency: one pose (joint choice with IK) and 200 poses batched, from the 12,000-pose table.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from calib import arm_trend, calibrate, correct, correctors, evaluation, synthetic
from calib import field as fld
from calib import table as tbl
from calib.correctors.state import build_dense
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


class Clock:
    """Wall and CPU time (every thread of the process) of one step."""

    def __init__(self) -> None:
        self.wall, self.cpu = time.perf_counter(), time.process_time()

    def stop(self) -> tuple[float, float]:
        return time.perf_counter() - self.wall, time.process_time() - self.cpu


class Cores:
    """The build's wall time on `cores` free cores, measured on a loaded machine (where its own wall
    says nothing): every dt s a sampler thread counts the process's runnable threads (Linux
    /proc/self/task/*/stat state R, itself excluded; a thread waiting for the GIL or a lock sleeps and
    is not counted) and the CPU they used meanwhile; free cores would have run that CPU on min(runnable,
    cores) of them, so the wall is the sum of each stretch's CPU over that."""

    def __init__(self, cores: int = 2, dt: float = 0.01) -> None:
        self.cores, self.dt, self.wall = cores, dt, 0.0
        self.own_cpu = 0.0  # the sampler's own CPU (the process's CPU counts it: subtract it)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Cores:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def _runnable(self, me: int) -> int:
        n = 0
        for tid in os.listdir("/proc/self/task"):
            if int(tid) == me:
                continue
            try:
                with open(f"/proc/self/task/{tid}/stat") as f:
                    n += f.read().rpartition(")")[2].split()[0] == "R"
            except OSError:  # the thread has just ended
                pass
        return n

    def _run(self) -> None:
        me = threading.get_native_id()
        last = time.process_time() - time.thread_time()  # the others' CPU
        while not self._stop.wait(self.dt):
            n = self._runnable(me)
            now = time.process_time() - time.thread_time()
            self.wall += (now - last) / min(max(n, 1), self.cores)
            last = now
        self.own_cpu = time.thread_time()


class Parts:
    """The field build's parts, timed by wrapping calib's functions: the nearest-local table (its own
    thread beside the corrector state: wall, that thread's CPU), the arm trend (wall: the correctors
    without a GP are cross-validated beside it, so the process's CPU meanwhile is not its own) and the
    two GP fits (they run side by side: wall from the first start to the last end, CPU the sum of the
    fitting threads' own)."""

    def __init__(self) -> None:
        self.table = (0.0, 0.0)
        self.trend_wall = 0.0
        self.gp_span: list[float] = []
        self.gp_cpu = 0.0
        self._orig = (arm_trend.fit, fld.fit_gp, calibrate.dense_table_of)

    def __enter__(self) -> Parts:
        trend_fit, fit_gp, table_of = self._orig

        def table(*a, **k):  # noqa: ANN002, ANN003, ANN202 - a pass-through
            t0, c0 = time.perf_counter(), time.thread_time()
            out = table_of(*a, **k)
            self.table = time.perf_counter() - t0, time.thread_time() - c0
            return out

        def trend(*a, **k):  # noqa: ANN002, ANN003, ANN202 - a pass-through
            t0 = time.perf_counter()
            out = trend_fit(*a, **k)
            self.trend_wall = time.perf_counter() - t0
            return out

        def gp(*a, **k):  # noqa: ANN002, ANN003, ANN202 - a pass-through
            t0, c0 = time.perf_counter(), time.thread_time()
            out = fit_gp(*a, **k)
            self.gp_span += [t0, time.perf_counter()]
            self.gp_cpu += time.thread_time() - c0
            return out

        arm_trend.fit, fld.fit_gp, calibrate.dense_table_of = trend, gp, table
        return self

    def __exit__(self, *exc: object) -> None:
        arm_trend.fit, fld.fit_gp, calibrate.dense_table_of = self._orig

    def gp(self) -> tuple[float, float]:
        return (max(self.gp_span) - min(self.gp_span), self.gp_cpu) if self.gp_span else (0.0, 0.0)


def wc(t: tuple[float, float]) -> str:
    return f"{t[0]:.2f} / {t[1]:.2f}"


def _build(d: synthetic.Campaign, model: RobotModel, name: str
           ) -> tuple[tbl.CalibrationTable, tuple[float, float], Parts, Cores]:
    """One timed build of corrector `name`'s table: the table, (wall, CPU) s, its parts, the sampler."""
    c, parts, cores = Clock(), Parts(), Cores()
    with cores:
        if name == "nearest-local":
            tab = calibrate.build_dense_table(d.poses, model, N=16)
            parts.table = c.stop()
        else:  # the table and, beside it, the corrector's own state (fields, trend, CV)
            with parts:
                tab = build_dense(d.poses, model, name, N=16)
        build_t = c.stop()
    return tab, (build_t[0], build_t[1] - cores.own_cpu), parts, cores


def scaling(sizes: list[int], names: tuple[str, ...] = ("nearest-local", "field-idw", "field"),
            repeat: int = 3) -> Table:
    model = RobotModel.load("ur10")
    t = Table(title="build, table size, load, correct (synthetic dense UR10 data); build times wall / CPU "
              f"s (CPU: every thread; on a loaded machine quote CPU, on 2 free cores wall; field: the median "
              f"of {repeat} builds)",
              title_justify="left")
    for col in ("poses", "corrector", "build", "2 free cores (sampled)", "table (beside)",
                "corrector", "trend wall", "GP fits", "save s", "JSON + npz", "load ms", "correct 1 pose ms",
                "correct 200 poses s"):
        t.add_column(col, justify="right")
    for J in sizes:
        d = synthetic.make_dense(model, J, seed=1)
        rng = np.random.default_rng(2)
        pick = rng.choice(J, 200, replace=False)
        T_S = d.truth.sensor_pose(d.poses.q_rad[pick] + np.radians(0.2))
        for name in names:
            runs = [_build(d, model, name) for _ in range(repeat if name == "field" else 1)]
            tab, build_t, parts, cores = sorted(runs, key=lambda r: r[1][0])[len(runs) // 2]  # the median
            table_t = parts.table
            attach_t = (build_t[0], build_t[1] - table_t[1])  # the state: all but the table's thread
            with tempfile.TemporaryDirectory() as tmp:
                path = Path(tmp) / "t.json"
                ts, _ = timed(lambda tab=tab, path=path: tbl.save(tab, path))
                size = sum(p.stat().st_size for p in Path(tmp).iterdir())
                tl, back = timed(lambda path=path: tbl.load(path), 3)
            correct.correct(back, T_S[:1], model)  # per-table constants
            t1, _ = timed(lambda back=back, T_S=T_S: correct.correct(back, T_S[0], model), 5)
            tm, _ = timed(lambda back=back, T_S=T_S: correct.correct(back, T_S, model), 2)
            dash = "–" if name == "nearest-local" else None
            t.add_row(str(J), name, wc(build_t), f"{cores.wall:.2f}",
                      wc(table_t), dash or wc(attach_t),
                      "–" if not parts.trend_wall else f"{parts.trend_wall:.2f}",
                      "–" if not parts.gp_span else wc(parts.gp()), f"{ts:.2f}", f"{size / 1e6:.1f} MB",
                      f"{tl * 1000:.0f}", f"{t1 * 1000:.1f}", f"{tm:.2f}")
    return t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="seed 0 only, 1,500 poses only")
    ap.add_argument("--scaling", type=int, nargs="+", metavar="POSES",
                    help="only the build / load / correct table, at these pose counts, the field alone")
    ap.add_argument("--repeat", type=int, default=3, help="the field's builds per size (the median is shown)")
    a = ap.parse_args()
    con = Console(width=190)
    if a.scaling:
        con.print(scaling(a.scaling, ("field",), a.repeat))
    else:
        con.print(series_b([0] if a.quick else [0, 1, 2, 3, 4]))
        con.print("targets: best median p <= 0.15 mm, eta <= 0.02 deg, <= 5 % worse than global, "
                  "95 % coverage 90-99 %")
        con.print(campaign_truth())
        con.print(scaling([1500] if a.quick else [1500, 12000], repeat=a.repeat))
    con.print("targets (12,000 poses): field build <= 2 s, load <= 100 ms, correct of 200 poses <= 0.3 s; "
              "'2 free cores (sampled)': each stretch's CPU over min(runnable threads, 2) (see Cores), the "
              "wall the build would take on 2 free cores, measured on a loaded machine")


if __name__ == "__main__":
    main()
