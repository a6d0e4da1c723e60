#!/usr/bin/env python3
"""The README's headline table, taken from the results pages so its numbers are never typed
by hand.

Each page under docs/results/ (and docs/benchmarks.md) states its headline rows itself, one
HTML comment per row:

    <!-- headline 10: what was measured | the figure -->

(the number orders the rows across pages). This tool rebuilds the README's table between
`<!-- headlines:begin -->` and `<!-- headlines:end -->` from those comments, each row linking
its page:

    python3 tools/headlines.py           # rewrite README.md
    python3 tools/headlines.py --check   # exit 1 (and show the difference) if it is stale

Standard library only; run from anywhere.
"""

import difflib
import pathlib
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
DOCS = ROOT / "docs"
BEGIN = "<!-- headlines:begin -->"
END = "<!-- headlines:end -->"
MARKER = re.compile(r"<!--\s*headline\s+(\d+):\s*(.+?)\s*\|\s*(.+?)\s*-->")


def rows():
    """(order, what, figure, page) for every headline comment of every results page."""
    found = []
    pages = sorted((DOCS / "results").glob("*.md")) + [DOCS / "benchmarks.md"]
    for page in pages:
        for line_no, line in enumerate(page.read_text().splitlines(), 1):
            if "<!-- headline" not in line:
                continue
            m = MARKER.search(line)
            if not m:
                sys.exit(f"{page}:{line_no}: a headline comment must read "
                         "`<!-- headline N: what | figure -->`")
            if "|" in m.group(3):
                sys.exit(f"{page}:{line_no}: a headline has two cells, what | figure")
            found.append((int(m.group(1)), m.group(2), m.group(3),
                          page.relative_to(DOCS).as_posix()))
    orders = [r[0] for r in found]
    for order in set(orders):
        if orders.count(order) > 1:
            pages = [r[3] for r in found if r[0] == order]
            sys.exit(f"headline {order} is claimed twice: {pages}")
    return sorted(found)


def table():
    lines = ["| what | figure | page |", "|---|---|---|"]
    for _, what, figure, page in rows():
        lines.append(f"| {what} | {figure} | [{page}](docs/{page}) |")
    return "\n".join(lines)


def refreshed(text):
    if BEGIN not in text or END not in text:
        sys.exit(f"{README}: no {BEGIN} ... {END} block to refresh")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{table()}\n{END}{tail}"


def main():
    check = "--check" in sys.argv[1:]
    text = README.read_text()
    new = refreshed(text)
    if check:
        if new != text:
            sys.stdout.writelines(difflib.unified_diff(
                text.splitlines(True), new.splitlines(True), "README.md", "refreshed"))
            print("README.md's headline table is stale: run python3 tools/headlines.py")
            return 1
        return 0
    if new != text:
        README.write_text(new)
        print("README.md: headline table refreshed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
