"""The campaign's progress: flights done, failed, and the time left. A rich progress bar on a
terminal; in a log (not a terminal) one plain line per finished flight, no bar redraws."""

from __future__ import annotations

import time

from sim.sweep.outcome import why_failed


def eta_s(done: int, total: int, elapsed_s: float) -> float | None:
    """The time left at the pace so far (None before the first flight ends)."""
    if done <= 0 or elapsed_s <= 0:
        return None
    return elapsed_s / done * max(total - done, 0)


def _clock(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    minutes, s = divmod(int(round(seconds)), 60)
    hours, m = divmod(minutes, 60)
    return f"{hours}:{m:02d}:{s:02d}" if hours else f"{m}:{s:02d}"


def _label(record: dict) -> str:
    variant = record.get("variant")
    return f"seed {record['seed']}" + (f" [{variant}]" if variant else "")


class Progress:
    """Counts the flights of this run as their records arrive, and shows them."""

    def __init__(self, console, total: int) -> None:
        self.console = console
        self.total = total
        self.ok = self.failed = 0
        self.t0 = time.monotonic()
        self._bar = None
        if console.is_terminal:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.progress import Progress as Bar

            self._bar = Bar(TextColumn("[bold]flights"), BarColumn(), MofNCompleteColumn(),
                            TextColumn("{task.fields[tally]}"), TimeElapsedColumn(),
                            TimeRemainingColumn(), console=console)
            self._task = self._bar.add_task("flights", total=total, tally="")

    def __enter__(self) -> Progress:
        if self._bar is not None:
            self._bar.start()
        return self

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.stop()

    def done(self, record: dict) -> None:
        if record.get("success"):
            self.ok += 1
        else:
            self.failed += 1
        if self._bar is not None:
            if not record.get("success"):
                self._bar.console.print(f"[red]{_label(record)} failed[/red]: "
                                        f"{why_failed(record)}  ({record['replay']})")
            self._bar.update(self._task, advance=1,
                             tally=f"[green]{self.ok} ok[/green] [red]{self.failed} failed[/red]")
            return
        n = self.ok + self.failed
        verdict = "ok" if record.get("success") else f"FAILED: {why_failed(record)}"
        left = eta_s(n, self.total, time.monotonic() - self.t0)
        self.console.print(f"[{n}/{self.total}] {_label(record)} {verdict}; {self.ok} ok, "
                           f"{self.failed} failed, about {_clock(left)} left",
                           markup=False, highlight=False, soft_wrap=True)
