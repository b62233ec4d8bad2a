"""Write a benchmark's results into its own section of ``docs/BENCHMARKS.md``.

Each benchmark script owns one section, delimited by ``<!-- BEGIN name -->`` and
``<!-- END name -->``; re-running a script replaces only its section, so the file keeps every
benchmark's latest figures together with the command and the machine they came from.
"""

from __future__ import annotations

import os
import platform
import re
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

BENCHMARKS_MD = Path(__file__).resolve().parents[2] / "docs" / "BENCHMARKS.md"


def machine_description() -> str:
    """One line naming the machine: CPU model, cores, memory, Python, numpy, OS."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    import numpy

    return (f"{cpu}, {os.cpu_count()} cores, {mem_gib:.0f} GiB, Python "
            f"{platform.python_version()}, numpy {numpy.__version__}, {platform.system()} "
            f"{platform.release()}")


def _git_revision() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, cwd=BENCHMARKS_MD.parent, check=False)
        return out.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def portable_command() -> str:
    """This process's command line as anyone can type it from the repository root:
    ``python -m tests.benchmarks.NAME ARGS`` (not this machine's interpreter path)."""
    script = Path(sys.argv[0]).resolve()
    root = BENCHMARKS_MD.parents[1]
    if script.suffix == ".py" and root in script.parents:
        module = ".".join(script.relative_to(root).with_suffix("").parts)
        return " ".join(["python -m", module, *sys.argv[1:]])
    return " ".join(["python", *sys.argv])


def write_section(name: str, title: str, body_md: str, command: str | None = None) -> Path:
    """Replace (or append) section ``name`` of docs/BENCHMARKS.md with ``body_md``.

    The section gets a heading, the command that reproduces it (default: this process's
    command line), the machine, the date and the git revision.
    """
    command = command or portable_command()
    stamp = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    section = (f"<!-- BEGIN {name} -->\n## {title}\n\n"
               f"Reproduce: `{command}`\n\n"
               f"Machine: {machine_description()}; run {stamp} at revision {_git_revision()}.\n\n"
               f"{body_md.strip()}\n<!-- END {name} -->")
    text = BENCHMARKS_MD.read_text() if BENCHMARKS_MD.exists() else "# Benchmarks\n"
    pattern = re.compile(rf"<!-- BEGIN {re.escape(name)} -->.*?<!-- END {re.escape(name)} -->",
                         re.S)
    if pattern.search(text):
        text = pattern.sub(lambda _m: section, text)
    else:
        text = text.rstrip() + "\n\n" + section + "\n"
    BENCHMARKS_MD.write_text(text)
    return BENCHMARKS_MD


def markdown_table(header: list[str], rows: list[list[object]]) -> str:
    """A GitHub-flavoured Markdown table from a header and rows of printable cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)
