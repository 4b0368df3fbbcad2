"""The foundation over real DDS: real nodes in real processes, the hirobot CLI, bags recorded live,
replay timing, crash safety of the recorder, and the launcher's process handling."""

from __future__ import annotations

import json
import pathlib
import re
import signal
import statistics
import time

import psutil
import pytest
from rclpy.qos import QoSProfile
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import Reader as RosbagsReader, ReaderError

from conftest import hirobot, peer, run_hirobot
from hirobot_bringup.launcher import executable_path, shm_files
from hirobot_common.bag import BagWriter
from hirobot_common.bag.qos import qos_to_dict
from peer import TOPICS, digest, digest_cdr, make_message

CONSOLE = [executable_path("hirobot_bringup", "console")]


def received(path: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def _status(pid: int) -> str:
    try:
        return psutil.Process(pid).status()
    except psutil.NoSuchProcess:
        return "gone"


def wait_until(predicate, timeout=10.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what() if callable(what) else what}")


# --- talking to the robot --------------------------------------------------------------------------
def test_interjection_reaches_a_subscriber_in_another_process(spawn, tmp_path):
    console = spawn(CONSOLE, "console")
    console.wait_for("listening")
    out = tmp_path / "got.jsonl"
    spawn(peer("listen", "--topic", "/hirobot/interjection", "--type", "std_msgs/msg/String", "--out", out)).wait_for("READY")
    result = run_hirobot("say", "--expect", "2", "that's", "not", "trash")
    assert result.returncode == 0, result.stderr
    assert "heard by console, test_listener" in result.stdout
    console.wait_for(r"USER \(interjection\): that's not trash")
    from std_msgs.msg import String
    wait_until(lambda: len(received(out)) == 1, what="the listener's copy")
    assert received(out)[0]["sha"] == digest(String(data="that's not trash"))

    result = run_hirobot("prompt", "clean up only the trash, not the dishes")
    assert result.returncode == 0, result.stderr
    console.wait_for(r"USER \(prompt\): clean up only the trash, not the dishes")


def test_say_refuses_bad_text_and_reports_nobody_listening():
    empty = run_hirobot("say", "   ")
    assert empty.returncode == 2 and "text is empty" in empty.stderr
    not_utf8 = run_hirobot("say", b"caf\xe9".decode("utf-8", "surrogateescape"))
    assert not_utf8.returncode == 2 and "UTF-8" in not_utf8.stderr
    nobody = run_hirobot("say", "--timeout", "1", "hello")
    assert nobody.returncode == 3 and "0 subscriber(s) on /hirobot/interjection after 1 s" in nobody.stderr
    assert run_hirobot("say", "--help").returncode == 0


def test_node_survives_malformed_messages(spawn):
    console = spawn(CONSOLE, "console")
    console.wait_for("listening")
    payloads = ["c3 28 ff".replace(" ", ""),         # not UTF-8
                "",                                    # empty string
                "repeat:1048576:a",                    # a 1 MB string
                "rawhex:0001000010000000",             # length field pointing past the end of the buffer
                "leave the rest".encode().hex()]       # then a good one
    pub = spawn(peer("publish-raw", "--topic", "/hirobot/interjection", *payloads))
    assert pub.wait(30) == 0, pub.text()
    console.wait_for(r"USER \(interjection\): leave the rest")
    log = console.text()
    assert "dropped a malformed message on /hirobot/interjection" in log
    assert "ignored a bad interjection: text is empty" in log
    assert "ignored a bad interjection: text is 1048576 characters long" in log
    assert console.popen.poll() is None, "the console node died"


# --- recording ----------------------------------------------------------------------------------
def record(spawn, bag, *topics, flush_period=0.5):
    rec = spawn(hirobot("bag", "record", "-o", bag, "--flush-period", str(flush_period), *topics), "recorder")
    rec.wait_for("recording topics")
    return rec


def test_ctrl_c_in_the_middle_of_a_callback_is_a_clean_exit(spawn):
    """SIGINT lets rclpy shut the context down under a running callback, whose next publish then fails:
    that is the stop the user asked for, not a crash with a traceback and exit 1. The node starts with
    SIGINT ignored, as a shell's background job does, so no KeyboardInterrupt comes first to hide it."""
    def background_job():
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    for attempt in range(3):
        busy = spawn(peer("busy-node"), f"busy{attempt}", preexec_fn=background_job)
        busy.wait_for("READY")
        time.sleep(0.5)
        assert busy.stop() == 0, busy.text()
        assert "Traceback" not in busy.text(), busy.text()


def test_recorded_bag_reads_back_message_for_message(spawn, tmp_path):
    bag = tmp_path / "live"
    topics = [TOPICS[k][0] for k in ("chatter", "camera", "chunk")]
    rec = record(spawn, bag, *topics)
    pub = spawn(peer("publish", "--topics", "chatter,camera,chunk", "--count", "60", "--rate", "30"), "publisher")
    assert pub.wait(60) == 0, pub.text()
    time.sleep(0.5)
    rec.signal(signal.SIGINT)
    assert rec.wait(20) == 0, rec.text()
    assert "bag closed" in rec.text()

    with RosbagsReader(bag) as reader:
        by_topic = {}
        for conn, _, raw in reader.messages():
            by_topic.setdefault(conn.topic, []).append(raw)
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    for kind in ("chatter", "camera", "chunk"):
        topic = TOPICS[kind][0]
        got = [digest_cdr(r, TOPICS[kind][1]) for r in by_topic[topic]]
        assert got == [digest(make_message(kind, i)) for i in range(60)], topic
        # the publisher's QoS, as discovery reports it (DDS does not share history/depth: rosbag2 stores
        # those as unknown/0 too)
        assert [q.reliability.name for q in qos[topic]] == ["RELIABLE"]
    from test_bag_format import read_ros2_messages
    decoded = read_ros2_messages(bag / "live_0.mcap")
    assert len(decoded) == 180
    assert [m.decoded_message.data for m in decoded if m.channel.topic == "/test/chatter"][-1] == "message 59"


def test_sigkill_during_recording_loses_nothing_already_flushed(spawn, tmp_path):
    bag = tmp_path / "killed"
    rec = record(spawn, bag, "/test/chatter", flush_period=0.2)
    pub = spawn(peer("publish", "--topics", "chatter", "--count", "400", "--rate", "50"), "publisher")
    pub.wait_for(r"SENT 150 ")
    kill_ns = time.time_ns()
    rec.kill()  # SIGKILL: no chance to finish the file
    pub.kill()
    sent = {int(i): int(t) for i, t in re.findall(r"SENT (\d+) (\d+)", pub.text())}
    # everything received more than a flush period (plus delivery slack) before the kill is on disk
    must_have = max(i for i, t in sent.items() if t < kill_ns - 0.2e9 - 0.3e9)
    with pytest.raises(ReaderError):  # no summary, no footer: readers that need them refuse it
        with RosbagsReader(bag) as reader:
            list(reader.messages())
    result = run_hirobot("bag", "reindex", str(bag))
    assert result.returncode == 0, result.stderr
    with RosbagsReader(bag) as reader:
        got = [digest_cdr(raw, "std_msgs/msg/String") for _, _, raw in reader.messages()]
    assert len(got) > must_have
    assert got == [digest(make_message("chatter", i)) for i in range(len(got))]


# --- playback -----------------------------------------------------------------------------------
GAPS_MS = [0, 5, 20, 100, 3, 50, 250, 10, 1, 40, 150, 7, 30, 2, 80]


def timed_bag(path) -> list[int]:
    qos = [qos_to_dict(QoSProfile(depth=10))]
    times, t = [], 1_700_000_000_000_000_000
    with BagWriter(path) as w:
        w.add_topic("/test/chatter", "std_msgs/msg/String", qos)
        w.add_topic("/test/chunk", "hirobot_msgs/msg/ActionChunk", qos)
        for i, gap in enumerate(GAPS_MS):
            t += gap * 1_000_000
            times.append(t)
            w.write("/test/chatter", serialize_message(make_message("chatter", i)), t)
            w.write("/test/chunk", serialize_message(make_message("chunk", i)), t)
    return times


def play_and_listen(spawn, tmp_path, bag, *play_args, topic="/test/chatter", type_name="std_msgs/msg/String"):
    out = tmp_path / f"listen-{len(list(tmp_path.glob('listen-*')))}.jsonl"
    spawn(peer("listen", "--topic", topic, "--type", type_name, "--out", out)).wait_for("READY")
    result = run_hirobot("bag", "play", str(bag), "--wait", "10", *play_args)
    assert result.returncode == 0, result.stderr
    time.sleep(0.3)
    return received(out), result


def test_play_reproduces_original_timing(spawn, tmp_path):
    bag = tmp_path / "timed"
    times = timed_bag(bag)
    got, _ = play_and_listen(spawn, tmp_path, bag)
    assert [g["sha"] for g in got] == [digest(make_message("chatter", i)) for i in range(len(GAPS_MS))]
    assert_paced(got, times, rate=1.0)


def assert_paced(got, times, rate):
    """Each message arrives at its bag time / rate, give or take delivery jitter.

    Errors are taken against the typical delivery latency, not the first message's: the first sample
    on a new connection alone can arrive tens of ms late on a loaded machine, which shifted every
    other error (or the first-to-last span) by that much. So that one sample may be late; no other.
    """
    assert len(got) == len(times)
    latency = statistics.median(g["t"] - (t - times[0]) / rate for g, t in zip(got, times))
    errors_ms = sorted(abs(g["t"] - (t - times[0]) / rate - latency) / 1e6 for g, t in zip(got, times))
    print(f"playback timing error at rate {rate}: median {statistics.median(errors_ms):.2f} ms, "
          f"worst two {errors_ms[-2]:.2f} / {errors_ms[-1]:.2f} ms")
    assert statistics.median(errors_ms) < 3.0 and errors_ms[-2] < 10.0, errors_ms


def test_play_rate_topic_filter_and_start_offset(spawn, tmp_path):
    bag = tmp_path / "timed"
    times = timed_bag(bag)
    got, _ = play_and_listen(spawn, tmp_path, bag, "--rate", "2", "--topics", "/test/chatter")
    assert [g["sha"] for g in got] == [digest(make_message("chatter", i)) for i in range(len(GAPS_MS))]
    assert_paced(got, times, rate=2.0)
    # start 0.3 s in: messages logged before that are skipped
    got, _ = play_and_listen(spawn, tmp_path, bag, "--start-offset", "0.3", topic="/test/chunk",
                             type_name="hirobot_msgs/msg/ActionChunk")
    expected = [i for i, t in enumerate(times) if t - times[0] >= 0.3e9]
    assert [g["sha"] for g in got] == [digest(make_message("chunk", i)) for i in expected]


def test_play_rejects_bad_bags_and_unknown_topics(tmp_path):
    bag = tmp_path / "timed"
    timed_bag(bag)
    unknown = run_hirobot("bag", "play", str(bag), "--topics", "/nope")
    assert unknown.returncode == 2 and "not in the bag: /nope" in unknown.stderr
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "junk_0.mcap").write_bytes(b"garbage" * 10)
    junk = run_hirobot("bag", "play", str(tmp_path / "junk"))
    assert junk.returncode == 2 and "not an MCAP file" in junk.stderr


