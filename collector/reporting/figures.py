"""The report's figures, the counterparts of the paper's Figs. 4-14: each a function of the report dict
(collector.reporting.report_html.report_data, or a simulation / study result) returning PNG bytes.

matplotlib's object API on the Agg canvas: no pyplot, no global figure state, no display needed.
Degrees and mm, as in the dict.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from typing import Any

import matplotlib

matplotlib.use("Agg")  # before anything touches a backend; harmless when already set
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.ticker import NullFormatter  # noqa: E402
from numpy.typing import ArrayLike  # noqa: E402

from calib.correctors import registry  # noqa: E402
from calib.summaries import CorrectorSummary  # noqa: E402
from collector.reporting.evaluation_docs import Evaluation  # noqa: E402

DPI = 100
WIDTH_IN = 8.2  # 820 px: beside a 400 px column of numbers on a 1280 px screen
GLOBAL, LOCAL, WORSE = "#888888", "#1f5fa8", "#d62728"


def _fig(h_in: float, ncols: int = 1, nrows: int = 1, **kw: Any) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(WIDTH_IN, h_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, axes.ravel()


def png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


def _hist(ax: Axes, values: ArrayLike, title: str, xlabel: str, bins: int = 40, color: str = LOCAL) -> None:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    ax.hist(v, bins=bins if len(v) > 1 else 1, color=color, alpha=0.85)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("count")


# ---- Figs. 4-5 ----------------------------------------------------------------------------------
def targets(d: dict) -> bytes:
    """Fig. 4: target positions with their z axes; Fig. 5: the axes on the unit sphere."""
    t = d["targets"]
    p, z = np.asarray(t["position_mm"]), np.asarray(t["z_axis"])
    fig = Figure(figsize=(WIDTH_IN, 4.0), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    a = fig.add_subplot(1, 2, 1, projection="3d")
    a.scatter(*p.T, color=LOCAL, s=12)
    scale = 0.12 * float(np.ptp(p, axis=0).max() or 100.0)
    a.quiver(*p.T, *(z * scale).T, color=WORSE, linewidth=0.8)
    for i in range(len(p)):
        a.text(*p[i], str(t["target"][i]), fontsize=6)
    a.set_xlabel("x (mm)")
    a.set_ylabel("y (mm)")
    a.set_zlabel("z (mm)")
    a.set_title("target positions, z axes (sensor frame)", fontsize=10)
    b = fig.add_subplot(1, 2, 2, projection="3d")
    u, v = np.mgrid[0 : 2 * np.pi : 30j, 0 : np.pi : 15j]  # type: ignore[misc]  # numpy's stubs refuse mgrid's complex (count) steps
    b.plot_wireframe(np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v), color="#dddddd", linewidth=0.5)
    b.scatter(*z.T, color=LOCAL, s=14)
    b.set_box_aspect((1, 1, 1))
    b.set_title("target z axes on the unit sphere", fontsize=10)
    return png(fig)


# ---- Figs. 6-7 ----------------------------------------------------------------------------------
def distances(d: dict) -> bytes:
    return png(distances_figure(d))


def distances_figure(d: dict) -> Figure:
    """Fig. 6: each inter-SMR distance about its mean, in µm (an axis in mm would need an offset such as
    '+1.226e2', which matplotlib draws over the axis label)."""
    rb = d["rigid_body"]
    fig, ax = _fig(2.8, ncols=3)
    for i, (name, dist) in enumerate(zip(rb["pair_names"], rb["distances_mm"], strict=True)):
        mean = rb["distance_mean_mm"][i]
        dev = (np.asarray(dist, dtype=float) - mean) * 1000.0
        _hist(ax[i], dev, f"SMR {name}: mean {mean:.3f} mm\nstd {rb['distance_std_mm'][i] * 1000:.1f} µm, "
              f"std/mean {rb['std_over_mean'][i] * 100:.3f}%", "distance − mean (µm)", bins=30)
        ax[i].ticklabel_format(axis="x", useOffset=False, style="plain")
    return fig


def psi(d: dict) -> bytes:
    rb = d["rigid_body"]
    v = np.asarray(rb["psi_deg"])
    keep = v <= rb["psi_threshold_deg"]
    fig, ax = _fig(3.0)
    _hist(ax[0], v[keep], f"ψ_j (Eq. 8): median {rb['psi_median_deg']:.4f}°, {int((~keep).sum())} above "
          f"{rb['psi_threshold_deg']}° left out", "ψ (°)")
    ax[0].axvline(rb["psi_median_deg"], color=WORSE, linestyle="--", label="median")
    ax[0].legend()
    return png(fig)


# ---- Fig. 8 -------------------------------------------------------------------------------------
def beta(d: dict) -> bytes:
    b = d["beta"]
    two = "target_pairs_deg" in b
    fig, ax = _fig(3.0, ncols=2 if two else 1)
    _hist(ax[0], b["all_pairs_deg"], f"(a) all {len(b['all_pairs_deg'])} pairs (i, j): std "
          f"{b['all_pairs_std_deg']:.3f}°", "β (°)", bins=60, color=GLOBAL)
    if two:
        _hist(ax[1], b["target_pairs_deg"], f"(b) target-fiducial pairs (k, j): std "
              f"{b['target_pairs_std_deg']:.3f}°", "β (°)", bins=40)
    return png(fig)


# ---- Fig. 9 -------------------------------------------------------------------------------------
def errors(d: dict) -> bytes:
    """η and p per target (or test pose), global vs local, log scale, medians dashed."""
    ev = d["evaluation"]
    if d["mode"] == "campaign":
        rows = ev["targets"]
        x = np.array([r["target"] for r in rows])
        eg, el = (np.array([r[k] for r in rows]) for k in ("eta_global_deg", "eta_local_deg"))
        pg, pl = (np.array([r[k] for r in rows]) for k in ("p_global_mm", "p_local_mm"))
        bad = np.array([r["degenerate"] for r in rows])
        xlabel = "target k"
    else:
        h = d["holdout"]
        x = np.arange(len(h["pose"]))
        eg, el, pg, pl = (np.asarray(h[k]) for k in ("eta_global_deg", "eta_local_deg", "p_global_mm",
                                                     "p_local_mm"))
        bad = np.asarray(h["degenerate"])
        xlabel = "test pose (index in the hold-out)"
    worse = ((el > eg) | (pl > pg)) & ~bad
    wild = unphysical(pl, pg) & ~bad
    fig, ax = _fig(4.6, nrows=2, sharex=True)
    for a, g, lo, unit, name in ((ax[0], eg, el, "°", "η"), (ax[1], pg, pl, "mm", "p")):
        a.semilogy(x, g, "s", color=GLOBAL, ms=4, label="(1) global")
        a.semilogy(x[~bad], lo[~bad], "o", color=LOCAL, ms=4, mfc="none", label="(2) local")
        if worse.any():
            a.semilogy(x[worse], lo[worse], "o", color=WORSE, ms=6, label="local worse than global")
        if wild.any():
            a.semilogy(x[wild], lo[wild], "x", color="k", ms=8, label="unphysical local fit")
        a.axhline(np.median(g), color=GLOBAL, linestyle="--", linewidth=0.8)
        if (~bad).any():
            a.axhline(np.median(lo[~bad]), color=LOCAL, linestyle="--", linewidth=0.8)
        a.set_ylabel(f"{name} ({unit})")
        a.yaxis.set_minor_formatter(NullFormatter())
        a.set_title(f"{name}: median global {np.median(g):.3g} {unit}, local "
                    f"{np.median(lo[~bad]) if (~bad).any() else float('nan'):.3g} {unit}", fontsize=10)
    ax[0].legend(fontsize=8, ncols=3)
    ax[1].set_xlabel(xlabel)
    return png(fig)


UNPHYSICAL_FACTOR = 10.0


def unphysical(p_local: object, p_global: object) -> np.ndarray:
    """Local fits whose position error exceeds UNPHYSICAL_FACTOR times the global calibration's median:
    no robot error is that large next to its neighbours; the neighbourhood left the fit ill-determined
    (nearly one rotation axis, short translations) without tripping the degeneracy test."""
    pl, pg = np.asarray(p_local, dtype=float), np.asarray(p_global, dtype=float)
    return pl > UNPHYSICAL_FACTOR * np.median(pg)


# ---- Figs. 10-11 --------------------------------------------------------------------------------
def deviations(d: dict) -> bytes:
    return png(deviations_figure(d))


def deviations_figure(d: dict) -> Figure:
    """Figs. 10-11: κ_X, κ_Y, Δx, Δy per target, as markers."""
    t = d["targets"]
    x = t["target"]
    fig, ax = _fig(4.4, ncols=2, nrows=2, sharex=True)
    for a, key, label in ((ax[0], "kappa_X_deg", "κ_X (°)  hand"), (ax[1], "kappa_Y_deg", "κ_Y (°)  eye"),
                          (ax[2], "dx_mm", "Δx (mm)  hand"), (ax[3], "dy_mm", "Δy (mm)  eye")):
        a.plot(x, t[key], "o", color=LOCAL, ms=4)  # markers: targets are not a sequence to join
        a.set_ylabel(label)
    ax[2].set_xlabel("target k")
    ax[3].set_xlabel("target k")
    return fig


# ---- Fig. 12 ------------------------------------------------------------------------------------
def beta_targets(d: dict) -> bytes:
    per = d["beta"]["per_target"]
    fig, ax = _fig(3.0)
    markers = "os^Dv<>"
    for i, (k, v) in enumerate(per.items()):
        ax[0].plot(np.arange(1, len(v) + 1), v, markers[i % len(markers)] + "-", ms=4, linewidth=0.7,
                   label=f"target {k}")
    ax[0].axhline(0.0, color="#bbbbbb", linewidth=0.7)
    ax[0].set_xlabel("fiducial j")
    ax[0].set_ylabel("β_kj (°)")
    ax[0].legend(fontsize=8)
    return png(fig)


# ---- Fig. 13 ------------------------------------------------------------------------------------
def sigma(d: dict) -> bytes:
    ev = d["evaluation"]
    x = np.array([r["target"] for r in ev["targets"]])
    s = np.array([np.nan if r["sigma_deg"] is None else r["sigma_deg"] for r in ev["targets"]])
    thr = ev["sigma_threshold_deg"]
    fig, ax = _fig(2.8)
    ax[0].plot(x, s, "o", color=LOCAL, ms=4)
    hi = s > thr
    ax[0].plot(x[hi], s[hi], "o", color=WORSE, ms=6)
    ax[0].axhline(thr, color="k", linestyle="--", linewidth=0.8, label=f"threshold {thr}°")
    ax[0].set_xlabel("target k")
    ax[0].set_ylabel("σ_k (°)")
    ax[0].legend(fontsize=8)
    return png(fig)


# ---- Δϑ (Sect. 4.3, target 48) ------------------------------------------------------------------
def delta_theta(d: dict) -> bytes:
    ev = d["evaluation"]
    if d["mode"] == "campaign":
        rows = ev["targets"]
        x = np.array([r["target"] for r in rows])
        dth = np.array([r["delta_theta_deg"] for r in rows])
        el, pl = (np.array([r[k] for r in rows]) for k in ("eta_local_deg", "p_local_mm"))
        pg = np.array([r["p_global_mm"] for r in rows])
        bad = np.array([r["degenerate"] for r in rows], dtype=bool)
        xlabel = "target k"
    else:
        h = d["holdout"]
        x = np.arange(len(h["pose"]))
        dth, el, pl = (np.asarray(h[k]) for k in ("delta_theta_deg", "eta_local_deg", "p_local_mm"))
        pg, bad = np.asarray(h["p_global_mm"]), np.asarray(h["degenerate"], dtype=bool)
        xlabel = "test pose"
    mark = bad | unphysical(pl, pg)  # degenerate or unphysical local fits: crosses, never plain points
    fig, ax = _fig(3.0, ncols=3)
    ax[0].plot(x, dth, "o", color=LOCAL, ms=3)
    ax[0].set_xlabel(xlabel)
    ax[0].set_ylabel("Δϑ (°)")
    lo, hi = float(np.nanmin(dth)), float(np.nanmax(dth))
    span = (lo - 1.0, hi + 1.0) if hi - lo < 1.0 else None  # one pattern everywhere: no offset notation
    if span:
        ax[0].set_ylim(*span)
    ax[0].ticklabel_format(axis="y", useOffset=False)
    for a, v, lab in ((ax[1], el, "local η (°)"), (ax[2], pl, "local p (mm)")):
        a.semilogy(dth[~mark], v[~mark], "o", color=LOCAL, ms=3, label="local fit")
        if mark.any():
            a.semilogy(dth[mark], v[mark], "x", color="k", ms=6, label="degenerate / unphysical (not used)")
            a.legend(fontsize=7)
        a.set_xlabel("Δϑ (°)")
        a.set_ylabel(lab)
        a.ticklabel_format(axis="x", useOffset=False)
        if span:
            a.set_xlim(*span)
    return png(fig)


# ---- correctors (issue 8) -----------------------------------------------------------------------
def corrector_holdout(ev: Evaluation) -> tuple[dict[str, CorrectorSummary], str]:
    """The correctors' figures at held-out poses only (never their cross-validation, on whose poses the
    bound factors are fitted: its coverage is 95 % by construction): a campaign's target poses (fitted
    on the fiducials), a dense hold-out's test poses, the same as Fig. 9's, so one page has one count
    of 'worse than global' (η or p worse, over every test pose)."""
    if ev["mode"] == "holdout":
        return ev["correctors"], "hold-out test poses, those of Fig. 9"
    return ev["correctors"], "held-out target poses (fitted on the fiducials)"


def coverage_rows(held: dict[str, CorrectorSummary]) -> list[tuple[str, str]]:
    """One row per corrector: how often its 95 % bounds (p / η) held per band of distance to the
    nearest training pose (coverage_by_distance), at held-out poses."""
    out = []
    for n, c in held.items():
        bands = c.get("coverage_by_distance")
        if n == registry.AUTO or not bands:
            continue
        cells = []
        for b in bands:
            if not b.get("n"):
                continue
            hi = "" if b.get("to_deg") is None else f"{b['to_deg']:g}"
            lo = f"{b['from_deg']:g}"
            where = f"≥ {lo}°" if not hi else f"{lo}-{hi}°"
            cells.append(f"{where}: {100 * (b.get('bound95_coverage') or 0):.0f} / "
                         f"{100 * (b.get('eta_bound95_coverage') or 0):.0f} % of {b['n']}")
        out.append((f"{n}: 95 % bound held (p / η) by distance to the data", "; ".join(cells)))
    return out


def correctors(d: dict) -> bytes:
    ev = d["evaluation"]
    cs = ev["correctors"]
    held, _ = corrector_holdout(ev)
    names = list(held)
    fig, ax = _fig(3.2, ncols=2)
    med = [held[n].get("p_median_mm") or np.nan for n in names]
    p90 = [held[n].get("p_p90_mm") or np.nan for n in names]
    y = np.arange(len(names))
    ax[0].barh(y - 0.2, med, 0.4, color=LOCAL, label="median p")
    ax[0].barh(y + 0.2, p90, 0.4, color=GLOBAL, label="p90")
    ax[0].set_yticks(y, names, fontsize=8)
    ax[0].set_xlabel("hold-out p (mm)")
    ax[0].legend(fontsize=8)
    top = 0.0
    for n in cs:
        pp = cs[n].get("per_pose") or {}
        a, p = np.asarray(pp.get("p_mm", []), float), np.asarray(pp.get("p_pred_mm", []), float)
        if a.size and p.size == a.size:
            ax[1].loglog(p, a, "o", ms=3, label=n)
            top = max(top, float(np.nanmax(np.concatenate([a, p]))))
    ax[1].loglog([top * 1e-3, top], [top * 1e-3, top], "k--", linewidth=0.7)
    ax[1].set_xlabel("predicted p (mm)")
    ax[1].set_ylabel("achieved p (mm)")
    ax[1].legend(fontsize=7)
    return png(fig)


FIGURES: dict[str, Callable[[dict], bytes]] = {
    "fig04_05_targets": targets, "fig06_distances": distances, "fig07_psi": psi, "fig08_beta": beta,
    "fig09_errors": errors, "fig10_11_deviations": deviations, "fig12_beta_targets": beta_targets,
    "fig13_sigma": sigma, "fig_delta_theta": delta_theta, "fig_correctors": correctors,
}


# ---- the campaign's weather and drift (collector.reporting.environment) --------------------------
def _run_time(t_s: ArrayLike) -> tuple[np.ndarray, str]:
    """Run time in seconds, minutes (from 2 min) or hours (from 2 h)."""
    t = np.asarray(t_s, dtype=float)
    end = float(t.max()) if len(t) else 0.0
    if end > 7200:
        return t / 3600.0, "run time (h)"
    return (t / 60.0, "run time (min)") if end > 120 else (t, "run time (s)")


def weather(d: dict) -> bytes:
    """Air temperature, pressure and humidity against run time; the band of the refraction rule around the
    first reported value, visits outside it in red."""
    w = d["environment"]["weather"]
    s = w["series"]
    t, xlabel = _run_time(s["t_s"])
    flagged = np.asarray(s["flagged"], dtype=bool)
    fig, ax = _fig(4.6, nrows=3, sharex=True)
    for a, (key, name, unit), lim in zip(ax, (("temperature_c", "air temperature", "°C"),
                                              ("pressure_mbar", "pressure", "mbar = hPa"),
                                              ("humidity_pct", "humidity", "%RH")),
                                         (w["rule"]["temperature_c"], w["rule"]["pressure_mbar"], None),
                                         strict=True):
        v = np.array([np.nan if x is None else x for x in s[key]], dtype=float)
        a.set_ylabel(f"{name}\n({unit})", fontsize=8)
        if not np.isfinite(v).any():
            a.text(0.5, 0.5, "not reported by the tracker", transform=a.transAxes, ha="center", va="center",
                   color=GLOBAL)
            a.set_yticks([])
            continue
        a.plot(t, v, ".-", color=LOCAL, markersize=3, linewidth=0.8)
        if lim is not None:
            v0 = v[np.isfinite(v)][0]
            a.axhspan(v0 - lim, v0 + lim, color=GLOBAL, alpha=0.12, linewidth=0)
            bad = flagged & (np.abs(v - v0) >= lim - 1e-9)  # the visits this quantity flagged
            a.plot(t[bad], v[bad], "o", color=WORSE, markersize=4, label=f"beyond ±{lim:g} {unit.split()[0]}")
            if bad.any():
                a.legend(fontsize=7, loc="best")
        a.ticklabel_format(axis="y", useOffset=False, style="plain")
    ax[0].set_title(f"weather at each visit ({w['flagged_visits']} of {w['visits']} visits beyond the "
                    "refraction rule ±1 °C / ±3 hPa, grey band)", fontsize=10)
    ax[-1].set_xlabel(xlabel)
    return png(fig)


def drift(d: dict) -> bytes:
    """Left: each drift check's RMS and max deviation (mm) with the tolerance lines, out-of-tolerance checks
    in red with the operator's action. Right: the mean offset per tracker axis and the fitted line."""
    dr = d["environment"]["drift"]
    checks = dr["reference_visits"]
    t, xlabel = _run_time([c["t_s"] for c in checks])
    rms = np.array([c["drift_rms_mm"] for c in checks])
    mx = np.array([c["drift_max_mm"] for c in checks])
    bad = np.array([not c["ok"] for c in checks])
    fig, ax = _fig(3.4, ncols=2)
    a = ax[0]
    a.plot(t, rms, "o-", color=LOCAL, markersize=4, label="RMS")
    a.plot(t, mx, "s--", color=GLOBAL, markersize=4, label="max")
    tol = dr.get("tolerance_mm") or {}
    for key, style in (("rms", "-"), ("max", "--")):
        if tol.get(key) is not None:
            a.axhline(tol[key], color=WORSE, linestyle=style, linewidth=0.9,
                      label=f"tolerance {key} {tol[key]:g}")
    a.plot(t[bad], rms[bad], "o", color=WORSE, markersize=7, fillstyle="none")
    for ti, r, c in zip(t[bad], rms[bad], [c for c in checks if not c["ok"]], strict=True):
        a.annotate(c["action"], (ti, r), textcoords="offset points", xytext=(4, 4), fontsize=7, color=WORSE)
    a.set_xlabel(xlabel)
    a.set_ylabel("deviation from the first reference visit (mm)")
    a.set_title(f"drift checks: {dr['out_of_tolerance']} of {dr['checks']} out of tolerance", fontsize=10)
    a.legend(fontsize=7)
    b = ax[1]
    off = np.array([c["offset_mm"] for c in checks])
    slope = dr.get("drift_slope_xyz_mm_per_h")
    for i, (axis, colour) in enumerate(zip("xyz", (LOCAL, WORSE, "#2ca02c"), strict=True)):
        b.plot(t, off[:, i], "o", color=colour, markersize=4, label=axis)
        if slope is not None:
            hours = np.asarray([c["t_s"] for c in checks]) / 3600.0
            fit = np.polyfit(hours, off[:, i], 1)
            b.plot(t, np.polyval(fit, hours), "-", color=colour, linewidth=0.8)
    rate = dr.get("drift_slope_mm_per_h")
    b.set_title("mean offset per tracker axis" + ("" if rate is None else f", {rate:.3g} mm/h"),
                fontsize=10)
    b.set_xlabel(xlabel)
    b.set_ylabel("offset (mm)")
    b.legend(fontsize=7)
    return png(fig)


