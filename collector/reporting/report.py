"""What the offline commands print: plain dict summaries (also the --json output) and their rich tables.

The summaries are computed here from calib results; rendering never computes anything, so the JSON
and the tables always say the same thing. Degrees and mm at this edge.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable, Mapping

import numpy as np
from rich import box
from rich.console import Console, Group
from rich.table import Table

from calib import metrics
from calib.correctors import registry
from calib.correctors.coverage import REPEAT_DEG
from calib.dataset import NO_TARGET, PoseSet
from calib.summaries import RigidBodySummary
from calib.triplet import PAIR_NAMES, PSI_OUTLIER_DEG
from collector.reporting.evaluation_docs import CampaignComparison, Evaluation


# ---- JSON ---------------------------------------------------------------------------------------
def jsonable(obj: object) -> object:
    """numpy scalars/arrays and dataclass-free containers → plain JSON types (NaN → None)."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return None if not math.isfinite(float(obj)) else float(obj)
    return obj


# ---- the data summary (localcal import) ---------------------------------------------------------
def data_summary(poses: PoseSet) -> dict:
    """Poses, targets, fiducials per target, joint ranges (deg) and, for SMR data, the rigid-body check."""
    grouped = poses.target != NO_TARGET
    ids, counts = np.unique(poses.target[grouped], return_counts=True)
    q = np.rad2deg(poses.q_rad)
    out: dict = {
        "source": poses.source,
        "format": poses.meta.get("format", ""),
        "poses": len(poses),
        "targets": len(ids),
        "dense_poses": int((~grouped).sum()),
        "fiducials_per_target": (
            {"min": int(counts.min() - 1), "max": int(counts.max() - 1)} if len(ids) else None
        ),
        "joint_range_deg": [
            {"joint": f"q{i + 1}", "min_deg": float(lo), "max_deg": float(hi)}
            for i, (lo, hi) in enumerate(zip(q.min(axis=0), q.max(axis=0), strict=True))
        ],
    }
    if poses.smr_mm is not None and len(poses) >= 2:
        out["rigid_body"] = metrics.rigid_summary(poses.smr_mm)
    if "register_rms_mm" in poses.meta:
        out["register_rms_median_mm"] = float(np.median(poses.meta["register_rms_mm"]))
    return out


def kv_table(title: str, rows: Iterable[tuple[str, str]]) -> Table:
    """A two-column table of (label, value) rows, labels bold."""
    t = Table(title=title, show_header=False, title_justify="left")
    t.add_column(style="bold")
    t.add_column()
    for k, v in rows:
        t.add_row(k, v)
    return t


def render_data_summary(s: dict) -> Group:
    fpt = s["fiducials_per_target"]
    rows = [("source", s["source"]), ("format", s["format"]), ("poses", str(s["poses"])),
            ("targets", str(s["targets"]))]
    if fpt:
        rows.append(("fiducials per target", f"{fpt['min']}" if fpt["min"] == fpt["max"]
                     else f"{fpt['min']}-{fpt['max']}"))
    if s["dense_poses"]:
        rows.append(("poses without target", str(s["dense_poses"])))
    if "register_rms_median_mm" in s:
        rows.append(("plate fit rms (median)", f"{s['register_rms_median_mm'] * 1000:.1f} µm"))
    parts: list = [kv_table("Data", rows)]
    jt = Table(title="Joint ranges", title_justify="left")
    for c in ("joint", "min_deg", "max_deg"):
        jt.add_column(c, justify="right")
    for r in s["joint_range_deg"]:
        jt.add_row(r["joint"], f"{r['min_deg']:.2f}", f"{r['max_deg']:.2f}")
    parts.append(jt)
    if "rigid_body" in s:
        parts.append(render_rigid_body(s["rigid_body"]))
    return Group(*parts)


