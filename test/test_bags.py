"""Episode bags: round trips of every field, standard readers, cut recordings, repair, refusals."""

import json
import textwrap

import numpy as np
import pytest
from mcap.reader import make_reader

from arm_sim import ArmParams, make_target_sets, rollout
from arm_sim import bags, task
from helpers import ROOT, sigkill_when_ready

P = ArmParams()


@pytest.fixture(scope="module")
def episodes():
    rng = np.random.default_rng(11)
    res = rollout(P, task.open_loop_policy(rng.uniform(0, 0.2, size=(200, 6))), make_target_sets(P)["L"][:3],
                  record=True)
    eps = bags.episodes_from_rollout(P, res, "open_loop", policy_version=4, first_id=7, info={"seed": 11})
    eps[1].labels = rng.uniform(0, 1, size=eps[1].u.shape)
    eps[1].labeller = "nops"
    return eps


def test_round_trip_keeps_every_field(tmp_path, episodes):
    for e in episodes:
        bags.write_episode(tmp_path / bags.episode_dirname("ep", e.episode_id, e.target), P, e)
    back = bags.read_episodes(tmp_path)
    assert len(back) == 3
    for e, b in zip(episodes, back):
        assert b.episode_id == e.episode_id and b.controller == "open_loop" and b.policy_version == 4
        np.testing.assert_array_equal(b.target, e.target)
        for name in ("q", "qd", "a", "hand", "hand_velocity", "u"):
            np.testing.assert_array_equal(getattr(b, name), getattr(e, name), err_msg=name)
        np.testing.assert_allclose(b.t, e.t, atol=1e-9)
        for name, value in e.result.to_dict().items():
            assert b.result.to_dict()[name] == value, name
        assert b.info["seed"] == 11 and b.params() == P and b.complete
    np.testing.assert_array_equal(back[1].labels, episodes[1].labels)
    assert back[1].labeller == "nops" and back[0].labels is None


