"""The last step of a benchmark script: print its Markdown report and, unless it ran --quick,
write it (atomically) to its results file."""

from __future__ import annotations

import sys
from pathlib import Path

from cartan.files import write_atomic

ROOT = Path(__file__).resolve().parents[1]


def publish(text: str, out: Path, quick: bool) -> int:
    print(text)
    if not quick:
        write_atomic(out, text.encode())
        print(f"wrote {out.relative_to(ROOT)}", file=sys.stderr)
    return 0
