"""A Simulator's episode recording: BagRecorder (on a thread of its own, or inline) and
RecorderProcess (the same bags written in a child process), and the child's loop
(`python -m arm_sim.recorder DATA_FD ACK_FD`).

Why a process: on a thread (BagRecorder) the writer shares the GIL with the control loop, and
a lockstep loop over ROS ran ~35 % faster inside episodes without recording at all
(benchmarks/bench_ros_loop.py --no-record).  Here the control loop only packs each record into a few
bytes and writes them to a pipe; the child runs an inline BagRecorder on them (the same writer, so the
same bags) on the other core.

Wire format (no pickle): every record is a little-endian header (payload length uint32, kind uint8) and
its payload.  Parent -> child on the data pipe:
  PARAMS   JSON {"params": ArmParams.to_dict(), "flush_every", "flush_period", "fsync"} (first record)
  OPEN     t_ns int64, then JSON {"path", "info"}
  STATE    t_ns int64, step uint32, in_goal uint8, 14 doubles (q, qd, a, hand, hand_velocity), then the
           ArmState CDR if the caller encoded it (else nothing)
  COMMAND  t_ns int64, step uint32, policy_version uint32, 6 doubles (u), then the controller (UTF-8)
  FINISH   t_ns int64, seq uint32, then JSON of the EpisodeSummary (bags.EpisodeSummary.to_dict)
  MARK     seq uint32 (drain)
  CLOSE    nothing: write out, close a bag left open, answer CLOSED, exit
Child -> parent on the ack pipe: DONE seq (that episode's bag is closed, complete and readable: its
Future may resolve, the fsync follows), MARK seq, ERROR message (UTF-8), CLOSED.
If the data pipe ends without CLOSE (the simulator was killed), the child hands what it has to the OS
(the pending chunk) and exits, leaving the bag cut as a killed in-process recorder would, minus the
records still queued: `adaptive-reach bag repair` makes it whole.
"""

from __future__ import annotations

import atexit
import json
import os
import queue
import select
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import Future
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from . import bags, cdr
from .params import ArmParams

#: The GIL switch interval (s) a background recorder sets if lower than the current one: a thread waiting
#: for the GIL gets it from a busy one only after this long.  CPython's default 5 ms let the writer delay
#: a control step by 5 ms while it opens or closes a bag; 0.2 ms let the writer interrupt the step
#: itself (apply +70 % at 100 Hz); 0.5-1 ms matched no recording (benchmarks/bench_recording.py).
#: Process-wide; 0 leaves it alone.
SWITCH_INTERVAL = 5e-4
_warmed_up = threading.Event()     # the recorder's first-use costs have been paid in this process


