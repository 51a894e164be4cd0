"""keep_freed_memory: freed blocks are reused instead of page-faulted again.

Each case runs in a fresh interpreter: the allocator policy is process-wide and set once.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from aacvp_cli.allocator import _glibc

pytestmark = pytest.mark.skipif(_glibc() is None, reason="needs Linux with glibc")

#: Allocate, touch and free a 64 MB tensor 20 times (above glibc's largest mmap threshold, as
#: the cost volumes are); print whether the policy is in effect and the minor faults of the
#: last 10 rounds (glibc's aligned allocation reaches a steady heap after a few rounds).
CHURN = """
import json, resource, torch
from aacvp_cli.allocator import keep_freed_memory
kept = keep_freed_memory()
for i in range(20):
    if i == 10:
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    block = torch.empty(16 * 2**20)  # 64 MB of float32
    block.fill_(1.0)
    del block
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(json.dumps({"kept": kept, "faults": faults}))
"""


def churn(policy: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "AACVP_MALLOC"}
    if policy is not None:
        env["AACVP_MALLOC"] = policy
    done = subprocess.run([sys.executable, "-c", CHURN], capture_output=True, text=True,
                          check=True, env=env)
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_freed_blocks_are_reused_not_faulted_again():
    system, kept = churn("system"), churn(None)
    assert not system["kept"] and kept["kept"]
    pages = 64 * 2**20 // os.sysconf("SC_PAGE_SIZE")
    # glibc's own policy maps and faults the block every time (10 x 16,384 pages of 4 kB;
    # fewer with huge pages); kept, the heap's blocks are reused without a fault.
    assert kept["faults"] < pages / 4
    assert system["faults"] > 5 * max(kept["faults"], 1)


def test_cli_applies_the_policy():
    code = ("from typer.testing import CliRunner; from aacvp_cli.cli.app import app; "
            "import aacvp_cli.allocator as a; r = CliRunner().invoke(app, ['views', '--help']); "
            "print(r.exit_code, a._applied)")
    env = {k: v for k, v in os.environ.items() if k != "AACVP_MALLOC"}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True, env=env)
    assert done.stdout.split()[-2:] == ["0", "True"]
