"""The weather and the drift of a campaign session, as `eval`, `report` and `session info` show them.

Weather: the /env records (one per visit, as the tracker reported the air) against run time, their
range, and the visits whose air differs from the campaign's first reported air by at least the
refraction rule of thumb: 1 °C or 3 hPa (1 mbar = 1 hPa). Each is about 1 ppm of the refractive index of
air (Edlén: ~0.95 ppm/°C, ~0.27 ppm/hPa), i.e. ~5 µm over a 5 m beam, the size of a tracker's distance
error budget; humidity is shown but not flagged (~0.01 ppm per %RH). A tracker compensates with the air
it is given: outside the rule, its environment parameters or weather station deserve a look.

Drift: the reference visits (/drift, plan --drift-check) against run time, their RMS and max deviation
from the first (mm) beside the plan's tolerance, the operator's action on each out-of-tolerance check
(the /event "drift" records: record | pause | stop), and the least-squares linear rate of the reference
points' mean offset (mm/h of recorded time, per tracker axis and its norm).

Run time is seconds since the campaign's first recorded measurement (across segments: a resume's gap
shows). A recording without /env or /drift records (older sessions, a tracker reporting no air, a plan
without drift checks) gives a note saying so, never an error. Pure reading; nothing is written.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rich.console import Group
from rich.table import Table

from calib.plan import PLAN_FILE
from collector.campaign.session import Recording, Session, drift_clock, drift_rate, env_range
from collector.reporting.report import kv_table

QUANTITIES = (("temperature_c", "air temperature", "°C"), ("pressure_mbar", "pressure", "mbar = hPa"),
              ("humidity_pct", "humidity", "%RH"))
RULE = {"temperature_c": 1.0, "pressure_mbar": 3.0}  # the refraction rule of thumb (module docstring)
RULE_TEXT = ("flagged: air differs from the campaign's first reported air by >= 1 °C or >= 3 hPa (each about "
             "1 ppm of the refractive index, ~5 µm over a 5 m beam); humidity is not flagged (~0.01 ppm/%RH)")
NO_WEATHER = ("no weather recorded: no /env records in this session (a recording made before localcal "
              "recorded the air, or a tracker that reports none)")
NO_DRIFT_PLAN = "no drift checks: the plan has no reference visits (plan --drift-check)"
NO_DRIFT_REC = "drift checks planned, but no reference visit recorded yet"
MEASURED = ("/joints", "/smr", "/pose", "/env", "/drift")


def is_session(path: str | Path) -> bool:
    p = Path(str(path))
    return p.is_dir() and (p / PLAN_FILE).is_file()


# ---- reading a session ----------------------------------------------------------------------------
def of_session(folder: str | Path, series: bool = False) -> dict:
    """{"weather", "drift"} of a session folder; series: add the per-visit arrays the report draws."""
    s = Session.open(Path(str(folder)), read_only=True)
    return of_recording(s, s.read(), series=series)


def of_recording(s: Session, rec: Recording, series: bool = False) -> dict:
    t0 = _start_ns(rec)
    return {"session": str(s.folder), "start_ns": t0, "weather": weather(rec, t0, series),
            "drift": drift(s, rec, t0)}


def _start_ns(rec: Recording) -> int | None:
    times = [r.time_ns for seg in rec.segments for r in seg.records if r.topic in MEASURED]
    times += [int(r["time_ns"]) for r in rec.state.drift.values()]  # stamped just before its record
    return min(times) if times else None


def weather(rec: Recording, t0: int | None, series: bool = False) -> dict:
    """The air over the campaign: range, flagged visits (RULE, against the first reported air)."""
    envs = [(r.time_ns, r.data) for seg in rec.segments for r in seg.records if r.topic == "/env"]
    out: dict = {"visits": len(envs), "rule": {"temperature_c": RULE["temperature_c"],
                                               "pressure_mbar": RULE["pressure_mbar"], "text": RULE_TEXT}}
    if not envs:
        return out | {"recorded": False, "note": NO_WEATHER, **env_range([])}
    t = np.array([(tn - (t0 or envs[0][0])) / 1e9 for tn, _ in envs])
    vals = {k: np.array([_num(e.get(k)) for _, e in envs]) for k, *_ in QUANTITIES}
    change = {k: vals[k] - _first(vals[k]) for k in RULE}  # NaN where not reported
    flagged = np.zeros(len(envs), dtype=bool)
    for k, lim in RULE.items():
        flagged |= np.nan_to_num(np.abs(change[k]), nan=0.0) >= lim - 1e-9
    out |= {"recorded": True, "sources": sorted({str(e.get("source")) for _, e in envs}),
            **env_range([e for _, e in envs])}
    for k, *_ in QUANTITIES:
        out[f"{k}_span"] = _span(vals[k])
    out["flagged_visits"] = int(flagged.sum())
    first = int(np.argmax(flagged)) if flagged.any() else None
    out["first_flagged"] = None if first is None else {
        "t_s": float(t[first]), "visit": envs[first][1].get("visit"), "pose": envs[first][1].get("pose"),
        **{f"{k}_change": _or_none(change[k][first]) for k in RULE}}
    if series:
        out["series"] = {"t_s": t.tolist(), **{k: [_or_none(x) for x in vals[k]] for k, *_ in QUANTITIES},
                         "visit": [e.get("visit") for _, e in envs], "pose": [e.get("pose") for _, e in envs],
                         "reference": [e.get("reference") for _, e in envs], "flagged": flagged.tolist()}
    return out


def drift(s: Session, rec: Recording, t0: int | None) -> dict:
    """The drift checks: each one's RMS / max (mm), tolerance, action, and the fitted linear rate."""
    plan = s.plan.drift
    tol = {"rms": plan.get("tol_rms_mm"), "max": plan.get("tol_max_mm")} if plan else None
    out: dict = {"planned": len(plan.get("before_visits", [])) if plan else 0,
                 "every": plan.get("every") if plan else None, "tolerance_mm": tol,
                 "checks": len(rec.state.drift), "corrected_in_table": table_drift_correct(s.folder)}
    if not plan and not rec.state.drift:
        return out | {"note": NO_DRIFT_PLAN}
    if not rec.state.drift:
        return out | {"note": NO_DRIFT_REC}
    actions = {e.get("reference"): str(e.get("action", "record"))
               for e in rec.events if e.get("kind") == "drift"}
    recs = [rec.state.drift[k] for k in sorted(rec.state.drift)]
    clock = drift_clock(rec.state)  # the same time stamps as session info's rate and --drift-correct
    tns = np.array([int(r[clock]) for r in recs], dtype=float)
    t = (tns - float(t0 if t0 is not None else tns[0])) / 1e9
    base = np.asarray(recs[0]["points_mm"], dtype=float)
    offset = np.array([(np.asarray(r["points_mm"], dtype=float) - base).mean(axis=0) for r in recs])
    checks = [{"k": int(r["k"]), "t_s": float(ti), "drift_rms_mm": float(r.get("rms_mm", 0.0)),
               "drift_max_mm": float(r.get("max_mm", 0.0)), "offset_mm": off.tolist(),
               "ok": bool(r.get("ok", True)), "baseline": bool(r.get("baseline", False)),
               "action": None if r.get("ok", True) else actions.get(int(r["k"]), "record")}
              for r, ti, off in zip(recs, t, offset, strict=True)]
    bad = [c for c in checks if not c["ok"]]
    rate = drift_rate(t, offset)
    return out | {
        "out_of_tolerance": len(bad),
        "max_drift_rms_mm": max(c["drift_rms_mm"] for c in checks),
        "max_drift_max_mm": max(c["drift_max_mm"] for c in checks),
        "actions": {a: sum(c["action"] == a for c in bad) for a in ("record", "pause", "stop")},
        "drift_slope_mm_per_h": None if rate is None else float(np.linalg.norm(rate[0])),
        "drift_slope_xyz_mm_per_h": None if rate is None else rate[0].tolist(),
        "linear_fit_rms_mm": None if rate is None else rate[1],
        "reference_visits": checks}


