"""Rich progress for `spmdaq measure`: the step being run and a per-iteration MIIC table."""

from __future__ import annotations

from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table


def miic_table(rows: list[tuple]) -> Table:
    table = Table(title="MIIC tracking error (steady-state copies)", expand=False)
    for col in ("k", "in-band", "full band", "max", "normal load", "bins updated", "verdict"):
        table.add_column(col, justify="right")
    for row in rows:
        table.add_row(*row)
    return table


class MeasureView:
    """A `reporter(kind, payload)` for the plan runner, drawing with rich."""

    def __init__(self, max_iterations: int, console: Console | None = None):
        self.console = console or Console(stderr=True)
        self.progress = Progress(TextColumn("{task.description}"), BarColumn(),
                                 TextColumn("{task.completed}/{task.total}"),
                                 TimeElapsedColumn(), console=self.console)
        self.step = self.progress.add_task("starting", total=None)
        self.miic = self.progress.add_task("MIIC iterations", total=max_iterations + 1)
        self.rows: list[tuple] = []
        self.live = Live(self._render(), console=self.console, refresh_per_second=4,
                         transient=False)

    def _render(self) -> Group:
        return Group(self.progress, miic_table(self.rows))

    def __enter__(self) -> MeasureView:
        self.live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.live.update(self._render())
        self.live.__exit__(*exc)
        self.console.line()  # the summary line that follows starts on a line of its own

    def __call__(self, kind: str, payload: Any) -> None:
        if kind == "step":
            self.progress.update(self.step, description=str(payload))
        elif kind == "warning":
            self.console.print(f"[yellow]warning:[/] {payload}")
        elif kind == "miic":
            m = payload.metrics
            self.rows.append((str(payload.iteration), f"{m.in_band:.2%}", f"{m.full_band:.2%}",
                              f"{m.max_error:.2%}", f"{m.dc_error:+.2%}",
                              str(int(payload.update_mask.sum())), str(payload.verdict)))
            self.progress.advance(self.miic)
        elif kind == "analysis":
            self.progress.update(self.step, description=str(payload))
        self.live.update(self._render())
