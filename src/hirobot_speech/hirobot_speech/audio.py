"""Audio plumbing for the speech path: validation of AudioChunk contents, resampling, WAV files, and
an energy voice-activity detector that cuts a stream into utterances."""

from __future__ import annotations

import io
import time
import wave
from dataclasses import dataclass

import numpy as np

RATE = 16000  # the speech path's sample rate (Hz), mono int16


class AudioError(ValueError):
    """Audio the speech path cannot use; str(error) says why."""


def resample(x: np.ndarray, rate: int, target: int = RATE) -> np.ndarray:
    """Linear-interpolation resampling of mono int16 (enough for speech at 16 kHz)."""
    if rate == target or len(x) == 0:
        return x.astype(np.int16)
    n = int(round(len(x) * target / rate))
    return np.interp(np.linspace(0, len(x) - 1, n), np.arange(len(x)), x.astype(np.float64)).astype(np.int16)


def with_white_noise(x: np.ndarray, snr_db: float, rng: np.random.Generator) -> np.ndarray:
    """int16 speech plus white noise at ``snr_db`` below the speech's power (samples above 100 count
    as speech, so leading and trailing quiet does not dilute it): the noisy test condition."""
    speech = x[np.abs(x) > 100].astype(np.float64)
    y = x + rng.normal(size=len(x)) * np.sqrt(np.mean(speech ** 2) / 10 ** (snr_db / 10))
    return np.clip(y, -32768, 32767).astype(np.int16)


def paced_blocks(audio: np.ndarray, seconds: float = 0.1):
    """Yield (offset, block) of ``seconds``-long blocks of 16 kHz audio at the pace of real time: each
    block as its own time comes (the first at once), as a microphone or a speaker would."""
    block, start = int(RATE * seconds), time.monotonic()
    for offset in range(0, len(audio), block):
        yield offset, audio[offset:offset + block]
        time.sleep(max(0.0, start + (offset + block) / RATE - time.monotonic()))


def to_mono16k(samples, rate: int, channels: int = 1) -> np.ndarray:
    """Validate raw samples (from a message or a file) and bring them to 16 kHz mono int16."""
    x = np.asarray(samples)
    if x.size == 0:
        raise AudioError("audio is empty")
    if not 4000 <= int(rate) <= 192000:
        raise AudioError(f"sample rate {rate} Hz is not usable (4-192 kHz)")
    if channels < 1 or x.size % channels:
        raise AudioError(f"{x.size} samples do not split into {channels} channel(s)")
    if x.dtype.kind == "f":
        if not np.isfinite(x).all():
            raise AudioError("audio holds NaN or inf")
        x = np.clip(x * (32767 if np.abs(x).max() <= 1.0 else 1), -32768, 32767)
    x = x.astype(np.int16)
    if channels > 1:
        x = x.reshape(-1, channels).mean(axis=1).astype(np.int16)
    return resample(x, int(rate))


def read_wav(path) -> np.ndarray:
    """A PCM WAV file -> 16 kHz mono int16."""
    try:
        with wave.open(str(path), "rb") as w:
            if w.getsampwidth() != 2:
                raise AudioError(f"{path}: {8 * w.getsampwidth()}-bit audio; need 16-bit PCM")
            data = np.frombuffer(w.readframes(w.getnframes()), np.int16)
            return to_mono16k(data, w.getframerate(), w.getnchannels())
    except (wave.Error, EOFError) as exc:
        raise AudioError(f"{path} is not a readable WAV file: {exc}") from None


def wav_bytes(x: np.ndarray, rate: int = RATE) -> bytes:
    buf = io.BytesIO()
    with wave.open(buf, "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(np.asarray(x, np.int16).tobytes())
    return buf.getvalue()


def write_wav(path, x: np.ndarray, rate: int = RATE) -> None:
    with open(path, "wb") as f:
        f.write(wav_bytes(x, rate))


@dataclass
class VADConfig:
    frame_ms: int = 30
    start_frames: int = 3         # loud frames in a row that open an utterance
    end_silence_ms: int = 500     # quiet this long closes it
    min_speech_ms: int = 250      # shorter bursts (a knock, a click) are not speech
    max_utterance_s: float = 10.0
    margin_db: float = 9.0        # a frame is speech this far above the noise floor
    min_level_db: float = 30.0    # ... and above this absolute level (dBFS + 90)
    pre_roll_ms: int = 200        # audio kept before the opening frames


class VoiceActivityDetector:
    """Feed 16 kHz int16 blocks with ``push``; it returns each finished utterance (int16 array).
    The noise floor follows the quiet frames, so steady background noise does not count as speech."""

    def __init__(self, cfg: VADConfig | None = None):
        self.cfg = cfg or VADConfig()
        self.frame = RATE * self.cfg.frame_ms // 1000
        self.buf = np.zeros(0, np.int16)
        self.floor_db: float | None = None
        self.active: list[np.ndarray] = []
        self.history: list[np.ndarray] = []
        self.loud_run = 0
        self.quiet_run = 0
        self.loud_frames = 0

    @staticmethod
    def level_db(frame: np.ndarray) -> float:
        rms = np.sqrt(np.mean(frame.astype(np.float64) ** 2)) + 1e-9
        return 20 * np.log10(rms / 32768) + 90

    def push(self, samples: np.ndarray) -> list[np.ndarray]:
        self.buf = np.concatenate([self.buf, np.asarray(samples, np.int16)])
        out = []
        c = self.cfg
        while len(self.buf) >= self.frame:
            f, self.buf = self.buf[: self.frame], self.buf[self.frame:]
            db = self.level_db(f)
            floor = self.floor_db if self.floor_db is not None else db
            loud = db > max(floor + c.margin_db, c.min_level_db)
            if not self.active:
                self.history = (self.history + [f])[-max(1, c.pre_roll_ms // c.frame_ms + c.start_frames):]
                self.loud_run = self.loud_run + 1 if loud else 0
                if not loud:
                    self.floor_db = db if self.floor_db is None else 0.95 * self.floor_db + 0.05 * db
                if self.loud_run >= c.start_frames:
                    self.active, self.history, self.quiet_run = list(self.history), [], 0
                    self.loud_frames = self.loud_run
                continue
            self.active.append(f)
            self.quiet_run = 0 if loud else self.quiet_run + 1
            self.loud_frames += loud
            length_ms = len(self.active) * c.frame_ms
            if self.quiet_run * c.frame_ms >= c.end_silence_ms or length_ms >= c.max_utterance_s * 1000:
                if self.loud_frames * c.frame_ms >= c.min_speech_ms:
                    out.append(np.concatenate(self.active))
                self.active, self.loud_run = [], 0
        return out

    def flush(self) -> list[np.ndarray]:
        """End of stream: an open utterance counts as finished."""
        done = self.push(np.zeros(RATE * self.cfg.end_silence_ms // 1000 + self.frame, np.int16)) if self.active else []
        return done
