"""The live demo: the whole graph on one domain, a scripted conversation (or a person typing), a bag,
an MP4 with the cameras and an overlay of who said what and the current command, and a summary.

  hirobot demo                                   table bussing, the default script
  hirobot demo --domain sandwich --seconds 90
  hirobot demo --interactive                     type interjections (a line starting "prompt:" is a new task)
  hirobot demo --spoken                          say the interjections: espeak-ng audio on /hirobot/audio/in,
                                                 heard by the speech_to_text node

The graph (robot bridge, low level, high level, text to speech, bag recorder) runs under `hirobot
launch` in a child process; this process is the director: it says the script's lines at their times,
films, and reports.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

import numpy as np

SCRIPTS = {  # (seconds after start, topic kind, words[, cue: said once the robot does this, CUE_WAIT_S at most])
    "table_bussing": [(1.0, "prompt", "clean up only the trash, not the dishes"),
                      (12.0, "interjection", "that's not trash", "holds_non_trash"), (28.0, "interjection", "leave the rest")],
    "sandwich": [(1.0, "prompt", "make me a sandwich, I'm allergic to pickles"), (25.0, "interjection", "no cheese please"),
                 (60.0, "interjection", "that's enough")],
    "grocery": [(1.0, "prompt", "get me something sweet"), (20.0, "interjection", "I also want a KitKat")],
}
TASKS = {"table_bussing": "only_trash", "sandwich": "no:pickles", "grocery": "sweet:1"}  # what the script asks for: scored
CAMERAS = {"table_bussing": ("front", "wrist"), "sandwich": ("base", "left_wrist"), "grocery": ("base", "left_wrist")}
CUE_WAIT_S = 10.0  # a cued line that has waited this long is said anyway


def picked_category(domain: str, pick: str) -> str | None:
    """The catalog category (dish, utensil, trash, ...) of what a pick command names; None if no pick."""
    from hirobot_sim.catalog import kinds

    names = [k for k in kinds(domain) if pick.startswith("pick up ") and pick.endswith(" " + k.name)]
    return max(names, key=lambda k: len(k.name)).category if names else None


class Director:
    """Says the script, films the cameras with an overlay, and keeps the numbers for the summary."""

    def __init__(self, node, domain: str, video_path: pathlib.Path, fps: float = 10.0, spoken: bool = False):
        import cv2
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Image, JointState
        from std_msgs.msg import String

        from hirobot_common import topics
        from hirobot_common.ros_util import safe_subscription
        from hirobot_msgs.msg import AudioChunk, Command, EpisodeStatus, Utterance

        self.node, self.domain, self.cv2 = node, domain, cv2
        self.cameras = CAMERAS[domain]
        self.images = {c: np.zeros((224, 224, 3), np.uint8) for c in self.cameras}
        self.user, self.robot, self.command = "", "", ""
        self.status = None
        self.commands, self.said, self.heard_at, self.latencies, self.heard = [], [], {}, [], []
        self.lock = threading.Lock()
        sensor = QoSProfile(depth=2, reliability=ReliabilityPolicy.BEST_EFFORT)
        for cam in self.cameras:
            safe_subscription(node, Image, topics.camera(cam), lambda m, c=cam: self.on_image(c, m), sensor)
        safe_subscription(node, Command, topics.COMMAND, self.on_command, 20)
        safe_subscription(node, Utterance, topics.UTTERANCE, self.on_utterance, 20)
        safe_subscription(node, EpisodeStatus, topics.EPISODE_STATUS, self.on_status, 10)
        safe_subscription(node, JointState, topics.JOINT_STATES, self.on_joints, sensor)
        self.holding, self.last_pick = False, ""
        self.pubs = {"prompt": node.create_publisher(String, topics.PROMPT, 10),
                     "interjection": node.create_publisher(String, topics.INTERJECTION, 10)}
        self.String = String
        self.voice = None
        if spoken:  # interjections go out as speech; what the speech-to-text node makes of them comes back
            from hirobot_speech.tts import EspeakEngine

            self.voice, self.AudioChunk = EspeakEngine(), AudioChunk
            self.audio_pub = node.create_publisher(AudioChunk, topics.AUDIO_IN, 50)
            safe_subscription(node, String, topics.INTERJECTION, lambda m: self.heard.append(m.data), 10)
        self.writer = cv2.VideoWriter(str(video_path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (224 * len(self.cameras), 224 + 96))
        self.frames = 0

    def on_image(self, cam, msg) -> None:
        if msg.encoding == "rgb8" and msg.height * msg.width * 3 == len(msg.data):
            self.images[cam] = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.width, 3)

    def on_command(self, msg) -> None:
        with self.lock:
            if msg.user_text and _plain(msg.user_text) in self.heard_at:
                self.latencies.append(time.monotonic() - self.heard_at.pop(_plain(msg.user_text)))
            if msg.skill != self.command:
                self.commands.append(msg.skill)
            self.command = msg.skill
            if msg.skill.startswith("pick up "):
                self.last_pick = msg.skill

    def on_utterance(self, msg) -> None:
        self.robot = msg.text
        self.said.append(msg.text)

    def on_status(self, msg) -> None:
        self.status = msg

    def on_joints(self, msg) -> None:
        from hirobot_common.ros_util import gripper_holding

        self.holding = bool(gripper_holding(msg.name, msg.effort))

    def cue_met(self, line: tuple, t: float) -> bool:
        """Whether a script line is due at ``t``: its time has come, and its cue, if any, is seen (or it
        has waited CUE_WAIT_S). ``holds_non_trash``: the gripper holds what the robot last picked, and
        that is not trash, the moment "that's not trash" is meant for."""
        if t < line[0]:
            return False
        if len(line) < 4 or t >= line[0] + CUE_WAIT_S:
            return True
        if line[3] == "holds_non_trash":
            return self.holding and picked_category(self.domain, self.last_pick) not in (None, "trash")
        raise ValueError(f"unknown script cue {line[3]!r}")

    def say(self, kind: str, words: str) -> None:
        self.user = words
        self.node.get_logger().info(f"user ({kind}{', spoken' if self.voice and kind == 'interjection' else ''}): {words}")
        if self.voice and kind == "interjection":
            threading.Thread(target=self.speak, args=(words,), daemon=True).start()
            return
        with self.lock:
            self.heard_at[_plain(words)] = time.monotonic()
        self.pubs[kind].publish(self.String(data=words))

    def speak(self, words: str) -> None:
        """The words as 0.1 s audio blocks in real time, then quiet so the listener's VAD ends the
        utterance; the latency then counts from the end of speech."""
        from hirobot_speech.audio import RATE, paced_blocks

        speech = self.voice.synthesize(words)
        quiet = np.random.default_rng(0).normal(0, 30, RATE).astype(np.int16)
        for offset, chunk in paced_blocks(np.concatenate([speech, quiet])):
            self.audio_pub.publish(self.AudioChunk(sample_rate=RATE, channels=1, samples=chunk.tolist()))
            if offset < len(speech) <= offset + len(chunk):  # the speech's last block is out
                with self.lock:
                    self.heard_at[_plain(words)] = time.monotonic()

    def film(self, t: float) -> None:
        cv2 = self.cv2
        frame = np.zeros((224 + 96, 224 * len(self.cameras), 3), np.uint8)
        frame[:224] = np.concatenate([self.images[c] for c in self.cameras], axis=1)[..., ::-1]
        progress = f"{self.status.progress:.2f}" if self.status else "-"
        lines = [(f"user: {self.user}", (120, 220, 255)), (f"robot: {self.robot}", (160, 255, 160)),
                 (f"command: {self.command}", (255, 255, 255)), (f"t {t:5.1f} s   task progress {progress}", (200, 200, 200))]
        for i, (text, color) in enumerate(lines):
            cv2.putText(frame, text[:70], (6, 244 + 22 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.42, color, 1, cv2.LINE_AA)
        self.writer.write(frame)
        self.frames += 1

    def summary(self, seconds: float) -> dict:
        st = self.status
        return {"domain": self.domain, "seconds": round(seconds, 1),
                "task": st.task if st else None, "goal": st.goal if st else None,
                "task_progress": round(st.progress, 3) if st else None, "violations": st.violations if st else None,
                "commands_issued": self.commands, "robot_said": self.said,
                **({"robot_heard": self.heard} if self.voice else {}),
                "user_to_command_latency_ms": [round(x * 1000) for x in self.latencies], "video_frames": self.frames}

    def close(self) -> None:
        self.writer.release()


def _plain(text: str) -> str:
    """Words only: what was said and what speech-to-text wrote back compare equal."""
    from hirobot_speech.stt import normalize

    return normalize(text)


def launch_graph(domain: str, seed: int, out: pathlib.Path, extra: list[str], spoken: bool = False) -> subprocess.Popen:
    root = pathlib.Path(os.environ.get("HIROBOT_ROOT", pathlib.Path(__file__).resolve().parents[3]))
    cmd = [sys.executable, "-m", "hirobot_bringup.cli", "launch",
           "--enable", "low_level", "--enable", "high_level", "--enable", "text_to_speech", "--enable", "bag_recorder",
           "--set", f"robot_bridge.domain={domain}", "--set", f"robot_bridge.seed={seed}",
           "--set", f"robot_bridge.task={TASKS[domain]}",
           "--set", f"low_level.checkpoint={root / 'checkpoints' / f'low_{domain}'}",
           "--set", f"high_level.domain={domain}", "--set", f"bag_recorder.output={out / 'bag'}",
           "--set", f"text_to_speech.wav_dir={out / 'speech'}",
           *(["--enable", "speech_to_text", "--set", f"speech_to_text.domain={domain}",
              "--set", f"speech_to_text.seed={seed}"] if spoken else []), *extra]
    return subprocess.Popen(cmd, stdout=open(out / "graph.log", "w"), stderr=subprocess.STDOUT, start_new_session=True)


def wait_for_listeners(node, listeners: dict, timeout: float) -> list[str]:
    """Wait until each topic has its node (``{topic: node name}``) subscribed; -> the nodes still missing."""
    deadline = time.monotonic() + timeout
    while True:
        missing = [name for topic, name in listeners.items()
                   if name not in {i.node_name for i in node.get_subscriptions_info_by_topic(topic)}]
        if not missing or time.monotonic() > deadline:
            return missing
        time.sleep(0.2)


def run(args) -> int:
    import rclpy

    from hirobot_common import topics
    from hirobot_common.ros_util import ros_context

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    low = pathlib.Path(os.environ.get("HIROBOT_ROOT", ".")) / "checkpoints" / f"low_{args.domain}"
    if not (low / "model.safetensors").is_file():
        print(f"error: no low-level checkpoint for {args.domain} at {low}; train one with "
              f"`python -m hirobot_low.train --domain {args.domain}`", file=sys.stderr)
        return 2
    graph = launch_graph(args.domain, args.seed, out, args.launch_arg, spoken=args.spoken)
    script = [] if args.interactive else list(SCRIPTS[args.domain])
    code = 0
    with ros_context():
        node = rclpy.create_node("demo_director")
        director = Director(node, args.domain, out / "demo.mp4", spoken=args.spoken)
        spinner = threading.Thread(target=rclpy.spin, args=(node,), daemon=True)
        spinner.start()
        if args.interactive:
            def read_lines():
                for line in sys.stdin:
                    line = line.strip()
                    if line:
                        kind, words = ("prompt", line[7:].strip()) if line.startswith("prompt:") else ("interjection", line)
                        director.say(kind, words)
            threading.Thread(target=read_lines, daemon=True).start()
            print("type what you say to the robot (a line starting 'prompt:' gives a new task); Ctrl-C ends", flush=True)
        # the graph needs a few seconds to come up (checkpoints load, discovery): start when the camera is live
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and director.status is None:
            if graph.poll() is not None:
                print(f"error: the graph stopped (see {out / 'graph.log'})", file=sys.stderr)
                return 1
            time.sleep(0.2)
        # the script starts once its listeners are up: a prompt sent before the high level subscribes
        # is lost (volatile topic), and loading Whisper beside it can take the high level a while
        listeners = {topics.PROMPT: "high_level", topics.COMMAND: "low_level",
                     **({topics.AUDIO_IN: "speech_to_text"} if args.spoken else {})}
        missing = wait_for_listeners(node, listeners, timeout=90)
        if missing:
            print(f"warning: no {', '.join(missing)} listening yet; starting anyway", file=sys.stderr)
        t0 = time.monotonic()
        try:
            while (t := time.monotonic() - t0) < args.seconds:
                while script and director.cue_met(script[0], t):
                    director.say(*script.pop(0)[1:3])
                director.film(t)
                time.sleep(max(0.0, t0 + director.frames / 10.0 - time.monotonic()))
        except KeyboardInterrupt:
            code = 130
        summary = director.summary(time.monotonic() - t0)
        director.close()
        node.destroy_node()
    os.killpg(graph.pid, signal.SIGINT)
    try:
        graph.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(graph.pid, signal.SIGKILL)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print_summary(summary, out)
    return code


def print_summary(s: dict, out: pathlib.Path) -> None:
    lat = s["user_to_command_latency_ms"]
    print("=" * 72)
    print(f"hirobot demo: {s['domain']}, {s['seconds']} s   task {s['task']!r} ({s['goal']})")
    print(f"task progress {s['task_progress']}   violations {s['violations']}")
    print(f"commands issued ({len(s['commands_issued'])}): " + " -> ".join(s["commands_issued"][:12])
          + (" ..." if len(s["commands_issued"]) > 12 else ""))
    print(f"robot said: {' | '.join(s['robot_said'][:6])}")
    if "robot_heard" in s:
        print(f"robot heard: {' | '.join(s['robot_heard']) or 'nothing'}")
    if lat:
        print(f"user words -> new command: median {int(np.median(lat))} ms, max {max(lat)} ms ({len(lat)} times)")
    print(f"video {out / 'demo.mp4'} ({s['video_frames']} frames), bag {out / 'bag'}, speech {out / 'speech'}")
    print("=" * 72)