class BagRecorder:
    """Writes a Simulator's episode bags, in order, on a thread of its own (background=True) or inline.

    Why a thread: writing a chunk costs ~0.1-0.2 ms (zstd), an fsync 0.5-10 ms, opening a bag ~2 ms and
    closing it ~1 ms (index, footer, metadata.yaml: bags.yaml_block; ruamel took 12-50 ms): on the
    control loop that is jitter a 100 Hz loop cannot afford.  The hot path only puts small records
    (stamps and copies of the arrays; the ArmState's CDR too when the caller encoded it to publish it:
    Simulator.encode_states) on a SimpleQueue; the thread encodes the rest (arm_sim.cdr, a few us a
    step), writes (bags._write_mcap_message), flushes and closes.
    Flushing: every flush_every messages (~7 steps) and, once the queue runs dry, flush_period s after
    the first unflushed message at the latest, so a killed process loses little (60-message chunks
    would make bags ~20 % smaller but lose 3x more at a kill).
    Chunks go to the OS without fsync (that survives a kill of the process); one fsync per bag once it
    is closed.  An episode's Future resolves when its bag is closed, complete and readable, before that
    fsync, so an EpisodeResult waits ~1 ms for its bag, not for the disk.
    Errors (a full disk, ...) never reach the caller: they are counted in `errors`, the last kept in
    `error` and passed to on_error(message); that episode's recording stops, the next one starts anew.
    The thread shares the GIL with the control loop, so it lowers the switch interval (SWITCH_INTERVAL:
    the loop then waits about that long for the GIL while the writer is busy, if the OS keeps the
    writer on a CPU) and first writes a scratch bag (the first use of rosbags costs ~0.2-0.4 s:
    typestore, generated serialisers, imports) rather than in the first episode.
    """

    def __init__(self, params: ArmParams, background: bool = True, flush_every: int = 20,
                 flush_period: float = 0.05, fsync: bool = False,
                 on_error: Optional[Callable[[str], None]] = None):
        self.params = params
        self.flush_every = flush_every
        self.flush_period = flush_period
        self.fsync = fsync
        self.on_error = on_error
        self.error = ""
        self.errors = 0
        self._writer: Optional[bags.EpisodeBagWriter] = None
        self._closed_unsynced: Optional[bags.EpisodeBagWriter] = None   # finished, fsync to come
        self._path = None             # the bag being written (for error messages)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = None
        if background:
            if 0 < SWITCH_INTERVAL < sys.getswitchinterval():
                sys.setswitchinterval(SWITCH_INTERVAL)
            self._thread = threading.Thread(target=self._run, name="bag-recorder", daemon=True)
            self._thread.start()
            atexit.register(self.close)   # a forgotten close() still writes out the queue at exit

    @property
    def background(self) -> bool:
        return self._thread is not None

    # ---- the hot path's side: records only ----
    def open(self, path: Path, info: dict, t_ns: int) -> None:
        self._put(("open", path, info, t_ns))

    def state(self, t_ns: int, step: int, q, qd, a, hand, hand_velocity, goal: bool,
              data: Optional[bytes] = None) -> None:
        """One state; the arrays must not change afterwards (pass copies).  data: its ArmState CDR if
        already encoded (bags.EpisodeBagWriter.state)."""
        self._put(("state", t_ns, step, q, qd, a, hand, hand_velocity, goal, data))

    def command(self, t_ns: int, step: int, u, controller: str, policy_version: int) -> None:
        self._put(("command", t_ns, step, u, controller, policy_version))

    def finish(self, t_ns: int, summary: bags.EpisodeSummary) -> Future:
        """Record the result and close the bag; the Future resolves with summary once it is closed
        (also when the recording failed: see `error`)."""
        fut = Future()
        self._put(("finish", t_ns, summary, fut))
        return fut

    def drain(self, timeout: Optional[float] = None) -> bool:
        """Wait until every record put so far is written; False on timeout."""
        done = threading.Event()
        self._put(("mark", done))
        return done.wait(timeout)

    def close(self) -> None:
        """Write out the queue, close a bag left open and stop the thread (later records: inline)."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None
            atexit.unregister(self.close)
        self._guard(self._close_writer)

    def _put(self, rec: tuple) -> None:
        if self._thread is not None:
            self._queue.put(rec)
        else:
            self._handle(rec)

    # ---- the writer's side ----
    def _run(self) -> None:
        self._warm_up()
        due = None          # when the pending chunk must be flushed, if nothing else comes first
        while True:
            w = self._writer
            if w is None or not w.pending:
                due = None
            elif due is None:
                due = time.monotonic() + self.flush_period
            try:
                rec = self._queue.get(timeout=None if due is None else max(0.0, due - time.monotonic()))
            except queue.Empty:
                self._guard(w.flush)
                continue
            if rec is None:
                return
            self._handle(rec)

    def _warm_up(self) -> None:
        """Write and close a scratch bag once per process (see the class docstring)."""
        if _warmed_up.is_set():
            return
        z2, z6 = np.zeros(2), np.zeros(6)
        try:
            with tempfile.TemporaryDirectory(prefix="arm_sim_warm_up_") as d:
                w = bags.EpisodeBagWriter(Path(d) / "bag", self.params, {"target": [0.0, 0.0]}, fsync=False)
                w.info(0)
                w.state(0, 0, z2, z2, z6, z2, z2, False)
                w.state(0, 1, z2, z2, z6, z2, z2, False, data=cdr.encode_arm_state(
                    0, z2, z2, z6, z2, z2, z2, 0, 1, False))
                w.command(0, 0, z6, "")
                w.result(0, bags.EpisodeSummary(z2, 0.0, 0.0, 0.0, False, 0, 0.0))
                w.close()
        except Exception:  # noqa: BLE001 - only an optimisation: real bags report their own errors
            pass
        _warmed_up.set()

    def _handle(self, rec: tuple) -> None:
        kind = rec[0]
        if kind == "mark":
            rec[1].set()
            return
        if kind == "open":
            self._guard(self._close_writer)      # a bag left open (never finished): close it
            self._guard(self._open, *rec[1:])
        elif self._writer is not None:
            self._guard(getattr(self, "_" + kind), *rec[1:])
        if kind == "finish":
            rec[3].set_result(rec[2])            # complete and readable: the EpisodeResult may go out
            w, self._closed_unsynced = self._closed_unsynced, None
            if w is not None:
                self._guard(w.sync)              # durable (fsync: 0.5-10 ms, off the result's path)

    def _guard(self, fn, *args) -> None:
        """fn(*args); an error stops this episode's recording instead of propagating."""
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - any failure of the disk or the writer is reported
            w, self._writer = self._writer, None
            self.errors += 1
            self.error = f"recording {self._path} failed: {type(exc).__name__}: {exc}"
            try:
                if w is not None:
                    w.close()                    # what was written stays readable
                if self.on_error is not None:
                    self.on_error(self.error)
            except Exception:  # noqa: BLE001 - best effort: the error above is the one to report
                pass

    def _open(self, path: Path, info: dict, t_ns: int) -> None:
        self._path = path
        self._writer = bags.EpisodeBagWriter(path, self.params, info, flush_every=self.flush_every,
                                             fsync=self.fsync)
        self._writer.info(t_ns)

    def _state(self, t_ns, step, q, qd, a, hand, hv, goal, data) -> None:
        self._writer.state(t_ns, step, q, qd, a, hand, hv, goal, data=data)

    def _command(self, t_ns, step, u, controller, policy_version) -> None:
        self._writer.command(t_ns, step, u, controller, policy_version)

    def _finish(self, t_ns, summary, fut) -> None:
        self._writer.result(t_ns, summary)
        w, self._writer = self._writer, None
        w.close()
        self._closed_unsynced = w

    def _close_writer(self) -> None:
        w = self._writer
        if w is not None:
            w.close(sync=True)
            self._writer = None

