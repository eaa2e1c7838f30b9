"""Campaign engine figures (a script, not a test): software overhead per pose, session write / read rates,
recovery time of a truncated recording. Paper-sized campaign: 50 targets x 17 poses, 3 SMRs, 10 samples.

    .venv/bin/python bench/bench_campaign.py [--sim]      # --sim: also through `localcal sim cell`

Overhead per pose = (campaign wall time - time inside robot.move_joints, the settle wait and
tracker.measure) / poses: the engine, the checks, the records, the MCAP writes with flush + fsync.
"""

from __future__ import annotations

import argparse
import io
import shutil
import tempfile
import time
from pathlib import Path

from collector.campaign import session
from collector.campaign.mcap_io import SegmentWriter, read_segment, read_stream
from collector.campaign.records import CHECKPOINT, Record
from collector.campaign.runner import run_session
from collector.services.demo import demo_plan, sim_cell_process
from drivers.sim.cell import Cell, CellConfig


def overhead(res, n_visits: int) -> float:
    t = res.timing
    return (t["total_s"] - t["move_s"] - t["settle_s"] - t["measure_s"]) / n_visits


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sim", action="store_true", help="also run the campaign through `localcal sim cell`")
    ap.add_argument("--targets", type=int, default=50)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_campaign_"))
    try:
        cfg = CellConfig.default()
        plan = demo_plan(cfg, args.targets, 7, 10, 0.0)
        P = plan.n_poses
        print(f"plan: {len(plan.target_id)} targets x {P // len(plan.target_id)} poses = {P} poses, "
              f"{plan.samples} samples per SMR")
        d = tmp / "fake"
        t0 = time.perf_counter()
        res = run_session(d, "fake", "fake", plan=plan, cell=Cell(cfg)).result
        wall = time.perf_counter() - t0
        print(f"in-process fakes: campaign {res.timing['total_s']:.2f} s (wall with set-up {wall:.2f} s); "
              f"device calls {res.timing['move_s'] + res.timing['measure_s']:.2f} s; "
              f"software overhead {1000 * overhead(res, len(plan.visit_pose)):.2f} ms per pose")
        seg = d / "segment-0001.mcap"
        size = seg.stat().st_size
        # write rate: replay the recorded messages into a new segment, flush + fsync per visit as the engine
        records = read_segment(seg).records
        t = time.perf_counter()
        w = SegmentWriter(tmp / "replay.mcap")
        for r in records:
            w(r)
            if r.topic in ("/pose",):
                w(Record(CHECKPOINT, {}))
        w.close()
        tw = time.perf_counter() - t
        print(f"session write: {len(records)} records, {size / 1e6:.2f} MB in {tw:.3f} s = "
              f"{len(records) / tw:,.0f} records/s, {size / 1e6 / tw:.1f} MB/s ({P} fsyncs)")
        t = time.perf_counter()
        rec = session.Session.open(d).read()
        tr = time.perf_counter() - t
        t = time.perf_counter()
        session.read_poses(d)
        tp = time.perf_counter() - t
        print(f"session read: {size / 1e6:.2f} MB in {tr:.3f} s = {size / 1e6 / tr:.1f} MB/s, "
              f"{len(rec.state.smr) // 3} poses; read + pose set (Procrustes, registration) {tp:.3f} s")
        data = seg.read_bytes()
        cut = len(data) * 2 // 3 + 17
        t = time.perf_counter()
        s = read_stream(io.BytesIO(data[:cut]), seg, cut)
        r2 = session.merge([s], P)
        tc = time.perf_counter() - t
        n = sum(r2.state.complete(p) for p in range(P))
        print(f"recovery of a recording cut at 2/3 ({cut:,} bytes): {tc:.3f} s, {n} complete poses kept")
        if args.sim:
            cell_file = tmp / "cell.toml"
            scale = 0.005
            cell_file.write_text(f"[motion]\ntime_scale = {scale}\n")
            settle = 1.5 * cfg.settle_s * scale + 0.002
            plan = demo_plan(cfg.replace(time_scale=scale), args.targets, 7, 10, settle)
            with sim_cell_process(cell_file) as (robot, tracker, _):
                res = run_session(tmp / "sim", robot, tracker, plan=plan).result
            t = res.timing
            print(f"sim cell (ur-rtde on loopback, tracker on a pty at 4 Mbaud, time scale {scale}): "
                  f"campaign {t['total_s']:.1f} s = moves {t['move_s']:.1f} s + settle {t['settle_s']:.1f} s "
                  f"+ tracker {t['measure_s']:.1f} s + software "
                  f"{1000 * overhead(res, len(plan.visit_pose)):.2f} ms per pose")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
