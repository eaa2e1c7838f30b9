"""`localcal report`: every number behind the paper's figures (Figs. 4-13) for one data set, and the
self-contained HTML page that shows them (PNG figures embedded as data URIs, so it opens offline).

One dict holds everything: `evaluation` is verbatim what `localcal eval --json` prints (the same
service, offline.evaluate), the other keys are the per-target / per-pose arrays the figures draw
(solved once by calib.calibrate.solve_campaign). The figures (collector.reporting.figures) and the --json
output both read this dict and nothing else. Degrees and mm.
"""

from __future__ import annotations

import base64
import html
import os
import tempfile
from pathlib import Path
from typing import TypedDict

import numpy as np

from calib import calibrate, evaluation, metrics, se3, triplet
from calib import table as calib_table
from calib.correctors import registry
from calib.dataset import PoseSet
from calib.errors import InputError
from calib.fileio import write_atomic
from calib.kinematics import RobotModel
from calib.rotations import quaternions
from collector.reporting import environment, figures
from collector.reporting.evaluation_docs import CampaignEvaluation, Evaluation
from collector.services import offline


class PaperValues(TypedDict):
    """The paper's quoted values (Franaszek & Cheok 2020, Sect. 5), shown beside ours."""

    distance_std_um: list[int]
    std_over_mean_pct: list[float]
    psi_median_deg: float
    psi_outliers_deg: list[float]
    beta_all_pairs_std_deg: float
    beta_target_pairs_std_deg: float
    eta_global_median_deg: float
    eta_local_median_deg: float
    p_global_median_mm: float
    p_local_median_mm: float
    sigma_threshold_deg: float
    delta_theta_deg: float
    n_targets: int
    n_poses: int


PAPER: PaperValues = {
    "distance_std_um": [14, 25, 17], "std_over_mean_pct": [0.03, 0.04, 0.02], "psi_median_deg": 0.0027,
    "psi_outliers_deg": [0.047, 0.12], "beta_all_pairs_std_deg": 0.326, "beta_target_pairs_std_deg": 0.044,
    "eta_global_median_deg": 0.329, "eta_local_median_deg": 0.029, "p_global_median_mm": 6.13,
    "p_local_median_mm": 0.22, "sigma_threshold_deg": 0.04, "delta_theta_deg": 16.0, "n_targets": 50,
    "n_poses": 850,
}


software_version = calib_table.software_version  # the one place it is read (also in tables, plans, sessions)


def _evaluate(poses: PoseSet, model: RobotModel, corrector: str | None, *, solver: str, holdout: int | None,
              seed: int, neighbours: int | None, sigma_threshold_deg: float) -> Evaluation:
    """offline.evaluate as `localcal eval` calls it."""
    if corrector is None:
        return offline.evaluate(poses, model, solver=solver, holdout=holdout, seed=seed,
                                neighbours=neighbours, sigma_threshold_deg=sigma_threshold_deg)
    return offline.evaluate(poses, model, solver=solver, holdout=holdout, seed=seed, neighbours=neighbours,
                            sigma_threshold_deg=sigma_threshold_deg, corrector=corrector)


def _solver(solver: str) -> calibrate.Solver:
    """--solver as calib's literal type; offline.evaluate has refused any other name already."""
    if solver == "shah+refine":
        return "shah+refine"
    if solver == "shah":
        return "shah"
    raise InputError(f"--solver: unknown solver '{solver}' (choose from {', '.join(calibrate.SOLVERS)})")


def report_data(
    poses: PoseSet, model: RobotModel, *, solver: str = "shah", holdout: int | None = None, seed: int = 0,
    neighbours: int | None = None, sigma_threshold_deg: float = 0.04, beta_targets: list[int] | None = None,
    session: str = "", corrector: str | None = None, operator: str | None = None,
    validation: list[Path] | None = None,
) -> dict:
    """Every number of the report: the eval summary (offline.evaluate) plus the arrays behind each figure,
    the header (who, what, when) and the summary box; validation: ISO 9283 sessions to summarise.
    neighbours, corrector: None for eval's defaults (--corrector all compares every corrector)."""
    ev = _evaluate(poses, model, corrector, solver=solver, holdout=holdout, seed=seed, neighbours=neighbours,
                   sigma_threshold_deg=sigma_threshold_deg)
    out: dict = {
        "session": session or poses.source, "robot": model.name, "solver": solver,
        "software": {"name": "localcal", "version": software_version()},
        "n_poses": len(poses), "mode": ev["mode"], "evaluation": ev, "paper": PAPER,
    }
    out["header"] = header(session or poses.source, model.name, solver, ev.get("corrector"), operator)
    if validation:
        from collector.services import validate

        out["validation"] = validate.session_report(list(validation), model.name)
    out["summary"] = summary_box(ev, out.get("validation"))
    if poses.smr_mm is not None:
        out["rigid_body"] = _rigid(poses.smr_mm)
    if ev["mode"] == "campaign":
        out.update(_campaign_arrays(poses, model, solver, beta_targets, ev))
        out["not_applicable"] = []
    else:
        out.update(_holdout_arrays(poses, model, ev["n_test"], seed, ev["neighbours"], solver))
        out["not_applicable"] = [
            "Figs. 4-5 (targets): dense data has no targets", "Fig. 8b, 12, 13 (beta_kj, sigma_k): no "
            "target-fiducial groups", "Figs. 10-11 (kappa, delta x/y): no per-target local calibrations"]
    if poses.smr_mm is None:
        out["not_applicable"].append("Figs. 6-7 (rigid body): 6-DOF data has no SMR triplets")
    env, na = _environment(session or poses.source, poses)
    out["not_applicable"] += na
    if env is not None:
        out["environment"] = env
    return out


