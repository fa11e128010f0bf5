"""pcnormal.runtime.heap: with keep_freed_memory, a large buffer freed and allocated again reuses
its pages instead of faulting in new ones (glibc only). Each case runs in a fresh interpreter, since
the policy is process-wide."""
import json
import os
import platform
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc malloc only")

# Allocate, touch and free a 64 MiB tensor 20 times; report the page faults of the last 10.
PROBE = """
import json, resource, sys, torch
from pcnormal.runtime.heap import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "keep" else None
def once():
    t = torch.empty(16 * 2**20, dtype=torch.float32)
    t.fill_(1.0)
    del t
for _ in range(10):
    once()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    once()
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(json.dumps({"applied": applied, "faults": faults}))
"""
PAGES = 64 * 2**20 // 4096          # the buffer's 4 KiB pages


def _probe(mode, **env):
    clean = {k: v for k, v in os.environ.items()
             if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    out = subprocess.run([sys.executable, "-c", PROBE, mode], env={**clean, **env},
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def test_keep_freed_memory_reuses_pages():
    kept = _probe("keep")
    assert kept["applied"] is True
    # Ten reuses of a buffer of 16,384 pages: almost no new page faults. (glibc needs a few
    # rounds first: the heap grows by a few copies of the buffer before its free chunks fit.)
    assert kept["faults"] < 0.1 * PAGES, kept


def test_default_heap_faults_the_buffer_in_again():
    # The baseline the policy changes: glibc unmaps the freed buffer, so every allocation faults
    # its pages in anew (unless transparent huge pages serve it, which the kernel decides).
    thp = "/sys/kernel/mm/transparent_hugepage/enabled"
    if os.path.exists(thp) and "[always]" in open(thp).read():
        pytest.skip("transparent huge pages are always on: the default faults huge pages")
    assert _probe("default")["faults"] > 5 * PAGES


def test_user_malloc_settings_are_left_alone():
    assert _probe("keep", MALLOC_MMAP_MAX_="65536")["applied"] is False
    assert _probe("keep", GLIBC_TUNABLES="glibc.malloc.trim_threshold=131072")["applied"] is False
