"""Result tables that fit the terminal.

A column that identifies a run (id, algo, env, seed, status) or is the point of the
table is never cut; the least important of the others are left out, and the caption
says which, until the rest fits. Cells wrap at spaces, never inside a word; nothing
ends in "…". The head of a report.md table is here too (`markdown_table_head`).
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

    def widest(self) -> int:
        return max(cell_len(text) for text in (self.header, *self.cells))

    def narrowest(self) -> int:
        """The longest word: as narrow as the column gets without breaking a word."""
        return max(cell_len(word) for text in (self.header, *self.cells) for word in text.split())


def fitted_table(console: Console, title: str, columns: list[Column]) -> Table:
    """A table of `columns` no wider than `console`, leaving out low-priority columns.

    Columns wrap at spaces (a header "final eval" over two lines, a name) when that makes
    the rest fit; rich would squeeze them further and break words, so their widths are
    set here, each at least its longest word.
    """
    shown = [c for c in columns if c.priority == 0]
    for candidate in sorted((c for c in columns if c.priority > 0), key=lambda c: c.priority):
        trial = [c for c in columns if c in shown or c is candidate]
        if _slack(console, title, trial) >= 0:
            shown = trial
    left_out = [c.header for c in columns if c not in shown]
    table = _table(title, shown, left_out)
    if _natural(console, table) <= console.width:
        return table
    slack = _slack(console, title, shown)
    if slack < 0:  # even the essential columns do not fit: rich folds them, never cuts
        return _table(title, shown, left_out, folding=True)
    return _table(title, shown, left_out, _wrapped_widths(shown, slack))


def _natural(console: Console, table: Table) -> int:
    # Measured unbounded: rich reports a table squeezed to the console as fitting it.
    return console.measure(table, options=console.options.update_width(10**6)).maximum


def _slack(console: Console, title: str, columns: list[Column]) -> int:
    """Width to spare with every column at its longest word (negative: does not fit)."""
    gaps = _natural(console, _table(title, columns, [])) - sum(c.widest() for c in columns)
    return console.width - gaps - sum(c.narrowest() for c in columns)


def _wrapped_widths(columns: list[Column], slack: int) -> list[int | None]:
    """Each column at its longest word, then `slack` spent on the columns that need the
    least to stay on one line (a two-word header before a long name)."""
    widths = [c.narrowest() for c in columns]
    for i in sorted(range(len(columns)), key=lambda i: columns[i].widest() - widths[i]):
        grow = min(columns[i].widest() - widths[i], slack)
        widths[i] += grow
        slack -= grow
    return list(widths)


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
            no_wrap=not (widths or folding),
            overflow="fold",  # a word longer than the screen breaks over lines, never "…"
        )
    for row in zip(*(c.cells for c in columns), strict=True):
        table.add_row(*row)
    return table


def markdown_table_head(title: str, head: list[str]) -> list[str]:
    """A report.md section's table under its `### title`: the header row and the rule,
    the first column left-aligned (names), the others right-aligned (numbers)."""
    rule = "|---|" + "---:|" * (len(head) - 1)
    return ["", f"### {title}", "", "| " + " | ".join(head) + " |", rule]
