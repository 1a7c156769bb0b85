"""Host memory for XLA:CPU: glibc's malloc backs its large blocks with transparent huge pages.

Each call of a compiled step on the CPU backend allocates the step's temporary buffer (the
``quick`` preset's BC step: 230,809,600 bytes) and frees it on return. Above glibc's largest
mmap threshold (32 MiB) every such block is a fresh ``mmap``, so every call faults its pages
in again: about 55,000 4-KiB page faults and 0.16-0.20 s of system CPU per BC step on a
2-core EPYC, 41 M faults and 140 s of system CPU in one ``quick`` run (docs/PERFORMANCE.md,
"glibc malloc and XLA:CPU"). Where the kernel hands out transparent huge pages only on
request (``/sys/kernel/mm/transparent_hugepage/enabled`` = ``madvise``, the common default),
glibc >= 2.35's tunable ``glibc.malloc.hugetlb=1`` makes malloc request them for its
mmapped blocks, and the same step faults about 250 times instead.

A tunable is read once, when the process starts, so an entry point that wants it re-executes
itself with the tunable added before it imports JAX (:func:`reexec_with_huge_pages`). Nothing
changes where the kernel already gives huge pages (``always``) or never does (``never``), on
other C libraries and other systems, or when ``S2D_HUGE_PAGES=0`` is set. The computation is
the same: only where the pages come from changes.
"""

from __future__ import annotations

import os
import platform
import sys

TUNABLE = "glibc.malloc.hugetlb=1"
THP_ENABLED = "/sys/kernel/mm/transparent_hugepage/enabled"
OPT_OUT = "S2D_HUGE_PAGES"


def thp_mode(path: str = THP_ENABLED) -> str:
    """The kernel's transparent-huge-page mode (the bracketed word of ``path``: ``always``,
    ``madvise`` or ``never``), or ``""`` where it cannot be read."""
    try:
        with open(path) as f:
            text = f.read()
    except OSError:
        return ""
    start, end = text.find("["), text.find("]")
    return text[start + 1:end] if 0 <= start < end else ""


def huge_page_env(environ: dict, libc: tuple[str, str], mode: str) -> dict | None:
    """The environment to re-execute with, or None where re-executing would change nothing.

    ``libc``: ``platform.libc_ver()``, e.g. ``("glibc", "2.36")``; ``mode``: :func:`thp_mode`.
    The tunable is appended to any ``GLIBC_TUNABLES`` already set (glibc reads a
    colon-separated list)."""
    if environ.get(OPT_OUT, "1") == "0" or mode != "madvise":
        return None
    name, version = libc
    try:
        major, minor = (int(x) for x in version.split(".")[:2])
    except ValueError:
        return None
    if name != "glibc" or (major, minor) < (2, 35):  # the tunable first shipped in 2.35
        return None
    tunables = environ.get("GLIBC_TUNABLES", "")
    if "glibc.malloc.hugetlb" in tunables:  # set already (by us, or by the user: theirs wins)
        return None
    env = dict(environ)
    env["GLIBC_TUNABLES"] = f"{tunables}:{TUNABLE}" if tunables else TUNABLE
    return env


def reexec_with_huge_pages() -> None:
    """Re-execute this process (the same interpreter, options and arguments) with
    :data:`TUNABLE` set, where :func:`huge_page_env` says it changes something; otherwise
    return. The entry points call it first thing, through experiments/entry.py."""
    if not sys.platform.startswith("linux"):
        return
    env = huge_page_env(dict(os.environ), platform.libc_ver(), thp_mode())
    if env is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, sys.orig_argv, env)
