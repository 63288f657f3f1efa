"""Progress reporting: rich bars (a bar per stage and per running run, steps/s and ETA) on a TTY,
plain rate-limited lines otherwise; the plan table and the end-of-study summary."""
from __future__ import annotations

import sys
import time
from typing import TextIO


def _fmt_params(p: dict) -> str:
    return ",".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in p.items())


def plan_rows(plan) -> list[list[str]]:
    rows = []
    for r in plan.runs:
        res = r.resources
        rows.append([r.key or "?", r.stage, r.kind, r.condition or "-", str(r.seed),
                     ("r%d " % r.round if r.round else "") + (_fmt_params(r.params) or "-"), r.status,
                     f"gpu={res['num_gpus']:g} cpu={res['num_cpus']:g} group={res['group_size']}"])
    return rows


HEADER = ["key", "stage", "kind", "condition", "seed", "params", "status", "resources"]


def print_plan(plan, stream: TextIO = sys.stdout) -> None:
    rows = plan_rows(plan)
    if stream.isatty():
        from rich.console import Console
        from rich.table import Table

        t = Table(title=f"study {plan.study.name}: {len(rows)} runs", show_lines=False)
        for h in HEADER:
            t.add_column(h)
        for row in rows:
            t.add_row(*row)
        Console(file=stream).print(t)
    else:
        widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(HEADER)]
        stream.write("  ".join(h.ljust(w) for h, w in zip(HEADER, widths)).rstrip() + "\n")
        for row in rows:
            stream.write("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() + "\n")
    for sp in plan.stages.values():
        extra = f" lock={sp.lock_path}" if sp.lock_path else ""
        stream.write(f"stage {sp.name} ({sp.kind}): {sp.status}, {len(sp.runs)} runs{extra}\n")
    c = plan.counts()
    stream.write("total: " + ", ".join(f"{v} {k}" for k, v in sorted(c.items())) + "\n")


class PlainReporter:
    """Lines like ``[pretrain] 3f2a..: step 40/100 (12.5 steps/s, ETA 5s)`` at most every ``every`` s."""

    def __init__(self, stream: TextIO = sys.stdout, every: float = 5.0):
        self.stream = stream
        self.every = every
        self._last: dict[str, float] = {}
        self._t0: dict[str, tuple[float, float]] = {}

    def _w(self, s: str) -> None:
        self.stream.write(s + "\n")
        self.stream.flush()

    def begin(self, plan) -> None:
        c = plan.counts()
        self._w(f"study {plan.study.name}: {len(plan.runs)} runs (" + ", ".join(f"{v} {k}" for k, v in sorted(c.items())) + ")")

    def stages(self, plan) -> None:
        pass

    def run_started(self, run) -> None:
        self._t0[run.key] = (time.monotonic(), None)
        self._w(f"[{run.stage}] {run.key} start: {run.condition or '-'} seed={run.seed} {_fmt_params(run.params)}".rstrip())

    def run_progress(self, run, done: float, total: float | None, info: dict) -> None:
        t = time.monotonic()
        t0, d0 = self._t0.get(run.key, (t, None))
        if d0 is None:
            self._t0[run.key] = (t, done)
            d0 = done
        if t - self._last.get(run.key, 0.0) < self.every and not (total and done >= total):
            return
        self._last[run.key] = t
        rate = (done - d0) / (t - t0) if t > t0 else 0.0
        eta = f", ETA {int((total - done) / rate)}s" if total and rate > 0 else ""
        extra = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in info.items())
        self._w(f"[{run.stage}] {run.key}: step {done:g}/{total if total is not None else '?'} "
                f"({rate:.1f} steps/s{eta}) {extra}".rstrip())

    def run_finished(self, run, status: str, reason: str | None) -> None:
        self._w(f"[{run.stage}] {run.key} {status}" + (f": {reason}" if reason else ""))

    def message(self, s: str) -> None:
        self._w(s)

    def close(self) -> None:
        pass


class RichReporter(PlainReporter):
    def __init__(self, stream: TextIO = sys.stdout):
        super().__init__(stream)
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn, TimeRemainingColumn
        from rich.text import Text

        class Speed(ProgressColumn):
            def render(self, task):
                return Text(f"{task.speed:.1f} steps/s" if task.speed else "", style="cyan")

        self.console = Console(file=stream)
        self.prog = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), Speed(),
                             TimeRemainingColumn(), console=self.console, transient=False)
        self.prog.start()
        self._stage_task: dict[str, int] = {}
        self._run_task: dict[str, int] = {}

    def _w(self, s: str) -> None:
        self.console.print(s, highlight=False, markup=False)

    def stages(self, plan) -> None:
        for sp in plan.stages.values():
            n = len(sp.runs)
            done = sum(r.status in ("done", "failed") for r in sp.runs)
            if sp.name not in self._stage_task:
                self._stage_task[sp.name] = self.prog.add_task(f"stage {sp.name}", total=max(n, 1), completed=done)
            else:
                self.prog.update(self._stage_task[sp.name], total=max(n, 1), completed=done)

    def run_started(self, run) -> None:
        self._run_task[run.key] = self.prog.add_task(f"  {run.stage} {run.key[:8]} {run.condition} s{run.seed}", total=None)

    def run_progress(self, run, done, total, info) -> None:
        tid = self._run_task.get(run.key)
        if tid is not None:
            self.prog.update(tid, completed=done, total=total)

    def run_finished(self, run, status, reason) -> None:
        tid = self._run_task.pop(run.key, None)
        if tid is not None:
            self.prog.remove_task(tid)
        if status != "done":
            self._w(f"[{run.stage}] {run.key} {status}" + (f": {reason}" if reason else ""))

    def close(self) -> None:
        self.prog.stop()


def make_reporter(stream: TextIO = sys.stdout):
    return RichReporter(stream) if stream.isatty() else PlainReporter(stream)


def print_summary(plan, stream: TextIO = sys.stdout) -> None:
    rows = []
    for sp in plan.stages.values():
        c: dict[str, int] = {}
        for r in sp.runs:
            c[r.status] = c.get(r.status, 0) + 1
        rows.append([sp.name, sp.kind, sp.status, str(len(sp.runs)), str(c.get("done", 0)), str(c.get("failed", 0)),
                     ", ".join(f"{k}={v}" for k, v in sorted(sp.lock["locked"].items())) if sp.lock else ""])
    head = ["stage", "kind", "status", "runs", "done", "failed", "locked"]
    if stream.isatty():
        from rich.console import Console
        from rich.table import Table

        t = Table(title="summary")
        for h in head:
            t.add_column(h)
        for row in rows:
            t.add_row(*row)
        Console(file=stream).print(t)
    else:
        widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(head)]
        stream.write("  ".join(h.ljust(w) for h, w in zip(head, widths)).rstrip() + "\n")
        for row in rows:
            stream.write("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() + "\n")
    for r in plan.runs:
        if r.status == "failed":
            reason = plan.store.run(r.key).status().get("reason", "")
            stream.write(f"failed: {r.stage} {r.key} ({r.condition or '-'} seed {r.seed}): {reason}\n")
