"""What `localcal run` shows while it measures: a subscriber of the engine's records, the operator's
prompts, and the summary.

At a terminal: a rich progress bar (pose k of N, target and fiducial, ETA, last rigid-body residual,
faults so far), with faults, skips and operator actions printed above it. Anywhere else (a pipe, a log
file, CI): one plain line per target, never cut to a console width. A prompt to the operator pauses the
bar, stands on its own line, and is read from the terminal (or, without one, one line of standard input);
end of input at a prompt raises OperatorGone, which stops the campaign as Ctrl-C does.
"""

from __future__ import annotations

import sys
from typing import TextIO

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from collector.campaign.engine import OperatorGone, RunResult
from collector.campaign.records import CHECKPOINT, Record


def _clock(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class ProgressDisplay:
    """Use as a context manager; pass the instance as an engine subscriber and `ask` as its prompt."""

    def __init__(self, console: Console | None = None, n_visits: int = 0,
                 answers: TextIO | None = None) -> None:
        self.console = console or Console(stderr=True, soft_wrap=True)
        self.live = self.console.is_terminal
        self.answers = answers  # None: sys.stdin at the time of the question
        self.progress = Progress(
            TextColumn("[bold]visit"), MofNCompleteColumn(), BarColumn(), TimeRemainingColumn(),
            TextColumn("{task.description}"), console=self.console, transient=False)
        self.task = self.progress.add_task("starting", total=n_visits or None)
        self._started = False
        self._target: int | None = None  # plain mode: the target whose line is still to print
        self._last: dict | None = None

    def __enter__(self) -> ProgressDisplay:
        return self  # the bar appears with the campaign's start event, not before (errors come first)

    def __exit__(self, *exc: object) -> None:
        if self.live:
            self.progress.stop()

    # ---- the operator ------------------------------------------------------------------------------
    def ask(self, message: str) -> None:
        """Show `message` on its own line and wait for Enter; OperatorGone at end of input."""
        running = self.live and self._started
        if running:
            self.progress.stop()
        try:
            stream = self.answers or sys.stdin
            self.console.print(f"[bold]>>> {message}[/bold]" if self.live else f">>> {message}",
                               highlight=False)
            line = stream.readline() if stream is not None else ""
            if not line:
                raise OperatorGone(f"end of input at the prompt ({message})")
        finally:
            if running:
                self.progress.start()

    # ---- records -----------------------------------------------------------------------------------
    def __call__(self, rec: Record) -> None:
        d = rec.data
        if not self._started and rec.topic == "/event" and d.get("kind") == "start":
            self._started = True
            self.progress.update(self.task, total=d.get("visits_todo") or None)
            if self.live:
                self.progress.start()
            else:
                self._say(f"campaign: {d.get('detail')}")
        if rec.topic == CHECKPOINT:
            self._checkpoint(d)
        elif rec.topic == "/event":
            self._event(d)

    def _checkpoint(self, d: dict) -> None:
        if not self.live:
            if d.get("pose") is None:  # the end: the last target's line
                self._plain_line(self._last, final=True)
                return
            if self._target is not None and d["target"] != self._target:
                self._plain_line(self._last)
            self._target, self._last = d["target"], d
            return
        if d.get("pose") is None:
            return
        rms = d.get("last_rms_mm")
        self.progress.update(
            self.task, completed=d["k"], total=d["n"],
            description=(f"pose {d['pose']} (target {d['target']}, fid. {d['fiducial']}) · "
                         f"{d['poses_complete']} poses complete · last rigid-body rms "
                         f"{'-' if rms is None else f'{1000 * rms:.1f} µm'} · faults {d['faults']}"))

    def _plain_line(self, d: dict | None, final: bool = False) -> None:
        if d is None:
            return
        rms = d.get("last_rms_mm")
        self._say(f"target {d['target']} done: visit {d['k']} of {d['n']}, {d['poses_complete']} poses "
                  f"complete, elapsed {_clock(d['elapsed_s'])}, last rigid-body rms "
                  f"{'-' if rms is None else f'{1000 * rms:.1f} µm'}, faults {d['faults']}, tracker "
                  f"faults retried {d.get('tracker_faults', 0)}, reconnects {d.get('reconnects', 0)}"
                  + (" (last target of this run)" if final else ""))
        self._target = None if final else self._target

    def _event(self, d: dict) -> None:
        kind = d.get("kind")
        if kind in ("fault", "remeasure"):
            self._say(f"fault: {d.get('detail')}", "yellow")
        elif kind == "skip":
            self._say(f"skipped visit {d.get('visit')} (pose {d.get('pose')}, target {d.get('target')}, "
                      f"fiducial {d.get('fiducial')}): {d.get('detail')}", "yellow")
        elif kind == "forced":
            self._say(f"warning: {d.get('detail')}", "yellow")
        elif kind == "reconnect":
            self._say(f"robot: {d.get('detail')}", "yellow")
        elif kind in ("resume", "plate"):
            self._say(str(d.get("detail")), "cyan")

    def _say(self, text: str, style: str = "") -> None:
        self.console.print(f"[{style}]{text}[/{style}]" if style and self.live else text, highlight=False,
                           markup=self.live)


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
    t.add_row("tracker lines retried", str(result.tracker_faults))
    t.add_row("robot reconnects", str(result.reconnects))
    tm = result.timing
    t.add_row("time", f"{tm['total_s']:.1f} s: motion {tm['move_s']:.1f} s, settle {tm['settle_s']:.1f} s, "
                      f"tracker {tm['measure_s']:.1f} s, operator {tm['wait_s']:.1f} s")
    t.add_row("recording", segment)
    return t
