"""Peer benchmark (not a test): localcal's correctors beside a generic boosted-tree compensator.

Run from the repository root: `pip install -e '.[bench]'` once, then
`nice -n 15 .venv/bin/python bench/bench_peers.py [--quick] [--only series-b|sim] [--json OUT.json]`.

The peer (issue 18): gradient-boosted trees (xgboost, 600 trees, depth 5, learning rate 0.05, subsample
0.8, no tuning) regressing the six components of the global calibration's residual
E = (R X_0)^-1 Y_0 S (translation mm, rotation vector rad) on [q, sin q, cos q]; its prediction X_0 E is
scored with Eq. 4 like every corrector. The peer is fitted on exactly the training poses and the global
calibration of `localcal eval --holdout` (calib.correctors.holdout), so only the corrections differ.

Data:
- series B (collector/data/ipa-ur10, 1,495 real UR10 poses), hold-out H = 200, seeds 0-4 (--quick: 0), over
  all test poses and over the no-repeat subset (test poses without a training pose within 0.03 deg,
  Eq.-10 distance), and a far split: the 200 poses farthest from every other (Eq.-10 nearest distance);
- simulated UR10 cells (calib.synthetic): random poses over the tracker-visible workspace and a grid of
  joint configurations, each with the synthetic arm's errors (placement + gravity compliance, which lie in
  the arm trend's span) and with more ("+ unmodelled": joint-angle harmonics 5-8, inside the trend's
  32 harmonics, and outside its span a coupled elbow-wrist term and a quadratic gravity sag; "+ gears":
  random poses with gear transmission errors of 12, 20 and 28 cycles per turn in the first three joints
  besides, 0.01 deg each, the kind of error series B's UR10 needs 32 harmonics for), random split and far
  split. The simulated errors are smaller and simpler than series B's: the real arm is
  the figure to plan with.

Per corrector: median p and eta, p90, the share of test poses worse than the global calibration in p and
in eta (counted separately), the 95 % bound's coverage (p, eta), fallbacks, and the ratio of its median p
to the peer's; then coverage by distance to the nearest training pose (repeat, < 20, 20-40, > 40 deg).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from calib import calibrate, correctors, evaluation, metrics, se3, synthetic
from calib import field as fld
from calib.kinematics import RobotModel
from calib.plan import unit
from calib.true_arm import TrueArm
from collector.data import SERIES_B
from collector.formats import measurements

ROOT = Path(__file__).resolve().parents[1]
NAMES = ("global", "nearest-local", "field-idw", "field")
REPEAT_DEG = 0.03
BANDS_DEG = (REPEAT_DEG, 20.0, 40.0)  # repeat, < 20, 20-40, > 40
GEAR_CYCLES = (12, 20, 28)  # the simulated gears' cycles per joint turn


# ---- the peer ---------------------------------------------------------------------------------------
def features(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q, np.sin(q), np.cos(q)], axis=1)


def peer_predict(q_tr: np.ndarray, v_tr: np.ndarray, q_te: np.ndarray, seed: int = 0) -> np.ndarray:
    """Boosted trees, one per residual component, as issue 18 specifies (no tuning)."""
    import xgboost as xgb

    out = np.empty((len(q_te), v_tr.shape[1]))
    scale = np.maximum(v_tr.std(axis=0), 1e-15)
    params = {"max_depth": 5, "eta": 0.05, "subsample": 0.8, "nthread": 2, "seed": seed,
              "tree_method": "hist", "objective": "reg:squarederror"}
    test = xgb.DMatrix(features(q_te))
    for c in range(v_tr.shape[1]):
        train = xgb.DMatrix(features(q_tr), label=v_tr[:, c] / scale[c])
        out[:, c] = xgb.train(params, train, num_boost_round=600).predict(test) * scale[c]
    return out


# ---- one split ----------------------------------------------------------------------------------------
@dataclasses.dataclass
class Split:
    """Per-pose errors of every corrector and the peer at one split's test poses."""

    p: dict[str, np.ndarray]
    eta: dict[str, np.ndarray]
    bound_p: dict[str, np.ndarray]
    bound_eta: dict[str, np.ndarray]
    fallback: dict[str, np.ndarray]
    near_deg: np.ndarray  # Eq.-10 distance of each test pose to its nearest training pose


