"""Writes one benchmark's table into its own section of BENCHMARKS.md (other sections untouched)."""
from __future__ import annotations

import os
import re
from pathlib import Path

from solver.cache import atomic_open

ROOT = Path(__file__).resolve().parent.parent
BENCHMARKS_MD = ROOT / "BENCHMARKS.md"
_HEADER = ("# FACS+ benchmarks\n\nEach section is rewritten by the script it names; figures within a "
           "section come from one run on the machine it states.\n")


def write_section(name: str, markdown: str, path: Path = BENCHMARKS_MD) -> None:
    """Replace (or append) the block between ``<!-- bench:NAME -->`` and ``<!-- /bench:NAME -->``."""
    start, end = f"<!-- bench:{name} -->", f"<!-- /bench:{name} -->"
    block = f"{start}\n{markdown.rstrip()}\n{end}\n"
    text = path.read_text() if path.exists() else _HEADER
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end) + r"\n?", re.S)
    text = pattern.sub(lambda m: block, text) if pattern.search(text) else text.rstrip() + "\n\n" + block
    with atomic_open(path, "w") as f:
        f.write(text)


def machine_line() -> str:
    import platform

    return (f"Machine: {os.cpu_count()} cores, {platform.processor() or platform.machine()}, "
            f"Python {platform.python_version()}")
