"""The ``hirobot`` command: talk to the robot, launch the graph, record and replay bags, inspect topics.

Exit codes: 0 success, 1 runtime failure, 2 bad usage or input, 3 nobody listening.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

EXIT_OK, EXIT_FAIL, EXIT_USAGE, EXIT_NO_LISTENER = 0, 1, 2, 3
SETTLE_S = 0.3  # how long the set of matched subscribers must stay the same before `say` sends


def _err(msg: str, code: int) -> int:
    print(f"hirobot: error: {msg}", file=sys.stderr)
    return code


# --- say / prompt -----------------------------------------------------------------------------------
def cmd_send(args, topic: str) -> int:
    import rclpy

    from hirobot_common.ros_util import ros_context
    from rclpy.duration import Duration
    from std_msgs.msg import String

    from hirobot_common.text import UserTextError, clean_user_text

    try:
        text = clean_user_text(" ".join(args.text))
    except UserTextError as exc:
        return _err(f"not sent: {exc}", EXIT_USAGE)
    with ros_context():
        node = rclpy.create_node("hirobot_cli")
        pub = node.create_publisher(String, topic, 10)
        if not args.no_wait:
            # Publishing before discovery has matched a subscriber loses the message: wait for one.
            # Discovery finds subscribers one by one: wait until every subscriber known is matched and no
            # new one has turned up for a moment, so the message reaches the console, the high level
            # and a recorder alike, not just whichever matched first.
            deadline = time.monotonic() + args.timeout
            settled_since, last_count = None, -1
            while time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=0.01)
                matched, known = pub.get_subscription_count(), node.count_subscribers(topic)
                if matched < max(1, args.expect) or matched < known or matched != last_count:
                    settled_since, last_count = time.monotonic(), matched
                elif time.monotonic() - settled_since >= SETTLE_S:
                    break
            if pub.get_subscription_count() < max(1, args.expect):
                return _err(f"{pub.get_subscription_count()} subscriber(s) on {topic} after {args.timeout:g} s, "
                            f"expected {max(1, args.expect)} (is the graph running? --no-wait publishes anyway)",
                            EXIT_NO_LISTENER)
        pub.publish(String(data=text))
        acked = pub.wait_for_all_acked(Duration(seconds=args.timeout)) if not args.no_wait else True
        listeners = sorted(i.node_name for i in node.get_subscriptions_info_by_topic(topic))
        node.destroy_node()
    if not acked:
        return _err(f"sent to {topic}, but not every subscriber confirmed it within {args.timeout:g} s", EXIT_FAIL)
    print(f"sent to {topic} (heard by {', '.join(listeners) or 'nobody'}): {text}")
    return EXIT_OK


# --- launch / run ------------------------------------------------------------------------------------
def cmd_launch(args) -> int:
    from .launcher import GraphError, Launcher, load_graph

    try:
        specs, params_file = load_graph(args.graph)
        if args.params:
            params_file = args.params
        by_name = {s.name: s for s in specs}
        for name in args.enable + args.disable:
            if name not in by_name:
                raise GraphError(f"no node {name!r} in the graph (it has {', '.join(by_name)})")
        for name in args.enable:
            by_name[name].enabled = True
        for name in args.disable:
            by_name[name].enabled = False
        for item in args.set:
            key, sep, value = item.partition("=")
            node, dot, param = key.partition(".")
            if not sep or not dot or node not in by_name:
                raise GraphError(f"--set wants NODE.PARAM=VALUE with a node of the graph, got {item!r}")
            import yaml
            by_name[node].parameters[param] = yaml.safe_load(value)
        launcher = Launcher(specs, params_file)
    except GraphError as exc:
        return _err(str(exc), EXIT_USAGE)
    return launcher.run()


def cmd_run(args) -> int:
    from .launcher import GraphError, executable_path

    try:
        exe = executable_path(args.package, args.executable)
    except GraphError as exc:
        return _err(str(exc), EXIT_USAGE)
    os.execv(exe, [str(exe), *args.arguments])


# --- bag ---------------------------------------------------------------------------------------------
def cmd_bag_record(args) -> int:
    import rclpy

    from hirobot_common.ros_util import ros_context
    from rclpy.executors import ExternalShutdownException

    from .launcher import param_arg
    from .recorder import BagRecorder, default_bag_name

    ros_args = ["--ros-args", *param_arg("output", args.output or default_bag_name()),
                *param_arg("compression", args.compression), *param_arg("flush_period", args.flush_period)]
    if args.topics:
        ros_args += param_arg("topics", list(args.topics))
    with ros_context(["hirobot", *ros_args]):
        try:
            recorder = BagRecorder()
        except (ValueError, FileExistsError) as exc:
            return _err(str(exc), EXIT_USAGE)
        deadline = time.monotonic() + args.duration if args.duration else None
        try:
            while rclpy.ok() and (deadline is None or time.monotonic() < deadline):
                rclpy.spin_once(recorder, timeout_sec=0.05)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            recorder.close()
            recorder.destroy_node()
    return EXIT_OK


def cmd_bag_play(args) -> int:

    from hirobot_common.ros_util import ros_context

    from hirobot_common.bag import BagError

    from .player import BagPlayer

    with ros_context():
        try:
            player = BagPlayer(bag=args.bag, rate=args.rate, loop=args.loop, topics=args.topics,
                               start_offset=args.start_offset, wait_for_subscribers=args.wait)
        except (ValueError, BagError) as exc:
            return _err(str(exc), EXIT_USAGE)
        try:
            n = player.play()
            print(f"played {n} messages from {args.bag}")
        except KeyboardInterrupt:
            pass
        finally:
            player.destroy_node()
    return EXIT_OK


def cmd_bag_info(args) -> int:
    from hirobot_common.bag import BagError, BagReader

    try:
        reader = BagReader(args.bag)
        topics = reader.topics()
        start, end = reader.time_range()
    except BagError as exc:
        return _err(str(exc), EXIT_USAGE)
    total = sum(t.count for t in topics.values())
    size = sum(f.stat().st_size for f in reader.files)
    print(f"Files:      {', '.join(str(f) for f in reader.files)}")
    print(f"Bag size:   {size / 1e6:.2f} MB")
    print(f"Duration:   {(end - start) / 1e9:.3f} s")
    if total:
        print(f"Start:      {start / 1e9:.6f}")
        print(f"End:        {end / 1e9:.6f}")
    print(f"Messages:   {total}")
    print("Topics:")
    for t in sorted(topics.values(), key=lambda t: t.name):
        print(f"  {t.name:<40} {t.type:<32} {t.count:>8} msgs")
    if reader.truncated:
        print(f"WARNING: the bag is truncated ({'; '.join(reader.errors)}). "
              f"Run 'hirobot bag reindex {args.bag}' to repair it.")
        return EXIT_FAIL
    return EXIT_OK


def cmd_bag_reindex(args) -> int:
    from hirobot_common.bag import BagError, reindex

    try:
        result = reindex(args.bag)
    except (BagError, OSError) as exc:
        return _err(str(exc), EXIT_USAGE)
    note = " (dropped a damaged tail: " + "; ".join(result["errors"]) + ")" if result["truncated"] else ""
    print(f"reindexed {args.bag}: {result['messages']} messages{note}")
    return EXIT_OK


# --- topics ------------------------------------------------------------------------------------------
def cmd_topics(args) -> int:
    import rclpy

    from hirobot_common.ros_util import ros_context
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from hirobot_common.ros_util import message_class

    with ros_context():
        node = rclpy.create_node("hirobot_topics")
        end = time.monotonic() + args.discovery
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        stats = {}
        # best effort matches reliable and best-effort publishers alike
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
        for name, types in node.get_topic_names_and_types():
            if not args.all and name in ("/rosout", "/parameter_events"):
                continue
            entry = stats[name] = {"type": types[0], "count": 0, "bytes": 0}
            try:
                cls = message_class(types[0])
            except LookupError:
                entry["type"] += " (unknown type)"
                continue

            def count(data, entry=entry):
                entry["count"] += 1
                entry["bytes"] += len(data)
            node.create_subscription(cls, name, count, qos, raw=True)
        start = time.monotonic()
        while time.monotonic() - start < args.duration:
            rclpy.spin_once(node, timeout_sec=0.05)
        elapsed = time.monotonic() - start
        print(f"{'topic':<40} {'type':<34} {'pubs':>4} {'subs':>4} {'rate Hz':>8} {'kB/s':>9}")
        for name in sorted(stats):
            e = stats[name]
            pubs = node.count_publishers(name)
            subs = node.count_subscribers(name) - (1 if "unknown" not in e["type"] else 0)
            print(f"{name:<40} {e['type']:<34} {pubs:>4} {subs:>4} {e['count'] / elapsed:>8.1f} "
                  f"{e['bytes'] / elapsed / 1e3:>9.1f}")
        if not stats:
            print("(no topics: is the graph running, with the same ROS_DOMAIN_ID?)")
        node.destroy_node()
    return EXIT_OK


# --- parser ------------------------------------------------------------------------------------------
def cmd_reset(args) -> int:
    import rclpy

    from hirobot_common import topics as t
    from hirobot_common.ros_util import ros_context
    from hirobot_msgs.srv import ResetEpisode

    with ros_context():
        node = rclpy.create_node("hirobot_cli")
        client = node.create_client(ResetEpisode, t.RESET)
        if not client.wait_for_service(timeout_sec=args.timeout):
            return _err(f"no {t.RESET} service after {args.timeout:g} s (is the robot bridge running?)", EXIT_NO_LISTENER)
        future = client.call_async(ResetEpisode.Request(domain=args.domain, seed=args.seed, task=args.task))
        rclpy.spin_until_future_complete(node, future, timeout_sec=60)
        result = future.result()
        node.destroy_node()
    if result is None:
        return _err("the reset did not answer within 60 s", EXIT_FAIL)
    if not result.success:
        return _err(f"reset refused: {result.message}", EXIT_USAGE)
    print(f"reset: {result.message}")
    return EXIT_OK


def cmd_demos(args) -> int:
    from hirobot_sim.tools import main as demos_main

    return demos_main(args.demo_args)


def cmd_listen(args) -> int:
    """Transcribe a WAV file with the speech-to-text engine, as the speech_to_text node would."""
    from hirobot_speech.audio import AudioError, read_wav
    from hirobot_speech.nodes import scene_object_names
    from hirobot_speech.stt import expected_phrases, make_engine

    try:
        audio = read_wav(args.wav)
    except (AudioError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    names = scene_object_names(args.domain, args.seed) if args.domain else None
    try:
        engine = make_engine(args.engine, expected_phrases(names), args.model_dir)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    text, confidence = engine.transcribe(audio)
    if not text or confidence < args.min_confidence:
        print(f"not understood (best guess {text!r}, confidence {confidence:.2f})", file=sys.stderr)
        return EXIT_FAIL
    print(text)
    print(f"confidence {confidence:.2f}", file=sys.stderr)
    return EXIT_OK


def cmd_speak(args) -> int:
    """Synthesize speech; write a WAV file and/or play it."""
    from hirobot_speech.audio import write_wav
    from hirobot_speech.tts import make_engine

    try:
        audio = make_engine(args.engine, voice=args.voice).synthesize(" ".join(args.text))
    except (FileNotFoundError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_FAIL
    if args.wav:
        write_wav(args.wav, audio)
        print(f"wrote {args.wav} ({len(audio) / 16000:.1f} s)")
    else:
        try:
            import sounddevice
            sounddevice.play(audio, 16000, blocking=True)
        except Exception as exc:  # noqa: BLE001 - no PortAudio or no device
            print(f"error: cannot play ({exc}); use --wav FILE", file=sys.stderr)
            return EXIT_FAIL
    return EXIT_OK


def cmd_demo(args) -> int:
    from .demo import run

    return run(args)


def build_parser() -> argparse.ArgumentParser:
    from hirobot_common import topics as t

    parser = argparse.ArgumentParser(prog="hirobot", description="Talk to a hirobot robot and operate its ROS 2 graph.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    for name, topic, what in (("say", t.INTERJECTION, "an interjection (mid-task feedback)"),
                              ("prompt", t.PROMPT, "a new task prompt")):
        p = sub.add_parser(name, help=f"send {what} on {topic}",
                           description=f"Send {what} on {topic}. Waits until a subscriber is matched, "
                                       "so the message is not lost to discovery.")
        p.add_argument("text", nargs="+", help="what you say; several words are joined by spaces")
        p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for a subscriber (default 5)")
        p.add_argument("--expect", type=int, default=1, metavar="N",
                       help="wait for at least N subscribers (default 1); discovery can take a second or two")
        p.add_argument("--no-wait", action="store_true", help="publish at once, even with no subscriber")
        p.set_defaults(func=lambda a, topic=topic: cmd_send(a, topic))

    p = sub.add_parser("launch", help="start the whole graph, each node its own process",
                       description="Start the graph of config/graph.yaml (or --graph). Ctrl-C stops every node.")
    p.add_argument("--graph", help="graph YAML file (default: hirobot_bringup's config/graph.yaml)")
    p.add_argument("--params", help="parameter YAML file for all nodes (default: the graph's)")
    p.add_argument("--enable", action="append", default=[], metavar="NODE", help="start a node the graph disables")
    p.add_argument("--disable", action="append", default=[], metavar="NODE", help="do not start this node")
    p.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE", help="override a parameter")
    p.set_defaults(func=cmd_launch)

    p = sub.add_parser("run", help="run one node, like 'ros2 run PACKAGE EXECUTABLE'")
    p.add_argument("package")
    p.add_argument("executable")
    p.add_argument("arguments", nargs=argparse.REMAINDER, help="passed on, e.g. --ros-args -p name:=value")
    p.set_defaults(func=cmd_run)

    bag = sub.add_parser("bag", help="record, play and inspect rosbag2 MCAP bags").add_subparsers(
        dest="bag_command", metavar="BAGCOMMAND", required=True)
    p = bag.add_parser("record", help="record topics into a bag (Ctrl-C to stop)")
    p.add_argument("topics", nargs="*", help="topics to record (default: all)")
    p.add_argument("-o", "--output", help="bag folder (default bags/hirobot_<date>-<time>)")
    p.add_argument("--compression", choices=["none", "zstd", "lz4"], default="none", help="MCAP chunk compression")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (default: until Ctrl-C)")
    p.add_argument("--flush-period", type=float, default=0.5,
                   help="seconds between writes to disk: the most a killed recorder loses (default 0.5)")
    p.set_defaults(func=cmd_bag_record)
    p = bag.add_parser("play", help="republish a bag with its original timing")
    p.add_argument("bag")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1)")
    p.add_argument("--loop", action="store_true", help="play again and again")
    p.add_argument("--topics", nargs="+", help="only these topics")
    p.add_argument("--start-offset", type=float, default=0.0, help="skip the first seconds")
    p.add_argument("--wait", type=float, default=1.0, help="seconds to wait for subscribers first (default 1)")
    p.set_defaults(func=cmd_bag_play)
    p = bag.add_parser("info", help="duration and message counts per topic")
    p.add_argument("bag")
    p.set_defaults(func=cmd_bag_info)
    p = bag.add_parser("reindex", help="repair a bag whose recorder was killed")
    p.add_argument("bag")
    p.set_defaults(func=cmd_bag_reindex)

    p = sub.add_parser("demo", help="the live demo: whole graph, a scripted conversation, bag + MP4 + summary")
    p.add_argument("--domain", default="table_bussing", choices=["table_bussing", "sandwich", "grocery"])
    p.add_argument("--seed", type=int, default=1004, help="scene layout (default 1004, never trained on)")
    p.add_argument("--seconds", type=float, default=40.0)
    p.add_argument("--interactive", action="store_true", help="type the interjections yourself")
    p.add_argument("--spoken", action="store_true",
                   help="say the script's interjections (espeak-ng audio to the speech_to_text node)")
    p.add_argument("--out", default="demo_output", help="folder for demo.mp4, the bag, speech WAVs, summary.json")
    p.add_argument("--launch-arg", action="append", default=[], help="passed on to `hirobot launch`")
    p.set_defaults(func=cmd_demo)
    sub.add_parser("eval", help="the paper's evaluation (IA, TP per method) in simulation (see hirobot eval --help)")

    p = sub.add_parser("listen", help="transcribe speech from a WAV file (what the robot would hear)")
    p.add_argument("--wav", required=True, help="16-bit PCM WAV, any rate (resampled to 16 kHz mono)")
    p.add_argument("--domain", default="", help="bias to this scene's objects (with --seed)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--engine", default="whisper", help="whisper (default) or pocketsphinx")
    p.add_argument("--model-dir", default="", help="whisper: a faster-whisper model directory (default: shipped tiny.en)")
    p.add_argument("--min-confidence", type=float, default=0.6)
    p.set_defaults(func=cmd_listen)
    p = sub.add_parser("speak", help="say something with text-to-speech (to the sound device or a WAV file)")
    p.add_argument("text", nargs="+")
    p.add_argument("--wav", help="write a WAV file instead of playing")
    p.add_argument("--voice", default="en-us", help="espeak-ng voice, e.g. en-us, en-gb")
    p.add_argument("--engine", default="espeak-ng")
    p.set_defaults(func=cmd_speak)

    p = sub.add_parser("reset", help="start a new episode on the robot bridge (domain, seed, task)")
    p.add_argument("--domain", default="", help="table_bussing | sandwich | grocery (default: keep)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--task", default="", help="task id, e.g. only_trash, vegetarian, sweet:2 (default: the seed's)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the service")
    p.set_defaults(func=cmd_reset)

    p = sub.add_parser("demos", help="generate, render and snapshot demonstration episodes (see: hirobot demos -h)",
                       add_help=False)
    p.add_argument("demo_args", nargs=argparse.REMAINDER)
    p.set_defaults(func=cmd_demos)

    p = sub.add_parser("topics", help="list live topics with publishers, subscribers and rates")
    p.add_argument("--duration", type=float, default=2.0, help="seconds to measure rates (default 2)")
    p.add_argument("--discovery", type=float, default=1.0, help="seconds to discover the graph first (default 1)")
    p.add_argument("--all", action="store_true", help="include /rosout and /parameter_events")
    p.set_defaults(func=cmd_topics)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["eval"]:  # its options are the harness's own (argparse REMAINDER drops leading --opts)
        from hirobot_high.closed_loop import main as eval_main
        return eval_main(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
