"""The simulator's recording (arm_sim.recorder.BagRecorder), no ROS: background and inline give the same
bags, a bag is complete when its episode's close Future resolves, close() drains, writer errors stay
out of the control loop."""

import threading
from pathlib import Path

import numpy as np
import pytest

from arm_sim import ArmParams, bags
from arm_sim.plant import hand_position, hand_velocity
from arm_sim.simulator import Simulator

P = ArmParams()
TARGETS = [(0.2, 0.5), (-0.3, 0.5), (0.0, 0.44), (0.1, 0.45)]


def counting_clock():
    """A deterministic clock: 1 ms more at every call."""
    t = [bags.OFFLINE_EPOCH_NS]

    def clock():
        t[0] += 1_000_000
        return t[0]
    return clock


def drive(sim, episodes=4, steps=30, seed=3, on_closed=None):
    """Episodes of `steps` random commands, each pre-empted by the next reset (the last one is left
    running); on_closed(future) is attached to each ended episode's close Future at once."""
    rng = np.random.default_rng(seed)
    n = 0
    for k in range(episodes):
        report, pre = sim.reset(TARGETS[k % len(TARGETS)], controller="test", policy_version=k)
        if pre is not None and on_closed is not None:
            report.closed.add_done_callback(on_closed)
        n += pre is not None
        for _ in range(steps):
            report = sim.apply(rng.uniform(0, 0.2, size=6), "test", k)
            assert report.finished is None
    return n


def assert_same_episodes(a, b):
    assert len(a) == len(b) and a
    for x, y in zip(a, b):
        assert x.episode_id == y.episode_id and x.controller == y.controller
        assert x.policy_version == y.policy_version and x.info == y.info
        for name in ("t", "q", "qd", "a", "hand", "hand_velocity", "u", "target"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name), err_msg=name)
        assert (x.result is None) == (y.result is None)
        if x.result is not None:
            assert x.result.to_dict() | {"bag_path": ""} == y.result.to_dict() | {"bag_path": ""}


def test_background_and_inline_recording_write_the_same_messages(tmp_path):
    runs = {}
    for background in (False, True):
        sim = Simulator(P, bag_dir=tmp_path / str(background), clock=counting_clock(), background=background)
        drive(sim)
        assert sim.close().outcome == "aborted"
        assert sim.recorder.errors == 0
        runs[background] = bags.read_episodes(tmp_path / str(background))
    assert_same_episodes(runs[False], runs[True])
    outcomes = [e.result.outcome for e in runs[True]]
    assert outcomes == ["preempted", "preempted", "preempted", "aborted"]
    # Same message counts per topic in every bag, too.
    for a, b in zip(sorted((tmp_path / "False").iterdir()), sorted((tmp_path / "True").iterdir())):
        ca, cb = bags.read_bag_file(next(a.glob("*.mcap"))), bags.read_bag_file(next(b.glob("*.mcap")))
        assert ca.topic_counts == cb.topic_counts and not ca.truncated and not cb.truncated


def test_inline_recording_matches_the_simulated_trajectory(tmp_path):
    sim = Simulator(P, bag_dir=tmp_path, clock=counting_clock(), background=False)
    rng = np.random.default_rng(0)
    report, _ = sim.reset((0.2, 0.5), controller="test")
    qs, us = [report.state.q[0].copy()], []
    for _ in range(12):
        us.append(rng.uniform(0, 0.2, size=6))
        qs.append(sim.apply(us[-1], "test").state.q[0].copy())
    sim.close()
    (e,) = bags.read_episodes(tmp_path)
    np.testing.assert_array_equal(e.q, np.array(qs))
    np.testing.assert_array_equal(e.u, np.array(us))


def test_the_close_future_resolves_once_the_bag_is_complete(tmp_path):
    seen = []

    def check(fut):
        summary = fut.result()
        # Runs on the recorder's thread right after the close: the bag must be whole already.
        (e,) = bags.read_episodes(summary.bag_path)
        seen.append((threading.current_thread().name, e.complete, e.steps, summary.steps,
                     e.result.outcome, (Path(summary.bag_path) / "metadata.yaml").exists()))

    sim = Simulator(P, bag_dir=tmp_path, clock=counting_clock(), background=True)
    assert drive(sim, episodes=3, steps=25, on_closed=check) == 2
    assert sim.recorder.drain(30.0)
    sim.close()
    assert len(seen) == 2
    for thread, complete, steps, summary_steps, outcome, meta in seen:
        assert thread == "bag-recorder"
        assert complete and steps == summary_steps == 25 and outcome == "preempted" and meta
    # Reached in one step: apply's report carries the Future.
    report, _ = sim.reset(P.start_xy)   # after close(): recording inline
    report = sim.apply(np.zeros(6))
    assert report.finished.outcome == "reached" and report.closed.done()
    assert bags.read_episodes(report.finished.bag_path)[0].complete


def test_without_recording_the_future_is_resolved_at_once():
    sim = Simulator(P)
    report, _ = sim.reset(P.start_xy)
    report = sim.apply(np.zeros(6))
    assert report.closed.done() and report.closed.result() is report.finished
    assert sim.close() is None


def test_close_drains_the_queue_and_stops_the_thread(tmp_path):
    sim = Simulator(P, bag_dir=tmp_path, clock=counting_clock(), background=True)
    thread = sim.recorder._thread
    sim.reset((0.2, 0.5), controller="test")
    for _ in range(150):
        sim.apply(np.full(6, 0.01), "test")
    summary = sim.close()
    assert not thread.is_alive() and not sim.recorder.background
    (e,) = bags.read_episodes(tmp_path)
    assert e.complete and e.steps == 150 and e.result.outcome == "aborted" == summary.outcome
    assert (tmp_path / Path(summary.bag_path).name / "metadata.yaml").exists()


