"""Text-to-speech engines: ``synthesize(text) -> 16 kHz mono int16``. espeak-ng by default (installed
by scripts/setup); others plug into ENGINES."""

from __future__ import annotations

import io
import shutil
import subprocess
import wave

import numpy as np

from .audio import resample


class EspeakEngine:
    name = "espeak-ng"

    def __init__(self, voice: str = "en-us", words_per_minute: int = 160):
        self.binary = shutil.which("espeak-ng")
        if self.binary is None:
            raise FileNotFoundError("espeak-ng is not installed (scripts/setup installs it with apt)")
        self.voice, self.wpm = voice, int(words_per_minute)

    def synthesize(self, text: str) -> np.ndarray:
        if not text.strip():
            return np.zeros(0, np.int16)
        out = subprocess.run([self.binary, "-v", self.voice, "-s", str(self.wpm), "--stdout", text],
                             capture_output=True, timeout=30)
        if out.returncode != 0 or not out.stdout:
            raise RuntimeError(f"espeak-ng failed for voice {self.voice!r}: {out.stderr.decode(errors='replace')[:200]}")
        with wave.open(io.BytesIO(out.stdout)) as w:
            rate = w.getframerate()
            x = np.frombuffer(w.readframes(w.getnframes()), np.int16)
        return resample(x, rate)


ENGINES = {"espeak-ng": EspeakEngine}


def make_engine(name: str = "espeak-ng", **kw):
    if name not in ENGINES:
        raise ValueError(f"unknown text-to-speech engine {name!r}; known: {', '.join(ENGINES)}")
    return ENGINES[name](**kw)
