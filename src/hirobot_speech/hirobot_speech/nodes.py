"""The speech nodes.

speech_to_text  /hirobot/audio/in (AudioChunk) -> voice activity -> transcribe -> /hirobot/interjection
                (std_msgs/String). Recognition is biased to the current scene: it follows
                /hirobot/episode_status (domain, seed) and rebuilds its phrase set for that layout.
                Low-confidence results publish nothing and are logged.
text_to_speech  /hirobot/utterance -> speech: /hirobot/audio/out (AudioChunk, paced in real time so
                a newer utterance preempts the rest of an older one), the sound device when there is
                one, and a WAV file per utterance when ``wav_dir`` is set.
microphone      the sound device's input -> /hirobot/audio/in; a clear message when there is none.
Malformed audio (wrong rate or channel count, empty, NaN) is logged with its reason and dropped.
"""

from __future__ import annotations

import pathlib
import queue
import threading
import time

import numpy as np
from rclpy.node import Node
from std_msgs.msg import String

from hirobot_common import topics
from hirobot_common.ros_util import Throttle, safe_subscription, spin_node
from hirobot_msgs.msg import AudioChunk, EpisodeStatus, Utterance

from .audio import RATE, AudioError, VoiceActivityDetector, paced_blocks, to_mono16k, write_wav
from .stt import expected_phrases, make_engine
from .tts import make_engine as make_tts

BLOCK_S = 0.1  # audio message length


def scene_object_names(domain: str, seed: int) -> list[str]:
    from hirobot_sim.scene import sample_layout

    layout = sample_layout(domain, seed)
    return sorted({o.kind for o in layout.objects} | {f"{o.color} {o.kind}" for o in layout.objects}
                  | {a for o in layout.objects for a in o.kind_info.aliases})


class SpeechToTextNode(Node):
    def __init__(self):
        super().__init__("speech_to_text")
        self.declare_parameter("engine", "whisper")
        self.declare_parameter("model_dir", "")  # whisper: a faster-whisper model directory ("" = shipped tiny.en)
        self.declare_parameter("min_confidence", 0.6)
        self.declare_parameter("output_topic", topics.INTERJECTION)
        self.declare_parameter("domain", "")   # the scene to expect until an episode status says otherwise
        self.declare_parameter("seed", 0)
        p = self.get_parameter
        self.engine_name = str(p("engine").value)
        self.model_dir = str(p("model_dir").value)
        self.min_confidence = float(p("min_confidence").value)
        self.scene = (str(p("domain").value), int(p("seed").value)) if p("domain").value else None
        phrases = expected_phrases(scene_object_names(*self.scene) if self.scene else None)
        self.engine = make_engine(self.engine_name, phrases, self.model_dir)
        self.vad = VoiceActivityDetector()
        self.jobs: queue.Queue = queue.Queue()
        self._throttle = Throttle()
        self.pub = self.create_publisher(String, str(p("output_topic").value), 10)
        # a deep queue: while an utterance is decoded the executor may lag, and audio must not be lost
        safe_subscription(self, AudioChunk, topics.AUDIO_IN, self.on_audio, 3000)
        safe_subscription(self, EpisodeStatus, topics.EPISODE_STATUS, self.on_status, 10)
        self.worker = threading.Thread(target=self.run, daemon=True)
        self.worker.start()
        self.get_logger().info(f"speech to text ready: {self.engine_name}, {len(self.engine.phrases)} phrases")

    def on_status(self, msg: EpisodeStatus) -> None:
        scene = (msg.domain, int(msg.seed))
        if scene != self.scene and msg.domain:
            self.scene = scene
            self.jobs.put(("scene", scene))

    def on_audio(self, msg: AudioChunk) -> None:
        try:
            samples = to_mono16k(np.asarray(msg.samples, np.int16), msg.sample_rate, max(1, msg.channels))
        except AudioError as exc:
            if self._throttle.ready("audio"):
                self.get_logger().warning(f"dropped audio: {exc}")
            return
        if msg.channels == 0 and self._throttle.ready("channels"):
            self.get_logger().warning("audio with channels=0: taken as mono")
        for utterance in self.vad.push(samples):
            self.jobs.put(("speech", (time.monotonic(), utterance)))

    def run(self) -> None:
        while True:
            kind, item = self.jobs.get()
            if kind == "stop":
                return
            try:
                if kind == "scene":
                    self.engine = make_engine(self.engine_name, expected_phrases(scene_object_names(*item)), self.model_dir)
                    self.get_logger().info(f"vocabulary of {item[0]} seed {item[1]}: {len(self.engine.phrases)} phrases")
                    continue
                ended, audio = item
                text, confidence = self.engine.transcribe(audio)
                if not text or confidence < self.min_confidence:
                    self.get_logger().info(f"not understood ({len(audio) / RATE:.1f} s, best guess {text!r}, "
                                           f"confidence {confidence:.2f}): nothing published")
                    continue
                self.pub.publish(String(data=text))
                self.get_logger().info(f"heard {text!r} (confidence {confidence:.2f}, "
                                       f"{(time.monotonic() - ended) * 1000:.0f} ms after the end of speech)")
            except Exception as exc:  # noqa: BLE001 - one bad utterance must not end the node
                self.get_logger().error(f"speech to text failed: {type(exc).__name__}: {exc}")

    def close(self) -> None:
        self.jobs.put(("stop", None))
        # a transcription under way finishes first: a process leaving while its thread is inside
        # CTranslate2 aborts ("terminate called without an active exception")
        self.worker.join(timeout=5.0)