def run_split(q: np.ndarray, R: np.ndarray, S: np.ndarray, test: np.ndarray, model: RobotModel,
              seed: int) -> Split:
    train = np.setdiff1d(np.arange(len(q)), test)
    h = correctors.holdout(q, R, S, test, N=16, names=NAMES, seed=seed, model=model)
    out = Split({}, {}, {}, {}, {}, np.degrees(correctors.Region.of(q[train]).nearest(q[test])))
    for n, e in h.errors.items():
        if n == "auto":
            continue
        out.p[n], out.eta[n] = e.p_mm, e.eta_rad
        out.bound_p[n], out.bound_eta[n], out.fallback[n] = e.bound95_p_mm, e.bound95_eta_rad, e.fallback
    g = calibrate.global_calibration(R[train], S[train])  # the same global calibration as holdout's
    v = fld.to_vec(fld.residuals(R[train], S[train], g.X, g.Y))
    Ep = fld.from_vec(peer_predict(q[train], v, q[test], seed))
    eta, p = metrics.target_errors(R[test], S[test], g.X @ Ep, np.broadcast_to(g.Y, Ep.shape))
    out.p["peer"], out.eta["peer"] = p, eta
    return out


def merge(splits: list[Split]) -> Split:
    cat = lambda attr: {n: np.concatenate([getattr(s, attr)[n] for s in splits])  # noqa: E731
                        for n in getattr(splits[0], attr)}
    return Split(cat("p"), cat("eta"), cat("bound_p"), cat("bound_eta"), cat("fallback"),
                 np.concatenate([s.near_deg for s in splits]))


def figures(s: Split, name: str, sel: np.ndarray) -> dict:
    p, eta = s.p[name][sel], s.eta[name][sel]
    gp, ge = s.p["global"][sel], s.eta["global"][sel]
    out = {"n": int(sel.sum()), "p_median_mm": float(np.median(p)),
           "eta_median_deg": float(np.degrees(np.median(eta))),
           "p_p90_mm": float(np.quantile(p, 0.9)), "worse_p": float(np.mean(p > gp)),
           "worse_eta": float(np.mean(eta > ge))}
    if name in s.bound_p:
        out |= {"cov_p": float(np.mean(p <= s.bound_p[name][sel])),
                "cov_eta": float(np.mean(eta <= s.bound_eta[name][sel])),
                "n_fallback": int(s.fallback[name][sel].sum())}
    return out


def bands(s: Split, name: str) -> list[dict]:
    edges = (0.0, *BANDS_DEG, np.inf)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = (s.near_deg >= lo) & (s.near_deg < hi)
        row = {"band_deg": [lo, None if not np.isfinite(hi) else hi], "n": int(sel.sum())}
        if sel.any():
            row |= {"cov_p": float(np.mean(s.p[name][sel] <= s.bound_p[name][sel])),
                    "cov_eta": float(np.mean(s.eta[name][sel] <= s.bound_eta[name][sel])),
                    "p_median_mm": float(np.median(s.p[name][sel]))}
        out.append(row)
    return out


def table(title: str, s: Split, sel: np.ndarray | None = None) -> tuple[Table, dict]:
    sel = np.ones(len(s.near_deg), dtype=bool) if sel is None else sel
    t = Table(title=f"{title} (n = {int(sel.sum())})", title_justify="left")
    for c in ("corrector", "p median mm", "vs peer", "eta median deg", "p90 mm", "worse p", "worse eta",
              "cov p", "cov eta", "fallback"):
        t.add_column(c, justify="right")
    peer = figures(s, "peer", sel)
    doc = {}
    for n in (*NAMES, "peer"):
        f = figures(s, n, sel)
        doc[n] = f
        pct = lambda k, f=f: f"{100 * f[k]:.1f} %" if k in f else "–"  # noqa: E731
        t.add_row(n, f"{f['p_median_mm']:.3f}", f"{f['p_median_mm'] / peer['p_median_mm']:.2f}",
                  f"{f['eta_median_deg']:.4f}", f"{f['p_p90_mm']:.3f}", pct("worse_p"), pct("worse_eta"),
                  pct("cov_p"), pct("cov_eta"), str(f.get("n_fallback", "–")))
    return t, doc