@pytest.mark.parametrize("background", [True, False])
def test_a_failing_writer_never_raises_into_the_loop(tmp_path, background, monkeypatch):
    errors = []
    sim = Simulator(P, bag_dir=tmp_path, clock=counting_clock(), background=background,
                    on_error=errors.append)
    real = bags.EpisodeBagWriter.command
    calls = [0]

    def failing(self, *args, **kwargs):
        calls[0] += 1
        if calls[0] == 5:
            raise OSError(28, "No space left on device")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(bags.EpisodeBagWriter, "command", failing)
    sim.reset((0.2, 0.5), controller="test")
    for _ in range(20):
        sim.apply(np.full(6, 0.01), "test")          # never raises
    report, pre = sim.reset((-0.3, 0.5), controller="test")
    assert pre.steps == 20
    for _ in range(10):
        sim.apply(np.full(6, 0.01), "test")
    sim.close()
    assert report.closed.done()                       # resolved although its bag failed
    assert sim.recorder.errors == 1 and "No space left" in sim.recorder.error
    assert errors == [sim.recorder.error]
    first, second = bags.read_episodes(tmp_path)
    assert not first.complete and first.steps == 4    # written up to the error, then closed
    assert second.complete and second.steps == 10     # the next episode records anew


KILLED_SIM = """
import sys, time
import numpy as np
sys.path.insert(0, {root!r})
from arm_sim import ArmParams
from arm_sim.simulator import Simulator
sim = Simulator(ArmParams(), bag_dir={path!r}, background=True)
sim.reset((0.2, 0.5), controller="killed")
for k in range(31):
    sim.apply(np.full(6, 0.01), "killed")
assert sim.recorder.drain(30.0)   # every record handled (the first bag of a process waits for the warm-up)
time.sleep(0.3)     # > flush_period: the recorder then flushes what is pending, its queue being dry
print("ready", flush=True)
time.sleep(60)
"""


def test_a_killed_background_recorder_leaves_the_steps_it_was_given(tmp_path):
    from helpers import ROOT, sigkill_when_ready
    sigkill_when_ready(KILLED_SIM.format(root=str(ROOT), path=str(tmp_path)))
    (folder,) = tmp_path.iterdir()
    assert not (folder / "metadata.yaml").exists()
    (e,) = bags.read_episodes(folder)
    # 96 messages: four 20-message chunks, the rest flushed by the flush_period rule, none lost.
    assert not e.complete and e.controller == "killed" and e.steps == 31


def test_simulator_in_goal_is_the_task_s():
    """Simulator.in_goal decides from its cached kinematics as arm_sim.task.in_goal does, bit for bit,
    also on states placed right at the goal set's edges."""
    from arm_sim import in_goal, inverse_kinematics
    from arm_sim.plant import PlantState

    p = ArmParams()
    rng = np.random.default_rng(3)
    sim = Simulator(p)
    target = np.array([0.1, 0.45])
    sim.reset(target)
    q_goal = inverse_kinematics(p, target[None, :])[0]
    agree = 0
    for k in range(3000):
        scale = rng.choice([1e-4, 1e-3, 3e-3, 1e-2])
        q = q_goal + rng.normal(0.0, scale, size=2)
        qd = rng.normal(0.0, scale * 10, size=2)
        sim._set_state(PlantState(q[None, :], qd[None, :], np.zeros((1, 6))))
        ref = bool(in_goal(p, sim.state, target[None, :])[0])
        assert sim.in_goal() == ref, (q, qd)
        agree += ref
    assert 100 < agree < 2900          # both sides of the edge were tried


@pytest.mark.parametrize("background", [False, True])
def test_states_encoded_once_are_the_bytes_the_bag_records(tmp_path, background):
    """encode_states: each recorded state's ArmState CDR is made once (StepReport.state_cdr, what the
    node publishes) and written to the bag as is; the bags are byte for byte those of a simulator that
    leaves the encoding to its recorder."""
    from arm_sim import cdr

    reports = {}
    for encode in (False, True):
        sim = Simulator(P, bag_dir=tmp_path / str(encode), clock=counting_clock(), background=background,
                        encode_states=encode)
        rng = np.random.default_rng(5)
        got = []
        report, _ = sim.reset(TARGETS[0], controller="test")
        got.append(report)
        for _ in range(12):
            got.append(sim.apply(rng.uniform(0, 0.2, size=6), "test"))
        sim.close()
        reports[encode] = got
    for r in reports[False]:
        assert r.state_cdr is None and r.stamp_ns is not None
    for k, r in enumerate(reports[True]):
        assert r.step == k
        hand = hand_position(P, r.state.q)[0]
        hv = hand_velocity(P, r.state.q, r.state.qd)[0]
        assert r.state_cdr == cdr.encode_arm_state(r.stamp_ns, r.state.q[0], r.state.qd[0], r.state.a[0],
                                                   hand, hv, TARGETS[0], 1, k, r.in_goal)
    raws = []
    for encode in (False, True):
        bag = next((tmp_path / str(encode)).iterdir())
        raws.append([m for m in bags.read_bag_file(next(bag.glob("*.mcap")), keep_raw=True).raw
                     if m[0] != "/arm/episode_result"])           # (its bag_path differs)
    assert len(raws[0]) == 1 + 13 + 13 + 12 and raws[0] == raws[1]
    states = [(t, data) for topic, _, t, data in raws[1] if topic == "/arm/state"]
    assert states == [(r.stamp_ns, r.state_cdr) for r in reports[True]]
