"""A short run of the input fuzzing (benchmarks/fuzz_inputs.py runs it long): generated messages,
requests, goals and command-line values for the four nodes and the commands; no crash, no hang, every
refusal with a reason and without a change of state."""

import sys

import pytest

from helpers import ROOT, needs_ros

sys.path.insert(0, str(ROOT / "benchmarks"))
pytestmark = [needs_ros, pytest.mark.ros]


@pytest.mark.slow
def test_fuzzed_inputs_are_applied_or_refused_with_a_reason():
    import fuzz_inputs                         # its run() initialises and shuts down its own context
    tally = fuzz_inputs.run(examples=25, seed=19)
    assert tally.total >= 250
    assert not tally.crashes, tally.crashes[:5]
    assert not tally.hangs, tally.hangs[:5]
    assert not tally.silent, tally.silent[:5]
    assert not tally.changed, tally.changed[:5]
    # both outcomes were exercised: the generated inputs are not all refused, nor all applied
    assert sum(tally.applied.values()) > 0 and sum(tally.refused.values()) > 0
