"""The Markdown pages' generated tables: every number a page shows from ``results/`` is written
there by the report, never by hand, so a page cannot drift from the committed results.

A page marks each generated table with a block naming the table and the folder it reads::

    <!-- synih.report results: results/cpu -->
    ...the table, as format_results writes it...
    <!-- /synih.report -->

Tables: ``results`` (a profile's results, ``results/<profile>``), ``arms`` (that profile and
its ``results/<profile>-<arm>/`` folders beside it), ``curves`` (learning curves) and
``nvs_metrics`` (synthesizer records); folders are relative to the repository root. The pages are
``README.md`` and ``docs/*.md``.

    python -m synih.report --pages            # rewrite every block from results/
    python -m synih.report --pages --check    # name each block that differs (exit status 1)
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

from synih import arms_report, records_report, report
from synih.files import write_text


def _results(folder: Path) -> str:
    return report.format_results(report.load_results(folder))


def _arms(folder: Path) -> str:
    return arms_report.arms_table(arms_report.arm_rows(arms_report.load_arms(folder.parent, folder.name)))


def _curves(folder: Path) -> str:
    return records_report.curve_table(records_report.load_curves(folder))


def _nvs_metrics(folder: Path) -> str:
    return records_report.nvs_metrics_table(records_report.load_nvs_metrics(folder))


TABLES: dict[str, Callable[[Path], str]] = {
    "results": _results, "arms": _arms, "curves": _curves, "nvs_metrics": _nvs_metrics,
}
OPEN = re.compile(r"^<!-- synih\.report (?P<table>[\w-]+): (?P<folder>\S+) -->$")
CLOSE = "<!-- /synih.report -->"


def pages(root: str | Path) -> list[Path]:
    """The pages that may hold blocks: ``README.md`` and ``docs/*.md`` under ``root``."""
    root = Path(root)
    return [p for p in [root / "README.md", *sorted((root / "docs").glob("*.md"))] if p.is_file()]


def blocks(text: str, page: str = "page") -> list[tuple[str, str, int, int]]:
    """(table, folder, first line, end line) of each block in ``text``: the lines strictly between
    its markers are ``lines[first:end]``. A marker that does not parse, an unknown table, a block
    left open or a stray close is a ValueError naming the page and line."""
    out, lines, start = [], text.split("\n"), None
    for i, line in enumerate(lines):
        if line.startswith("<!-- synih.report"):
            m = OPEN.match(line)
            if start is not None:
                raise ValueError(f"{page}:{i + 1}: a block opens inside the block of line {start[2] + 1}")
            if not m:
                raise ValueError(f"{page}:{i + 1}: expected '<!-- synih.report TABLE: FOLDER -->', got {line!r}")
            if m["table"] not in TABLES:
                raise ValueError(f"{page}:{i + 1}: unknown table {m['table']!r}; expected one of {', '.join(TABLES)}")
            start = (m["table"], m["folder"], i)
        elif line == CLOSE:
            if start is None:
                raise ValueError(f"{page}:{i + 1}: {CLOSE} without a block to close")
            out.append((start[0], start[1], start[2] + 1, i))
            start = None
    if start is not None:
        raise ValueError(f"{page}:{start[2] + 1}: block {start[0]}: {start[1]} is never closed ({CLOSE})")
    return out


def render(text: str, root: str | Path, page: str = "page") -> str:
    """``text`` with every block's content regenerated from the folders under ``root``."""
    lines = text.split("\n")
    for table, folder, first, end in reversed(blocks(text, page)):
        lines[first:end] = TABLES[table](Path(root) / folder).split("\n")
    return "\n".join(lines)


def write_pages(root: str | Path = ".") -> list[Path]:
    """Rewrite the blocks of every page under ``root`` (atomically); returns the pages changed."""
    changed = []
    for path in pages(root):
        text = path.read_text()
        new = render(text, root, str(path.relative_to(root)))
        if new != text:
            write_text(path, new)
            changed.append(path)
    return changed


def check_pages(root: str | Path = ".") -> list[str]:
    """One line per block whose content differs from what the report writes now (empty: all agree)."""
    problems = []
    for path in pages(root):
        name = str(path.relative_to(root))
        text = path.read_text()
        lines = text.split("\n")
        for table, folder, first, end in blocks(text, name):
            if lines[first:end] != TABLES[table](Path(root) / folder).split("\n"):
                problems.append(f"{name}:{first}: block '{table}: {folder}' differs from what the report writes "
                                "(python -m synih.report --pages rewrites it)")
    return problems
