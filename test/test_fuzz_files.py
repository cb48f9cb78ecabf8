"""A short run of the file fuzzing (benchmarks/fuzz_files.py runs it long): mutated bags and policy
files are read, refused or recovered in part, never a crash, a hang or an unbounded allocation, and a
repaired bag holds at least the messages the damaged one gave."""

import sys

import pytest

from helpers import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))


@pytest.mark.slow
def test_mutated_bags_and_policy_files_are_refused_or_recovered():
    import fuzz_files
    c = fuzz_files.run(n_bags=40, n_policies=40, seed=19)
    assert sum(c["bags"].values()) >= 40 and sum(c["policies"].values()) >= 40
    assert not c["crashes"], c["crashes"][:3]
    assert not c["hangs"] and not c["memory"], (c["hangs"][:3], c["memory"][:3])
    assert not c["worse"], c["worse"][:3]
    # the mutations reached the readers' refusals and their recovery
    assert c["bags"]["damaged"] > 0 and c["policies"]["refused"] > 0 and c["repaired"] > 0