def render_rigid_body(rb: RigidBodySummary) -> Table:
    """metrics.rigid_summary: inter-SMR distances (mean, std, std/mean) and the psi angles of Eq. 8."""
    psi = _deg(rb["psi_median_deg"])
    caption = f"median psi {psi}, {rb['n_psi_outliers']} with psi > {PSI_OUTLIER_DEG:g}°"
    t = Table(title="Rigid body (SMR distances)", caption=caption, title_justify="left",
              caption_justify="left")
    for c in ("pair", "mean_mm", "std_um", "std/mean %"):
        t.add_column(c, justify="right")
    for name, m, sd, r in zip(PAIR_NAMES, rb["distance_mean_mm"], rb["distance_std_mm"], rb["std_over_mean"],
                              strict=True):
        t.add_row(name, f"{m:.3f}", f"{sd * 1000:.1f}", f"{r * 100:.3f}")
    return t


# ---- the calibration comparison (localcal eval) -------------------------------------------------
ERRORS_CAPTION = ("eta_deg: orientation error, the angle between where the calibration puts the end "
                  "effector and where the tracker measured it; p_mm: position error, the distance between "
                  "the two (Eq. 4)")
CORRECTORS_CAPTION = ("fallback: poses where the corrector used the global calibration; worse: poses where "
                      "eta or p is above global's; bound95: share of poses within the corrector's predicted "
                      "95 % bound; pred p_mm: its median predicted position error")


NO_REPEAT_COLUMNS = ("eta_deg no-rep", "p_mm no-rep")


def render_comparison(s: Evaluation | CampaignComparison) -> Group:
    """Global vs local target errors (medians), local-worse count, flags, beta, kappa and rigid body.

    s is evaluation.Comparison.to_dict() (mode 'campaign') or evaluation.Holdout.to_dict() (mode 'holdout')
    with the command's header fields.
    """
    n = s["n_targets"] if s["mode"] == "campaign" else s["n_test"]
    what = "targets" if s["mode"] == "campaign" else "held-out poses"
    nr = s.get("no_repeat")  # the same medians over the test poses without a repeat in training
    title = f"Target errors, {s['robot']}, {n} {what}"
    if nr is not None:
        title += (f"; no-rep: the {nr['n_no_repeat']} of {n} without a training pose within "
                  f"{nr['repeat_deg']:g}°")
    t = Table(title=title, title_justify="left", caption=ERRORS_CAPTION, caption_justify="left")
    for c in ("calibration", "median eta_deg", "median p_mm", *(NO_REPEAT_COLUMNS if nr else ())):
        t.add_column(c, justify="right")
    nd = s.get("n_degenerate") or 0  # degenerate local calibrations fall back to the global one
    t.add_row(f"global (all {n})", _num(s["eta_global_median_deg"], 4), _num(s["p_global_median_mm"], 3),
              *_pair_cells(nr, "eta_global_median_deg", "p_global_median_mm"))
    local = f"local (all {n})" if not nd else f"local (all {n}, {nd} fall back to global)"
    t.add_row(local, _num(s["eta_local_median_deg"], 4), _num(s["p_local_median_mm"], 3),
              *_pair_cells(nr, "eta_local_median_deg", "p_local_median_mm"))
    if nd and n - nd:  # a subset figure, labelled as one: never the headline
        blank = ("", "") if nr else ()
        t.add_row(f"  subset: global, {n - nd} observable", _num(s["eta_global_median_same_deg"], 4),
                  _num(s["p_global_median_same_mm"], 3), *blank)
        t.add_row(f"  subset: local, {n - nd} observable", _num(s.get("eta_local_median_observable_deg"), 4),
                  _num(s.get("p_local_median_observable_mm"), 3), *blank)
    parts: list = [t]
    if cs := s.get("correctors"):
        parts.append(render_correctors(cs, what))
        if any(f.get("coverage_by_distance") for f in cs.values()):
            parts.append(render_coverage(cs, what))
    rows = [("local worse than global (eta or p)", f"{s['n_local_worse']} of {n}"),
            ("median joint spread Δθ", _deg(s.get("delta_theta_median_deg")))]
    if s["mode"] == "campaign":
        rows += [
            (f"flagged (sigma_k > {s['sigma_threshold_deg']:g}° or degenerate)", _ids(s["flagged_targets"])),
            ("beta std, all fiducial pairs", _deg(s["beta_all_pairs_std_deg"])),
            ("beta std, target-fiducial pairs", _deg(s["beta_target_pairs_std_deg"])),
            ("median kappa_X / kappa_Y", _pair(s["kappa_X_median_deg"], s["kappa_Y_median_deg"])),
            ("median Δx / Δy", f"{_mm(s['dx_median_mm'])} / {_mm(s['dy_median_mm'])} mm"),
        ]
    else:
        rows.append(("holdout seed / neighbours per local", f"{s['seed']} / {s['neighbours']}"))
        rows.append(("degenerate local calibrations", str(s["n_degenerate"])))
    parts.append(kv_table("Comparison", rows))
    if rb := s.get("rigid_body"):
        parts.append(render_rigid_body(rb))
    return Group(*parts)