FIGURES |= {"fig_weather": weather, "fig_drift": drift}


# ---- ISO 9283 validation (collector.services.validate) ------------------------------------------
BLOCK_COLOURS = (GLOBAL, LOCAL, "#2ca02c", "#9467bd")


def validation(d: dict) -> bytes:
    """AP_P and RP_l per pose, one bar per block (few poses: the ISO cube), else histograms of AP_P and the
    orientation accuracy over all poses, one colour per block (nominal grey)."""
    blocks = d["blocks"]
    names = [p["pose"] for p in blocks[0]["poses"]]
    fig, ax = _fig(3.2, ncols=2)
    if len(names) <= 12:
        x = np.arange(len(names))
        w = 0.8 / len(blocks)
        for i, b in enumerate(blocks):
            for a, key in ((ax[0], "AP_P_mm"), (ax[1], "RP_l_mm")):
                v = [np.nan if p[key] is None else p[key] for p in b["poses"]]
                a.bar(x + (i - (len(blocks) - 1) / 2) * w, v, w, color=BLOCK_COLOURS[i % 4], label=b["label"])
        for a, t in ((ax[0], "pose accuracy AP_P (mm)"), (ax[1], "position repeatability RP_l (mm)")):
            a.set_xticks(x, names)
            a.set_ylabel(t)
            a.legend(fontsize=7)
        return png(fig)
    for i, b in enumerate(blocks):
        ap = np.array([p["AP_P_mm"] for p in b["poses"]], dtype=float)
        ang = np.array([[p[f"AP_{k}_deg"] for k in "abc"] for p in b["poses"]], dtype=float)
        c = BLOCK_COLOURS[i % 4]
        ax[0].hist(ap, bins=40, histtype="step", color=c, linewidth=1.5, label=b["label"])
        ax[1].hist(np.linalg.norm(ang, axis=1), bins=40, histtype="step", color=c, linewidth=1.5,
                   label=b["label"])
    ax[0].set_xlabel("AP_P per pose (mm)")
    ax[1].set_xlabel("|(AP_a, AP_b, AP_c)| per pose (°)")
    for a in ax:
        a.set_ylabel("poses")
        a.legend(fontsize=7)
    return png(fig)