# --- topics ---------------------------------------------------------------------------------------
def test_topics_lists_live_topics_with_rates(spawn):
    spawn(peer("publish", "--topics", "chatter", "--count", "400", "--rate", "20", "--subscribers", "0")).wait_for("READY")
    result = run_hirobot("topics", "--discovery", "3", "--duration", "2")
    assert result.returncode == 0, result.stderr
    row = next(line for line in result.stdout.splitlines() if line.startswith("/test/chatter"))
    rate = float(row.split()[4])
    assert 15 <= rate <= 25, row


# --- launcher ---------------------------------------------------------------------------------------
def write_graph(tmp_path, nodes: str) -> pathlib.Path:
    (tmp_path / "params.yaml").write_text("crasher:\n  ros__parameters:\n    bag: ''\n")
    graph = tmp_path / "graph.yaml"
    graph.write_text("parameters: params.yaml\nnodes:\n" + nodes)
    return graph


GRAPH = """\
  - {name: console, package: hirobot_bringup, executable: console, respawn: true, respawn_delay: 0.5}
  - {name: crasher, package: hirobot_bringup, executable: bag_player}
  - {name: recorder, package: hirobot_bringup, executable: bag_recorder, parameters: {output: BAG}}
"""


def started_pids(text: str) -> dict[str, list[int]]:
    pids: dict[str, list[int]] = {}
    for name, pid in re.findall(r"\[launcher\] started (\S+) \(pid (\d+)\)", text):
        pids.setdefault(name, []).append(int(pid))
    return pids


