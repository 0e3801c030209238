"""Copy a grid's report into docs/reproduction.md: the claims and tables of
``rivc experiment report``'s report.md replace the doc's (from its claims table to its first
figure), and the report's PNG figures are copied beside the doc as ``reproduction-*.png``.
The doc's own prose around them is left as it is.

    python scripts/refresh_reproduction.py [--grid runs/experiments] [--doc docs/reproduction.md]
"""

from __future__ import annotations

import argparse
import re
import shutil
from pathlib import Path

START = "| claim of the paper"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--grid", type=Path, default=Path("runs/experiments"))
    ap.add_argument("--doc", type=Path, default=Path("docs/reproduction.md"))
    args = ap.parse_args()
    report = (args.grid / "report.md").read_text()
    doc = args.doc.read_text()
    for name, text in (("report", report), ("doc", doc)):
        if START not in text or "![" not in text[text.index(START):]:
            raise SystemExit(f"{name}: no claims table followed by a figure to replace")
    start = report.index(START)
    body = report[start:report.index("![", start)]
    i = doc.index(START)
    doc = doc[:i] + body + doc[doc.index("![", i):]
    args.doc.write_text(doc)
    for png in re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", report):
        shutil.copyfile(args.grid / png, args.doc.parent / f"reproduction-{png}")
        print(f"copied {png} -> {args.doc.parent / ('reproduction-' + png)}")
    print(f"refreshed {args.doc} from {args.grid / 'report.md'}")


if __name__ == "__main__":
    main()
