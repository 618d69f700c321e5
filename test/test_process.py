"""The programs' process settings (dual_psd_calib.process): what they change, measured in a child process."""

import subprocess
import sys

import pytest

# A fit's pattern of temporaries (ten 720 kB arrays alive at once, then freed), and the page faults per round.
_SCRIPT = """
import resource, sys
import numpy as np
if sys.argv[1] == "keep":
    from dual_psd_calib.process import keep_heap_top
    if not keep_heap_top():
        sys.exit(3)
def fit_like():
    xs = [np.ones(90_000) for _ in range(10)]
    return sum(float(x[0]) for x in xs)
fit_like()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    fit_like()
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 10)
"""


def _faults_per_round(mode: str) -> float:
    env = {"PATH": "/usr/bin:/bin"}           # no MALLOC_* tunables from the caller
    out = subprocess.run([sys.executable, "-c", _SCRIPT, mode], capture_output=True, text=True, timeout=60, env=env)
    if out.returncode == 3:
        pytest.skip("no glibc mallopt here: keep_heap_top changes nothing")
    assert out.returncode == 0, out.stderr
    return float(out.stdout)


def test_the_heap_top_is_kept_so_temporaries_do_not_fault_their_pages_in_again():
    """With glibc's defaults every round of a fit's temporaries faults its 7 MB in again (~1 760 pages:
    the freed heap top went back to the system); with keep_heap_top, after the first round, none."""
    kept = _faults_per_round("keep")
    assert _faults_per_round("default") > 1000
    assert kept < 20
