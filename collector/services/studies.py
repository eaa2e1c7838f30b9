"""`localcal simulate` (the paper's Sect. 4.3 and Fig. 14) and `localcal study domain` (the question the
paper leaves open: how large may a local domain be?), as services returning plain dicts (degrees, mm).

Simulation rule for scenario (1), stated: the target stays at its planned joints; with rule "flip"
(default) every second fiducial (j = 2, 4, ...) lands in the nearest *other* arm configuration of its
pose, as a controller given Cartesian poses may do; with rule "home" every fiducial takes the solution
nearest a home posture (the controller's default seed). Scenario (2): every fiducial takes the
solution nearest its target's joints (the same configuration).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from rich.table import Table

from calib import calibrate, handeye, metrics, simulate, synthetic
from calib.dataset import PoseSet
from calib.kinematics import RobotModel, joint_distance
from calib.plan import PAPER_DELTAS_DEG, fiducial_offsets, joint_plan, load_plan, sample_targets
from calib.se3 import Array
from calib.true_arm import TrueArm
from collector.errors import UserError
from collector.reporting import figures, report
from collector.services import offline

RULES = ("flip", "home")


# ---- Sect. 4.3 ------------------------------------------------------------------------------------
def _joints_of(source: Path | None, robot: str, n_targets: int, seed: int) -> tuple[RobotModel, Array,
                                                                                 np.ndarray, np.ndarray]:
    """Model, joints (P, n), target ids, fiducial numbers: from a plan / session folder, or synthetic."""
    if source is None:
        model = RobotModel.load(robot)
        c = synthetic.make_campaign(model, n_targets, 16, seed=seed, errors=False, noise_mm=0.0,
                                    repeatability_rad=0.0)
        return model, c.poses.q_rad, c.poses.target, c.poses.fiducial
    path = Path(source) / "plan.json" if Path(source).is_dir() else Path(source)
    plan = load_plan(path)
    model = RobotModel.load(plan.robot.get("name", robot))
    return model, plan.q_rad, plan.target, plan.fiducial


def simulate_section43(
    source: Path | None = None, *, robot: str = "kuka-lwr4p", targets: list[int] | None = None,
    offset_deg: list[float] | None = None, gravity: bool = False, seed: int = 0, rule: str = "flip",
    home_deg: list[float] | None = None, n_random_seeds: int = 48,
) -> dict:
    """Both scenarios of Sect. 4.3 for the chosen targets: IK solutions, eta, p, delta theta (Fig. 14)."""
    if rule not in RULES:
        raise UserError(f"--rule {rule!r}: one of {', '.join(RULES)}")
    n_default = 8 if targets is None else max(targets) + 1
    model, q, tgt, fid = _joints_of(source, robot, n_default, seed)
    n = model.n_joints
    fixed = (2,) if n == 7 else ()
    if fixed and np.any(np.abs(q[:, 2]) > 1e-9):
        raise UserError("a 7-joint arm is simulated with joint 3 held at 0 (the paper's LWR): this plan "
                        "moves joint 3")
    ids = list(dict.fromkeys(tgt[tgt >= 0].tolist()))
    chosen = ids[:8] if targets is None else targets
    missing = [t for t in chosen if t not in ids]
    if missing:
        raise UserError(f"--targets: no target {missing[0]} (targets {ids[0]}..{ids[-1]})")
    o = simulate.paper_offset_rad(n) if offset_deg is None else np.radians(offset_deg)
    if len(o) != n:
        raise UserError(f"--offset-deg needs {n} values (one per joint), got {len(o)}")
    red = simulate.fix_joints(model, fixed)
    keep = [i for i in range(n) if i not in fixed]
    # groups: target pose and its fiducials, equal counts (the plan's pattern)
    q_t = np.stack([q[(tgt == k) & (fid == 0)][0] for k in chosen])
    q_f = np.stack([q[(tgt == k) & (fid > 0)] for k in chosen])  # (K, F, n)
    K, F = q_f.shape[:2]
    T_f = red.fk(q_f[..., keep].reshape(-1, len(keep)))
    T_t = red.fk(q_t[:, keep])
    sols = simulate.all_ik(red, np.concatenate([T_t, T_f]), n_random=n_random_seeds, seed=seed)
    sol_f = simulate.Solutions(sols.q[K:], sols.count[K:])
    ref = np.repeat(q_t[:, keep], F, axis=0)
    q2, _ = simulate.nearest(sol_f, ref)
    if rule == "flip":
        q_other, has = simulate.nearest(sol_f, ref, other=True)
        flip = (np.arange(K * F) % F) % 2 == 1  # fiducials 2, 4, ... (j = index + 1)
        q1 = np.where((flip & has)[:, None], q_other, q2)
    else:
        home = np.zeros(len(keep)) if home_deg is None else np.radians(home_deg)[keep]
        q1, _ = simulate.nearest(sol_f, np.broadcast_to(home, ref.shape))
    changed = (np.abs(simulate.wrap(q1 - q2)).max(-1) > np.radians(1.0)).reshape(K, F)
    truth, *_ = synthetic.make_truth(model, np.random.default_rng(seed), errors=False)
    arm = TrueArm.of(model, np.zeros(n), np.zeros((n + 1, 6)), np.full(n, 4.0), 5e-6) if gravity else None
    full = lambda a: simulate.expand(a, fixed, n).reshape(K, F, n)  # noqa: E731
    res = [simulate.local_errors(model, q_t, full(qs), o, truth.X, truth.Y, arm) for qs in (q1, q2)]
    deg = np.degrees
    r1, r2 = res
    rows = [{
        "target": int(k), "n_solutions_target": int(sols.count[i]),
        "n_solutions_fiducials": sol_f.count.reshape(K, F)[i].tolist(),
        "n_fiducials_other_configuration": int(changed[i].sum()),
        "s1_eta_deg": float(deg(r1.eta_rad[i])), "s1_p_mm": float(r1.p_mm[i]),
        "s1_delta_theta_deg": float(deg(r1.delta_theta_rad[i])), "s1_degenerate": bool(r1.degenerate[i]),
        "s2_eta_deg": float(deg(r2.eta_rad[i])), "s2_p_mm": float(r2.p_mm[i]),
        "s2_delta_theta_deg": float(deg(r2.delta_theta_rad[i])), "s2_degenerate": bool(r2.degenerate[i]),
    } for i, k in enumerate(chosen)]
    return {
        "robot": model.name, "source": "synthetic" if source is None else str(source), "seed": seed,
        "fixed_joints": [i + 1 for i in fixed], "offset_deg": deg(o).tolist(), "gravity": gravity,
        "rule": rule, "n_fiducials": F, "targets": rows,
        "s1_eta_median_deg": float(np.median([r["s1_eta_deg"] for r in rows])),
        "s1_p_median_mm": float(np.median([r["s1_p_mm"] for r in rows])),
        "s2_eta_median_deg": float(np.median([r["s2_eta_deg"] for r in rows])),
        "s2_p_median_mm": float(np.median([r["s2_p_mm"] for r in rows])),
    }


def print_simulation(res: dict) -> None:
    t = Table(title=f"Sect. 4.3 simulation: {res['robot']}, o = {np.round(res['offset_deg'], 3).tolist()}°, "
              f"rule {res['rule']}" + (", gravity" if res["gravity"] else ""))
    for c in ("target", "IK sol.", "fid. other cfg", "(1) η °", "(1) p mm", "(1) Δϑ °", "(2) η °", "(2) p mm",
              "(2) Δϑ °"):
        t.add_column(c, justify="right")
    for r in res["targets"]:
        t.add_row(str(r["target"]), str(r["n_solutions_target"]), f"{r['n_fiducials_other_configuration']}/"
                  f"{res['n_fiducials']}", f"{r['s1_eta_deg']:.4f}", f"{r['s1_p_mm']:.3f}",
                  f"{r['s1_delta_theta_deg']:.1f}", f"{r['s2_eta_deg']:.5f}", f"{r['s2_p_mm']:.4f}",
                  f"{r['s2_delta_theta_deg']:.1f}")
    t.caption = (f"medians: (1) {res['s1_eta_median_deg']:.4f}° / {res['s1_p_median_mm']:.3f} mm, "
                 f"(2) {res['s2_eta_median_deg']:.5f}° / {res['s2_p_median_mm']:.4f} mm")
    report.print_renderable(t)


def fig14(res: dict) -> bytes:
    """Fig. 14: eta, p, delta theta per target; grey squares scenario (1), black dots scenario (2)."""
    rows = res["targets"]
    x = np.arange(len(rows))
    fig, ax = figures._fig(3.2, ncols=3)
    for a, key, lab, log in ((ax[0], "eta_deg", "(a) η (°)", True), (ax[1], "p_mm", "(b) p (mm)", True),
                             (ax[2], "delta_theta_deg", "(c) Δϑ (°)", False)):
        plot = a.semilogy if log else a.plot
        plot(x, [r["s1_" + key] for r in rows], "s-", color="#999999", label="(1) other configurations")
        plot(x, [r["s2_" + key] for r in rows], "o-", color="k", label="(2) target's configuration")
        a.set_xticks(x, [str(r["target"]) for r in rows])
        a.set_xlabel("target")
        a.set_title(lab, fontsize=10)
    ax[0].legend(fontsize=7)
    return figures.png(fig)


# ---- the domain study -----------------------------------------------------------------------------
DISTANCES_DEG = (0.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)  # Eq.-10 joint distance of test poses from a target


def domain_study(
    *, robot: str = "ur10", spreads_deg: Sequence[float] = (1, 2, 4, 8, 15),
    fiducials: Sequence[int] = (8, 16),
    threshold_mm: float = 0.1, n_targets: int = 6, n_tests: int = 6, distances_deg: tuple = DISTANCES_DEG,
    error_scale: float = 1.0, compliance_rad_per_nm: float = 5e-6, noise_mm: float = 0.025, seed: int = 0,
    real: Path | None = None, real_tests: int = 100, real_neighbours: int = 16,
) -> dict:
    """Per (spread, F): a campaign with the paper's pattern scaled to ±spread, test poses at growing joint
    distance from each target (random directions), median eta and p with the target's local, the global
    and the nearest other target's local calibration; and the largest domain keeping median p <= thr."""
    model = RobotModel.load(robot)
    n = model.n_joints
    fixed = (2,) if n == 7 else ()
    free = [i for i in range(n) if i not in fixed]
    rng = np.random.default_rng(seed)
    truth, plate, holders = synthetic.make_truth(model, rng, error_scale=error_scale,
                                                 compliance_rad_per_nm=compliance_rad_per_nm)
    margin = np.radians(max(max(spreads_deg), max(distances_deg) / len(free)) + 1.0)
    q_k = sample_targets(model, truth.Y[:3, 3], holders, n_targets, rng, margin_rad=margin,
                         fixed_joints=fixed)
    # test poses: q_k + d u, u random with sum |u| = 1 over the free joints (so the Eq.-10 distance is d)
    u = np.zeros((n_targets, n_tests, n))
    u[..., free] = rng.normal(size=(n_targets, n_tests, len(free)))
    u /= np.abs(u).sum(-1, keepdims=True)
    d = np.radians(np.asarray(distances_deg, dtype=float))
    q_test = q_k[:, None, None] + d[None, :, None, None] * u[:, None]  # (K, D, T, n)
    ok = model.within_limits(q_test)
    flat = q_test.reshape(-1, n)
    _, S_test = synthetic.measure(truth, plate, holders, flat, rng, noise_mm=noise_mm)
    R_test = model.fk(flat)
    own = np.repeat(np.arange(n_targets), len(d) * n_tests)
    # the nearest other target (joint space) of each test pose
    dist = joint_distance(flat[:, None], q_k[None])
    dist[np.arange(len(flat)), own] = np.inf
    other = np.argmin(dist, axis=1)
    scale = max(PAPER_DELTAS_DEG)
    rows = []
    for F in fiducials:
        for sp in spreads_deg:
            try:
                offs = fiducial_offsets(n, F, np.asarray(PAPER_DELTAS_DEG)[: len(free)] * sp / scale
                                        if len(free) <= len(PAPER_DELTAS_DEG) else None, fixed)
            except ValueError as e:
                raise UserError(f"--fiducials {F}: {e}") from None
            q, tgt, fid = joint_plan(q_k, offs)
            P, S = synthetic.measure(truth, plate, holders, q, rng, noise_mm=noise_mm)
            poses = PoseSet(q, S, tgt, fid, P, source="domain-study")
            sol = calibrate.solve_campaign(poses, model)
            he = sol.local.he
            errs = {
                "local": metrics.target_errors(R_test, S_test, he.X[own], he.Y[own]),
                "global": metrics.target_errors(R_test, S_test, sol.g.X, sol.g.Y),
                "other_local": metrics.target_errors(R_test, S_test, he.X[other], he.Y[other]),
            }
            good = (ok & ~np.asarray(he.degenerate)[:, None, None]).reshape(-1)
            row: dict[str, Any] = {"spread_deg": float(sp), "fiducials": int(F),
                   "pattern_delta_theta_deg": float(np.degrees(np.abs(offs).sum(-1).mean())),
                   "n_degenerate": int(np.sum(he.degenerate)),
                   "distance_deg": list(map(float, distances_deg))}
            for name, (eta, p) in errs.items():
                ee = np.where(good, eta, np.nan).reshape(n_targets, len(d), n_tests)
                pp = np.where(good, p, np.nan).reshape(n_targets, len(d), n_tests)
                row[f"{name}_eta_median_deg"] = _nanmed(np.degrees(ee))
                row[f"{name}_p_median_mm"] = _nanmed(pp)
            pl = np.array([np.inf if v is None else v for v in row["local_p_median_mm"]])
            within = np.cumprod(pl <= threshold_mm).astype(bool)  # every distance up to this one keeps it
            row["max_distance_deg"] = float(np.asarray(distances_deg)[within].max()) if within.any() else None
            rows.append(row)
    best = [r for r in rows if r["max_distance_deg"] is not None]
    best.sort(key=lambda r: (-r["max_distance_deg"], r["fiducials"], -r["spread_deg"]))
    out = {
        "robot": model.name, "seed": seed, "threshold_mm": threshold_mm, "n_targets": n_targets,
        "n_tests_per_distance": n_tests, "error_scale": error_scale,
        "compliance_rad_per_nm": compliance_rad_per_nm, "noise_mm": noise_mm,
        "distance_measure": "Eq. 10: sum over joints of |q - q_target| (deg)", "rows": rows,
        "answer": None if not best else {
            "spread_deg": best[0]["spread_deg"], "fiducials": best[0]["fiducials"],
            "max_distance_deg": best[0]["max_distance_deg"],
            "text": (f"median p <= {threshold_mm} mm up to a joint distance of "
                     f"{best[0]['max_distance_deg']:g}° "
                     f"(sum |dq|) from the target, with {best[0]['fiducials']} fiducials at ±"
                     f"{best[0]['spread_deg']:g}°")},
    }
    if real is not None:
        out["real"] = real_curve(real, N=real_neighbours, n_tests=real_tests, seed=seed)
    return out