def test_bags_open_with_rosbags_anyreader(tmp_path, episodes):
    from rosbags.highlevel import AnyReader
    path = bags.write_episode(tmp_path / "one", P, episodes[0])
    with AnyReader([path]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics["/arm/state"] == "adaptive_reach/msg/ArmState"
        assert topics["/joint_states"] == "sensor_msgs/msg/JointState"
        n = 0
        for conn, t_ns, raw in reader.messages(connections=[c for c in reader.connections
                                                            if c.topic == "/arm/state"]):
            msg = reader.deserialize(raw, conn.msgtype)
            np.testing.assert_array_equal(msg.q, episodes[0].q[msg.step])
            n += 1
        assert n == episodes[0].q.shape[0]
    meta = (path / "metadata.yaml").read_text()
    assert "storage_identifier: mcap" in meta and "adaptive_reach.info" in meta


def test_offline_bags_are_deterministic(tmp_path, episodes):
    a = bags.write_episode(tmp_path / "a" / "ep", P, episodes[2])
    b = bags.write_episode(tmp_path / "b" / "ep", P, episodes[2])
    assert (a / "ep.mcap").read_bytes() == (b / "ep.mcap").read_bytes()
    assert (a / "metadata.yaml").read_text() == (b / "metadata.yaml").read_text()


def test_never_overwrites(tmp_path, episodes):
    bags.write_episode(tmp_path / "x", P, episodes[0])
    with pytest.raises(FileExistsError):
        bags.write_episode(tmp_path / "x", P, episodes[0])


KILLED_WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    sys.path.insert(0, {root!r})
    from arm_sim import ArmParams, bags
    p = ArmParams()
    w = bags.EpisodeBagWriter({path!r}, p, {{"controller": "killed", "episode_id": 5, "target": [0.0, 0.44]}},
                              flush_every=20)
    w.info(1000)
    for k in range(100):
        w.state(1000 + k * 10_000_000, k, [0.6, 0.7], [k * 0.01, 0.0], [0.1] * 6, [0.3, 0.5], [0.0, 0.0], False)
        w.command(1000 + k * 10_000_000, k, [0.01 * (k % 7)] * 6, "killed")
    w.flush()
    w.state(2_000_000_000, 100, [0.6, 0.7], [1.0, 0.0], [0.1] * 6, [0.3, 0.5], [0.0, 0.0], False)
    print("ready", flush=True)
    time.sleep(60)
""")


def test_sigkill_mid_episode_leaves_a_readable_and_repairable_bag(tmp_path):
    path = tmp_path / "cut"
    sigkill_when_ready(KILLED_WRITER.format(root=str(ROOT), path=str(path)))
    assert not (path / "metadata.yaml").exists()
    contents = bags.read_bag_file(path / "cut.mcap")
    assert contents.truncated
    (ep,) = contents.episodes
    assert not ep.complete and ep.controller == "killed"
    assert ep.steps == 99   # 100 flushed states = 99 whole steps (the 100th command has no state)
    np.testing.assert_allclose(ep.qd[:, 0], np.arange(100) * 0.01, atol=1e-12)
    assert "cut" in bags.bag_info(path)
    repaired = bags.repair_bag(path)
    assert (repaired / "metadata.yaml").exists() and (tmp_path / "cut.orig").exists()
    fixed = bags.read_bag_file(next(repaired.glob("*.mcap")))
    assert not fixed.truncated
    assert fixed.episodes[0].steps == 99
    from rosbags.highlevel import AnyReader
    with AnyReader([repaired]) as reader:
        assert sum(1 for _ in reader.messages()) == contents.topic_counts["/arm/state"] * 2 + \
            contents.topic_counts["/arm/command"] + 1


def _rewrite_info(tmp_path, episodes, **changes):
    e = episodes[0]
    path = tmp_path / "src"
    store_info = {"controller": "x", "episode_id": 1, "target": [0.0, 0.44]}
    with bags.EpisodeBagWriter(path, P, store_info) as w:
        w._info.update(changes)
        w.info(0)
        w.state(1, 0, e.q[0], e.qd[0], e.a[0], e.hand[0], e.hand_velocity[0], False)
    return path


def test_newer_format_version_refused_with_a_clear_message(tmp_path, episodes):
    path = _rewrite_info(tmp_path, episodes, format_version=bags.BAG_FORMAT_VERSION + 1)
    with pytest.raises(bags.BagError, match="newer"):
        bags.read_episodes(path)


def test_foreign_and_corrupt_files_refused(tmp_path, episodes):
    path = _rewrite_info(tmp_path, episodes, format="somebody.else")
    with pytest.raises(bags.BagError, match="not an adaptive_reach"):
        bags.read_episodes(path)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(bags.BagError, match="not an MCAP"):
        bags.read_episodes(junk)
    with pytest.raises(FileNotFoundError):
        bags.read_episodes(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(bags.BagError, match="no .mcap"):
        bags.read_episodes(tmp_path / "empty")
    # Garbage in the middle of a valid bag: the readable part is kept, the rest reported.
    good = bags.write_episode(tmp_path / "good", P, episodes[0])
    data = bytearray((good / "good.mcap").read_bytes())
    with open(good / "good.mcap", "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    # Garbage over the middle chunk's record header.  (Inside a chunk's compressed bytes it may pass
    # unseen: rosbags writes chunks without a CRC and zstd frames without a checksum.)
    mid = chunks[len(chunks) // 2].chunk_start_offset
    data[mid:mid + 64] = b"\xff" * 64
    (good / "good.mcap").write_bytes(bytes(data))
    c = bags.read_bag_file(good / "good.mcap")
    assert c.truncated and c.error
    json.dumps(c.topic_counts)


def test_bag_schemas_are_self_contained_ros2msg_with_cdr_channels_as_foxglove_reads_them():
    """Foxglove decodes ROS 2 MCAP from the file alone: ros2msg schemas that carry the definition of
    every nested type ("MSG: pkg/Type" sections) and cdr message encoding on every channel."""
    import re
    from mcap.reader import make_reader
    path = sorted((ROOT / "bags" / "demos_L").glob("*/*.mcap"))[0]
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert all(ch.message_encoding == "cdr" for ch in summary.channels.values())
    primitives = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
                  "int32", "uint32", "int64", "uint64", "string", "wstring"}
    for schema in summary.schemas.values():
        assert schema.encoding == "ros2msg", schema.name
        text = schema.data.decode()
        defined = set(re.findall(r"^MSG: (\S+)$", text, flags=re.M))
        used = {m.split("[")[0] for m in re.findall(r"^(\S+)\s+\w+", text, flags=re.M)
                if not m.startswith(("MSG:", "="))}
        nested = {u for u in used if u.split("[")[0] not in primitives}
        assert nested <= defined, (schema.name, nested - defined)


def test_metadata_yaml_reads_back_as_written():
    """bags.yaml_block writes metadata.yaml: YAML (ruamel, as rosbags reads it) must read it as the data."""
    from ruamel.yaml import YAML

    data = {"rosbag2_bagfile_information": {
        "version": 9, "names": ["/arm/state", "a b", "true", "1.5", "null", "x: y", "'q'", '"d"', "é", "", "-x"],
        "empty_list": [], "empty_map": {}, "none": None, "flag": False, "float": 0.25,
        "nested": [{"topic_metadata": {"name": "/t", "offered_qos_profiles": []}, "message_count": 3},
                   [1, [2, 3]], {}],
        "custom_data": {"adaptive_reach.info": json.dumps({"a": [1, 2], "b": "c: d"})}}}
    assert YAML(typ="safe").load(bags.yaml_block(data)) == data


def test_metadata_record_in_the_mcap_file_is_metadata_yaml(tmp_path, episodes):
    """The MCAP file's "rosbag2" metadata record holds metadata.yaml's document (as rosbag2 writes it),
    so a lone .mcap file still says what its folder held."""
    from ruamel.yaml import YAML

    path = bags.write_episode(tmp_path / "ep", P, episodes[0])
    meta = YAML(typ="safe").load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    with open(next(path.glob("*.mcap")), "rb") as fh:
        record = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}["rosbag2"]
    assert YAML(typ="safe").load(record["serialized_metadata"]) == meta
    assert record["serialized_metadata"] == bags.yaml_block(meta).strip()
    assert meta["message_count"] == sum(t["message_count"] for t in meta["topics_with_message_count"])
    assert meta["relative_file_paths"] == ["ep.mcap"] and meta["storage_identifier"] == "mcap"


def test_bags_name_their_writer_in_the_mcap_header(tmp_path, episodes):
    path = bags.write_episode(tmp_path / "a", P, episodes[0])
    with open(next(path.glob("*.mcap")), "rb") as fh:
        header = make_reader(fh).get_header()
    assert header.profile == "ros2" and header.library == bags.WRITER_LIBRARY
    assert "mcap-python" in header.library


def test_writing_bags_changes_no_library_state(tmp_path, episodes):
    """Bags go through public APIs only: no module global of rosbags or mcap is replaced."""
    import mcap.writer
    import rosbags.rosbag2.storage_mcap as storage_mcap
    import rosbags.rosbag2.writer as rosbags_writer

    def globals_of(*modules):
        return [(m.__name__, k, id(v)) for m in modules for k, v in sorted(vars(m).items())]

    before = globals_of(storage_mcap, rosbags_writer, mcap.writer)
    bags.write_episode(tmp_path / "a", P, episodes[1])
    bags.repair_bag(tmp_path / "a")
    assert globals_of(storage_mcap, rosbags_writer, mcap.writer) == before


def _rosbags_copy(src, dst):
    """The messages of bag folder src written again with rosbags' public Writer into dst."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
    from ruamel.yaml import YAML

    meta = YAML(typ="safe").load((src / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    types = {t["topic_metadata"]["name"]: t["topic_metadata"]["type"]
             for t in meta["topics_with_message_count"]}
    writer = Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    for k, v in meta["custom_data"].items():
        writer.set_custom_data(k, v)
    writer.open()
    store = bags.typestore()
    conns = {topic: writer.add_connection(topic, msgtype, typestore=store) for topic, msgtype in types.items()}
    for f in sorted(src.glob("*.mcap")):
        for topic, _, t_ns, data in bags.read_bag_file(f, keep_raw=True).raw:
            writer.write(conns[topic], t_ns, data)
    writer.close()
    return dst


def test_bags_hold_what_rosbags_writer_writes_for_the_same_messages(tmp_path, episodes):
    """metadata.yaml, schemas, channels and messages as rosbags' own Writer writes them (its
    ros_distro aside), read back by rosbags' AnyReader; small chunks too (the recorder's flush_every),
    every chunk with its CRC."""
    import zlib

    import zstandard
    from rosbags.highlevel import AnyReader
    from ruamel.yaml import YAML

    e = episodes[1]                                      # with labels: every topic
    ours = [bags.write_episode(tmp_path / "ours" / "ep", P, e)]
    with bags.EpisodeBagWriter(tmp_path / "ours" / "small", P, {"episode_id": 3, "target": [0.1, 0.4]},
                               flush_every=5, fsync=False) as w:
        w.info(1)
        for k in range(23):
            w.state(10 + k, k, e.q[k], e.qd[k], e.a[k], e.hand[k], e.hand_velocity[k], False)
            w.command(10 + k, k, e.u[k], "test", 2)
    ours.append(tmp_path / "ours" / "small")
    for path in ours:
        theirs = _rosbags_copy(path, tmp_path / "theirs" / path.name)
        docs = [YAML(typ="safe").load((p / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
                for p in (path, theirs)]
        assert docs[0].pop("ros_distro") == "jazzy" and docs[1].pop("ros_distro") == "rosbags"
        assert docs[0] == docs[1]
        summaries = []
        for p in (path, theirs):
            with open(next(p.glob("*.mcap")), "rb") as fh:
                s = make_reader(fh).get_summary()
            summaries.append(([(c.topic, c.message_encoding, c.metadata, s.schemas[c.schema_id].name,
                                s.schemas[c.schema_id].encoding, s.schemas[c.schema_id].data)
                               for c in s.channels.values()],
                              {k: n for k, n in s.statistics.channel_message_counts.items() if n}))
        assert summaries[0] == summaries[1]
        read = []
        for p in (path, theirs):
            with AnyReader([p]) as reader:
                read.append([(c.topic, c.msgtype, c.digest, t, bytes(raw)) for c, t, raw in reader.messages()])
        assert read[0] == read[1] and len(read[0]) == docs[0]["message_count"]
        with open(next(path.glob("*.mcap")), "rb") as fh:
            messages = list(make_reader(fh, validate_crcs=True).iter_messages())
        assert len(messages) == docs[0]["message_count"]
        from mcap.records import Chunk
        from mcap.stream_reader import StreamReader
        with open(next(path.glob("*.mcap")), "rb") as fh:
            found = [r for r in StreamReader(fh, emit_chunks=True).records if isinstance(r, Chunk)]
        assert len(found) > (1 if path.name == "small" else 0)
        for c in found:
            assert c.uncompressed_crc == zlib.crc32(zstandard.decompress(c.data, c.uncompressed_size)) != 0
    assert bags.read_episodes(ours[1])[0].q.shape == (23, 2)