_HEAD = struct.Struct("<IB")            # payload length, kind
PARAMS, OPEN, STATE, COMMAND, FINISH, MARK, CLOSE = range(1, 8)
DONE, MARKED, ERROR, CLOSED = range(1, 5)
_T = struct.Struct("<q")
_STATE = struct.Struct("<qIB")          # t_ns, step, in_goal
_COMMAND = struct.Struct("<qII")        # t_ns, step, policy_version
_FINISH = struct.Struct("<qI")          # t_ns, seq
_SEQ = struct.Struct("<I")
_N_STATE = 14                           # doubles: q 2, qd 2, a 6, hand 2, hand_velocity 2
PIPE_SIZE = 1 << 20                     # bytes the data pipe holds (~3,000 steps) before a write blocks
_F_SETPIPE_SZ = 1031                    # fcntl.F_SETPIPE_SZ (Linux; Python 3.10+ names it)


def _record(kind: int, payload: bytes = b"") -> bytes:
    return _HEAD.pack(len(payload), kind) + payload


def _json(obj) -> bytes:
    return json.dumps(obj, default=lambda o: o.item() if isinstance(o, np.generic) else str(o)).encode()


def _summary_from_dict(d: dict) -> bags.EpisodeSummary:
    d = dict(d)
    d["target"] = np.asarray(d["target"], dtype=float)
    return bags.EpisodeSummary(**d)


class _Link:
    """One child process: its pipes, and what waits for its answers."""

    def __init__(self, proc: subprocess.Popen, fd: int):
        self.proc = proc
        self.fd = fd                             # the data pipe's write end (-1 once closed)
        self.lock = threading.Lock()
        self.seq = 0
        self.finishing: dict = {}               # seq -> (Future, summary)
        self.marks: dict = {}                   # seq -> threading.Event
        self.dead = False                       # the child is gone (the ack pipe ended)
        self.acks: Optional[threading.Thread] = None

    def wait_for(self, table: dict, value) -> Optional[int]:
        """A new sequence number with value registered in table; None if the child is gone."""
        with self.lock:
            if self.dead or self.fd < 0:
                return None
            self.seq = (self.seq + 1) & 0xFFFFFFFF
            table[self.seq] = value
            return self.seq