def band_table(title: str, s: Split) -> tuple[Table, dict]:
    t = Table(title=f"{title}: 95 % bound coverage p / eta by distance to the nearest training pose",
              title_justify="left")
    t.add_column("corrector")
    heads = ("repeat", "< 20 deg", "20-40 deg", "> 40 deg")
    for h in heads:
        t.add_column(h, justify="right")
    doc = {}
    for n in NAMES:
        b = bands(s, n)
        doc[n] = b
        t.add_row(n, *(f"{100 * r['cov_p']:.0f} / {100 * r['cov_eta']:.0f} % (n {r['n']}, "
                       f"{r['p_median_mm']:.3f} mm)" if r["n"] else "–" for r in b))
    return t, doc


# ---- data ---------------------------------------------------------------------------------------------
def far_split(q: np.ndarray, H: int = 200) -> np.ndarray:
    """The H poses farthest (Eq.-10) from every other pose."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(q).query(q, k=2, p=1)
    return np.sort(np.argsort(d[:, 1])[-H:])


@dataclasses.dataclass(frozen=True)
class UnmodelledArm(TrueArm):
    """A simulated arm with errors outside the arm trend's span: joint-angle harmonics 5-8 of every joint,
    an elbow error coupled to the wrist (cable-like, not additive over joints) and a gravity sag
    quadratic in the torque (a softening gear)."""

    harm: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((6, 4, 2)))
    couple_rad: float = 0.0
    sag_rad_per_nm2: float = 0.0
    gear: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((6, len(GEAR_CYCLES), 2)))

    def joints(self, q):  # noqa: ANN001, ANN201 - TrueArm's signature
        q = np.asarray(q, dtype=float)
        m = np.arange(5, 9)
        ang = q[..., :, None] * m
        extra = (self.harm[..., 0] * np.sin(ang) + self.harm[..., 1] * np.cos(ang)).sum(-1)
        ang = q[..., :, None] * np.asarray(GEAR_CYCLES)
        extra += (self.gear[..., 0] * np.sin(ang) + self.gear[..., 1] * np.cos(ang)).sum(-1)
        extra[..., 2] += self.couple_rad * np.sin(q[..., 2] + q[..., 4]) * np.cos(q[..., 3])
        tau = self.deflection(q) / self.compliance_rad_per_nm
        return q + self.deflection(q) + extra + self.sag_rad_per_nm2 * tau * np.abs(tau)


def unmodelled(c: synthetic.Campaign, seed: int, gears: bool = False) -> synthetic.Truth:
    """gears: also gear transmission errors of GEAR_CYCLES cycles per turn in the first three joints
    (0.01 deg each: what series B's UR10 needs 32 harmonics for)."""
    rng = np.random.default_rng(1000 + seed)
    a = c.truth.arm
    gear = np.zeros((6, len(GEAR_CYCLES), 2))
    if gears:
        gear[:3] = np.radians(0.01) * rng.choice([-1.0, 1.0], (3, len(GEAR_CYCLES), 2))
    arm = UnmodelledArm(a.nominal, a.model, a.joint_offsets_rad, a.placement_errors, a.masses_kg,
                        a.compliance_rad_per_nm, harm=np.radians(rng.uniform(-0.004, 0.004, (6, 4, 2))),
                        couple_rad=np.radians(0.01), sag_rad_per_nm2=5e-9, gear=gear)
    return dataclasses.replace(c.truth, arm=arm)


def remeasure(c: synthetic.Campaign, truth: synthetic.Truth, q: np.ndarray, seed: int) -> np.ndarray:
    _, S = synthetic.measure(truth, c.plate, c.holders_flange_mm, q, np.random.default_rng(seed))
    return S


def grid_joints(model: RobotModel, c: synthetic.Campaign, n_levels: int = 6) -> np.ndarray:
    """A grid of joint configurations (n_levels per joint over the random poses' range), kept where the
    plate faces the tracker in reach (calib.plan.sample_targets' tests, dexterity aside)."""
    q = c.poses.q_rad
    lo, hi = np.quantile(q, 0.02, axis=0), np.quantile(q, 0.98, axis=0)
    axes = [np.linspace(lo[i], hi[i], n_levels) for i in range(q.shape[1])]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, q.shape[1])
    T = model.fk(g)
    centre = se3.apply(T, c.holders_flange_mm.mean(axis=0))
    sight = unit(c.truth.Y[:3, 3] - centre)
    reach = np.linalg.norm(model.placements[:, :3, 3], axis=-1).sum()
    r = np.linalg.norm(centre[:, :2], axis=-1)
    ok = ((np.einsum("ij,ij->i", T[:, :3, 2], sight) > np.cos(np.radians(60.0))) & (centre[:, 2] > 100.0)
          & (r > 0.3 * reach) & (np.linalg.norm(centre, axis=-1) < 0.85 * reach) & (centre[:, 0] > 0.0))
    return g[ok]


