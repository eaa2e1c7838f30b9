"""`localcal simulate` (the paper's Sect. 4.3 and Fig. 14) and `localcal study domain` (the question the
paper leaves open: how large may a local domain be?), as services returning plain dicts (degrees, mm).

Simulation rule for scenario (1), stated: the target stays at its planned joints; with rule "flip"
(default) every second fiducial (j = 2, 4, ...) lands in the nearest *other* arm configuration of its
pose, as a controller given Cartesian poses may do; with rule "home" every fiducial takes the solution
nearest a home posture (the controller's default seed). Scenario (2): every fiducial takes the
solution nearest its target's joints (the same configuration).
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import warnings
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
MAX_SPREAD_DEG = 30.0  # the targets keep this margin to the joint limits, whatever spreads are asked for
DEFAULT_SEEDS = 20  # the best pattern's domain to about ±1° (seeds 0-19 vs 20-39, 40-59, ...)
MEASURES = (
    "The paper (Sect. 6) leaves open how large a local domain may be: its fiducials deviate 2-4° from the "
    "target, and a larger domain needs fewer campaigns but is less accurate near its edge. Here, on a "
    "simulated cell whose truth is known (hidden kinematic errors, gravity compliance, tracker noise on "
    "the campaign), each pattern (F fiducials at ±spread, the paper's pattern scaled) calibrates every "
    "target locally; test poses at growing Eq.-10 joint distance Σ|Δq| from the target (random "
    "directions) are scored against their true pose. The domain is the joint distance up to which the "
    "local calibration's median position error p stays within the threshold (interpolated between the "
    "distances tried), of the median p over every seed's test poses (each seed a new cell: errors, "
    "targets, test poses, noise), with a 90 % bootstrap interval over the seeds.")
RULE = ("the pattern whose domain has the largest lower 90 % bound (the domain it keeps on 95 % of cells "
        "like these; ties: the larger domain, then fewer fiducials, then the smaller spread); patterns whose "
        "domain reaches that bound are named beside it (not distinguishable from it at this many seeds)")


@dataclasses.dataclass(frozen=True)
class _Cell:
    """One seed's simulated cell: the truth, the targets and the test poses with their true poses."""

    truth: synthetic.Truth
    plate: Any
    holders: Array
    fixed: tuple[int, ...]
    free: list[int]
    q_k: Array  # (K, n) targets
    R_test: Array  # (K*D*T, 4, 4) model forward kinematics of the test poses
    S_test: Array  # their true tracker poses (noise-free: the simulation knows them)
    own: np.ndarray  # target of each test pose
    other: np.ndarray  # nearest other target (joint space) of each test pose
    ok: np.ndarray  # (K, D, T) test pose within the joint limits


def _cell(model: RobotModel, seed: int, n_targets: int, n_tests: int, distances_deg: Sequence[float],
          error_scale: float, compliance_rad_per_nm: float) -> _Cell:
    """The cell of one seed; it depends on nothing the spreads or fiducial counts say."""
    n = model.n_joints
    fixed = (2,) if n == 7 else ()
    free = [i for i in range(n) if i not in fixed]
    rng = np.random.default_rng([seed, 0])
    truth, plate, holders = synthetic.make_truth(model, rng, error_scale=error_scale,
                                                 compliance_rad_per_nm=compliance_rad_per_nm)
    margin = np.radians(max(MAX_SPREAD_DEG, max(distances_deg) / len(free)) + 1.0)
    q_k = sample_targets(model, truth.Y[:3, 3], holders, n_targets, rng, margin_rad=margin,
                         fixed_joints=fixed)
    # test poses: q_k + d u, u random with sum |u| = 1 over the free joints (so the Eq.-10 distance is d)
    u = np.zeros((n_targets, n_tests, n))
    u[..., free] = rng.normal(size=(n_targets, n_tests, len(free)))
    u /= np.abs(u).sum(-1, keepdims=True)
    d = np.radians(np.asarray(distances_deg, dtype=float))
    q_test = q_k[:, None, None] + d[None, :, None, None] * u[:, None]  # (K, D, T, n)
    flat = q_test.reshape(-1, n)
    _, S_test = synthetic.measure(truth, plate, holders, flat, rng, noise_mm=0.0)
    dist = joint_distance(flat[:, None], q_k[None])
    own = np.repeat(np.arange(n_targets), len(d) * n_tests)
    dist[np.arange(len(flat)), own] = np.inf
    return _Cell(truth, plate, holders, fixed, free, q_k, model.fk(flat), S_test, own,
                 np.argmin(dist, axis=1), model.within_limits(q_test))


