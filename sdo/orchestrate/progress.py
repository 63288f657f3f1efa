"""Progress reporting: rich bars (a bar per stage and per running run, its phase, env-steps/s and ETA)
on a TTY, plain throttled lines otherwise (``SDO_PROGRESS_EVERY`` seconds apart, default 15); the plan
table and the end-of-study summary.

A stage tells its phase through ``ctx.progress(done, total, phase=..., unit=..., sps=...)``:
``compiling`` (building the XLA program), ``training``, ``evaluating``; ``unit`` names what ``done``
counts (``env-steps`` for PPO) and ``sps`` is the measured rate per run in that unit."""
from __future__ import annotations

import os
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
        from rich.console import Console  # local: rich loads only when printing to a terminal
        from rich.table import Table  # local: rich loads only when printing to a terminal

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


def _n(v: float) -> str:
    return f"{v:,.0f}" if abs(v) >= 100 else f"{v:.3g}"


def _eta(s: float) -> str:
    s = int(round(s))
    return f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s"


class _RunState:
    __slots__ = ("stage", "phase", "done", "total", "unit", "rate", "t0", "d0")

    def __init__(self, stage: str):
        self.stage, self.phase, self.done, self.total, self.unit = stage, "starting", 0.0, None, "steps"
        self.rate: float | None = None
        self.t0: float | None = None
        self.d0 = 0.0


def _phase_of(info: dict, done: float) -> str:
    return str(info.get("phase") or ("running" if done else "starting"))


class PlainReporter:
    """Progress as plain lines (CI, ``nohup``, ``| tee``): per stage, one line when its runs enter a
    new phase (``compiling``, ``training``, ``evaluating``; the driver adds ``writing``), and while they
    stay in it at most one line every ``every`` seconds, e.g.

        [formal] training 6 runs: 2,048/4,096 env-steps each, 410 env-steps/s a run, ETA 5s

    The rate is the stage's measured one (``info['sps']``, the learner's own timing without compile
    time) where given, else the progress since the phase began; the ETA divides what is left by it.
    A line identical to the stage's previous one is never printed again."""

    def __init__(self, stream: TextIO = sys.stdout, every: float | None = None, clock=time.monotonic):
        self.stream = stream
        self.every = float(os.environ.get("SDO_PROGRESS_EVERY", "15")) if every is None else every
        self.clock = clock
        self._runs: dict[str, _RunState] = {}
        self._active: dict[str, set[str]] = {}  # stage -> keys of its running runs
        self._last_t: dict[str, float] = {}
        self._last_line: dict[str, str] = {}
        self._last_phase: dict[str, str] = {}
        self._last_done: dict[str, float] = {}

    def _w(self, s: str) -> None:
        self.stream.write(s + "\n")
        self.stream.flush()

    def begin(self, plan) -> None:
        c = plan.counts()
        self._w(f"study {plan.study.name}: {len(plan.runs)} runs (" + ", ".join(f"{v} {k}" for k, v in sorted(c.items())) + ")")

    def stages(self, plan) -> None:
        pass

    def run_started(self, run) -> None:
        self._runs[run.key] = _RunState(run.stage)
        self._active.setdefault(run.stage, set()).add(run.key)
        self._w(f"[{run.stage}] {run.key} start: {run.condition or '-'} seed={run.seed} {_fmt_params(run.params)}".rstrip())

    def run_progress(self, run, done: float, total: float | None, info: dict) -> None:
        t = self.clock()
        rs = self._runs.get(run.key)
        if rs is None:
            rs = self._runs[run.key] = _RunState(run.stage)
            self._active.setdefault(run.stage, set()).add(run.key)
        phase = _phase_of(info, done)
        if phase != rs.phase:
            rs.phase, rs.t0, rs.d0, rs.rate = phase, t, float(done), None
        rs.done, rs.total, rs.unit = float(done), total, str(info.get("unit", rs.unit))
        if isinstance(info.get("sps"), (int, float)) and info["sps"] > 0:
            rs.rate = float(info["sps"])
        elif rs.t0 is not None and t > rs.t0 and done > rs.d0:
            rs.rate = (done - rs.d0) / (t - rs.t0)
        stage = run.stage
        new_phase = self._last_phase.get(stage) != phase
        if not new_phase and t - self._last_t.get(stage, -1e18) < self.every:
            return
        line = self._stage_line(stage, phase)
        if line == self._last_line.get(stage):
            return
        lead = min((self._runs[k].done for k in self._active.get(stage, ()) if self._runs[k].phase == phase), default=0.0)
        if not new_phase and lead == self._last_done.get(stage):
            return  # no run of the stage moved since its last line: a new rate alone is not news
        self._last_done[stage] = lead
        self._last_t[stage], self._last_line[stage], self._last_phase[stage] = t, line, phase
        self._w(line)

    def _stage_line(self, stage: str, phase: str) -> str:
        active = sorted(self._active.get(stage, ()))
        rs = [self._runs[k] for k in active if self._runs[k].phase == phase]
        n = len(active)
        head = f"[{stage}] {phase}" + (f" {n} runs" if n > 1 else "")
        if not rs:
            return head
        r0 = min(rs, key=lambda r: r.done)
        unit = r0.unit
        if phase in ("compiling", "evaluating", "starting"):
            return head
        prog = f"{_n(r0.done)}/{_n(r0.total) if r0.total else '?'} {unit}" + (" each" if n > 1 else "")
        rates = [r.rate for r in rs if r.rate]
        rate = min(rates) if rates else None
        tail = ""
        if rate:
            tail = f", {_n(rate)} {unit}/s" + (" a run" if n > 1 else "")
            if r0.total:
                tail += f", ETA {_eta(max(r0.total - r0.done, 0) / rate)}"
        return f"{head}: {prog}{tail}"

    def run_finished(self, run, status: str, reason: str | None) -> None:
        self._active.get(run.stage, set()).discard(run.key)
        self._runs.pop(run.key, None)
        self._w(f"[{run.stage}] {run.key} {status}" + (f": {reason}" if reason else ""))

    def message(self, s: str) -> None:
        self._w(s)

    def close(self) -> None:
        pass


