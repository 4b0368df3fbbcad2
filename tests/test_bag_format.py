"""The bag format, without a ROS graph: what we write opens in rosbags and mcap_ros2, message for
message; definitions and type hashes agree with rosbags' own computation; damaged bags fail clearly
or are repaired by reindex."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import Reader as RosbagsReader, ReaderError
from rosbags.typesys import Stores, get_typestore, get_types_from_msg

from conftest import run_hirobot
from hirobot_common.bag import BagError, BagReader, BagWriter, reindex
from hirobot_common.bag.msgdef import full_definition, type_hash
from hirobot_common.bag.qos import qos_from_dict, qos_to_dict
from peer import TOPICS, digest, digest_cdr, make_message

KINDS = ["chatter", "camera", "chunk"]
T0 = 1_700_000_000_000_000_000


def write_bag(path, n=30, compression="none", flush_period=0.5):
    qos = [qos_to_dict(QoSProfile(depth=10))]
    with BagWriter(path, compression=compression, flush_period=flush_period) as w:
        for k in KINDS:
            w.add_topic(TOPICS[k][0], TOPICS[k][1], qos)
        for i in range(n):
            for j, k in enumerate(KINDS):
                w.write(TOPICS[k][0], serialize_message(make_message(k, i)), T0 + i * 10_000_000 + j)
    return path


def read_ros2_messages(path):
    """Decode every message with mcap_ros2 (from the schemas in the file, not from installed types)."""
    with open(path, "rb") as fh:
        return list(make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages())


def typestore_with(type_names):
    """A rosbags typestore that knows our types, parsed from the definitions we store."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name in type_names:
        types.update(get_types_from_msg(full_definition(name).split("=" * 80)[0], name))
    store.register(types)
    return store


@pytest.mark.parametrize("type_name", ["std_msgs/msg/String", "sensor_msgs/msg/Image", "sensor_msgs/msg/JointState",
                                       "hirobot_msgs/msg/ActionChunk", "hirobot_msgs/msg/Command",
                                       "hirobot_msgs/msg/EpisodeStatus"])
def test_type_hash_matches_the_one_computed_from_our_definition(type_name):
    store = typestore_with(["hirobot_msgs/msg/" + n for n in ("ActionChunk", "Command", "EpisodeStatus")])
    assert type_hash(type_name).startswith("RIHS01_")
    assert store.hash_rihs01(type_name) == type_hash(type_name)


def test_full_definition_nests_every_dependency_once():
    text = full_definition("sensor_msgs/msg/Image")
    assert text.count("MSG: std_msgs/Header") == 1 and text.count("MSG: builtin_interfaces/Time") == 1
    assert full_definition("std_msgs/msg/String").count("=" * 80) == 0


@pytest.mark.parametrize("compression", ["none", "zstd", "lz4"])
def test_bag_reads_back_message_for_message_in_rosbags_and_mcap_ros2(tmp_path, compression):
    bag = write_bag(tmp_path / "bag", compression=compression)
    assert (bag / "bag_0.mcap").is_file()
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap" and meta["message_count"] == 90
    assert meta["duration"]["nanoseconds"] == 29 * 10_000_000 + 2

    store = typestore_with(["hirobot_msgs/msg/ActionChunk"])
    seen = {k: 0 for k in KINDS}
    kind_of = {TOPICS[k][0]: k for k in KINDS}
    with RosbagsReader(bag) as reader:
        assert {c.topic: c.msgcount for c in reader.connections} == {TOPICS[k][0]: 30 for k in KINDS}
        for conn, _, raw in reader.messages():
            k = kind_of[conn.topic]
            got, want = store.deserialize_cdr(raw, conn.msgtype), make_message(k, seen[k])
            if k == "chatter":
                assert got.data == want.data
            elif k == "camera":
                assert got.header.frame_id == want.header.frame_id and bytes(got.data) == bytes(want.data)
            else:
                assert np.allclose(got.data, want.data) and got.command == want.command
            seen[k] += 1
    assert seen == {k: 30 for k in KINDS}

    decoded = read_ros2_messages(bag / "bag_0.mcap")
    assert len(decoded) == 90
    chatter = [m.decoded_message.data for m in decoded if m.channel.topic == "/test/chatter"]
    assert chatter == [f"message {i}" for i in range(30)]
    frames = [m.decoded_message for m in decoded if m.channel.topic == "/test/camera"]
    assert [f.header.frame_id for f in frames] == [f"frame {i}" for i in range(30)]
    assert bytes(frames[7].data) == bytes(make_message("camera", 7).data)
    times = [m.message.log_time for m in decoded]
    assert times == sorted(times)