def table_drift_correct(folder: Path) -> dict | None:
    """What SESSION/table.json records of `build --drift-correct` (None: no table there)."""
    from calib import table as tbl

    path = Path(folder) / "table.json"
    if not path.is_file():
        return None
    try:
        t = tbl.load(path)
    except (ValueError, OSError):
        return None
    return drift_correct_of(t.provenance)


def drift_correct_of(provenance: dict) -> dict:
    """`build --drift-correct` as a table's provenance records it: applied or not, and its effect."""
    dc = provenance.get("drift_correct")
    if not isinstance(dc, dict):
        return {"applied": False}
    return {"applied": True, **dc}


# ---- eval: a PoseSet's source, a table's provenance -----------------------------------------------
def for_data(source: str) -> dict | None:
    """eval's "environment" of data read from a session folder (None for a file: it has no weather)."""
    if not is_session(source):
        return None
    return of_session(source)


def for_table(provenance: dict, table_path: Path) -> dict:
    """eval's "environment" of a table: whether --drift-correct was applied (and its effect), and the weather
    and drift of the session it was built from, when that folder is here (relative to the working folder
    or to the table)."""
    data = provenance.get("data")
    out: dict = {"drift_correct": drift_correct_of(provenance), "data": data}
    found = next((p for p in ([Path(str(data)), Path(table_path).parent / str(data)] if data else [])
                  if is_session(p)), None)
    if found is None:
        return out | {"note": f"the table's data ({data or 'not recorded'}) is no session folder here: "
                              "no weather or drift to show"}
    return out | of_session(found)