def _environment(source: str, poses: PoseSet) -> tuple[dict | None, list[str]]:
    """The session's weather and drift (collector.reporting.environment), and what of them does not apply:
    a file has neither, an older recording no /env, a plan without drift checks no /drift."""
    if not environment.is_session(source):
        return None, (["Weather and drift: the data is a file, not a session folder (no weather nor "
                       "reference visits recorded with it)"] if Path(str(source)).is_file() else [])
    env = environment.of_session(source, series=True)
    env["drift"]["corrected_in_report"] = bool((poses.meta.get("drift") or {}).get("corrected"))
    na = [] if env["weather"]["recorded"] else [f"Weather: {env['weather']['note']}"]
    if not env["drift"].get("reference_visits"):
        na.append(f"Drift: {env['drift']['note']}")
    return env, na


def header(source: str, robot: str, solver: str, corrector: str | None, operator: str | None) -> dict:
    """Who measured what, when and with which devices and software: from the session's record where the
    data is a session folder (segments: times, robot and tracker URLs, the tracker's identity)."""
    from datetime import UTC, datetime

    h: dict = {"session": str(source), "robot_model": robot, "controller": None, "tracker": None,
               "measured_utc": None, "operator": operator, "localcal": software_version(), "solver": solver,
               "corrector": corrector or registry.DEFAULT,
               "generated_utc": datetime.now(UTC).isoformat(timespec="seconds")}
    if Path(str(source)).is_dir():
        try:
            from collector.campaign import session as sess

            meta = sess.Session.open(Path(str(source))).meta
        except Exception:  # noqa: BLE001 - the header is informative; the data was read already
            meta = {}
        segs = [g for g in meta.get("segments", []) if isinstance(g, dict)]
        times = [t for g in segs for t in (g.get("started_utc"), g.get("stopped_utc")) if t]
        if times:
            h["measured_utc"] = f"{min(times)} – {max(times)}"
        h["controller"] = ", ".join(sorted({_controller_text(g) for g in segs if g.get("robot_url")})) or None
        h["tracker"] = ", ".join(sorted({f"{g.get('tracker_identity') or 'identity not reported'} "
                                         f"({g.get('tracker_url')})" for g in segs})) or None
        h["operator"] = operator or meta.get("operator") or None
    return h


def _controller_text(seg: dict) -> str:
    """'UR10, software 5.11.1.0 (ur://10.0.0.2)': what the segment recorded of the robot controller."""
    model, version = seg.get("robot_controller_model"), seg.get("robot_controller_version")
    parts = [str(model) if model else "model not reported"]
    parts.append(f"software {version}" if version else "version not reported")
    return f"{', '.join(parts)} ({seg['robot_url']})"