def datasets(quick: bool, only: str | None = None
             ) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, RobotModel, list]]:
    """(label, q, R, S, model, [(split label, test indices, seed)]); only: "series-b" or "sim"."""
    model = RobotModel.load("ur10")
    out = []
    b = measurements.read_poses(SERIES_B, preset="ipa-ur10")
    qb = b.q_rad
    seeds = [0] if quick else [0, 1, 2, 3, 4]
    if only != "sim":
        out.append(("series B", qb, model.fk(qb), b.S, model,
                    [("random", evaluation.holdout_split(len(qb), 200, s, 16), s) for s in seeds]
                    + [("far", far_split(qb), 0)]))
    sim_seeds = [] if only == "series-b" else [3] if quick else [3, 4]
    for s in sim_seeds:
        c = synthetic.make_dense(model, 2800, seed=s)
        q = c.poses.q_rad
        truth = unmodelled(c, s)
        qg = grid_joints(model, c)
        for label, qq, tr in (("sim random", q, c.truth), ("sim random + unmodelled", q, truth),
                              ("sim random + unmodelled + gears", q, unmodelled(c, s, gears=True)),
                              ("sim grid + unmodelled", qg, truth)):
            S = c.poses.S if tr is c.truth and qq is q else remeasure(c, tr, qq, s)
            splits = [("random", evaluation.holdout_split(len(qq), 200, s, 16), s), ("far", far_split(qq), s)]
            out.append((f"{label} (seed {s}, {len(qq)} poses)", qq, model.fk(qq), S, model, splits))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="series B seed 0 and one simulated cell")
    ap.add_argument("--json", type=Path, help="write every figure to this JSON file")
    ap.add_argument("--only", choices=("series-b", "sim"), help="one part only (to run the two side by side)")
    a = ap.parse_args()
    try:
        import xgboost  # noqa: F401
    except ImportError:
        sys.exit("bench_peers: the peer needs xgboost: pip install -e '.[bench]'")
    con = Console(width=160)
    doc: dict = {}
    for label, q, R, S, model, splits in datasets(a.quick, a.only):
        by: dict[str, list[Split]] = {}
        t0 = time.perf_counter()
        for split, test, seed in splits:
            by.setdefault(split, []).append(run_split(q, R, S, test, model, seed))
        con.print(f"[dim]{label}: {time.perf_counter() - t0:.1f} s[/dim]")
        for split, runs in by.items():
            s = merge(runs)
            name = f"{label}, {split} split" + (f", seeds pooled ({len(runs)})" if len(runs) > 1 else "")
            t, d = table(name, s)
            con.print(t)
            entry = {"all": d}
            if split == "random":
                t, d = table(f"{name}, no repeat within {REPEAT_DEG} deg", s, s.near_deg >= REPEAT_DEG)
                con.print(t)
                entry["no_repeat"] = d
            t, d = band_table(name, s)
            con.print(t)
            entry["coverage_by_distance"] = d
            doc[name] = entry
    if a.json:
        a.json.write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