def _pattern(model: RobotModel, cell: _Cell, spread_deg: float, n_fiducials: int) -> Array:
    """Fiducial offsets (F, n): the paper's pattern scaled so that its largest offset is spread_deg."""
    deltas = (np.asarray(PAPER_DELTAS_DEG)[: len(cell.free)] * spread_deg / max(PAPER_DELTAS_DEG)
              if len(cell.free) <= len(PAPER_DELTAS_DEG) else None)
    try:
        return fiducial_offsets(model.n_joints, n_fiducials, deltas, cell.fixed)
    except ValueError as e:
        raise UserError(f"--fiducials {n_fiducials}: {e}") from None


def _one_campaign(model: RobotModel, cell: _Cell, seed: int, spread_deg: float, n_fiducials: int,
                  noise_mm: float) -> tuple[float, int, dict[str, tuple[Array, Array]]]:
    """One pattern on one seed's cell: its pattern Δϑ (deg), degenerate local calibrations, and eta (deg)
    and p (mm) at every test pose (K, D, T; NaN where unusable) for the target's local, the global and
    the nearest other target's local calibration. Its measurement noise comes from (seed, F, spread)
    alone, so a pattern's answer does not depend on which other patterns are studied."""
    offs = _pattern(model, cell, spread_deg, n_fiducials)
    rng = np.random.default_rng([seed, 1, n_fiducials, round(spread_deg * 1000)])
    q, tgt, fid = joint_plan(cell.q_k, offs)
    P, S = synthetic.measure(cell.truth, cell.plate, cell.holders, q, rng, noise_mm=noise_mm)
    sol = calibrate.solve_campaign(PoseSet(q, S, tgt, fid, P, source="domain-study"), model)
    he = sol.local.he
    errs = {
        "local": metrics.target_errors(cell.R_test, cell.S_test, he.X[cell.own], he.Y[cell.own]),
        "global": metrics.target_errors(cell.R_test, cell.S_test, sol.g.X, sol.g.Y),
        "other_local": metrics.target_errors(cell.R_test, cell.S_test, he.X[cell.other], he.Y[cell.other]),
    }
    good = (cell.ok & ~np.asarray(he.degenerate)[:, None, None]).reshape(-1)
    shape = cell.ok.shape
    out = {name: (np.degrees(np.where(good, eta, np.nan)).reshape(shape),
                  np.where(good, p, np.nan).reshape(shape)) for name, (eta, p) in errs.items()}
    return float(np.degrees(np.abs(offs).sum(-1).mean())), int(np.sum(he.degenerate)), out


def domain_of(distances_deg: Sequence[float], p_mm: Sequence[float | None], threshold_mm: float) -> float:
    """The joint distance up to which the error curve p(d) stays <= threshold: 0 if it does not even at
    the first distance, the last distance if it does everywhere, else interpolated (log p linear in d)
    between the last distance that keeps it and the first that does not."""
    d = np.asarray(distances_deg, dtype=float)
    p = np.array([np.inf if v is None else v for v in p_mm], dtype=float)
    over = np.flatnonzero(~(p <= threshold_mm))  # NaN (nothing left) counts as over
    if over.size == 0:
        return float(d[-1])
    i = int(over[0])
    if i == 0:
        return 0.0
    if not np.isfinite(p[i]):
        return float(d[i - 1])
    lo, hi = np.log(max(p[i - 1], 1e-12)), np.log(p[i])
    return float(d[i - 1] + (d[i] - d[i - 1]) * (np.log(threshold_mm) - lo) / (hi - lo))


