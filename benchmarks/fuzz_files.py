"""File fuzzing: policy files and episode bags mutated, every reader fed the result.

Mutations: truncation at every chunk boundary (bags) and at random offsets, bit flips in headers and
in records, the magic replaced, absurd declared lengths (an MCAP record's length, a chunk's sizes, a
zip member's sizes, an .npy header's shape), a newer format version.  Each mutated file is read by
the readers the commands use (bags.read_bag_file / read_episodes / bag_info, XCSFPolicy.load) in a
child process with a memory limit and a time limit, so a crash, a hang or an unbounded allocation is
seen and counted rather than taking this process down.  For a bag that reads, `bag repair` is run too
and the repaired bag must hold at least the messages the damaged one gave (never worse).

    python benchmarks/fuzz_files.py [--bags N] [--policies N] [--seed S]

prints the counts (goal: >= 2,000 mutated files, 0 crashes, 0 hangs, repair never worse).
test/test_fuzz_files.py runs it short.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import struct
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import _common  # noqa: F401 - the repo on sys.path
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
#: A reader taking longer than this (s) on one file counts as a hang; more memory than this (bytes)
#: as an unbounded allocation.
HANG_S = 20.0
MEMORY_LIMIT = 1 << 30

# ---- mutations ----------------------------------------------------------------------------------
def bag_mutations(data: bytes, rng: np.random.Generator, n: int):
    """(name, bytes) mutations of an MCAP file: every chunk boundary cut, then random ones."""
    from mcap.reader import make_reader
    import io
    summary = make_reader(io.BytesIO(data)).get_summary()
    bounds = sorted({c.chunk_start_offset for c in summary.chunk_indexes} |
                    {c.chunk_start_offset + c.chunk_length for c in summary.chunk_indexes})
    out = [(f"cut at chunk boundary {b}", data[:b]) for b in bounds]
    out += [(f"cut at chunk boundary {b} - 1", data[:b - 1]) for b in bounds[:5]]
    chunks = summary.chunk_indexes
    kinds = ["cut", "flip", "flip header", "flip record", "magic", "record length", "chunk sizes", "garbage",
             "newer format"]
    while len(out) < n:
        kind = kinds[int(rng.integers(len(kinds)))]
        b = bytearray(data)
        if kind == "cut":
            k = int(rng.integers(len(b)))
            out.append((f"cut at {k}", bytes(b[:k])))
            continue
        if kind == "flip":
            for _ in range(int(rng.integers(1, 16))):
                k = int(rng.integers(len(b)))
                b[k] ^= 1 << int(rng.integers(8))
        elif kind == "flip header":
            k = int(rng.integers(8, 64))
            b[k] ^= 1 << int(rng.integers(8))
        elif kind == "flip record":
            c = chunks[int(rng.integers(len(chunks)))]
            k = c.chunk_start_offset + int(rng.integers(min(c.chunk_length, 60)))
            b[k] ^= 1 << int(rng.integers(8))
        elif kind == "magic":
            b[:8] = b"\x89MCAP1\r\n" if rng.random() < 0.5 else bytes(rng.integers(0, 256, 8, dtype=np.uint8))
        elif kind == "record length":
            c = chunks[int(rng.integers(len(chunks)))]
            value = int(rng.choice([2**63 - 1, 2**40, len(b), len(b) * 2, 0, 1]))
            b[c.chunk_start_offset + 1:c.chunk_start_offset + 9] = struct.pack("<Q", value)
        elif kind == "chunk sizes":
            c = chunks[int(rng.integers(len(chunks)))]
            field = int(rng.choice([25, 33 + 4 + 4 + 4]))  # uncompressed size, or compressed size (after "zstd")
            value = int(rng.choice([2**62, 2**31, 0, 1 << 27]))
            b[c.chunk_start_offset + field:c.chunk_start_offset + field + 8] = struct.pack("<Q", value)
        elif kind == "garbage":
            k = int(rng.integers(len(b) - 64))
            b[k:k + 64] = bytes(rng.integers(0, 256, 64, dtype=np.uint8))
        elif kind == "newer format":
            text = b'"format_version": 1'
            k = bytes(b).find(text)
            if k < 0:
                continue
            b[k:k + len(text)] = b'"format_version": 9'
        out.append((kind, bytes(b)))
    return out[:max(n, len(bounds))]


def policy_mutations(data: bytes, rng: np.random.Generator, n: int):
    import zipfile
    import io
    infos = zipfile.ZipFile(io.BytesIO(data)).infolist()
    kinds = ["cut", "flip", "flip member", "magic", "zip sizes", "npy shape", "garbage", "random bytes"]
    out = []
    while len(out) < n:
        kind = kinds[int(rng.integers(len(kinds)))]
        b = bytearray(data)
        if kind == "cut":
            out.append((kind, bytes(b[:int(rng.integers(len(b)))])))
            continue
        if kind == "flip":
            for _ in range(int(rng.integers(1, 8))):
                k = int(rng.integers(len(b)))
                b[k] ^= 1 << int(rng.integers(8))
        elif kind == "flip member":
            info = infos[int(rng.integers(len(infos)))]
            start = info.header_offset + 30 + len(info.filename)
            k = start + int(rng.integers(max(1, min(info.compress_size, 200))))
            b[k % len(b)] ^= 1 << int(rng.integers(8))
        elif kind == "magic":
            b[:4] = bytes(rng.integers(0, 256, 4, dtype=np.uint8))
        elif kind == "zip sizes":
            info = infos[int(rng.integers(len(infos)))]
            at = info.header_offset + int(rng.choice([18, 22]))     # local header compressed / uncompressed size
            b[at:at + 4] = struct.pack("<I", int(rng.choice([0xFFFFFFFF, 0x7FFFFFFF, 0, 1])))
        elif kind == "npy shape":
            # a stored (uncompressed) member's shape, rewritten in place to an absurd one
            k = bytes(b).find(b"'shape': (")
            if k < 0:
                b[int(rng.integers(len(b)))] ^= 0xFF
            else:
                b[k + 10:k + 16] = b"99999999"[:6]
        elif kind == "garbage":
            k = int(rng.integers(max(1, len(b) - 64)))
            b[k:k + 64] = bytes(rng.integers(0, 256, 64, dtype=np.uint8))
        elif kind == "random bytes":
            b = bytearray(rng.integers(0, 256, int(rng.integers(0, 5000)), dtype=np.uint8).tobytes())
        out.append((kind, bytes(b)))
    return out


# ---- the readers, in a child process ------------------------------------------------------------
CHILD = r"""
import json, resource, sys, traceback
resource.setrlimit(resource.RLIMIT_AS, ({limit}, {limit}))
sys.path.insert(0, {root!r})
from pathlib import Path
from arm_sim import bags
from xcsf_policy.policy import PolicyFileError, XCSFPolicy
for line in sys.stdin:
    job = json.loads(line)
    out = {{"id": job["id"]}}
    try:
        if job["kind"] == "policy":
            try:
                XCSFPolicy.load(job["path"])
                out["result"] = "read"
            except PolicyFileError as exc:
                out["result"], out["reason"] = "refused", str(exc)[:300]
        else:
            folder = Path(job["path"])
            try:
                c = bags.read_bag_file(next(folder.glob("*.mcap")))
                n = sum(c.topic_counts.values())
                bags.bag_info(folder)
                bags.read_episodes(folder)
                out["result"] = "damaged" if (c.truncated or c.damage) else "read"
                out["messages"] = n
                out["reason"] = c.error[:300]
                if n:
                    fixed = bags.repair_bag(folder, folder.with_name(folder.name + ".fixed"))
                    r = bags.read_bag_file(next(fixed.glob("*.mcap")))
                    out["repaired"] = sum(r.topic_counts.values())
                    out["repaired_whole"] = not (r.truncated or r.damage)
            except (bags.BagError, FileNotFoundError) as exc:
                out["result"], out["reason"] = "refused", str(exc)[:300]
    except MemoryError:
        out["result"] = "memory"
    except BaseException as exc:
        out["result"] = "crash"
        out["reason"] = traceback.format_exc()[-1500:]
    print(json.dumps(out), flush=True)
