"""The study's progress on stderr: runs done / total and the time left, for the whole study and its stage.

::

    display = StudyProgress({"collect": 5, "sweep-mpcc": 9, "closed-loop": 7}, enabled=True)
    tracker = display.tracker("sweep-mpcc")      # given to run_sweep / Runner: expect(n), record(run)
    ...
    lmpcc reproduce: sweep-mpcc 4/~9 runs, ~1 min 10 s left | study 9/~21 runs, ~2 min 50 s left

Each stage that runs closed loops gets a :class:`RunTracker`; the runner tells it of every run that ends
(:meth:`RunTracker.record`: cached ones count as done at once) and the stage (a sweep: after each of its
rounds) how many runs it now expects (:meth:`RunTracker.expect`). Totals not final are marked ``~``: a
bisection learns how many runs it needs as it goes, and before a stage starts its total is the plan
(:func:`lmpcc.study.reproduce.planned_runs`).

Time left = the runs left x the seconds per run so far: the stage's own (its wall time over the runs it ran,
cached ones not counted, so the parallel workers are in it), or the study's before the stage has run one. It
counts the runs only (training and evaluating the models take a minute or two more). A terminal gets one line
rewritten in place, a file or pipe a line per update; the stage lines (``stage train-gp: done in 9 s``) are
written either way, the progress lines only when ``enabled`` (``--no-progress`` hides them). Nothing of this
goes into the study's files.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, TextIO

__all__ = ["RunTracker", "StudyProgress", "format_duration"]


def format_duration(seconds: float | None) -> str:
    """``45 s``, ``3 min 10 s``, ``1 h 05 min``; ``?`` when unknown."""
    if seconds is None:
        return "?"
    s = max(0, int(round(seconds)))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


@dataclass
class RunTracker:
    """The runs of one stage: how many it expects, how many ended, and for how long it ran."""

    stage: str
    expected: int
    display: StudyProgress | None = None
    cached: int = 0
    ran: int = 0
    started: float | None = None
    finished: float | None = None
    final: bool = False

    @property
    def ended(self) -> int:
        return self.cached + self.ran

    @property
    def total(self) -> int:
        """The expected runs, never fewer than those ended (and one more while the stage still runs)."""
        floor = self.ended + (0 if self.final or self.finished is not None else int(self.started is not None))
        return max(self.expected, floor) if not self.final else self.ended

    def expect(self, n: int) -> None:
        """The stage now expects ``n`` runs in all (ended ones included)."""
        self.expected = int(n)
        self._update()

    def record(self, record: Any) -> None:
        """One run ended: ``record.state`` ``cached`` (found in the cache) or anything else (it ran)."""
        if getattr(record, "state", None) == "cached":
            self.cached += 1
        else:
            self.ran += 1
        self._update()

    def seconds_per_run(self, now: float) -> float | None:
        if self.ran == 0 or self.started is None:
            return None
        return ((self.finished or now) - self.started) / self.ran

    def _update(self) -> None:
        if self.display is not None:
            self.display.refresh()


@dataclass
class StudyProgress:
    """The study's one progress display (module docstring).

    Attributes:
        planned: stage name -> the runs it is expected to need (stages without runs are not listed).
        enabled: show the progress lines (the stage lines are written regardless).
        stream: where to write (default ``sys.stderr``).
        clock: seconds (tests give their own).
    """

    planned: Mapping[str, int]
    enabled: bool = True
    stream: TextIO | None = None
    clock: Callable[[], float] = time.monotonic
    trackers: dict[str, RunTracker] = field(default_factory=dict)
    current: str | None = None
    _shown: bool = False

    def __post_init__(self) -> None:
        self.trackers = {name: RunTracker(name, int(n), self) for name, n in self.planned.items()}

    @property
    def out(self) -> TextIO:
        return self.stream if self.stream is not None else sys.stderr

    def tracker(self, stage: str) -> RunTracker:
        """The tracker of ``stage`` (created with no planned runs when the plan did not list it)."""
        if stage not in self.trackers:
            self.trackers[stage] = RunTracker(stage, 0, self)
        tr = self.trackers[stage]
        if tr.started is None:
            tr.started = self.clock()
        return tr

    # ---- the stage graph's events ----------------------------------------------------------------
    def on_stage(self, name: str, state: str, res: Any) -> None:
        """:attr:`lmpcc.study.stages.StageGraph.on_stage`: ``running``, then ``cached`` or ``done``."""
        if state == "running":
            self.current = name
            self.refresh()
            return
        tr = self.trackers.get(name)
        if tr is not None:
            if state == "cached":  # a stage found whole: its runs are all there
                tr.cached, tr.ran = max(tr.ended, _runs_in(getattr(res, "result", None))), 0
            tr.finished, tr.final = self.clock(), True
        took = f" in {res.wall_time:.0f} s" if res is not None and state == "done" else ""
        self.write(f"lmpcc reproduce: stage {name}: {state}{took}" + (f" ({res.key[:12]})" if res else ""))
        self.current = None

    # ---- output -----------------------------------------------------------------------------------
    def status(self) -> str:
        """The progress line: the running stage's runs and time left, then the study's."""
        now = self.clock()
        rates = [t.seconds_per_run(now) for t in self.trackers.values()]
        ran = sum(t.ran for t in self.trackers.values())
        busy = sum(r * t.ran for r, t in zip(rates, self.trackers.values()) if r is not None)
        study_rate = busy / ran if ran else None
        left_total: float | None = 0.0
        done = total = 0
        estimated = False
        for t in self.trackers.values():
            done += t.ended
            total += t.total
            estimated |= not t.final
            left = t.total - t.ended
            rate = t.seconds_per_run(now) or study_rate
            if left and rate is None:
                left_total = None
            elif left and left_total is not None:
                left_total += left * rate
        parts = []
        if self.current is not None:
            tr = self.trackers.get(self.current)
            if tr is None:
                parts.append(f"{self.current} running")
            else:
                rate = tr.seconds_per_run(now) or study_rate
                left = None if rate is None else (tr.total - tr.ended) * rate
                parts.append(f"{self.current} {tr.ended}/{'' if tr.final else '~'}{tr.total} runs, "
                             f"~{format_duration(left)} left")
        parts.append(f"study {done}/{'~' if estimated else ''}{total} runs, ~{format_duration(left_total)} left")
        return "lmpcc reproduce: " + " | ".join(parts)

    def refresh(self) -> None:
        """Show :meth:`status` (in place on a terminal)."""
        if not self.enabled:
            return
        if self._tty():
            self.out.write("\r" + self.status() + "\x1b[K")
            self._shown = True
        else:
            self.out.write(self.status() + "\n")
        self.out.flush()

    def write(self, text: str) -> None:
        """A line that stays (a stage's end, a note), above the progress line."""
        if self._shown:
            self.out.write("\r\x1b[K")
            self._shown = False
        self.out.write(text + "\n")
        self.out.flush()
        if self.enabled and self._tty() and self.current is not None:
            self.refresh()

    def close(self) -> None:
        if self._shown:
            self.out.write("\r\x1b[K")
            self.out.flush()
            self._shown = False

    def _tty(self) -> bool:
        isatty = getattr(self.out, "isatty", None)
        return bool(isatty and isatty())


def _runs_in(result: Mapping[str, Any] | None) -> int:
    """The runs a stored stage result holds: a sweep's counts, the closed loops' rows, the collected runs."""
    if not isinstance(result, Mapping):
        return 0
    if "runs_done" in result:
        return int(sum(result.get(k) or 0 for k in ("runs_cached", "runs_done", "runs_error")))
    for key in ("rows", "runs"):
        if isinstance(result.get(key), list):
            return len(result[key])
    return 0
