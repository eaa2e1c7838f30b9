"""The rich progress display of `localcal run`: a subscriber of the engine's records, and the summary.

Pose k of N, the target and fiducial being measured, ETA, the last rigid-body residual, faults so far;
faults, skips and operator actions are printed above the bar as they happen.
"""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from collector.campaign.engine import RunResult
from collector.campaign.records import CHECKPOINT, Record


class ProgressDisplay:
    """Use as a context manager; pass the instance as an engine subscriber."""

    def __init__(self, console: Console | None = None, n_visits: int = 0) -> None:
        self.console = console or Console(stderr=True)
        self.progress = Progress(
            TextColumn("[bold]visit"), MofNCompleteColumn(), BarColumn(), TimeRemainingColumn(),
            TextColumn("{task.description}"), console=self.console, transient=False)
        self.task = self.progress.add_task("starting", total=n_visits or None)
        self._started = False

    def __enter__(self) -> ProgressDisplay:
        return self  # the bar appears with the campaign's start event, not before (errors come first)

    def __exit__(self, *exc: object) -> None:
        self.progress.stop()

    def __call__(self, rec: Record) -> None:
        d = rec.data
        if not self._started and rec.topic == "/event" and d.get("kind") == "start":
            self._started = True
            self.progress.update(self.task, total=d.get("visits_todo") or None)
            self.progress.start()
        if rec.topic == CHECKPOINT:
            if d.get("pose") is None:
                return
            rms = d.get("last_rms_mm")
            self.progress.update(
                self.task, completed=d["k"], total=d["n"],
                description=(f"pose {d['pose']} (target {d['target']}, fid. {d['fiducial']}) · "
                             f"{d['poses_complete']} poses complete · last rigid-body rms "
                             f"{'-' if rms is None else f'{1000 * rms:.1f} µm'} · faults {d['faults']}"))
        elif rec.topic == "/event":
            kind = d.get("kind")
            if kind in ("fault", "remeasure"):
                self.console.print(f"[yellow]fault: {d.get('detail')}")
            elif kind == "skip":
                self.console.print(f"[yellow]skipped visit {d.get('visit')} (pose {d.get('pose')}, target "
                                   f"{d.get('target')}, fiducial {d.get('fiducial')}): {d.get('detail')}")
            elif kind in ("resume", "plate"):
                self.console.print(f"[cyan]{d.get('detail')}")


def render_summary(result: RunResult, segment: str) -> Table:
    """The run's summary: poses, skips, faults, stop reason, timing."""
    t = Table(title="Campaign", title_justify="left", show_header=False)
    t.add_column("", style="bold")
    t.add_column("")
    t.add_row("stop", f"{result.reason}" + (f": {result.detail}" if result.detail else ""))
    t.add_row("poses complete", f"{result.poses_complete} of {result.poses_planned}")
    t.add_row("visits this segment", str(result.visits_done))
    t.add_row("skipped visits", ", ".join(f"{v} ({r})" for v, r in sorted(result.skipped.items())) or "none")
    t.add_row("faults (incl. retries)", str(result.faults))
    tm = result.timing
    t.add_row("time", f"{tm['total_s']:.1f} s: motion {tm['move_s']:.1f} s, settle {tm['settle_s']:.1f} s, "
                      f"tracker {tm['measure_s']:.1f} s, operator {tm['wait_s']:.1f} s")
    t.add_row("recording", segment)
    return t