class RecorderProcess:
    """BagRecorder's interface (open, state, command, finish, drain, close, error, errors),
    the writing done by a child process.

    finish() returns a Future resolved (on the ack reader thread, as BagRecorder resolves it on its
    writer thread) once the child reports the bag closed and readable, or at once if the child is
    gone.  Errors of the child's writer (a full disk, ...) come back as messages: counted in `errors`,
    the last in `error`, passed to on_error.  A child that dies is reported the same way (what waits
    for it is resolved) and started anew at the next episode.  After close(), records are written
    inline in this process.
    batch: records (a step is a command and a state) gathered per write to the pipe, fewer wake-ups
    of the child; FINISH and MARK go at once, and Simulator.flush_records (the node's timer) sends
    what waited flush_period.  defer: a due batch waits for send_batch() (Simulator.send_records),
    which the node calls once the step's state is published.  So a kill of the
    simulator loses at most batch - 1 records or flush_period more than the thread's recorder does.
    A child that falls behind by more than the pipe holds (PIPE_SIZE) makes the loop's write wait.
    """

    def __init__(self, params: ArmParams, flush_every: int = 20, flush_period: float = 0.05,
                 fsync: bool = False, on_error: Optional[Callable[[str], None]] = None, batch: int = 8):
        self.params = params
        self.batch = max(1, int(batch))
        self._since = 0.0
        self.defer = False                      # batches wait for send_batch() (the node's call)
        self.flush_every = flush_every
        self.flush_period = flush_period
        self.fsync = fsync
        self.on_error = on_error
        self.error = ""
        self.errors = 0
        self._out: list = []                    # records not yet written (a command waits for its state)
        self._link: Optional[_Link] = None
        self._inline = None                     # after close(): a BagRecorder writing in this process
        self._start()
        atexit.register(self.close)

    @property
    def background(self) -> bool:
        return self._inline is None

    # ---- the child ----
    def _start(self) -> None:
        data_r, data_w = os.pipe()
        ack_r, ack_w = os.pipe()
        try:
            import fcntl
            fcntl.fcntl(data_w, _F_SETPIPE_SZ, PIPE_SIZE)
        except OSError:     # above /proc/sys/fs/pipe-max-size: the default 64 KiB then
            pass
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        try:
            proc = subprocess.Popen([sys.executable, "-m", "arm_sim.recorder", str(data_r), str(ack_w)],
                                    pass_fds=(data_r, ack_w), stdin=subprocess.DEVNULL, env=env)
        except BaseException:
            for fd in (data_w, ack_r):
                os.close(fd)
            raise
        finally:
            os.close(data_r)
            os.close(ack_w)
        link = _Link(proc, data_w)
        link.acks = threading.Thread(target=self._read_acks, args=(link, ack_r), daemon=True,
                                     name="bag-recorder-acks")
        link.acks.start()
        self._link = link
        self._out = []
        self._write(_record(PARAMS, _json({"params": self.params.to_dict(), "flush_every": self.flush_every,
                                           "flush_period": self.flush_period, "fsync": self.fsync})))

    def _read_acks(self, link: _Link, fd: int) -> None:
        buf = bytearray()
        try:
            while True:
                chunk = os.read(fd, 65536)
                if not chunk:
                    break
                buf += chunk
                while len(buf) >= _HEAD.size:
                    n, kind = _HEAD.unpack_from(buf, 0)
                    if len(buf) < _HEAD.size + n:
                        break
                    payload = bytes(buf[_HEAD.size:_HEAD.size + n])
                    del buf[:_HEAD.size + n]
                    self._ack(link, kind, payload)
        finally:
            os.close(fd)
        code = link.proc.wait()
        with link.lock:
            link.dead = True
            finishing, link.finishing = link.finishing, {}
            marks, link.marks = link.marks, {}
        if code != 0 or finishing or marks:
            self._report(f"the recorder process exited (code {code}); "
                         f"{len(finishing)} episode bag(s) left as far as it wrote them")
        for fut, summary in finishing.values():
            fut.set_result(summary)
        for ev in marks.values():
            ev.set()

    def _ack(self, link: _Link, kind: int, payload: bytes) -> None:
        if kind == DONE:
            with link.lock:
                fut, summary = link.finishing.pop(_SEQ.unpack(payload)[0], (None, None))
            if fut is not None:
                fut.set_result(summary)       # its bag is complete: the EpisodeResult may go out
        elif kind == MARKED:
            with link.lock:
                ev = link.marks.pop(_SEQ.unpack(payload)[0], None)
            if ev is not None:
                ev.set()
        elif kind == ERROR:
            self._report(payload.decode("utf-8", "replace"))

    def _report(self, message: str) -> None:
        self.errors += 1
        self.error = message
        if self.on_error is not None:
            try:
                self.on_error(message)
            except Exception:  # noqa: BLE001 - best effort: the error is kept in self.error
                pass

    def _close_fd(self, link: _Link) -> None:
        with link.lock:
            fd, link.fd = link.fd, -1
        if fd >= 0:
            os.close(fd)

    def _write(self, data: bytes) -> None:
        link = self._link
        if link is None or link.fd < 0:
            return
        if link.dead:
            return self._close_fd(link)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(link.fd, view):]
        except OSError:      # the child died (EPIPE): its ack reader reports it and resolves the waiters
            self._close_fd(link)

    def _send(self, rec: bytes, now: bool = True) -> None:
        """Queue rec; write the queue if now, else once a batch is due (_batch_due) unless the caller
        defers that to its send_batch()."""
        if not self._out:
            self._since = time.monotonic()
        self._out.append(rec)
        if now or (not self.defer and self._batch_due()):
            self._write_out()

    def _batch_due(self) -> bool:
        return len(self._out) >= self.batch or time.monotonic() - self._since >= self.flush_period

    def _write_out(self) -> None:
        out, self._out = self._out, []
        self._write(b"".join(out))

    def send_batch(self) -> None:
        """With defer: write the queue if a batch is due (the node calls this once the step's state
        is published, so the child, woken by the write, cannot delay that publication)."""
        if self._out and self._batch_due():
            self._write_out()

    def flush_pending(self) -> None:
        """Write what waits in this process if it waited flush_period (call it now and then from a
        timer: a loop that stops stepping mid-episode leaves its last records here otherwise)."""
        if self._out and time.monotonic() - self._since >= self.flush_period:
            self._write_out()

    # ---- the hot path's side ----
    def open(self, path: Path, info: dict, t_ns: int) -> None:
        if self._inline is not None:
            return self._inline.open(path, info, t_ns)
        link = self._link
        if link is None or link.dead or link.fd < 0:
            if link is not None:
                self._close_fd(link)
            self._start()              # the previous child died: a new one for this episode
        self._send(_record(OPEN, _T.pack(int(t_ns)) + _json({"path": str(path), "info": info})), now=False)

    def state(self, t_ns: int, step: int, q, qd, a, hand, hand_velocity, goal: bool,
              data: Optional[bytes] = None) -> None:
        if self._inline is not None:
            return self._inline.state(t_ns, step, q, qd, a, hand, hand_velocity, goal, data)
        self._send(_record(STATE, b"".join((
            _STATE.pack(int(t_ns), int(step), 1 if goal else 0), np.asarray(q, "<f8").tobytes(),
            np.asarray(qd, "<f8").tobytes(), np.asarray(a, "<f8").tobytes(),
            np.asarray(hand, "<f8").tobytes(), np.asarray(hand_velocity, "<f8").tobytes(), data or b""))),
            now=False)

    def command(self, t_ns: int, step: int, u, controller: str, policy_version: int) -> None:
        if self._inline is not None:
            return self._inline.command(t_ns, step, u, controller, policy_version)
        self._send(_record(COMMAND, _COMMAND.pack(int(t_ns), int(step), int(policy_version)) +
                           np.asarray(u, "<f8").tobytes() + str(controller).encode()), now=False)

    def finish(self, t_ns: int, summary: bags.EpisodeSummary) -> Future:
        """Record the result and close the bag; the Future resolves with summary once it is closed
        (also when the recording failed: see `error`)."""
        if self._inline is not None:
            return self._inline.finish(t_ns, summary)
        fut = Future()
        seq = None if self._link is None else self._link.wait_for(self._link.finishing, (fut, summary))
        if seq is None:
            fut.set_result(summary)
            return fut
        self._send(_record(FINISH, _FINISH.pack(int(t_ns), seq) + _json(summary.to_dict())))
        return fut

    def drain(self, timeout: Optional[float] = None) -> bool:
        """Wait until every record sent so far is written; False on timeout."""
        if self._inline is not None:
            return self._inline.drain(timeout)
        ev = threading.Event()
        seq = None if self._link is None else self._link.wait_for(self._link.marks, ev)
        if seq is None:
            return True
        self._send(_record(MARK, _SEQ.pack(seq)))
        return ev.wait(timeout)

    def close(self, timeout: float = 30.0) -> None:
        """Write out what was sent, close a bag left open and stop the child (later records: inline)."""
        if self._inline is not None:
            return
        link = self._link
        if link is not None:
            self._send(_record(CLOSE))
            self._close_fd(link)
            link.acks.join(timeout)
            if link.proc.poll() is None:
                try:
                    link.proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    link.proc.kill()
                    self._report("the recorder process did not stop in time: killed")
        self._inline = BagRecorder(self.params, background=False, flush_every=self.flush_every,
                                   flush_period=self.flush_period, fsync=self.fsync, on_error=self.on_error)
        atexit.unregister(self.close)