# ---- console --------------------------------------------------------------------------------------
def render(env: dict | None) -> Group:
    """Weather and drift as two small tables (nothing for data that is no session)."""
    if not env:
        return Group()
    parts: list = []
    if "weather" in env:
        parts.append(_weather_table(env["weather"]))
        parts.append(_drift_table(env["drift"]))
    dc = env.get("drift_correct")
    if dc is not None:
        parts.append(kv_table("Drift correction (build --drift-correct)", _correction_rows(dc)))
    if env.get("note"):
        parts.append(kv_table("Environment", [("note", env["note"])]))
    return Group(*parts)


def weather_rows(w: dict) -> list[tuple[str, str]]:
    if not w.get("recorded"):
        return [("weather", w.get("note", NO_WEATHER))]
    rows = [("visits with weather", f"{w['visits']} (source: {', '.join(w['sources'])})")]
    for k, name, unit in QUANTITIES:
        r = w.get(k)
        rows.append((f"{name} ({unit})", "not reported" if not r else
                     f"{r['min']:.2f} .. {r['max']:.2f} (span {w[f'{k}_span']:.2f})"))
    f = w.get("first_flagged")
    first = "" if not f else (f", first at {f['t_s'] / 60:.1f} min (visit {f['visit']}, pose {f['pose']})")
    rows.append(("changed enough to matter (±1 °C / ±3 hPa)", f"{w['flagged_visits']} of {w['visits']} "
                 f"visits{first}"))
    return rows


def drift_rows(d: dict) -> list[tuple[str, str]]:
    if d.get("note"):
        rows = [("drift", d["note"])]
    else:
        tol = d["tolerance_mm"] or {}
        rows = [("drift checks", f"{d['checks']} of {d['planned']} reference visits (every {d['every']})"),
                ("tolerance", f"{_g(tol.get('rms'))} mm RMS, {_g(tol.get('max'))} mm max"),
                ("largest RMS / max deviation",
                 f"{d['max_drift_rms_mm']:.3f} / {d['max_drift_max_mm']:.3f} mm"),
                ("out of tolerance", f"{d['out_of_tolerance']}" + (
                    " (" + ", ".join(f"{a} {n}" for a, n in d["actions"].items() if n) + ")"
                    if d["out_of_tolerance"] else ""))]
        slope = d.get("drift_slope_mm_per_h")
        fit = d.get("linear_fit_rms_mm")
        rows.append(("linear drift rate", "-" if slope is None else
                     f"{slope:.3f} mm/h ({', '.join(f'{v:+.3f}' for v in d['drift_slope_xyz_mm_per_h'])} "
                     "x, y, z tracker frame)" + ("" if fit is None else f", fit residual {fit:.3f} mm RMS")))
    dc = d.get("corrected_in_table")
    if dc is not None:
        rows.append(("SESSION/table.json", _correction_text(dc)))
    return rows


def _correction_rows(dc: dict) -> list[tuple[str, str]]:
    return [("applied", _correction_text(dc))]


def _correction_text(dc: dict) -> str:
    if not dc.get("applied"):
        return "built without --drift-correct"
    b, a = dc.get("global_before") or {}, dc.get("global_after") or {}
    return (f"built with --drift-correct: up to {_g(dc.get('max_drift_removed_mm'), '.3f')} mm removed "
            f"({dc.get('reference_visits')} reference visits); global residual "
            f"{_g(b.get('pos_rms_mm'), '.4f')} -> {_g(a.get('pos_rms_mm'), '.4f')} mm")


def _weather_table(w: dict) -> Table:
    return kv_table("Weather over the campaign", weather_rows(w))


def _drift_table(d: dict) -> Table:
    return kv_table("Drift checks", drift_rows(d))


def _g(v: object, fmt: str = "g") -> str:
    return f"{v:{fmt}}" if isinstance(v, int | float) else "-"


def _num(v: object) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else float("nan")


def _first(v: np.ndarray) -> float:
    ok = np.isfinite(v)
    return float(v[ok][0]) if ok.any() else float("nan")


def _span(v: np.ndarray) -> float | None:
    ok = v[np.isfinite(v)]
    return float(ok.max() - ok.min()) if len(ok) else None


def _or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None
