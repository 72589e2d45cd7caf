"""Run the command-line programs with tcmalloc when the machine has it.

XLA:CPU allocates the buffers of every jitted call afresh. glibc's malloc serves blocks over
32 MiB with mmap and unmaps them on free, so every training step page-faults its GiB of
temporaries again and the kernel zeroes each page (about a quarter of a reference-size train
step on the 2-core machine; see the README). tcmalloc keeps freed memory for reuse. The
allocator must be chosen before the process starts, so `use_tcmalloc()` re-executes the
command once with the library in LD_PRELOAD. Linux only; the library is looked up at the
usual paths (Debian/Ubuntu: `apt-get install libtcmalloc-minimal4`); without it the command
runs unchanged. DTPP_ALLOCATOR=system keeps glibc's malloc.
"""
from __future__ import annotations

import glob
import os
import sys
from typing import Mapping, Sequence

SWITCH = "DTPP_ALLOCATOR"  # "tcmalloc" (default: when installed) or "system"
_REEXECUTED = "_DTPP_ALLOCATOR_REEXECUTED"  # set in the child: one attempt, never a loop
LIBRARY_PATTERNS = (
    "/usr/lib/*-linux-gnu/libtcmalloc_minimal.so.4",
    "/usr/lib/*-linux-gnu/libtcmalloc.so.4",
    "/usr/lib64/libtcmalloc_minimal.so.4",
    "/usr/lib64/libtcmalloc.so.4",
    "/usr/local/lib/libtcmalloc_minimal.so.4",
    "/usr/local/lib/libtcmalloc.so.4",
)
# tcmalloc settings of the re-executed command (the caller's environment overrides them):
# - it reports every allocation above 1 GiB on stderr by default; training makes many;
# - it returns freed pages to the OS over time, and on the 2-core VM the pages of later calls
#   then fault in again: with the training and evaluation steps alternating, some bf16 steps
#   took 7-12 s instead of 3.3-3.6 s; never releasing (rate 0) removed those after the first
#   call (the process keeps its peak, 9-13 GiB for the reference size).
TCMALLOC_SETTINGS = {"TCMALLOC_LARGE_ALLOC_REPORT_THRESHOLD": str(1 << 40),
                     "TCMALLOC_RELEASE_RATE": "0"}


def find_tcmalloc(patterns: Sequence[str] = LIBRARY_PATTERNS) -> str | None:
    """Path of the first tcmalloc shared library matching `patterns` (glob), or None."""
    for pattern in patterns:
        hits = sorted(glob.glob(pattern))
        if hits:
            return hits[0]
    return None


def loaded_allocator(maps_path: str = "/proc/self/maps") -> str:
    """'tcmalloc' if a tcmalloc library is mapped into this process, 'system' if not,
    'unknown' where the process's memory map cannot be read (not Linux)."""
    try:
        with open(maps_path) as f:
            return "tcmalloc" if "libtcmalloc" in f.read() else "system"
    except OSError:
        return "unknown"


def reexec_plan(environ: Mapping[str, str], argv: Sequence[str], executable: str,
                library: str | None) -> tuple[list[str], dict[str, str]] | None:
    """The (argv, environment) that re-runs this command with `library` preloaded, or None
    when it should run as it is: DTPP_ALLOCATOR=system, no library, tcmalloc already in
    LD_PRELOAD, or this process is already the re-executed one.

    argv: the interpreter's original command line (sys.orig_argv: interpreter, then e.g.
    '-m', 'train.train', ...); executable: sys.executable. Raises ValueError for an unknown
    DTPP_ALLOCATOR value.
    """
    choice = environ.get(SWITCH, "tcmalloc")
    if choice not in ("tcmalloc", "system"):
        raise ValueError(f"{SWITCH}={choice!r}: expected 'tcmalloc' or 'system'")
    preloaded = environ.get("LD_PRELOAD", "")
    if (choice == "system" or library is None or "libtcmalloc" in preloaded
            or environ.get(_REEXECUTED)):
        return None
    env = {**TCMALLOC_SETTINGS, **environ}
    env["LD_PRELOAD"] = f"{library}:{preloaded}" if preloaded else library
    env[_REEXECUTED] = "1"
    return [executable, *argv[1:]], env


def use_tcmalloc() -> None:
    """First thing under `if __name__ == "__main__":` of a long-running command: replaces
    the process by the same command with tcmalloc preloaded when that applies (see
    reexec_plan); otherwise returns and the command runs with the system allocator."""
    if not sys.platform.startswith("linux") or loaded_allocator() == "tcmalloc":
        return
    plan = reexec_plan(os.environ, sys.orig_argv, sys.executable, find_tcmalloc())
    if plan is None:
        return
    argv, env = plan
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(argv[0], argv, env)
