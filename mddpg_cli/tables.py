"""Result tables that fit the terminal.

A column that identifies a run (id, algo, env, seed, status) or is the point of the
table is never cut; the least important of the others are left out, and the caption
says which, until the rest fits. Free text wraps at its spaces. Nothing ends in "…".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from rich import box
from rich.cells import cell_len
from rich.console import Console
from rich.table import Table


@dataclass
class Column:
    header: str
    cells: list[str]
    # 0: always shown (it identifies a run or is the point of the table); otherwise the
    # column with the highest number is the first left out when the table is too wide.
    priority: int = 0
    justify: Literal["left", "right"] = "left"
    # Cells of unbounded length (env ids, names) may break over lines if nothing else is
    # left to drop; short bounded ones (ids, algos, statuses) never need to.
    wraps: bool = False

    def widest(self) -> int:
        return max(cell_len(text) for text in (self.header, *self.cells))

    def narrowest(self) -> int:
        """The longest word: as narrow as the column gets without breaking a word."""
        return max(cell_len(word) for text in (self.header, *self.cells) for word in text.split())


def fitted_table(console: Console, title: str, columns: list[Column]) -> Table:
    """A table of `columns` no wider than `console`, leaving out low-priority columns.

    Free-text columns wrap at their spaces when that makes the rest fit; rich would
    squeeze them further and break words, so their widths are set here.
    """
    shown = list(columns)
    left_out: list[str] = []
    while True:
        table = _table(title, shown, left_out)
        natural = console.measure(table, options=console.options.update_width(10**6)).maximum
        if natural <= console.width:
            return table
        gaps = natural - sum(c.widest() for c in shown)  # padding and dividers
        slack = console.width - gaps - sum(c.narrowest() if c.wraps else c.widest() for c in shown)
        if slack >= 0:
            return _table(title, shown, left_out, _wrapped_widths(shown, slack))
        optional = [c for c in shown if c.priority > 0]
        if not optional:  # only essential columns: let rich fold them rather than cut them
            return _table(title, shown, left_out, folding=True)
        drop = max(optional, key=lambda c: c.priority)
        shown.remove(drop)
        left_out.insert(0, drop.header)


def _wrapped_widths(columns: list[Column], slack: int) -> list[int | None]:
    """Each free-text column at its longest word plus a share of `slack` by its length."""
    spare = [c.widest() - c.narrowest() if c.wraps else 0 for c in columns]
    total = sum(spare) or 1
    return [
        c.narrowest() + slack * extra // total if c.wraps else None
        for c, extra in zip(columns, spare, strict=True)
    ]


def _table(
    title: str,
    columns: list[Column],
    left_out: list[str],
    widths: list[int | None] | None = None,
    *,
    folding: bool = False,
) -> Table:
    caption = (
        f"left out at this width: {', '.join(left_out)} (--format json has them)"
        if left_out
        else None
    )
    table = Table(
        title=title,
        caption=caption,
        box=box.SIMPLE_HEAD,
        show_edge=False,
        pad_edge=False,
        title_justify="left",
        caption_justify="left",
        padding=(0, 1, 0, 0),  # with the blank divider: two spaces between columns
    )
    for column, width in zip(columns, widths or [None] * len(columns), strict=True):
        table.add_column(
            column.header,
            justify=column.justify,
            width=width,
            no_wrap=not (column.wraps or folding),
            overflow="fold",  # what must give way breaks over lines instead of ending in "…"
        )
    for row in zip(*(c.cells for c in columns), strict=True):
        table.add_row(*row)
    return table
