"""The simulator's recorder process (arm_sim.recorder.RecorderProcess), no ROS: the same bags as inline,
byte for byte; a bag is complete when its episode's Future resolves; errors and a dead child are
reported, never raised into the loop; a killed simulator leaves the steps it had sent."""

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from arm_sim import bags, simulator
from arm_sim.recorder import RecorderProcess
from arm_sim.simulator import Simulator
from test_recording import P, TARGETS, assert_same_episodes, counting_clock, drive


def process_sim(bag_dir, **kwargs):
    return Simulator(P, bag_dir=bag_dir, clock=counting_clock(), background=True, recorder_process=True,
                     **kwargs)


def test_the_process_writes_the_bytes_inline_recording_writes(tmp_path, monkeypatch):
    monkeypatch.setattr(simulator.time, "strftime", lambda fmt: "20260101_000000")   # same bag names
    files = {}
    for mode in ("inline", "process"):
        sim = process_sim(tmp_path / "run") if mode == "process" else \
            Simulator(P, bag_dir=tmp_path / "run", clock=counting_clock(), background=False)
        assert isinstance(sim.recorder, RecorderProcess) == (mode == "process")
        drive(sim)
        assert sim.close().outcome == "aborted" and sim.recorder.errors == 0
        (tmp_path / "run").rename(tmp_path / mode)
        files[mode] = {str(f.relative_to(tmp_path / mode)): f.read_bytes()
                       for f in sorted((tmp_path / mode).rglob("*")) if f.is_file()}
    assert len(files["process"]) == 8 and files["process"].keys() == files["inline"].keys()
    for name, data in files["inline"].items():
        assert files["process"][name] == data, name
    assert_same_episodes(bags.read_episodes(tmp_path / "inline"), bags.read_episodes(tmp_path / "process"))


def test_the_future_resolves_once_the_bag_is_complete(tmp_path):
    import threading
    seen = []

    def check(fut):
        summary = fut.result()
        (e,) = bags.read_episodes(summary.bag_path)
        seen.append((threading.current_thread().name, e.complete, e.steps, summary.steps,
                     (Path(summary.bag_path) / "metadata.yaml").exists()))

    sim = process_sim(tmp_path)
    assert drive(sim, episodes=3, steps=25, on_closed=check) == 2
    report = None
    for _ in range(200):            # reached at once from the start: apply's report carries the Future
        report = sim.apply(np.zeros(6), "test")
        if report.finished is not None:
            break
    assert sim.recorder.drain(30.0)
    assert len(seen) == 2
    for thread, complete, steps, summary_steps, meta in seen:
        assert thread == "bag-recorder-acks" and complete and steps == summary_steps == 25 and meta
    assert report.closed.result(30.0) is report.finished
    assert bags.read_episodes(report.finished.bag_path)[0].complete
    link = sim.recorder._link
    sim.close()
    assert link.proc.poll() == 0 and not sim.recorder.background
    # After close(): inline, as BagRecorder does
    report, _ = sim.reset(TARGETS[0], controller="test")
    sim.apply(np.zeros(6), "test")
    assert sim.close().steps == 1
    assert sim.recorder.errors == 0


def test_a_failing_writer_is_reported_not_raised(tmp_path):
    errors = []
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    sim = process_sim(blocker / "bags", on_error=errors.append)
    sim.reset(TARGETS[0], controller="test")
    for _ in range(5):
        sim.apply(np.full(6, 0.01), "test")
    report, pre = sim.reset(TARGETS[1], controller="test")
    assert report.closed.result(30.0) is pre          # resolved although its bag failed
    assert sim.recorder.drain(30.0)
    assert sim.recorder.errors >= 1 and errors and errors[-1] == sim.recorder.error
    assert "recording" in errors[0] and "failed" in errors[0]
    sim.close()


