"""Speech-to-text accuracy of one engine, in process (no VAD, no topic), on phrases it expects.

  source scripts/env.bash && python bench/bench_stt_accuracy.py [--engine whisper] [--domain sandwich --seed 1004]

Draws ``--n`` phrases from the scene's expected set (what the speech_to_text node would expect there),
says each with espeak-ng in two voices (en-us, en-gb), clean and with 10 dB white noise, and reports the
word accuracy (a phrase below ``--min-confidence`` scores 0, as it publishes nothing) and the time per
utterance. Then 20 everyday off-topic sentences and loud noise, which should all stay below the
threshold. The Whisper engine's confidence was fitted on these off-topic sentences and on the phrases of
tests/test_speech.py (table bussing, seed 1004), so the other scenes' phrases are the held-out measure.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

OFF_TOPIC = [
    "did you watch the football game last night", "i need to call my sister after lunch",
    "the meeting has been moved to thursday", "where did i put my car keys", "this coffee is really good",
    "it is going to rain all weekend", "my phone battery is almost dead", "we should paint the living room blue",
    "the bus was late again this morning", "have you read that new book about whales",
    "turn left at the next traffic light", "i think the printer is out of paper", "happy birthday to you",
    "let me check my calendar", "the dog needs a walk", "how much did those shoes cost", "i forgot to buy milk",
    "the movie starts at eight", "can you hear the music next door", "what time is it in tokyo",
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--engine", default="whisper")
    ap.add_argument("--domain", default="sandwich")
    ap.add_argument("--seed", type=int, default=1004)
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--min-confidence", type=float, default=0.6)
    args = ap.parse_args()
    from hirobot_speech.audio import RATE, with_white_noise
    from hirobot_speech.nodes import scene_object_names
    from hirobot_speech.stt import expected_phrases, make_engine, word_accuracy
    from hirobot_speech.tts import EspeakEngine

    expected = expected_phrases(scene_object_names(args.domain, args.seed))
    phrases = list(np.random.default_rng(5).choice(expected, args.n, replace=False))
    engine = make_engine(args.engine, expected)
    rng = np.random.default_rng(1)
    print(f"{args.engine}, {args.domain} seed {args.seed}: {args.n} of {len(expected)} expected phrases, "
          f"min_confidence {args.min_confidence}")
    accuracy = {"clean": [], "10 dB": []}
    accepted_off_topic, times = 0, []
    for voice in ("en-us", "en-gb"):
        tts = EspeakEngine(voice)
        for condition in accuracy:
            for text in phrases + OFF_TOPIC + [None]:
                audio = rng.normal(0, 2000, 2 * RATE).astype(np.int16) if text is None else tts.synthesize(text)
                if condition == "10 dB" and text is not None:
                    audio = with_white_noise(audio, 10, rng)
                start = time.perf_counter()
                heard, confidence = engine.transcribe(audio)
                times.append(time.perf_counter() - start)
                published = bool(heard) and confidence >= args.min_confidence
                if text in phrases:
                    accuracy[condition].append(word_accuracy(text, heard) if published else 0.0)
                elif published:
                    accepted_off_topic += 1
                    print(f"  accepted off-topic: {text or '<noise>'!r} -> {heard!r} ({confidence:.2f})")
    for condition, values in accuracy.items():
        print(f"word accuracy, {condition}: {np.mean(values):.3f}")
    print(f"off-topic sentences and noise published: {accepted_off_topic}/{2 * 2 * (len(OFF_TOPIC) + 1)}")
    print(f"time per utterance: p50 {np.percentile(times, 50) * 1000:.0f} ms, p95 {np.percentile(times, 95) * 1000:.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