def render_correctors(c: Mapping, what: str = "test poses") -> Table:
    """One row per corrector: figures over all test poses, fallbacks counted beside the median."""
    first = next(iter(c.values())) if c else {}
    n = first.get("n", 0)
    nr = "n_no_repeat" in first  # the same medians over the test poses without a repeat in training
    title = f"Correctors over all {n} {what} (medians of eta_deg, p_mm; p90: 90th percentile)"
    if nr:
        k = first["n_no_repeat"]
        title += f"; no-rep: the {k} of {n} with no training pose within {REPEAT_DEG:g}°"
    t = Table(title=title, title_justify="left", caption=CORRECTORS_CAPTION, caption_justify="left")
    for col in ("corrector", "eta_deg", "p_mm", *(NO_REPEAT_COLUMNS if nr else ()), "p90_mm", "fallback",
                "worse", "bound95", "pred p_mm"):
        t.add_column(col, justify="right")
    for name, f in c.items():
        label = f"{name} → {f['chosen']}" if "chosen" in f else name
        cov = f.get("bound95_coverage")
        norep = _pair_cells(f if nr else None, "eta_median_no_repeat_deg", "p_median_no_repeat_mm")
        t.add_row(label, _num(f["eta_median_deg"], 4), _num(f["p_median_mm"], 3), *norep,
                  _num(f["p_p90_mm"], 3),
                  str(f["n_fallback"]), f"{f['n_worse_than_global']} of {f['n']}",
                  "-" if cov is None else f"{100 * cov:.1f}%", _num(f.get("p_pred_median_mm"), 3))
    return t


def render_coverage(c: Mapping, what: str = "test poses") -> Table:
    """The 95 % bounds' coverage (p / eta) per band of distance to the nearest training pose, at the
    held-out poses (coverage_by_distance): a bound must hold far from the data too."""
    t = Table(title=f"95 % bound held (p / eta) at {what}, by Eq.-10 distance to the nearest training pose",
              title_justify="left")
    t.add_column("corrector")
    bands: list = next((f["coverage_by_distance"] for f in c.values() if f.get("coverage_by_distance")), [])
    for b in bands:
        hi = b.get("to_deg")
        head = (f"repeat (< {hi:g}°)" if b["from_deg"] == 0 else f"> {b['from_deg']:g}°" if hi is None
                else f"{b['from_deg']:g}-{hi:g}°")
        t.add_column(head, justify="right")
    for name, f in c.items():
        cb = f.get("coverage_by_distance")
        if name == registry.AUTO or not cb:
            continue
        t.add_row(name, *("-" if not b["n"] else
                          f"{100 * b['bound95_coverage']:.0f} / {100 * b['eta_bound95_coverage']:.0f}% "
                          f"of {b['n']}" for b in cb))
    return t


def _pair_cells(d: Mapping | None, eta_key: str, p_key: str) -> tuple[str, ...]:
    """(eta, p) cells of the no-repeat columns; none when d is None (no such columns)."""
    return () if d is None else (_num(d.get(eta_key), 4), _num(d.get(p_key), 3))


def render_table_data(d: dict) -> Table:
    rows = [("data", f"{d['source']} ({d['n_poses']} poses)"),
            ("median eta global / local", _pair(d["eta_global_median_deg"], d["eta_local_median_deg"])),
            ("median p global / local", f"{_mm(d['p_global_median_mm'])} / {_mm(d['p_local_median_mm'])} mm"),
            ("local worse than global", f"{d['n_local_worse']} of {d['n_poses']}")]
    return kv_table("Table on data", rows)


def _pair(a: float | None, b: float | None) -> str:
    return f"{_deg(a)} / {_deg(b)}"