def test_launcher_reports_crashes_respawns_and_stops_cleanly(spawn, tmp_path):
    shm_before = shm_files()
    graph = write_graph(tmp_path, GRAPH.replace("BAG", str(tmp_path / "bag")))
    launch = spawn(hirobot("launch", "--graph", graph), "launch")
    launch.wait_for(r"\[console\] .*listening")
    launch.wait_for(r"\[launcher\] ERROR: node crasher exited with code 2")
    assert "[crasher] [error] no bag given" in launch.text()
    console_pid = started_pids(launch.text())["console"][0]
    psutil.Process(console_pid).kill()
    launch.wait_for(r"restarting console in 0.5 s")
    wait_until(lambda: len(started_pids(launch.text())["console"]) == 2, what="console restarted")
    launch.wait_for(r"(?s)restarting console.*\[console\] .*listening")
    assert run_hirobot("say", "--expect", "2", "are you still there").returncode == 0  # console + recorder
    launch.wait_for(r"\[console\] .*USER \(interjection\): are you still there")

    launch.signal(signal.SIGINT)  # what Ctrl-C in a terminal sends
    assert launch.wait(30) == 0, launch.text()
    assert "[launcher] all nodes stopped" in launch.text()
    assert "bag closed" in launch.text()  # the recorder finished its bag on SIGINT
    for pids in started_pids(launch.text()).values():
        for pid in pids:
            assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE, pid
    assert shm_files() - shm_before == set()


