"""Defects found by trying the project as a new user would (issue 19), each with the behaviour that
replaces it: damaged policy files and bags refused with a reason, commands that never overwrite or
lose a file, out-of-range values refused."""

import json
import zlib

import numpy as np
import pytest

from arm_sim import ArmParams, bags, make_target_sets, rollout, task
from conftest import ROOT

P = ArmParams()
POLICY = ROOT / "policies" / "pi0.npz"


# ---- policy files ----------------------------------------------------------------------------------
def _flip_until(data: bytes, wanted, rng, max_tries: int = 2000) -> bytes:
    """Flip one byte at a time at random offsets of a copy of data until wanted(copy) holds."""
    for _ in range(max_tries):
        b = bytearray(data)
        k = int(rng.integers(len(b)))
        b[k] ^= 0xFF
        if wanted(bytes(b)):
            return bytes(b)
    raise AssertionError("no such flip found")


def test_a_policy_file_with_flipped_bytes_is_a_policy_file_error_not_a_zlib_error(tmp_path):
    """A flip inside a compressed member made numpy's reader raise zlib.error, which no caller knew."""
    import zipfile
    from xcsf_policy.policy import PolicyFileError, XCSFPolicy

    data = POLICY.read_bytes()
    with zipfile.ZipFile(POLICY) as zf:
        info = zf.getinfo("xcsf.weights.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    rng = np.random.default_rng(3)
    path = tmp_path / "flipped.npz"

    def raises_zlib(b: bytes) -> bool:
        path.write_bytes(b)
        try:
            with np.load(path, allow_pickle=False) as d:
                d["xcsf.weights"]
        except zlib.error:
            return True
        except Exception:  # noqa: BLE001 - another error: look for a flip that gives zlib.error
            return False
        return False

    for _ in range(200):                       # a flip inside the weights' deflate stream
        b = bytearray(data)
        k = start + int(rng.integers(64, info.compress_size - 64))
        b[k] ^= 0xFF
        if raises_zlib(bytes(b)):
            break
    else:
        pytest.fail("no flip giving zlib.error found")
    with pytest.raises(PolicyFileError, match="not a readable policy file"):
        XCSFPolicy.load(path)


def test_random_bytes_are_refused_without_numpy_s_unsafe_loading_advice(tmp_path):
    from xcsf_policy.policy import PolicyFileError, XCSFPolicy
    path = tmp_path / "random.npz"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    with pytest.raises(PolicyFileError) as info:
        XCSFPolicy.load(path)
    assert "pickle" not in str(info.value).lower() and "unsafe" not in str(info.value).lower()
    assert "not a readable policy file" in str(info.value)


def test_a_policy_member_declaring_more_data_than_it_holds_is_refused_before_it_is_read(tmp_path):
    """An .npy header whose shape claims 10^12 values: refused, nothing of that size allocated."""
    import io
    import zipfile
    from xcsf_policy.policy import PolicyFileError, XCSFPolicy

    arrays = {k: v for k, v in np.load(POLICY, allow_pickle=False).items()}
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arrays["xcsf.weights"])
    npy = buf.getvalue()
    shape = repr(arrays["xcsf.weights"].shape).encode()
    assert shape in npy
    big = npy.replace(shape, b"(1000000000000,)".ljust(len(shape)), 1)
    out = tmp_path / "absurd.npz"
    with zipfile.ZipFile(out, "w") as zf:
        for k, v in arrays.items():
            if k == "xcsf.weights":
                zf.writestr("xcsf.weights.npy", big)
            else:
                b = io.BytesIO()
                np.lib.format.write_array(b, v)
                zf.writestr(k + ".npy", b.getvalue())
    with pytest.raises(PolicyFileError, match="declares"):
        XCSFPolicy.load(out)


# ---- bags ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def episode():
    rng = np.random.default_rng(5)
    res = rollout(P, task.open_loop_policy(rng.uniform(0, 0.2, size=(200, 6))), make_target_sets(P)["L"][:1],
                  record=True)
    return bags.episodes_from_rollout(P, res, "open_loop", first_id=1)[0]


