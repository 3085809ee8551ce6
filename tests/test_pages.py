"""synih.pages: every table a page shows from results/ is the report's, between markers."""

from pathlib import Path

import numpy as np
import pytest

from synih.arms_report import arm_rows, arms_table, load_arms
from synih.evaluate import build_results
from synih.pages import blocks, check_pages, write_pages
from synih.report import format_results, load_results, main, publish

ROOT = Path(__file__).resolve().parents[1]


def test_committed_pages_show_the_tables_the_report_writes_from_the_committed_results():
    found = {(table, folder) for page in [ROOT / "README.md", *(ROOT / "docs").glob("*.md")]
             for table, folder, *_ in blocks(page.read_text(), page.name)}
    assert {("results", "results/cpu"), ("arms", "results/cpu"), ("curves", "results/curves"),
            ("nvs_metrics", "results/nvs_prior")} <= found
    assert check_pages(ROOT) == [], "run: python -m synih.report --pages"


def _results_tree(root: Path) -> None:
    """results/cpu (the default arm) and results/cpu-crop of one task, as the eval stage publishes them."""
    seeds, av = [0, 1], np.array([[1, 0], [0, 0]])
    for arm, synih in ((None, [[1, 1], [0, 1]]), ("crop", [[0, 0], [0, 1]])):
        runs = [build_results("can", "av", "fmp", seeds, av, in_hand_source="none"),
                build_results("can", "av_gtih", "fmp", seeds, np.array([[1, 1], [1, 0]]), in_hand_source="render"),
                build_results("can", "av_synih", "fmp", seeds, np.array(synih), av_only=av, in_hand_source="nvs",
                              nvs={"psnr": 21.0, "ssim": 0.8, "ms_per_frame": 5.0, "model": {"av_warp": arm is None}})]
        for r in runs if arm is None else runs[2:]:
            publish(r, root / "results", "cpu", arm)


PAGE = """# Results

Prose stays as written.

<!-- synih.report results: results/cpu -->
| task | AV |
|---|---|
| can | 0.99 ± 0.00 |
<!-- /synih.report -->

Between the tables.
<!-- synih.report arms: results/cpu -->
<!-- /synih.report -->
The end.
"""


def test_the_writer_regenerates_every_block_and_leaves_the_prose(tmp_path, capsys):
    _results_tree(tmp_path)
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "results.md").write_text(PAGE)
    (tmp_path / "README.md").write_text("# Title\n\nNo tables here.\n")

    problems = check_pages(tmp_path)
    assert len(problems) == 2 and all(p.startswith("docs/results.md:") for p in problems)
    assert "'results: results/cpu'" in problems[0] and "'arms: results/cpu'" in problems[1]
    with pytest.raises(SystemExit) as stop:
        main(["--pages", "--check", str(tmp_path)])
    assert stop.value.code == 1 and "docs/results.md" in capsys.readouterr().out

    main(["--pages", str(tmp_path)])
    text = (tmp_path / "docs" / "results.md").read_text()
    results = format_results(load_results(tmp_path / "results" / "cpu"))
    arms = arms_table(arm_rows(load_arms(tmp_path / "results", "cpu")))
    assert text == PAGE.replace("| task | AV |\n|---|---|\n| can | 0.99 ± 0.00 |", results).replace(
        "<!-- synih.report arms: results/cpu -->\n", f"<!-- synih.report arms: results/cpu -->\n{arms}\n")
    assert "0.99" not in text and "| can | crop |" in text
    assert (tmp_path / "README.md").read_text() == "# Title\n\nNo tables here.\n"
    assert check_pages(tmp_path) == [] and write_pages(tmp_path) == []  # a second run changes nothing
    with pytest.raises(SystemExit) as stop:
        main(["--pages", "--check", str(tmp_path)])
    assert stop.value.code == 0


@pytest.mark.parametrize("text, message", [
    ("<!-- synih.report table: results/cpu -->\n<!-- /synih.report -->\n", r"page.md:1: unknown table 'table'"),
    ("a\n<!-- synih.report results: results/cpu -->\nx\n", r"page.md:2: block results: results/cpu is never closed"),
    ("<!-- /synih.report -->\n", r"page.md:1: .* without a block to close"),
    ("<!-- synih.report results results/cpu -->\n<!-- /synih.report -->\n", r"page.md:1: expected '<!-- synih.report"),
    ("<!-- synih.report results: a -->\n<!-- synih.report curves: b -->\n", r"page.md:2: a block opens inside"),
])
def test_a_malformed_block_is_one_error_naming_the_page_and_line(text, message):
    with pytest.raises(ValueError, match=message):
        blocks(text, "page.md")
