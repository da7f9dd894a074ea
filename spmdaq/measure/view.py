"""The operator's view of `spmdaq measure`: live progress while it runs, the result at the end.

While running (stderr): a spinner with the step being done (calibration, approach, MIIC probe,
plays, analysis) and its elapsed time; once MIIC iterates, a bar of iterations k/N and the
per-iteration error table. Nothing shows a count it does not know (no "0/None").

At the end (stdout, `result_lines`): both moduli with their uncertainty (the `_std` fields of
the summary when present), the viscoelastic model and its parameters, the range of J(t), the
calibration used and the record path, i.e. what the run exists for.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table


def miic_table(rows: list[tuple]) -> Table:
    table = Table(title="MIIC tracking error (steady-state copies)", expand=False)
    for col in ("k", "in-band", "full band", "max", "normal load", "bins updated", "verdict"):
        table.add_column(col, justify="right")
    for row in rows:
        table.add_row(*row)
    return table


class MeasureView:
    """A `reporter(kind, payload)` for the plan runner, drawing with rich on `console`.

    Kinds: "step" and "analysis" (text of the step now running: spinner + elapsed time),
    "miic" (one MIIC iteration: a table row, the iteration bar advances), "warning".
    """

    def __init__(self, max_iterations: int, console: Console | None = None):
        self.console = console or Console(stderr=True)
        self.steps = Progress(SpinnerColumn(), TextColumn("{task.description}"),
                              TimeElapsedColumn(), console=self.console)
        self.step = self.steps.add_task("starting", total=None)
        self.iterations = Progress(TextColumn("{task.description}"), BarColumn(),
                                   MofNCompleteColumn(), TimeElapsedColumn(),
                                   console=self.console)
        self.miic = self.iterations.add_task("MIIC iterations", total=max_iterations + 1,
                                             visible=False, start=False)
        self.rows: list[tuple] = []
        self.live = Live(self._render(), console=self.console, refresh_per_second=4,
                         transient=False)

    def _render(self) -> Group:
        parts: list[Any] = [self.steps]
        if self.rows:
            parts += [self.iterations, miic_table(self.rows)]
        return Group(*parts)

    def __enter__(self) -> MeasureView:
        self.live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if exc and exc[0] is None:
            self.steps.update(self.step, description="done", total=1, completed=1)
            if self.rows:  # MIIC ended (converged or stopped): the bar shows what it took
                done = len(self.rows)
                self.iterations.update(self.miic, total=done, completed=done)
        self.steps.stop_task(self.step)
        self.live.update(self._render())
        self.live.__exit__(*exc)
        self.console.line()  # what follows starts on a line of its own

    def __call__(self, kind: str, payload: Any) -> None:
        if kind in ("step", "analysis"):
            self.steps.reset(self.step, description=str(payload), total=None)
        elif kind == "warning":
            self.console.print(f"[yellow]warning:[/] {payload}")
        elif kind == "miic":
            m = payload.metrics
            self.rows.append((str(payload.iteration), f"{m.in_band:.2%}", f"{m.full_band:.2%}",
                              f"{m.max_error:.2%}", f"{m.dc_error:+.2%}",
                              str(int(payload.update_mask.sum())), str(payload.verdict)))
            if not self.iterations.tasks[0].started:
                self.iterations.start_task(self.miic)
            self.iterations.update(self.miic, visible=True, advance=1)
            self.steps.update(self.step, description=f"MIIC: iteration {payload.iteration} "
                                                     f"({payload.verdict})")
        self.live.update(self._render(), refresh=True)  # reports are rare: show each one


# ------------------------------------------------------------------------ the result


class CountProgress:
    """`progress(done, n)`: a rich bar of `label` with done/n, ETA and elapsed time, on
    stderr (or `console`), started at the first call; nothing with `quiet`. A context
    manager: the bar stops on exit. The map and vendor-map analyses report through it."""

    def __init__(self, label: str, quiet: bool = False, console: Console | None = None):
        self.label = label
        self.quiet = quiet
        self.console = console
        self._bar: Progress | None = None
        self._task = None

    def __enter__(self) -> CountProgress:
        return self

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.stop()

    def __call__(self, done: int, n: int) -> None:
        if self.quiet:
            return
        if self._bar is None:
            self._bar = Progress(TextColumn(self.label), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("ETA"), TimeRemainingColumn(),
                                 TimeElapsedColumn(),
                                 console=self.console or Console(stderr=True))
            self._bar.start()
            self._task = self._bar.add_task(self.label, total=n)
        self._bar.update(self._task, completed=done)


def _num(x: Any) -> float | None:
    return float(x) if isinstance(x, int | float) and math.isfinite(x) else None


def _pm(value: Any, std: Any, scale: float, unit: str, digits: int = 1) -> str:
    """'617.3 ± 29.9 kPa' (value and std divided by `scale`), or 'n/a'."""
    v = _num(value)
    if v is None:
        return "n/a"
    s = _num(std)
    text = f"{v / scale:.{digits}f}"
    if s is not None:
        text += f" ± {s / scale:.{digits}f}"
    return f"{text} {unit}"


def _sci(value: Any, std: Any = None) -> str:
    v = _num(value)
    if v is None:
        return "n/a"
    s = _num(std)
    return f"{v:.4e}" + (f" ± {s:.2e}" if s is not None else "")


def _param_text(value: Any) -> str:
    if isinstance(value, Mapping):
        return ", ".join(f"{k} {_param_text(v)}" for k, v in value.items())
    if isinstance(value, Sequence) and not isinstance(value, str):
        return "[" + ", ".join(_param_text(v) for v in value) + "]"
    v = _num(value)
    return f"{v:.4g}" if v is not None else str(value)


def result_lines(out: Mapping[str, Any]) -> list[str]:
    """The result of a `spmdaq measure` summary (its --json dict) as plain text lines.

    Moduli in kPa with their 1-sigma uncertainty where the summary has `*_std`; the Prony
    series (J0, Ji in 1/Pa, tau_i in s, with std); the model kind and parameters; J(t) over
    its time range; the calibration used; the record path.
    """
    lines: list[str] = ["result"]
    moduli = out.get("moduli") or {}
    if moduli:
        lines.append("  instantaneous modulus 1/J(0)  "
                     + _pm(moduli.get("instantaneous"), moduli.get("instantaneous_std"),
                           1e3, "kPa"))
        lines.append("  relaxed modulus 1/J(inf)      "
                     + _pm(moduli.get("relaxed"), moduli.get("relaxed_std"), 1e3, "kPa"))
    else:
        lines.append("  moduli                        n/a (no analysis in this run)")
    prony = out.get("prony") or {}
    if _num(prony.get("J0")) is not None:
        lines.append("  Prony series J(t) = J0 + sum Ji exp(-t/tau_i)")
        lines.append(f"    J0      {_sci(prony['J0'], prony.get('J0_std'))} 1/Pa")
        ji, tau = prony.get("Ji") or [], prony.get("tau_i") or []
        ji_std, tau_std = prony.get("Ji_std") or [], prony.get("tau_std") or []
        for i, (j, t) in enumerate(zip(ji, tau, strict=False)):
            js = ji_std[i] if i < len(ji_std) else None
            ts = tau_std[i] if i < len(tau_std) else None
            lines.append(f"    J{i + 1}      {_sci(j, js)} 1/Pa   tau{i + 1} {_sci(t, ts)} s")
    model = out.get("model") or {}
    if model.get("kind"):
        params = model.get("params") or {}
        lines.append(f"  model   {model['kind']}" + (f": {_param_text(params)}" if params else ""))
    creep = out.get("creep") or {}
    t, j = creep.get("t") or [], [x for x in (creep.get("J") or []) if _num(x) is not None]
    if t and j:
        lines.append(f"  J(t)    {min(j):.4e} .. {max(j):.4e} 1/Pa over t = "
                     f"{t[0] * 1e3:.3g} ms .. {t[-1]:.3g} s")
    cal = out.get("calibration") or {}
    if cal:
        lines.append(f"  calibration ({cal.get('source', '?')})  k = "
                     f"{_param_text(cal.get('spring_constant'))} N/m, invols = "
                     f"{_param_text(cal.get('invols_nm_per_volt'))} nm/V")
    miic = out.get("miic") or {}
    if miic:
        err = miic.get("rms_error") or []
        last = f"{err[-1]:.2%}" if err else "n/a"
        lines.append(f"  MIIC    {miic.get('iterations', len(err))} iterations, in-band error "
                     f"{last} ({miic.get('verdict', '?')})")
        if miic.get("drive_limited"):  # issue 22: what the AO limits let MIIC reach
            best, reach = _num(miic.get("in_band_error")), _num(miic.get("reachable_error"))
            lines.append("  MIIC    drive-limited: the AO limits cut the drive; best in-band "
                         f"error {'n/a' if best is None else f'{best:.2%}'} against z_d, "
                         f"{'n/a' if reach is None else f'{reach:.2%}'} against what they "
                         "allow (record: /miic/limits)")
    lines.append(f"  record  {out.get('record') or 'none (no --out)'}")
    return lines


def print_result(out: Mapping[str, Any], console: Console | None = None) -> None:
    """Print `result_lines(out)` (stdout by default): the last thing `spmdaq measure` shows."""
    console = console or Console(highlight=False)
    for line in result_lines(out):
        console.print(line, markup=False, highlight=False, soft_wrap=True)