def _nanmed(a: Array) -> list[float | None]:
    """Median over targets and tests per distance (axis 1), None where nothing is left."""
    flat = np.moveaxis(a, 1, 0).reshape(a.shape[1], -1)
    return [None if np.isnan(v).all() else float(np.nanmedian(v)) for v in flat]


def real_curve(path: Path, *, N: int = 16, n_tests: int = 100, seed: int = 0, windows: int = 6) -> dict:
    """Dense real data: each test pose's local calibration from N neighbours ranked r..r+N in joint
    distance (r = 0, N, 2N, 4N, ...), eta and p at the test pose vs the neighbours' mean distance."""
    poses = offline.load_data(Path(path), preset="ipa-ur10")
    model = RobotModel.load(poses.meta.get("model") or "ur10")
    rng = np.random.default_rng(seed)
    test = np.sort(rng.choice(len(poses), size=min(n_tests, len(poses) // 4), replace=False))
    train = np.setdiff1d(np.arange(len(poses)), test)
    starts = [0] + [N * 2**i for i in range(windows - 1)]
    if starts[-1] + N > len(train):
        raise UserError(f"{path}: too few poses for {windows} neighbour windows of {N}")
    nb = train[calibrate.neighbours(poses.q_rad[train], poses.q_rad[test], starts[-1] + N,
                                    exclude_self=False)]
    R = model.fk(poses.q_rad)
    rows = []
    for s in starts:
        idx = nb[:, s : s + N]
        he = handeye.shah(R[idx], poses.S[idx], on_degenerate="flag")
        eta, p = metrics.target_errors(R[test], poses.S[test], he.X, he.Y)
        ok = ~np.asarray(he.degenerate)
        dth = np.degrees(metrics.delta_theta(poses.q_rad[test], poses.q_rad[idx]))
        rows.append({"rank_start": s, "delta_theta_median_deg": float(np.median(dth)),
                     "eta_median_deg": float(np.degrees(np.median(eta[ok]))) if ok.any() else None,
                     "p_median_mm": float(np.median(p[ok])) if ok.any() else None,
                     "n_degenerate": int((~ok).sum())})
    g = calibrate.global_calibration(R, poses.S, np.isin(np.arange(len(poses)), train))
    eg, pg = metrics.target_errors(R[test], poses.S[test], g.X, g.Y)
    return {"source": str(path), "neighbours": N, "n_test": len(test), "windows": rows,
            "global_eta_median_deg": float(np.degrees(np.median(eg))),
            "global_p_median_mm": float(np.median(pg))}


def print_domain(res: dict) -> None:
    for r in res["rows"]:
        t = Table(title=f"{res['robot']}: {r['fiducials']} fiducials at ±{r['spread_deg']:g}° (pattern Δϑ "
                  f"{r['pattern_delta_theta_deg']:.1f}°), median p mm / η °")
        t.add_column("distance °", justify="right")
        for c in ("local", "global", "other local"):
            t.add_column(c, justify="right")
        for i, dd in enumerate(r["distance_deg"]):
            t.add_row(f"{dd:g}", *(f"{_s(r[k + '_p_median_mm'][i], 3)} / {_s(r[k + '_eta_median_deg'][i], 4)}"
                                   for k in ("local", "global", "other_local")))
        report.print_renderable(t)
    if "real" in res:
        rl = res["real"]
        t = Table(title=f"real data {Path(rl['source']).name}: local calibration of {rl['neighbours']} "
                  "neighbours ranked r.. r+N; median p mm / η °")
        for c in ("rank r", "Δϑ °", "local", "global"):
            t.add_column(c, justify="right")
        for w in rl["windows"]:
            t.add_row(str(w["rank_start"]), f"{w['delta_theta_median_deg']:.1f}",
                      f"{_s(w['p_median_mm'], 3)} / {_s(w['eta_median_deg'], 4)}",
                      f"{rl['global_p_median_mm']:.3f} / {rl['global_eta_median_deg']:.4f}")
        report.print_renderable(t)
    a = res["answer"]
    print(f"answer: {a['text']}" if a else f"answer: no spread keeps median p <= {res['threshold_mm']} mm "
          "even at the target")


def _s(v: float | None, digits: int) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def domain_figures(res: dict) -> dict[str, bytes]:
    """Median p (and eta) vs joint distance per spread, one column per fiducial count; the real curve."""
    Fs = sorted({r["fiducials"] for r in res["rows"]})
    fig, ax = figures._fig(5.0, ncols=len(Fs), nrows=2, sharex=True)
    ax = ax.reshape(2, len(Fs))
    cmap = figures.matplotlib.colormaps["viridis"]
    spreads = sorted({r["spread_deg"] for r in res["rows"]})
    for j, F in enumerate(Fs):
        for r in (r for r in res["rows"] if r["fiducials"] == F):
            c = cmap(spreads.index(r["spread_deg"]) / max(len(spreads) - 1, 1))
            x = np.maximum(r["distance_deg"], 0.5)  # log axis: the target itself drawn at 0.5°
            for i, (key, unit_) in enumerate((("p_median_mm", "mm"), ("eta_median_deg", "°"))):
                y = [np.nan if v is None else v for v in r["local_" + key]]
                ax[i, j].loglog(x, y, "o-", color=c, ms=3, label=f"local ±{r['spread_deg']:g}°")
                if r["spread_deg"] == spreads[-1]:
                    ax[i, j].loglog(x, [np.nan if v is None else v for v in r["global_" + key]], "k--",
                                    label="global")
                    ax[i, j].loglog(x, [np.nan if v is None else v for v in r["other_local_" + key]], "k:",
                                    label="nearest other local")
                ax[i, j].set_ylabel(f"median {'p' if i == 0 else 'η'} ({unit_})")
        ax[0, j].axhline(res["threshold_mm"], color="#d62728", linewidth=0.8)
        ax[0, j].set_title(f"{F} fiducials", fontsize=10)
        ax[1, j].set_xlabel("joint distance from target, Σ|Δq| (°)")
    ax[0, 0].legend(fontsize=6, ncols=2)
    out = {"domain_error_vs_distance": figures.png(fig)}
    if "real" in res:
        rl = res["real"]
        fig, ax = figures._fig(3.0, ncols=2)
        x = [w["delta_theta_median_deg"] for w in rl["windows"]]
        for a, k, g, lab in ((ax[0], "p_median_mm", rl["global_p_median_mm"], "median p (mm)"),
                             (ax[1], "eta_median_deg", rl["global_eta_median_deg"], "median η (°)")):
            a.semilogy(x, [np.nan if w[k] is None else w[k] for w in rl["windows"]], "o-",
                       color=figures.LOCAL, label=f"local ({rl['neighbours']} neighbours)")
            a.axhline(g, color="k", linestyle="--", label="global")
            a.set_xlabel("Δϑ of the neighbours (°)")
            a.set_ylabel(lab)
        ax[0].axhline(res["threshold_mm"], color="#d62728", linewidth=0.8)
        ax[0].legend(fontsize=7)
        out["domain_real_series_b"] = figures.png(fig)
    return out


def write_pngs(out_dir: Path, pngs: dict[str, bytes]) -> list[Path]:
    """PNG files in out_dir (created), each written to a temporary file and renamed."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for stem, blob in pngs.items():
        path = out_dir / f"{stem}.png"
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=out_dir)
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
        written.append(path)
    return written