def _chunks(path):
    """(record offset, Chunk) of every chunk record of an MCAP file."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader
    out = []
    with open(path, "rb") as fh:
        reader = StreamReader(fh, emit_chunks=True)
        for rec in reader.records:
            if isinstance(rec, Chunk):
                out.append(rec)
    return out


def test_episode_bags_carry_the_crc_of_every_chunk(tmp_path, episode):
    path = bags.write_episode(tmp_path / "ep", P, episode)
    chunks = _chunks(path / "ep.mcap")
    assert len(chunks) > 3
    import zstandard
    for c in chunks:
        assert c.uncompressed_crc != 0
        assert c.uncompressed_crc == zlib.crc32(zstandard.decompress(c.data, c.uncompressed_size))


def test_flipped_bytes_in_a_chunk_are_found_dropped_with_a_reason_and_refused_for_training(tmp_path, episode,
                                                                                           capsys):
    """64 bytes flipped mid-file: `bag info` said complete and read_episodes returned altered states."""
    from mcap.reader import make_reader
    path = bags.write_episode(tmp_path / "demos" / "ep", P, episode)
    mcap = path / "ep.mcap"
    with open(mcap, "rb") as fh:
        index = make_reader(fh).get_summary().chunk_indexes
    mid = index[len(index) // 2]
    data = bytearray(mcap.read_bytes())
    # inside the chunk's compressed bytes (past its record header and fields)
    at = mid.chunk_start_offset + mid.chunk_length - 64 - 16
    data[at:at + 64] = bytes(v ^ 0xFF for v in data[at:at + 64])
    mcap.write_bytes(bytes(data))

    c = bags.read_bag_file(mcap)
    assert c.damage and "dropped" in c.damage[0]
    (e,) = c.episodes
    assert e.damage
    info = bags.bag_info(path)
    assert "DAMAGED" in info and "complete" not in info.splitlines()[0]
    # what was read is what was written: the damaged chunk's states are missing, not altered
    np.testing.assert_array_equal(e.q[:10], episode.q[:10])
    with pytest.raises(bags.BagError, match="damaged"):
        bags.read_episodes(path, allow_damaged=False)
    from reach_cli.main import main
    code = main(["train", "--bags", str(tmp_path / "demos"), "--out", str(tmp_path / "p.npz"),
                 "--iterations", "10"])
    assert code == 1 and "damaged" in capsys.readouterr().err
    assert not (tmp_path / "p.npz").exists()
    # repair keeps the readable part and does not hide the damage: states are still missing
    repaired = bags.repair_bag(path)
    fixed = bags.read_episodes(repaired)
    assert fixed[0].damage and "missing" in fixed[0].damage


def test_bag_repair_twice_keeps_the_original(tmp_path, episode):
    path = bags.write_episode(tmp_path / "ep", P, episode)
    original = (path / "ep.mcap").read_bytes()
    bags.repair_bag(path)
    bags.repair_bag(path)
    assert (tmp_path / "ep.orig" / "ep.mcap").read_bytes() == original
    assert (tmp_path / "ep.orig.2").is_dir()
    assert bags.read_episodes(path)[0].steps == episode.steps


def test_shipped_bags_stay_readable():
    eps = bags.read_episodes(ROOT / "bags" / "demos_L", allow_damaged=False)
    assert eps and all(e.complete and not e.damage for e in eps)


# ---- train -----------------------------------------------------------------------------------------
def test_train_without_out_never_overwrites_a_policy_and_help_shows_the_defaults(tmp_path, monkeypatch,
                                                                                 capsys):
    import shutil
    from reach_cli.main import build_parser, main
    monkeypatch.chdir(tmp_path)
    (tmp_path / "policies").mkdir()
    shipped = tmp_path / "policies" / "pi0.npz"
    shutil.copy(POLICY, shipped)
    before = shipped.read_bytes()
    demos = str(ROOT / "bags" / "demos_L")
    assert main(["train", "--bags", demos, "--iterations", "20"]) == 0
    assert shipped.read_bytes() == before
    written = [p for p in (tmp_path / "policies").glob("*.npz") if p != shipped]
    assert len(written) == 1
    first = written[0].read_bytes()
    capsys.readouterr()
    assert main(["train", "--bags", demos, "--iterations", "20", "--seed", "1"]) == 1
    assert "exists" in capsys.readouterr().err and written[0].read_bytes() == first
    assert main(["train", "--bags", demos, "--iterations", "20", "--seed", "1", "--force"]) == 0
    assert written[0].read_bytes() != first
    sub = build_parser()._subparsers._group_actions[0].choices["train"]
    assert "default: policies/pi_trained.npz" in " ".join(sub.format_help().split())