class RichReporter(PlainReporter):
    def __init__(self, stream: TextIO = sys.stdout):
        super().__init__(stream)
        from rich.console import Console  # local: rich loads only when printing to a terminal
        from rich.progress import (  # local: rich loads only when printing to a terminal
            BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn, TimeRemainingColumn)
        from rich.text import Text  # local: rich loads only when printing to a terminal

        class Speed(ProgressColumn):
            def render(self, task):
                rate = task.fields.get("rate") or task.speed
                return Text(f"{_n(rate)} {task.fields.get('unit', 'steps')}/s" if rate else "", style="cyan")

        self.console = Console(file=stream)
        self.prog = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), Speed(),
                             TimeRemainingColumn(), console=self.console, transient=False)
        self.prog.start()
        self._stage_task: dict[str, int] = {}
        self._run_task: dict[str, int] = {}
        self._run_label: dict[str, str] = {}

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
        label = f"  {run.stage} {run.key[:8]} {run.condition} s{run.seed}"
        self._run_label[run.key] = label
        self._run_task[run.key] = self.prog.add_task(f"{label} · starting", total=None)

    def run_progress(self, run, done, total, info) -> None:
        tid = self._run_task.get(run.key)
        if tid is not None:
            phase = _phase_of(info, done)
            rate = info.get("sps") if isinstance(info.get("sps"), (int, float)) else None
            self.prog.update(tid, completed=done, total=total, description=f"{self._run_label[run.key]} · {phase}",
                             rate=rate, unit=str(info.get("unit", "steps")))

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


def print_summary(plan, stream: TextIO = sys.stdout, err: TextIO | None = None) -> None:
    """The stage table on `stream`, then one `failed: ...` line per failed run on `err` (stderr for the
    CLI, so that a script sending stdout elsewhere still shows why a run failed)."""
    err = stream if err is None else err
    rows = []
    for sp in plan.stages.values():
        c: dict[str, int] = {}
        for r in sp.runs:
            c[r.status] = c.get(r.status, 0) + 1
        rows.append([sp.name, sp.kind, sp.status, str(len(sp.runs)), str(c.get("done", 0)), str(c.get("failed", 0)),
                     ", ".join(f"{k}={v}" for k, v in sorted(sp.lock["locked"].items())) if sp.lock else ""])
    head = ["stage", "kind", "status", "runs", "done", "failed", "locked"]
    if stream.isatty():
        from rich.console import Console  # local: rich loads only when printing to a terminal
        from rich.table import Table  # local: rich loads only when printing to a terminal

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
            err.write(f"failed: {r.stage} {r.key} ({r.condition or '-'} seed {r.seed}): {reason}\n")