def summary_box(ev: Evaluation, validation: dict | None) -> list[tuple[str, str]]:
    """The page's top box: global vs the best corrector (median p at held-out poses), how often the
    predicted 95 % bound held there, and the validation's AP/RP when given."""
    rows = [("global calibration, median p / η", f"{_fmt(ev['p_global_median_mm'])} mm / "
                                                  f"{_fmt(ev['eta_global_median_deg'])}°")]
    held, where = figures.corrector_holdout(ev) if ev.get("correctors") else ({}, "")
    others = {n: c for n, c in held.items()
              if n not in (registry.GLOBAL, registry.AUTO) and c.get("p_median_mm") is not None}
    if others:
        best = min(others, key=lambda n: others[n]["p_median_mm"] or np.inf)  # None filtered out above
        c = others[best]
        rows.append((f"best corrector ({best}), median p / η",
                     f"{_fmt(c['p_median_mm'])} mm / {_fmt(c.get('eta_median_deg'))}° ({where})"))
        cover = _fmt(100 * (c.get("bound95_coverage") or 0), 1)
        cover_eta = _fmt(100 * (c.get("eta_bound95_coverage") or 0), 1)
        rows.append(("predicted 95 % bound held at (p / η)",
                     f"{cover} / {cover_eta} % of {c.get('n')} held-out poses"))
        rows.append(("worse than global (η or p)", f"{c.get('n_worse_than_global')} of {c.get('n')}"))
    else:
        rows.append(("local calibrations, median p / η", f"{_fmt(ev['p_local_median_mm'])} mm / "
                                                          f"{_fmt(ev['eta_local_median_deg'])}°"))
    for b in (validation or {}).get("blocks", []):
        s = b["summary"]
        rows.append((f"ISO 9283 {b['label']}: AP_P median / RP_l max",
                     f"{_fmt(s['AP_P_median_mm'])} mm / {_fmt(s['RP_l_max_mm'])} mm ({b['cycles']} cycles)"))
    return rows


GLOSSARY = (
    ("η", "orientation error of a pose: the angle between where the calibration puts the end effector and "
          "where the tracker measured it (Eq. 4)"),
    ("p", "position error of a pose, the same comparison in mm (Eq. 4)"),
    ("β", "relative-angle misalignment of a pair of poses: angle between two measured orientations minus "
          "the angle between the same two flange orientations (Eq. 5)"),
    ("σ_k", "spread (std) of β over target k's fiducial pairs; flagged above the threshold (Fig. 13)"),
    ("κ_X, κ_Y", "rotation angle between a local and the global X (hand) or Y (eye) (Eq. 9)"),
    ("Δx, Δy", "distance between the translations of a local and the global X or Y (Eq. 10)"),
    ("ψ", "angle of one SMR triplet's orientation about the Karcher mean of all (rigid-body check, Eq. 8)"),
    ("Δϑ", "mean over a target's fiducials of the summed absolute joint differences to the target "
           "(second Eq. 10): large means another arm configuration"),
    ("AP, RP", "ISO 9283 pose accuracy (mean attained − commanded) and repeatability (l̄ + 3 S_l)"),
)


def _rigid(smr_mm: np.ndarray) -> dict:
    rb = triplet.rigid_body(smr_mm)
    psi = np.degrees(rb.psi_rad)
    return {
        "pair_names": list(triplet.PAIR_NAMES), "distances_mm": rb.distances_mm.T.tolist(),
        "distance_mean_mm": rb.mean_mm.tolist(), "distance_std_mm": rb.std_mm.tolist(),
        "std_over_mean": rb.ratio.tolist(), "psi_deg": psi.tolist(),
        "psi_median_deg": float(np.degrees(rb.psi_median_rad)),
        "psi_threshold_deg": triplet.PSI_OUTLIER_DEG,
        "psi_outliers": [{"pose": int(i), "psi_deg": float(psi[i])} for i in rb.outliers],
    }