def test_a_dead_child_is_reported_and_replaced(tmp_path):
    errors = []
    sim = process_sim(tmp_path, on_error=errors.append)
    sim.reset(TARGETS[0], controller="test")
    for _ in range(5):
        sim.apply(np.full(6, 0.01), "test")
    assert sim.recorder.drain(30.0)
    first = sim.recorder._link
    os.kill(first.proc.pid, signal.SIGKILL)
    first.acks.join(10.0)
    assert errors and "exited" in errors[0]
    for _ in range(5):
        sim.apply(np.full(6, 0.01), "test")           # never raises
    report, pre = sim.reset(TARGETS[1], controller="test")
    assert report.closed.result(10.0) is pre
    for _ in range(7):
        sim.apply(np.full(6, 0.01), "test")
    assert sim.close().steps == 7
    assert sim.recorder._link is not first
    second = bags.read_episodes(tmp_path)[-1]
    assert second.complete and second.steps == 7      # the next episode records anew


def alive(pid) -> bool:
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


KILLED_SIM = """
import sys, time
import numpy as np
sys.path.insert(0, {root!r})
from arm_sim import ArmParams
from arm_sim.simulator import Simulator
sim = Simulator(ArmParams(), bag_dir={path!r}, background=True, recorder_process=True)
sim.reset((0.2, 0.5), controller="killed")
for k in range(31):
    sim.apply(np.full(6, 0.01), "killed")
time.sleep(0.1)
sim.flush_records()        # a loop stalled mid-episode: its timer hands the last steps over
assert sim.recorder.drain(30.0)
print("ready", sim.recorder._link.proc.pid, flush=True)
time.sleep(60)
"""


def test_a_killed_simulator_leaves_the_steps_it_sent(tmp_path):
    import subprocess
    import sys
    from helpers import ROOT
    proc = subprocess.Popen([sys.executable, "-c", KILLED_SIM.format(root=str(ROOT), path=str(tmp_path))],
                            stdout=subprocess.PIPE, text=True)
    try:
        word, child = proc.stdout.readline().split()
        assert word == "ready"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    end = time.monotonic() + 10
    while alive(child) and time.monotonic() < end:   # the child sees the pipe end, flushes, exits
        time.sleep(0.01)
    (folder,) = tmp_path.iterdir()
    assert not (folder / "metadata.yaml").exists()
    (e,) = bags.read_episodes(folder)
    assert not e.complete and e.controller == "killed" and e.steps == 31


@pytest.mark.parametrize("batch", [1, 20])
def test_batches_of_steps_change_nothing_but_the_writes(tmp_path, batch, monkeypatch):
    monkeypatch.setattr(simulator.time, "strftime", lambda fmt: "20260101_000000")
    sim = process_sim(tmp_path / str(batch))
    sim.recorder.batch = batch
    drive(sim, episodes=2, steps=12)
    sim.close()
    eps = bags.read_episodes(tmp_path / str(batch))
    assert [e.steps for e in eps] == [12, 12] and all(e.complete for e in eps)


def test_deferred_batches_wait_for_send_records(tmp_path):
    """The node defers a due batch until the step's state is published (Simulator.send_records)."""
    sim = process_sim(tmp_path)
    sim.recorder.defer = True
    sim.reset(TARGETS[0], controller="test")
    for _ in range(5):
        sim.apply(np.full(6, 0.01), "test")
    assert len(sim.recorder._out) == 12                 # OPEN, step 0, 5 x (command, state): all held
    sim.send_records()
    assert sim.recorder._out == []
    sim.apply(np.full(6, 0.01), "test")
    sim.send_records()                                   # 2 records: no batch due yet
    assert len(sim.recorder._out) == 2
    summary = sim.end_episode("cancelled")               # FINISH goes at once, with what waits
    assert sim.recorder._out == [] and sim.recorder.drain(30.0)
    (e,) = bags.read_episodes(tmp_path)
    assert e.complete and e.steps == summary.steps == 6
    sim.close()