"""


class Reader:
    """A child process reading files on request, restarted when it dies or hangs."""

    def __init__(self):
        self.proc = None
        self._start()

    def _start(self):
        code = CHILD.format(limit=MEMORY_LIMIT, root=str(ROOT))
        self.proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, bufsize=1)

    def read(self, job: dict) -> dict:
        import select
        self.proc.stdin.write(json.dumps(job) + "\n")
        self.proc.stdin.flush()
        ready, _, _ = select.select([self.proc.stdout], [], [], HANG_S)
        if not ready:
            self.proc.kill()
            self.proc.wait()
            self._start()
            return {"id": job["id"], "result": "hang"}
        line = self.proc.stdout.readline()
        if not line:
            code = self.proc.wait()
            self._start()
            return {"id": job["id"], "result": "crash", "reason": f"the reader process died (code {code})"}
        return json.loads(line)

    def close(self):
        if self.proc and self.proc.poll() is None:
            self.proc.stdin.close()
            self.proc.wait(timeout=10)


def run(n_bags: int = 1000, n_policies: int = 1000, seed: int = 0) -> dict:
    from arm_sim import ArmParams, bags, make_target_sets, rollout, task
    rng = np.random.default_rng(seed)
    tmp = Path(tempfile.mkdtemp(prefix="fuzz_files_"))
    p = ArmParams()
    res = rollout(p, task.open_loop_policy(rng.uniform(0, 0.2, size=(200, 6))), make_target_sets(p)["L"][:1],
                  record=True)
    ep = bags.episodes_from_rollout(p, res, "open_loop", first_id=1)[0]
    src = bags.write_episode(tmp / "src" / "ep", p, ep)
    bag_bytes = (src / "ep.mcap").read_bytes()
    meta = (src / "metadata.yaml").read_text()
    policy_bytes = (ROOT / "policies" / "pi0.npz").read_bytes()
    counts = {"bags": Counter(), "policies": Counter(), "worse": [], "crashes": [], "hangs": [],
              "memory": [], "repaired_whole": 0, "repaired": 0}
    reader = Reader()
    t0 = time.monotonic()
    try:
        for i, (name, data) in enumerate(bag_mutations(bag_bytes, rng, n_bags)):
            folder = tmp / "bags" / f"b{i:05d}"
            folder.mkdir(parents=True)
            (folder / f"b{i:05d}.mcap").write_bytes(data)
            (folder / "metadata.yaml").write_text(meta)
            r = reader.read({"id": i, "kind": "bag", "path": str(folder)})
            counts["bags"][r["result"]] += 1
            if r["result"] in ("crash", "hang", "memory"):
                counts[{"crash": "crashes", "hang": "hangs", "memory": "memory"}[r["result"]]].append(
                    f"bag {name}: {r.get('reason', '')[-400:]}")
            if "repaired" in r:
                counts["repaired"] += 1
                counts["repaired_whole"] += bool(r.get("repaired_whole"))
                if r["repaired"] < r["messages"]:
                    counts["worse"].append(f"bag {name}: {r['messages']} -> {r['repaired']} messages")
        for i, (name, data) in enumerate(policy_mutations(policy_bytes, rng, n_policies)):
            path = tmp / "policies" / f"p{i:05d}.npz"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
            r = reader.read({"id": i, "kind": "policy", "path": str(path)})
            counts["policies"][r["result"]] += 1
            if r["result"] in ("crash", "hang", "memory"):
                counts[{"crash": "crashes", "hang": "hangs", "memory": "memory"}[r["result"]]].append(
                    f"policy {name}: {r.get('reason', '')[-400:]}")
            path.unlink()
    finally:
        reader.close()
    counts["seconds"] = time.monotonic() - t0
    import shutil
    shutil.rmtree(tmp, ignore_errors=True)
    return counts


def report(c: dict) -> str:
    nb, npol = sum(c["bags"].values()), sum(c["policies"].values())
    lines = [f"bags     {nb:>6} mutated: " + ", ".join(f"{k} {v}" for k, v in sorted(c["bags"].items())),
             f"policies {npol:>6} mutated: " + ", ".join(f"{k} {v}" for k, v in sorted(c["policies"].items())),
             f"repair: {c['repaired']} bags with readable messages repaired, {c['repaired_whole']} whole "
             f"afterwards, {len(c['worse'])} with fewer messages than before",
             f"crashes {len(c['crashes'])}, hangs (> {HANG_S:g} s) {len(c['hangs'])}, over "
             f"{MEMORY_LIMIT >> 20} MiB {len(c['memory'])}; {c['seconds']:.0f} s"]
    for what in ("crashes", "hangs", "memory", "worse"):
        for item in c[what][:5]:
            lines.append(f"  {what}: {item}")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bags", type=int, default=1000, help="mutated bags")
    ap.add_argument("--policies", type=int, default=1200, help="mutated policy files")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    c = run(args.bags, args.policies, args.seed)
    print(report(c))
    total = sum(c["bags"].values()) + sum(c["policies"].values())
    ok = total >= 2000 and not (c["crashes"] or c["hangs"] or c["memory"] or c["worse"])
    print(f"goal (>= 2,000 mutated files, 0 crashes, 0 hangs, repair never worse): {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