def domain_study(
    *, robot: str = "ur10", spreads_deg: Sequence[float] = (1, 2, 4, 8, 15),
    fiducials: Sequence[int] = (8, 16),
    threshold_mm: float = 0.1, n_targets: int = 6, n_tests: int = 6,
    distances_deg: Sequence[float] = DISTANCES_DEG,
    error_scale: float = 1.0, compliance_rad_per_nm: float = 5e-6, noise_mm: float = 0.025, seed: int = 0,
    seeds: int = DEFAULT_SEEDS, real: Path | None = None, real_tests: int = 100, real_neighbours: int = 16,
) -> dict:
    """Per pattern (spread, F), on the cells of seeds seed..seed+seeds-1: a campaign with the paper's
    pattern scaled to ±spread, test poses at growing joint distance from each target, median eta and p
    (pooled over seeds) with the target's local, the global and the nearest other target's local
    calibration, the domain with its bootstrap interval, and the answer by RULE. The patterns are a set:
    order and repeats in spreads_deg / fiducials change nothing."""
    if seeds < 1 or seed < 0:
        raise UserError(f"--seeds {seeds} --seed {seed}: at least one seed, seeds >= 0")
    sp_list = sorted({float(s) for s in spreads_deg})
    f_list = sorted({int(f) for f in fiducials})
    if not sp_list or not f_list:
        raise UserError("--spreads-deg / --fiducials: at least one value each")
    if sp_list[0] <= 0 or sp_list[-1] > MAX_SPREAD_DEG:
        raise UserError(f"--spreads-deg: each in (0, {MAX_SPREAD_DEG:g}]°")
    dist = sorted({float(x) for x in distances_deg})
    model = RobotModel.load(robot)
    seed_list = list(range(seed, seed + seeds))
    configs = [(F, sp) for F in f_list for sp in sp_list]
    runs = []  # runs[s][c]: seed s, pattern c
    for s in seed_list:
        cell = _cell(model, s, n_targets, n_tests, dist, error_scale, compliance_rad_per_nm)
        runs.append([_one_campaign(model, cell, s, sp, F, noise_mm) for F, sp in configs])
    # the bootstrap resamples whole seeds (cells), the same draws for every pattern; they depend on the
    # number of seeds alone
    draws = np.random.default_rng(BOOTSTRAP_SEED).integers(0, seeds, size=(BOOTSTRAP_N, seeds))
    rows = [_pattern_row([r[c] for r in runs], F, sp, dist, threshold_mm, draws)
            for c, (F, sp) in enumerate(configs)]
    out: dict[str, Any] = {
        "robot": model.name, "seed": seed, "seeds": seed_list, "threshold_mm": threshold_mm,
        "n_targets": n_targets, "n_tests_per_distance": n_tests, "error_scale": error_scale,
        "compliance_rad_per_nm": compliance_rad_per_nm, "noise_mm": noise_mm,
        "distance_measure": "Eq. 10: sum over joints of |q - q_target| (deg)", "measures": MEASURES,
        "rule": RULE, "rows": rows, "answer": _answer(rows, threshold_mm),
    }
    if real is not None:
        out["real"] = real_curve(real, N=real_neighbours, n_tests=real_tests, seed=seed)
    return out


BOOTSTRAP_N = 400
BOOTSTRAP_SEED = 20200  # fixed: the interval of a configuration is the same however it is asked for


def _pattern_row(per_seed: list[tuple[float, int, dict[str, tuple[Array, Array]]]], F: int, sp: float,
                 dist: list[float], threshold_mm: float, draws: np.ndarray) -> dict:
    """One pattern's row: medians pooled over seeds' test poses, the local p curve's and the domain's
    bootstrap 90 % interval (over seeds), and each seed's own curve and domain."""
    row: dict[str, Any] = {"spread_deg": sp, "fiducials": F, "pattern_delta_theta_deg": per_seed[0][0],
                           "n_degenerate": sum(r[1] for r in per_seed), "distance_deg": dist}
    for name in ("local", "global", "other_local"):
        for i, key in ((0, f"{name}_eta_median_deg"), (1, f"{name}_p_median_mm")):
            row[key] = _nanmed(np.concatenate([r[2][name][i] for r in per_seed]))
    p = np.stack([r[2]["local"][1] for r in per_seed])  # (seeds, K, D, T)
    boot = np.moveaxis(p[draws], 3, 1).reshape(len(draws), len(dist), -1)  # (B, D, seeds*K*T)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: nothing left at that distance
        curves = np.nanmedian(boot, axis=-1)  # (B, D)
        lo, hi = np.nanpercentile(curves, [5, 95], axis=0)
    row["local_p_lo_mm"] = [None if np.isnan(v) else float(v) for v in lo]
    row["local_p_hi_mm"] = [None if np.isnan(v) else float(v) for v in hi]
    dom = domain_of(dist, row["local_p_median_mm"], threshold_mm)
    d_lo, d_hi = np.percentile([domain_of(dist, c, threshold_mm) for c in curves], [5, 95])
    row.update(domain_deg=dom, domain_lo_deg=float(d_lo), domain_hi_deg=float(d_hi),
               domain_is_lower_bound=bool(dom >= dist[-1]))
    row["per_seed"] = [{"local_p_median_mm": c, "domain_deg": domain_of(dist, c, threshold_mm)}
                       for c in (_nanmed(r[2]["local"][1]) for r in per_seed)]
    return row