def _campaign_arrays(poses: PoseSet, model: RobotModel, solver: str, beta_targets: list[int] | None,
                     ev: CampaignEvaluation) -> dict:
    """Per-target arrays of Figs. 4-5 and 8-13 from one solve."""
    sol = calibrate.solve_campaign(poses, model, poses.meta.get("plate"), solver=_solver(solver))
    c = evaluation.comparison_of(sol, sigma_threshold_deg=ev["sigma_threshold_deg"])
    loc = sol.local
    ti = loc.target_index
    b_all = metrics.beta_all_pairs_q(sol.q_R[sol.fiducials], sol.q_S[sol.fiducials])
    b_t = metrics.beta_groups(sol.q_R, sol.q_S, ti, loc.members, loc.weights)
    S_t = poses.S[ti]
    ids = loc.target_ids.tolist()
    sig = np.degrees(c.sigma_rad)
    if beta_targets is None:  # the paper shows a typical target and the worst one (3 and 48)
        order = np.argsort(np.where(np.isnan(sig), -np.inf, sig))
        beta_targets = sorted({ids[order[len(order) // 2]], ids[order[-1]]})
    missing = [t for t in beta_targets if t not in ids]
    if missing:
        raise InputError(f"--beta-targets: no target {missing[0]} in the data (targets {ids[0]}..{ids[-1]})")
    deg = np.degrees
    return {
        "targets": {
            "target": ids,
            "position_mm": S_t[:, :3, 3].tolist(),
            "z_axis": S_t[:, :3, 2].tolist(),
            "rotvec_deg": deg(se3.to_rotvec(S_t)).tolist(),
            "kappa_X_deg": deg(c.kappa_X_rad).tolist(), "kappa_Y_deg": deg(c.kappa_Y_rad).tolist(),
            "dx_mm": c.dx_mm.tolist(), "dy_mm": c.dy_mm.tolist(),
        },
        "beta": {
            "all_pairs_deg": deg(b_all).tolist(),
            "target_pairs_deg": deg(b_t[loc.weights > 0]).tolist(),
            "all_pairs_std_deg": ev["beta_all_pairs_std_deg"],
            "target_pairs_std_deg": ev["beta_target_pairs_std_deg"],
            "per_target": {str(t): deg(b_t[ids.index(t)][loc.weights[ids.index(t)] > 0]).tolist()
                           for t in beta_targets},
        },
    }


def _holdout_arrays(poses: PoseSet, model: RobotModel, H: int, seed: int, N: int, solver: str) -> dict:
    """Per test pose arrays of the hold-out (the same split as offline.evaluate) and beta of all pairs."""
    h = evaluation.holdout_evaluation(poses, model, H, seed=seed, N=N, solver=_solver(solver))
    R = model.fk(poses.q_rad)
    b_all = metrics.beta_all_pairs_q(quaternions(R), quaternions(poses.S))
    deg = np.degrees
    return {
        "holdout": {
            "pose": h.test_index.tolist(), "eta_global_deg": deg(h.eta_global_rad).tolist(),
            "p_global_mm": h.p_global_mm.tolist(), "eta_local_deg": deg(h.eta_local_rad).tolist(),
            "p_local_mm": h.p_local_mm.tolist(), "delta_theta_deg": deg(h.delta_theta_rad).tolist(),
            "degenerate": h.degenerate.tolist(),
        },
        "beta": {"all_pairs_deg": deg(b_all).tolist(),
                 "all_pairs_std_deg": float(deg(np.std(b_all, ddof=1))) if len(b_all) > 1 else None},
    }


# ---- the page -----------------------------------------------------------------------------------
CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:0;color:#222;background:#fafafa}
main{max-width:1240px;margin:0 auto;padding:16px 20px}
h1{font-size:22px;margin:8px 0} h2{font-size:17px;margin:0 0 6px 0}
.meta{font-size:13px;color:#555;margin-bottom:12px} .meta code{background:#eee;padding:0 3px}
section{display:flex;gap:18px;align-items:flex-start;background:#fff;border:1px solid #ddd;
 border-radius:6px;padding:12px;margin:12px 0}
section img{width:820px;max-width:100%;height:auto;flex:0 0 auto}
.nums{flex:1 1 300px;font-size:13px;min-width:280px}
table{border-collapse:collapse;width:100%} td,th{border-bottom:1px solid #eee;padding:3px 5px;text-align:left}
th{background:#f3f3f3} .note{color:#666;font-size:12px;margin-top:6px} .na{color:#777;font-size:13px}
@page{size:A4;margin:12mm}
@media print{body{background:#fff} main{max-width:none;padding:0} section{display:block;break-inside:avoid}
 section img{width:100%} .nums{min-width:0}}
"""


def _fmt(v: object, digits: int = 3) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.{digits}g}" if abs(v) < 1e-3 and v != 0 else f"{v:.{digits}f}"
    if isinstance(v, list):
        return ", ".join(_fmt(x, digits) for x in v) if v else "none"
    return html.escape(str(v))


Row = tuple[str, object, object]  # quantity, this data's value, the paper's (None: not in the paper)
Section = tuple[str, str, list[Row], str]  # file stem, title, number rows, note


def _nums_table(rows: list[Row]) -> str:
    body = "".join(f"<tr><td>{html.escape(k)}</td><td>{_fmt(ours)}</td><td>{_fmt(paper)}</td></tr>"
                   for k, ours, paper in rows)
    return f"<table><tr><th>quantity</th><th>this data</th><th>paper</th></tr>{body}</table>"


def sections(data: dict) -> list[Section]:
    """(file stem, title, number rows, note) per figure that applies to this data."""
    ev, P = data["evaluation"], PAPER
    out: list[Section] = []
    rows: list[Row]
    if "targets" in data:
        out.append(("fig04_05_targets", "Target positions and orientations (Figs. 4-5)",
                    [("targets", ev["n_targets"], P["n_targets"]), ("poses", data["n_poses"], P["n_poses"])],
                    "Sensor frame; arrows are the end-effector z axes, right: the same axes on the unit "
                    "sphere."))
    if "rigid_body" in data:
        rb = data["rigid_body"]
        rows = [(f"std {n} (µm)", s * 1000, p) for n, s, p in
                zip(rb["pair_names"], rb["distance_std_mm"], P["distance_std_um"], strict=True)]
        rows += [(f"std/mean {n} (%)", r * 100, p) for n, r, p in
                 zip(rb["pair_names"], rb["std_over_mean"], P["std_over_mean_pct"], strict=True)]
        out.append(("fig06_distances", "Rigid body: SMR distances (Fig. 6)", rows, ""))
        outl = [f"pose {o['pose']} ({o['psi_deg']:.3f}°)" for o in rb["psi_outliers"][:12]]
        more = len(rb["psi_outliers"]) - len(outl)
        out.append(("fig07_psi", "Rigid body: ψ_j about the Karcher mean (Fig. 7)",
                    [("median ψ (°)", rb["psi_median_deg"], P["psi_median_deg"]),
                     (f"outliers > {rb['psi_threshold_deg']}° (count)", len(rb["psi_outliers"]), 2)],
                    "Outliers (left out of the histogram): " + (", ".join(outl) or "none")
                    + (f" and {more} more" if more > 0 else "")))
    b = data["beta"]
    rows = [("std β all pairs (°)", b["all_pairs_std_deg"], P["beta_all_pairs_std_deg"]),
            ("pairs", len(b["all_pairs_deg"]), None)]
    if "target_pairs_deg" in b:
        rows.append(("std β target pairs (°)", b["target_pairs_std_deg"], P["beta_target_pairs_std_deg"]))
    out.append(("fig08_beta", "β by both strategies (Fig. 8, Eq. 5)", rows, ""))
    if ev["mode"] == "campaign":
        out.append(("fig09_errors", "Target errors, global vs local (Fig. 9)", [
            ("median η global (°)", ev["eta_global_median_deg"], P["eta_global_median_deg"]),
            ("median η local (°)", ev["eta_local_median_deg"], P["eta_local_median_deg"]),
            ("median p global (mm)", ev["p_global_median_mm"], P["p_global_median_mm"]),
            ("median p local (mm)", ev["p_local_median_mm"], P["p_local_median_mm"]),
            ("local worse than global", ev["local_worse_targets"], [48]),
            ("degenerate local fits", ev["degenerate_targets"], None)],
            "Filled red markers: local worse than global. Degenerate local fits are left out of the "
            "medians."))
        t = data["targets"]
        kx, dx = int(np.argmax(t["kappa_X_deg"])), int(np.argmax(t["dx_mm"]))
        out.append(("fig10_11_deviations", "Local vs global X and Y (Figs. 10-11, Eqs. 9-10)", [
            ("median κ_X (°)", ev["kappa_X_median_deg"], None),
            ("median κ_Y (°)", ev["kappa_Y_median_deg"], None),
            ("median Δx (mm)", ev["dx_median_mm"], None), ("median Δy (mm)", ev["dy_median_mm"], None),
            ("largest κ_X (°), target", f"{max(t['kappa_X_deg']):.3f}, #{t['target'][kx]}", "#48"),
            ("largest Δx (mm), target", f"{max(t['dx_mm']):.3f}, #{t['target'][dx]}", "#48")],
            "The paper: κ_X and Δx hardly change between targets except #48; κ_Y and Δy vary more."))
        out.append(("fig12_beta_targets", "β_kj of chosen targets (Fig. 12)",
                    [(f"σ target {k} (°)", _sigma_of(ev, int(k)), None) for k in b["per_target"]],
                    "Default: the target of median σ and the one of largest σ (the paper shows #3 and #48)."))
        out.append(("fig13_sigma", "σ_k per target (Fig. 13)", [
            ("threshold (°)", ev["sigma_threshold_deg"], P["sigma_threshold_deg"]),
            ("flagged targets", ev["flagged_targets"], "7 targets")], ""))
        out.append(("fig_delta_theta", "Δϑ_k and the errors (Sect. 4.3, target 48)", [
            ("median Δϑ (°)", ev["delta_theta_median_deg"], P["delta_theta_deg"])],
            "Δϑ_k = mean over fiducials of Σ_n |ϑ_k(n) − ϑ_kj(n)|. Fiducials in the target's configuration "
            "give the pattern's Δϑ (16° for the paper's); much larger means another arm configuration."))
    else:
        out.append(("fig09_errors", "Hold-out errors per test pose, global vs local (cf. Fig. 9)", [
            ("test poses", ev["n_test"], None), ("neighbours N", ev["neighbours"], 16),
            ("median η global (°)", ev["eta_global_median_deg"], P["eta_global_median_deg"]),
            ("median η local (°)", ev["eta_local_median_deg"], P["eta_local_median_deg"]),
            ("median p global (mm)", ev["p_global_median_mm"], P["p_global_median_mm"]),
            ("median p local (mm)", ev["p_local_median_mm"], P["p_local_median_mm"]),
            ("local worse than global (η or p)", ev["n_local_worse"], None),
            ("degenerate local fits", ev["n_degenerate"], None)],
            "Each test pose's local calibration comes from its N nearest other poses in joint space. "
            "Worse than global: η or p larger, over every test pose (a degenerate fit counts as the global "
            "calibration it falls back to); the correctors' section counts the same way. " + MARKED_NOTE))
        out.append(("fig_delta_theta", "Δϑ of the neighbours and the errors", [
            ("median Δϑ (°)", ev["delta_theta_median_deg"], P["delta_theta_deg"]),
            ("degenerate or unphysical local fits", _n_marked(data), None)], MARKED_NOTE))
    out += _environment_sections(data.get("environment"))
    if ev.get("correctors"):
        held, where = figures.corrector_holdout(ev)
        rows = [(f"{n}: median p / p90 (mm)", f"{_fmt(c.get('p_median_mm'))} / {_fmt(c.get('p_p90_mm'))}",
                 None) for n, c in held.items()]
        rows += [(f"{n}: worse than global / bound95 coverage",
                  f"{c.get('n_worse_than_global')} / {_fmt(c.get('bound95_coverage'))}", None)
                 for n, c in held.items()]
        rows += [(k, v, None) for k, v in figures.coverage_rows(held)]
        auto = (ev.get("cross_validation") or {}).get("auto_choice")
        out.append(("fig_correctors", "Correctors: hold-out errors, predicted vs achieved", rows,
                    f"Left: {where}. Right: each corrector's predicted error against the achieved one at the "
                    "evaluation's poses." + (f" Cross-validation picks: {auto}." if auto else "")))
    return out


def _environment_sections(env: dict | None) -> list[Section]:
    """The weather and drift sections of a session (figures.weather, figures.drift)."""
    if not env:
        return []
    out: list[Section] = []
    w, dr = env["weather"], env["drift"]
    if w.get("recorded"):
        out.append(("fig_weather", "Weather over the campaign", [(k, v, None) for k, v in
                                                                 environment.weather_rows(w)],
                    "The air as the tracker reported it at each visit (a weather station with the "
                    "measurement, else its status temperature). " + environment.RULE_TEXT + "."))
    if dr.get("reference_visits"):
        rows: list[Row] = [(k, v, None) for k, v in environment.drift_rows(dr)]
        rows.append(("this report's data", "drift removed (--drift-correct)" if dr.get("corrected_in_report")
                     else "as measured (no --drift-correct)", None))
        out.append(("fig_drift", "Drift checks against run time", rows,
                    "Each reference visit measures the reference pose again; its deviation from the first "
                    "is the drift of the tracker frame (and of the arm's repeatability). Red: out of "
                    "tolerance, labelled with the operator's action (record: go on, pause: asked, stop: "
                    "stopped). Right: the mean offset per tracker axis with the least-squares line, whose "
                    "slope is the drift rate in mm per hour of recorded time. `build --drift-correct` "
                    "removes the drift linear in time between reference visits."))
    return out


MARKED_NOTE = (f"Crosses: degenerate local fits (the neighbourhood's rotations nearly share one axis; the "
               f"correction uses the global calibration there) and unphysical ones (p above "
               f"{figures.UNPHYSICAL_FACTOR:g} × the global median: ill-determined, never a robot error).")


def _n_marked(data: dict) -> int:
    h = data["holdout"]
    bad = np.asarray(h["degenerate"], dtype=bool)
    return int((bad | figures.unphysical(h["p_local_mm"], h["p_global_mm"])).sum())


def _sigma_of(ev: dict, k: int) -> float | None:
    return next((t["sigma_deg"] for t in ev["targets"] if t["target"] == k), None)


def render(data: dict) -> dict[str, bytes]:
    """The PNG of every section that applies: {file stem: PNG bytes}."""
    return {stem: figures.FIGURES[stem](data) for stem, *_ in sections(data)}


def page(data: dict, pngs: dict[str, bytes]) -> str:
    """The self-contained HTML page (figures as data URIs)."""
    ev = data["evaluation"]
    parts = []
    for stem, title, rows, note in sections(data):
        uri = "data:image/png;base64," + base64.b64encode(pngs[stem]).decode("ascii")
        parts.append(f'<section id="{stem}"><img src="{uri}" alt="{html.escape(title)}">'
                     f'<div class="nums"><h2>{html.escape(title)}</h2>{_nums_table(rows)}'
                     + (f'<div class="note">{html.escape(note)}</div>' if note else "") + "</div></section>")
    na = "".join(f"<li>{html.escape(s)}</li>" for s in data["not_applicable"])
    warn = "".join(f"<li>{html.escape(w)}</li>" for w in ev.get("warnings", []))
    mode = ("target campaign" if data["mode"] == "campaign"
            else f"dense data, hold-out of {ev['n_test']} poses (seed {ev['seed']}, N = {ev['neighbours']})")
    meta = (f"session <code>{html.escape(str(data['session']))}</code> · {data['n_poses']} poses · {mode}"
            f" · robot model <code>{html.escape(data['robot'])}</code> · solver <code>"
            f"{html.escape(data['solver'])}</code> · localcal {html.escape(data['software']['version'])}")
    head = _header_html(data.get("header"), data.get("summary"))
    return (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        "<meta name='viewport' content='width=device-width, initial-scale=1'>"
        f"<title>localcal report: {html.escape(Path(str(data['session'])).name)}</title>"
        f"<style>{CSS}</style></head><body><main>"
        "<h1>Local hand-eye calibrations: report</h1>"
        f"<div class='meta'>{meta}<br>Paper values: Franaszek &amp; Cheok (2020), KUKA LWR 4+, "
        "50 targets × 17 poses, Leica tracker.</div>" + head
        + (f"<div class='na'>Warnings:<ul>{warn}</ul></div>" if warn else "")
        + "".join(parts)
        + (f"<div class='na'>Figures that do not apply to this data:<ul>{na}</ul></div>" if na else "")
        + _glossary_html() + "</main></body></html>\n"
    )


HEADER_ROWS = (("measured (UTC)", "measured_utc"), ("session", "session"), ("robot model", "robot_model"),
               ("robot controller (model, software, connection)", "controller"),
               ("tracker (identity, connection)", "tracker"), ("operator", "operator"),
               ("localcal", "localcal"), ("solver", "solver"), ("corrector", "corrector"),
               ("report generated (UTC)", "generated_utc"))


def _header_html(h: dict | None, box: list | None) -> str:
    """The header (a field the data does not hold says so) beside the summary box."""
    if not h:
        return ""
    rows = "".join(f"<tr><td>{k}</td><td>{html.escape(str(h.get(key) or 'not recorded in the data'))}"
                   "</td></tr>" for k, key in HEADER_ROWS)
    summ = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>" for k, v in box or [])
    return (f"<section id='header'><div class='nums'><h2>Measurement</h2><table>{rows}</table></div>"
            f"<div class='nums'><h2>Summary</h2><table>{summ}</table></div></section>")


def _glossary_html() -> str:
    rows = "".join(f"<tr><td><b>{html.escape(k)}</b></td><td>{html.escape(v)}</td></tr>" for k, v in GLOSSARY)
    return f"<section id='glossary'><div class='nums'><h2>Symbols</h2><table>{rows}</table></div></section>"


def write_report(data: dict, out_dir: Path) -> list[Path]:
    """report.html and one PNG per figure in out_dir (created); every file written atomically."""
    out_dir.mkdir(parents=True, exist_ok=True)
    pngs = render(data)
    written = []
    for stem, png in pngs.items():
        written.append(_write_bytes(out_dir / f"{stem}.png", png))
    written.append(out_dir / "report.html")
    write_atomic(written[-1], page(data, pngs))
    return written


def _write_bytes(path: Path, blob: bytes) -> Path:
    """A binary file written to a temporary file beside it, then renamed (never half-written)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


# ---- the ISO 9283 validation page (collector.services.validate) ---------------------------------
VALIDATION_ROWS = (
    ("poses", "n_poses", ""), ("AP_P mean (mm)", "AP_P_mean_mm", ""),
    ("AP_P median (mm)", "AP_P_median_mm", ""),
    ("AP_P 95th percentile (mm)", "AP_P_p95_mm", ""), ("AP_P max (mm)", "AP_P_max_mm", ""),
    ("AP_x std over poses (mm)", "AP_x_std_mm", ""), ("AP_y std over poses (mm)", "AP_y_std_mm", ""),
    ("AP_z std over poses (mm)", "AP_z_std_mm", ""),
    ("|AP_a|, |AP_b|, |AP_c| max (°)", "AP_abc_max_deg", ""),
    ("RP_l max (mm)", "RP_l_max_mm", ""),
)
PER_POSE_COLS = ("cycles", "AP_P_mm", "AP_x_mm", "AP_y_mm", "AP_z_mm", "AP_a_deg", "AP_b_deg", "AP_c_deg",
                 "RP_l_mm", "RP_a_deg", "RP_b_deg", "RP_c_deg")


def _reg_text(r: dict) -> str:
    y = r["Y_sensor_to_base"]
    rms = r.get("pos_rms_mm")
    fit = f", rms {rms:.3f} mm" if rms is not None and np.isfinite(rms) else ""
    return (f"{html.escape(r['method'])}, {r['n_poses']} poses{fit}; Y (sensor → base): "
            f"t = ({y['x_mm']:.2f}, {y['y_mm']:.2f}, {y['z_mm']:.2f}) mm, rotation vector "
            f"({y['rx_deg']:.4f}, {y['ry_deg']:.4f}, {y['rz_deg']:.4f})°")


def validation_page(d: dict, png_bytes: bytes) -> str:
    """The ISO 9283 page: header, summary side by side, per-pose table (up to 30 poses), registration,
    formulas and notes; the figure embedded."""
    blocks = d["blocks"]
    head = "".join(f"<th>{html.escape(b['label'])}</th>" for b in blocks)
    body = "".join(f"<tr><td>{html.escape(k)}</td>" + "".join(f"<td>{_fmt(b['summary'].get(key))}</td>"
                                                            for b in blocks) + "</tr>"
                   for k, key, _ in VALIDATION_ROWS)
    if any(b.get("prediction") for b in blocks):
        for k, key in (("predicted AP_P, median (mm)", "p_pred_median_mm"),
                       ("95 % bound of AP_P, median (mm)", "bound95_p_median_mm")):
            body += f"<tr><td>{k}</td>" + "".join(f"<td>{_fmt((b.get('prediction') or {}).get(key))}</td>"
                                                   for b in blocks) + "</tr>"
    summary = f"<table><tr><th>over all poses</th>{head}</tr>{body}</table>"
    what = "".join(f"<li><b>{html.escape(b['label'])}</b>: {html.escape(b['what'])}. Registration: "
                   f"{_reg_text(b['registration'])}</li>" for b in blocks)
    per_pose = ""
    if len(blocks[0]["poses"]) <= 30:
        cols = "".join(f"<th>{c}</th>" for c in PER_POSE_COLS)
        rows = "".join(f"<tr><td>{html.escape(b['label'])}</td><td>{html.escape(str(p['pose']))}</td>"
                       + "".join(f"<td>{_fmt(p.get(c))}</td>" for c in PER_POSE_COLS) + "</tr>"
                       for b in blocks for p in b["poses"])
        per_pose = ("<section><div class='nums'><h2>Per pose</h2><table><tr><th></th><th>pose</th>"
                    f"{cols}</tr>{rows}</table></div></section>")
    else:
        n = len(blocks[0]["poses"])
        per_pose = f"<div class='na'>{n} poses: the per-pose figures are in the JSON.</div>"
    formulas = "".join(f"<li><code>{html.escape(k)}</code> = {html.escape(v)}</li>"
                       for k, v in d["formulas"].items())
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in d["notes"])
    uri = "data:image/png;base64," + base64.b64encode(png_bytes).decode("ascii")
    meta = (f"data <code>{html.escape(str(d['source']))}</code> · {d['n_poses']} poses × "
            f"{d['cycles']} cycle(s)"
            f" · robot model <code>{html.escape(d['robot'])}</code> · frame: {html.escape(d['frame'])}"
            f" · localcal {html.escape(d['software']['version'])}")
    return (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        "<meta name='viewport' content='width=device-width, initial-scale=1'>"
        f"<title>localcal validation: {html.escape(Path(str(d['source'])).name)}</title>"
        f"<style>{CSS}</style></head><body><main><h1>ISO 9283 pose accuracy and repeatability</h1>"
        f"<div class='meta'>{meta}</div>"
        + (f"<div class='na'>Notes:<ul>{notes}</ul></div>" if notes else "")
        + f"<section id='validation'><img src='{uri}' alt='ISO 9283 accuracy'><div class='nums'>"
        f"<h2>Accuracy (ISO 9283 Sect. 7.2)</h2>{summary}<div class='note'><ul>{what}</ul></div></div>"
        "</section>"
        + per_pose
        + f"<section><div class='nums'><h2>Formulas</h2><ul>{formulas}</ul></div></section>"
        + "</main></body></html>\n"
    )


def write_validation(d: dict, out_dir: Path) -> list[Path]:
    """validation.html, validation.png and validation.json in out_dir (created), each written atomically."""
    out_dir.mkdir(parents=True, exist_ok=True)
    blob = figures.validation(d)
    written = [_write_bytes(out_dir / "validation.png", blob)]
    write_atomic(out_dir / "validation.json", offline.to_json(d) + "\n")
    write_atomic(out_dir / "validation.html", validation_page(d, blob))
    return written + [out_dir / "validation.json", out_dir / "validation.html"]