def test_children_end_when_the_launcher_is_killed(spawn, tmp_path):
    graph = write_graph(tmp_path, "  - {name: console, package: hirobot_bringup, executable: console}\n")
    launch = spawn(hirobot("launch", "--graph", graph), "launch")
    launch.wait_for(r"\[console\] .*listening")
    pid = started_pids(launch.text())["console"][0]
    launch.popen.send_signal(signal.SIGKILL)  # no chance to clean up: the children must still go
    # a zombie has exited: reaping it is up to whoever adopted it
    wait_until(lambda: _status(pid) in ("gone", psutil.STATUS_ZOMBIE), timeout=10,
               what=lambda: f"orphaned console {pid} to exit (it is {_status(pid)})")


def test_launch_rejects_bad_graphs(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("nodes:\n  - {name: x, package: no_such_package, executable: y}\n")
    result = run_hirobot("launch", "--graph", bad)
    assert result.returncode == 2 and "package 'no_such_package' not found" in result.stderr
    bad.write_text("nodes: [unclosed")
    result = run_hirobot("launch", "--graph", bad)
    assert result.returncode == 2 and "not valid YAML" in result.stderr
    result = run_hirobot("launch", "--set", "console.x")
    assert result.returncode == 2 and "NODE.PARAM=VALUE" in result.stderr