class TextToSpeechNode(Node):
    def __init__(self):
        super().__init__("text_to_speech")
        self.declare_parameter("engine", "espeak-ng")
        self.declare_parameter("voice", "en-us")
        self.declare_parameter("wav_dir", "")
        self.declare_parameter("play", True)
        p = self.get_parameter
        self.engine = make_tts(str(p("engine").value), voice=str(p("voice").value))
        self.wav_dir = pathlib.Path(p("wav_dir").value) if p("wav_dir").value else None
        if self.wav_dir:
            self.wav_dir.mkdir(parents=True, exist_ok=True)
        self.device = None
        if bool(p("play").value):
            try:
                import sounddevice
                sounddevice.query_devices(kind="output")
                self.device = sounddevice
            except Exception as exc:  # noqa: BLE001 - PortAudio missing or no device: publish only
                self.get_logger().info(f"no sound output device ({exc}): speech goes to {topics.AUDIO_OUT} only")
        self.pub = self.create_publisher(AudioChunk, topics.AUDIO_OUT, 50)
        self.latest = 0
        self.count = 0
        self.lock = threading.Lock()
        safe_subscription(self, Utterance, topics.UTTERANCE, self.on_utterance, 10)
        self.get_logger().info(f"text to speech ready: {self.engine.name} voice {self.engine.voice}")

    def on_utterance(self, msg: Utterance) -> None:
        with self.lock:
            self.latest += 1
            token = self.latest
        threading.Thread(target=self.speak, args=(msg.text, token), daemon=True).start()

    def speak(self, text: str, token: int) -> None:
        t0 = time.monotonic()
        try:
            audio = self.engine.synthesize(text)
        except (RuntimeError, OSError, ValueError) as exc:
            self.get_logger().error(f"could not synthesize {text!r}: {exc}")
            return
        if token != self.latest or not len(audio):
            return
        self.get_logger().info(f"saying {text!r} ({len(audio) / RATE:.1f} s, synthesized in "
                               f"{(time.monotonic() - t0) * 1000:.0f} ms)")
        if self.wav_dir:
            self.count += 1
            write_wav(self.wav_dir / f"utterance_{self.count:04d}.wav", audio)
        if self.device is not None:
            self.device.stop()
            self.device.play(audio, RATE)
        for _, chunk in paced_blocks(audio, BLOCK_S):
            if token != self.latest:  # a newer utterance took over
                if self.device is not None:
                    self.device.stop()
                return
            msg = AudioChunk(sample_rate=RATE, channels=1, samples=chunk.tolist())
            msg.header.stamp = self.get_clock().now().to_msg()
            self.pub.publish(msg)


class MicrophoneNode(Node):
    def __init__(self):
        super().__init__("microphone")
        self.declare_parameter("device", "")
        import sounddevice

        device = self.get_parameter("device").value or None
        try:
            sounddevice.check_input_settings(device=device, samplerate=RATE, channels=1, dtype="int16")
        except Exception as exc:  # noqa: BLE001 - the message names the cause (no device, no PortAudio)
            raise LookupError(f"no usable microphone ({exc}); feed {topics.AUDIO_IN} from elsewhere "
                              "(a bag, a remote microphone) or pass -p device:=NAME") from None
        self.pub = self.create_publisher(AudioChunk, topics.AUDIO_IN, 50)
        self.stream = sounddevice.InputStream(samplerate=RATE, channels=1, dtype="int16", device=device,
                                              blocksize=int(RATE * BLOCK_S), callback=self.on_block)
        self.stream.start()
        self.get_logger().info(f"microphone ready: {device or 'default input'}")

    def on_block(self, data, frames, t, status) -> None:
        msg = AudioChunk(sample_rate=RATE, channels=1, samples=data[:, 0].tolist())
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub.publish(msg)

    def close(self) -> None:
        self.stream.stop()


def stt_main(args=None):
    return spin_node(SpeechToTextNode, args)


def tts_main(args=None):
    return spin_node(TextToSpeechNode, args)


def microphone_main(args=None):
    try:
        import sounddevice  # noqa: F401
    except OSError as exc:  # PortAudio library missing
        print(f"[error] no audio input: {exc}", flush=True)
        return 2
    return spin_node(MicrophoneNode, args)