# ---------------------------------------------------------------------------------------------------
# The child
# ---------------------------------------------------------------------------------------------------
def _child(data_fd: int, ack_fd: int) -> int:
    def ack(kind: int, payload: bytes = b"") -> None:
        try:
            os.write(ack_fd, _record(kind, payload))
        except OSError:      # the simulator is gone; its bags still get what was sent
            pass

    def report(message: str) -> None:
        ack(ERROR, message.encode("utf-8", "replace"))

    buf = bytearray()
    recorder = None
    due = None               # when the pending chunk must be flushed, if nothing else comes first
    while True:
        w = recorder._writer if recorder is not None else None
        if w is None or not w.pending:
            due = None
        elif due is None:
            due = time.monotonic() + recorder.flush_period
        ready, _, _ = select.select([data_fd], [], [], None if due is None else max(0.0, due - time.monotonic()))
        if not ready:
            recorder._guard(w.flush)
            continue
        chunk = os.read(data_fd, 1 << 20)
        if not chunk:        # no CLOSE: the simulator died; hand the pending chunk to the OS, leave the bag cut
            if w is not None:
                recorder._guard(w.flush)
            return 0
        buf += chunk
        pos = 0
        while len(buf) - pos >= _HEAD.size:
            n, kind = _HEAD.unpack_from(buf, pos)
            start = pos + _HEAD.size
            if len(buf) - start < n:
                break
            payload = bytes(buf[start:start + n])
            pos = start + n
            try:
                if kind == PARAMS:
                    cfg = json.loads(bytes(payload))
                    recorder = BagRecorder(ArmParams.from_dict(cfg["params"]), background=False,
                                           flush_every=int(cfg["flush_every"]),
                                           flush_period=float(cfg["flush_period"]), fsync=bool(cfg["fsync"]),
                                           on_error=report)
                    recorder._warm_up()
                elif kind == STATE:
                    t_ns, step, goal = _STATE.unpack_from(payload, 0)
                    v = np.frombuffer(payload, "<f8", _N_STATE, _STATE.size).astype(float)
                    data = bytes(payload[_STATE.size + 8 * _N_STATE:]) or None
                    recorder._handle(("state", t_ns, step, v[0:2], v[2:4], v[4:10], v[10:12], v[12:14],
                                      bool(goal), data))
                elif kind == COMMAND:
                    t_ns, step, version = _COMMAND.unpack_from(payload, 0)
                    u = np.frombuffer(payload, "<f8", 6, _COMMAND.size).astype(float)
                    controller = bytes(payload[_COMMAND.size + 48:]).decode()
                    recorder._handle(("command", t_ns, step, u, controller, version))
                elif kind == OPEN:
                    (t_ns,) = _T.unpack_from(payload, 0)
                    d = json.loads(bytes(payload[_T.size:]))
                    recorder._handle(("open", Path(d["path"]), d["info"], t_ns))
                elif kind == FINISH:
                    t_ns, seq = _FINISH.unpack_from(payload, 0)
                    fut = Future()
                    fut.add_done_callback(lambda _f, seq=seq: ack(DONE, _SEQ.pack(seq)))
                    recorder._handle(("finish", t_ns, _summary_from_dict(json.loads(bytes(payload[_FINISH.size:]))),
                                      fut))
                elif kind == MARK:
                    ack(MARKED, bytes(payload))
                elif kind == CLOSE:
                    if recorder is not None:
                        recorder.close()
                    ack(CLOSED)
                    return 0
                else:
                    report(f"recorder process: unknown record kind {kind}")
            except Exception as exc:  # noqa: BLE001 - a bad record is reported, the next one goes on
                report(f"recorder process: {type(exc).__name__}: {exc}")
        del buf[:pos]


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # A Ctrl-C in the simulator's terminal reaches its whole process group: the simulator then closes
    # its episode and sends CLOSE; this child must live until it has written that out.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    return _child(int(argv[0]), int(argv[1]))


if __name__ == "__main__":
    sys.exit(main())