def _answer(rows: list[dict], threshold_mm: float) -> dict | None:
    """The pattern RULE chooses and the others that reach its lower bound; None if no pattern keeps the
    threshold even at the target."""
    # the largest lower bound; ties: the larger median, then fewer fiducials, then the smaller spread
    best = min(rows, key=lambda r: (-r["domain_lo_deg"], -r["domain_deg"], r["fiducials"], r["spread_deg"]))
    if best["domain_deg"] <= 0.0:
        return None
    close = [r for r in rows if r is not best and r["domain_deg"] > 0.0
             and r["domain_deg"] >= best["domain_lo_deg"]]
    keys = ("spread_deg", "fiducials", "domain_deg", "domain_lo_deg", "domain_hi_deg")
    at_least = "at least " if best["domain_is_lower_bound"] else ""
    also = ", ".join(f"{r['fiducials']} at ±{r['spread_deg']:g}° ({r['domain_deg']:.1f}°)" for r in close)
    return {**{k: best[k] for k in keys}, "reaching_lower_bound": [{k: r[k] for k in keys} for r in close],
            "text": (f"median p <= {threshold_mm:g} mm up to a joint distance Σ|Δq| of {at_least}"
                     f"{best['domain_deg']:.1f}° (90 % interval {best['domain_lo_deg']:.1f}-"
                     f"{best['domain_hi_deg']:.1f}°) from the target, with {best['fiducials']} fiducials "
                     f"at ±{best['spread_deg']:g}°"
                     + (f"; reaching its lower bound too: {also}" if close else ""))}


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
    n = len(res["seeds"])
    seeds = f"seed {res['seeds'][0]}" if n == 1 else f"seeds {res['seeds'][0]}-{res['seeds'][-1]}"
    print(f"what this measures: {res['measures']}")
    for r in res["rows"]:
        t = Table(title=f"{res['robot']}: {r['fiducials']} fiducials at ±{r['spread_deg']:g}° (pattern Δϑ "
                  f"{r['pattern_delta_theta_deg']:.1f}°), median p mm / η °, {seeds}")
        t.add_column("distance °", justify="right")
        for c in ("local", "local p 90 % interval", "global", "other local"):
            t.add_column(c, justify="right")
        for i, dd in enumerate(r["distance_deg"]):
            t.add_row(f"{dd:g}",
                      f"{_s(r['local_p_median_mm'][i], 3)} / {_s(r['local_eta_median_deg'][i], 4)}",
                      f"{_s(r['local_p_lo_mm'][i], 3)}-{_s(r['local_p_hi_mm'][i], 3)}",
                      *(f"{_s(r[k + '_p_median_mm'][i], 3)} / {_s(r[k + '_eta_median_deg'][i], 4)}"
                        for k in ("global", "other_local")))
        report.print_renderable(t)
    t = Table(title=f"domain: joint distance keeping median p <= {res['threshold_mm']:g} mm, {seeds}")
    for c in ("fiducials", "spread °", "p at target mm", "domain °", "90 % interval °", "seeds min-max °"):
        t.add_column(c, justify="right")
    for r in res["rows"]:
        t.add_row(str(r["fiducials"]), f"{r['spread_deg']:g}", _s(r["local_p_median_mm"][0], 3),
                  ("≥" if r["domain_is_lower_bound"] else "") + f"{r['domain_deg']:.1f}",
                  f"{r['domain_lo_deg']:.1f}-{r['domain_hi_deg']:.1f}",
                  "-".join(f"{f([x['domain_deg'] for x in r['per_seed']]):.1f}" for f in (min, max)))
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
    print(f"rule: {res['rule']}")
    a = res["answer"]
    print(f"answer: {a['text']}" if a else f"answer: no pattern keeps median p <= {res['threshold_mm']:g} mm "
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
                if i == 0:  # the bootstrap 90 % interval over the seeds
                    lo, hi = ([np.nan if v is None else v for v in r[k]] for k in ("local_p_lo_mm",
                                                                                    "local_p_hi_mm"))
                    ax[i, j].fill_between(x, lo, hi, color=c, alpha=0.2, linewidth=0)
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