def _num(v: float | None, digits: int) -> str:
    """A figure for a table cell; '-' where there is none (degenerate data gives None, never a number)."""
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _mm(v: float | None) -> str:
    return _num(v, 3)


def _deg(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.4f}°"


def _ids(ids: list) -> str:
    if not ids:
        return "none"
    shown = ", ".join(str(i) for i in ids[:12])
    return f"{len(ids)}: {shown}{' …' if len(ids) > 12 else ''}"


def render_table_summary(s: dict) -> Table:
    """A calibration table's global and per-entry stored quality."""
    g = s["global"]
    rows = [("robot", s["robot"]), ("solver", s["solver"]), ("entries", str(s["entries"])),
            ("global rot rms", _deg(g["rot_rms_deg"])), ("global pos rms", f"{_mm(g['pos_rms_mm'])} mm"),
            ("entry rot rms (median / max)", _pair(s["rot_rms_median_deg"], s["rot_rms_max_deg"])),
            ("entry pos rms (median / max)",
             f"{_mm(s['pos_rms_median_mm'])} / {_mm(s['pos_rms_max_mm'])} mm"),
            ("flagged entries", _ids(s["flagged"]))]
    if s.get("n_usable") is not None:
        rows.append(("usable entries", f"{s['n_usable']} of {s['entries']}"))
    if s.get("corrector"):
        auto = f" (auto: {s['auto_choice']})" if s.get("auto_choice") else ""
        rows.append(("default corrector", f"{s['corrector']}{auto}"))
    for name, f in (s.get("cross_validation") or {}).items():
        rows.append((f"cross-validated {name}: median p / eta",
                     f"{_mm(f.get('p_median_mm'))} mm / {_deg(f.get('eta_median_deg'))} over {f.get('n')}"))
    return kv_table("Calibration table", rows)


PREDICTION_COLUMNS = ("#", "p_pred_mm", "bound95_p_mm", "eta_pred_deg", "bound95_eta_deg", "fallback")


def render_corrections(rows: list[dict]) -> Group:
    """Corrected poses (and joints when IK ran): one row per pose."""
    t = Table(title="Corrected poses (robot base frame)", title_justify="left", box=box.SIMPLE)
    cols = ["x_mm", "y_mm", "z_mm", "rx_deg", "ry_deg", "rz_deg"]
    for c in ["#", *cols, "entry", "in_domain", "ik_ok"]:
        t.add_column(c, justify="right", no_wrap=True)
    for i, r in enumerate(rows):
        t.add_row(str(i), *(_mm(r[c]) for c in cols), str(r["entry"]), str(r["in_domain"]),
                  "-" if r.get("ik_ok") is None else str(r["ik_ok"]))
    parts: list = [t]
    if rows and "p_pred_mm" in rows[0]:  # a table with a corrector block (every table build writes)
        pt = Table(title="Predicted errors and 95 % bounds (fallback: the global calibration used)",
                   title_justify="left", box=box.SIMPLE)
        for c in PREDICTION_COLUMNS:
            pt.add_column(c, justify="right", no_wrap=True)
        for i, r in enumerate(rows):
            pt.add_row(str(i), _mm(r["p_pred_mm"]), _mm(r["bound95_p_mm"]), _num(r["eta_pred_deg"], 4),
                       _num(r.get("bound95_eta_deg"), 4), str(r["fallback"]))
        parts.append(pt)
    qcols = [c for c in rows[0] if c.startswith("q") and c.endswith("_deg")] if rows else []
    if qcols:
        jt = Table(title="Joints (deg)", title_justify="left", box=box.SIMPLE)
        for c in ["#", *qcols]:
            jt.add_column(c, justify="right", no_wrap=True)
        for i, r in enumerate(rows):
            jt.add_row(str(i), *("IK failed" if r[c] is None else f"{r[c]:.4f}" for c in qcols))
        parts.append(jt)
    return Group(*parts)


def print_renderable(obj: object, err: bool = False, console: Console | None = None) -> None:
    """Print to console, else stdout (or stderr); 120 columns when not a terminal, so piped tables keep
    their digits."""
    if console is None:
        stream = sys.stderr if err else sys.stdout
        console = Console(stderr=err, width=None if stream.isatty() else 120)
    console.print(obj)
