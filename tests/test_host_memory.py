"""experiments/host_memory.py: when an entry point re-executes itself with glibc's
huge-page tunable, and that the re-executed process faults a large block in by huge pages."""

import os
import subprocess
import sys

import pytest

from experiments import host_memory as hm

GLIBC = ("glibc", "2.36")


def test_the_tunable_is_added_only_where_it_changes_something():
    assert hm.huge_page_env({"A": "1"}, GLIBC, "madvise") == {
        "A": "1", "GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}
    # a tunable list already set keeps its entries; glibc reads them colon-separated
    assert hm.huge_page_env({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, GLIBC, "madvise") == {
        "GLIBC_TUNABLES": "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"}
    for environ, libc, mode in [
        ({}, GLIBC, "always"),  # the kernel gives huge pages unasked
        ({}, GLIBC, "never"),  # and here never
        ({}, GLIBC, ""),  # the mode could not be read
        ({}, ("glibc", "2.34"), "madvise"),  # before the tunable existed
        ({}, ("musl", "1.2.4"), "madvise"),
        ({}, ("", ""), "madvise"),  # platform.libc_ver() knows no C library
        ({"S2D_HUGE_PAGES": "0"}, GLIBC, "madvise"),  # the opt-out
        ({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}, GLIBC, "madvise"),  # the user's choice
        ({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}, GLIBC, "madvise"),  # re-executed already
    ]:
        assert hm.huge_page_env(environ, libc, mode) is None, (environ, libc, mode)
    assert hm.huge_page_env({}, ("glibc", "2.40"), "madvise") is not None


def test_thp_mode_reads_the_bracketed_word(tmp_path):
    path = tmp_path / "enabled"
    path.write_text("always [madvise] never\n")
    assert hm.thp_mode(str(path)) == "madvise"
    path.write_text("[always] madvise never\n")
    assert hm.thp_mode(str(path)) == "always"
    assert hm.thp_mode(str(tmp_path / "absent")) == ""


# A child that re-executes itself, then mallocs, writes and frees a 64 MiB block ten times and
# prints its GLIBC_TUNABLES and its minor page faults over the loop. (numpy would not do:
# it asks for huge pages for its own large arrays.)
CHILD = """
import ctypes, os, resource
from experiments.host_memory import reexec_with_huge_pages
reexec_with_huge_pages()
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
n = 64 << 20
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    p = libc.malloc(n)
    ctypes.memset(p, 1, n)
    libc.free(p)
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(os.environ.get("GLIBC_TUNABLES", ""), faults)
"""


def _child(**env) -> tuple[str, int]:
    environ = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    out = subprocess.run([sys.executable, "-c", CHILD], env={**environ, **env}, check=True,
                         capture_output=True, text=True, cwd=os.path.dirname(os.path.dirname(
                             os.path.abspath(__file__)))).stdout.split()
    return (out[0], int(out[1])) if len(out) == 2 else ("", int(out[0]))


def _madvise_glibc() -> bool:  # read here, not through the module under test
    try:
        with open("/sys/kernel/mm/transparent_hugepage/enabled") as f:
            mode = f.read()
    except OSError:
        return False
    name, version = __import__("platform").libc_ver()
    return ("[madvise]" in mode and name == "glibc"
            and tuple(int(x) for x in version.split(".")[:2]) >= (2, 35))


@pytest.mark.skipif(not _madvise_glibc(), reason="needs glibc >= 2.35 and THP in madvise mode")
def test_the_reexecuted_process_faults_large_blocks_in_by_huge_pages():
    tunables, faults = _child()
    assert tunables == "glibc.malloc.hugetlb=1"
    # 10 x 64 MiB written by 4 KiB pages is 10 x 16,384 = 163,840 faults; by 2 MiB pages,
    # 10 x 32 = 320 plus the pages glibc's headers and Python touch
    assert faults < 20_000, faults
    tunables, faults = _child(S2D_HUGE_PAGES="0")  # the opt-out: no re-execution
    assert tunables == "" and faults > 150_000, (tunables, faults)