def test_qos_survives_the_round_trip():
    best_effort = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
    back = qos_from_dict(yaml.safe_load(yaml.safe_dump(qos_to_dict(best_effort))))
    assert back.reliability == ReliabilityPolicy.BEST_EFFORT and back.depth == 10


def test_killed_recording_keeps_every_flushed_message_and_reindex_repairs_it(tmp_path):
    bag = tmp_path / "bag"
    qos = [qos_to_dict(QoSProfile(depth=10))]
    w = BagWriter(bag, flush_period=1e9)
    w.add_topic("/test/chatter", "std_msgs/msg/String", qos)
    for i in range(50):
        w.write("/test/chatter", serialize_message(make_message("chatter", i)), T0 + i)
    w.flush()
    for i in range(50, 60):  # buffered, never flushed: what a SIGKILL now loses
        w.write("/test/chatter", serialize_message(make_message("chatter", i)), T0 + i)
    # no close(): the process "dies" here
    with pytest.raises(ReaderError):  # no summary, no footer: readers that need them refuse it
        with RosbagsReader(bag) as reader:
            list(reader.messages())
    assert yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]["message_count"] == 50
    result = reindex(bag)
    assert result["messages"] == 50
    with RosbagsReader(bag) as reader:
        assert [digest_cdr(raw, "std_msgs/msg/String") for _, _, raw in reader.messages()] == [
            digest(make_message("chatter", i)) for i in range(50)]


def test_truncated_mid_chunk_recovers_the_complete_chunks(tmp_path):
    bag = tmp_path / "bag"
    qos = [qos_to_dict(QoSProfile(depth=10))]
    w = BagWriter(bag, flush_period=1e9)
    w.add_topic("/test/camera", "sensor_msgs/msg/Image", qos)
    sizes = []
    for i in range(6):
        w.write("/test/camera", serialize_message(make_message("camera", i)), T0 + i)
        w.flush()
        sizes.append((bag / "bag_0.mcap").stat().st_size)
    mcap = bag / "bag_0.mcap"
    data = mcap.read_bytes()
    mcap.write_bytes(data[: sizes[3] + (sizes[4] - sizes[3]) // 2])  # cut inside chunk #5
    reader = BagReader(bag)
    assert [m.log_time_ns - T0 for m in reader.messages()] == [0, 1, 2, 3]
    assert reader.truncated and "truncated" in reader.errors[0]
    assert reindex(bag)["messages"] == 4
    assert len(read_ros2_messages(mcap)) == 4


def test_corrupt_and_missing_bags_give_clear_errors(tmp_path):
    with pytest.raises(BagError, match="no bag at"):
        BagReader(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="holds no .mcap file"):
        BagReader(tmp_path / "empty")
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "junk_0.mcap").write_bytes(b"this is not an mcap file at all")
    with pytest.raises(BagError, match="not an MCAP file"):
        BagReader(junk)
    bag = write_bag(tmp_path / "bag", n=3)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed")
    with pytest.raises(BagError, match="reindex"):
        BagReader(bag)


def test_cli_bag_info_and_reindex(tmp_path):
    bag = write_bag(tmp_path / "bag", n=5)
    out = run_hirobot("bag", "info", str(bag))
    assert out.returncode == 0, out.stderr
    assert "/test/camera" in out.stdout and "Messages:   15" in out.stdout
    broken = tmp_path / "broken"
    shutil.copytree(bag, broken)
    (broken / "bag_0.mcap").rename(broken / "broken_0.mcap")
    shutil.rmtree(bag)
    mcap = broken / "broken_0.mcap"
    mcap.write_bytes(mcap.read_bytes()[:-200])  # footer and summary gone
    (broken / "metadata.yaml").unlink()
    out = run_hirobot("bag", "reindex", str(broken))
    assert out.returncode == 0, out.stderr
    out = run_hirobot("bag", "info", str(broken))
    assert out.returncode == 0 and "Messages:   15" in out.stdout, out.stdout + out.stderr
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00" * 100)
    out = run_hirobot("bag", "info", str(junk))
    assert out.returncode == 2 and "not an MCAP file" in out.stderr
