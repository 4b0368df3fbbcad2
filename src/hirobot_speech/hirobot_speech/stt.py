"""Speech-to-text engines behind one interface: ``transcribe(audio) -> (text, confidence)``.

The default, PocketSphinxEngine, runs CMU PocketSphinx with the en-us acoustic model its package
ships (offline) over the phrases the robot expects: the interaction phrasings of p_gen filled in
with the current scene's object names (that is the bias toward the scene's vocabulary). It decodes
twice: with a whole-phrase grammar (the answer: one expected phrase, or a path that ends inside one
when nothing fits) and with a bigram language model of the same phrases, which can also say something
else. Confidence: 0 when no complete phrase fits (off-topic talk and noise end there: the node
publishes nothing), else 0.5 plus half the two decodes' word agreement.
"""

from __future__ import annotations

import collections
import difflib
import functools
import math
import pathlib
import re
import tempfile

import numpy as np

from .audio import RATE

# words the shipped dictionary lacks: their pronunciations (CMU phones)
EXTRA_PRONUNCIATIONS = {"kitkat": "K IH T K AE T", "twix": "T W IH K S"}


def normalize(text: str) -> str:
    """Lowercase words and apostrophes only: how the recognizer writes text."""
    return " ".join(re.findall(r"[a-z']+", text.lower().replace("-", " ")))


def expected_phrases(object_names=None) -> list[str]:
    """What users say to the robot: every p_gen phrasing, with {thing}/{item} filled by object names."""
    from hirobot_high import pgen
    from hirobot_sim.catalog import CATALOG

    names = sorted(set(object_names or [k.name for k in CATALOG.values()]))
    tables = [*pgen.PROMPTS.values(), pgen.CONSTRAINTS, pgen.NEGATIVE, pgen.ADDITION, pgen.CORRECTION,
              pgen.STOP, pgen.PAUSE, pgen.CONTINUE]
    out = set()
    for table in tables:
        for families in (table.values() if "plain" not in table else [table]):
            for phrasings in families.values():
                for p in phrasings:
                    if "{" in p:
                        out.update(p.format(thing=n, item=n) for n in names)
                    elif p:
                        out.add(p)
    return sorted(out)


def bigram_arpa(sentences: list[str], discount: float = 0.5) -> str:
    """A backoff bigram language model (ARPA text) of the sentences: absolute discounting over
    add-one unigrams, so unseen word orders stay possible, only less likely."""
    uni, bi = collections.Counter(), collections.Counter()
    for s in sentences:
        w = ["<s>"] + s.split() + ["</s>"]
        uni.update(w)
        bi.update(zip(w, w[1:]))
    vocab = sorted(uni)
    total = sum(uni.values()) + len(vocab)
    p_uni = {w: (uni[w] + 1) / total for w in vocab}
    follow = collections.defaultdict(list)
    for (h, w), c in bi.items():
        follow[h].append((w, c))
    lines = ["\\data\\", f"ngram 1={len(vocab)}", f"ngram 2={len(bi)}", "", "\\1-grams:"]
    for w in vocab:
        p = -99.0 if w == "<s>" else math.log10(p_uni[w])
        bow = ""
        if w in follow:
            count = sum(c for _, c in follow[w])
            left = max(1.0 - sum(p_uni[v] for v, _ in follow[w]), 1e-6)
            bow = f" {math.log10(discount * len(follow[w]) / count / left):.4f}"
        lines.append(f"{p:.4f} {w}{bow}")
    lines += ["", "\\2-grams:"]
    for (h, w), c in sorted(bi.items()):
        count = sum(cc for _, cc in follow[h])
        p = (c - discount) / count + discount * len(follow[h]) / count * p_uni[w]
        lines.append(f"{math.log10(p):.4f} {h} {w}")
    return "\n".join(lines + ["", "\\end\\", ""])


@functools.lru_cache(maxsize=1)
def _dictionary() -> str:
    """The shipped CMU dictionary plus EXTRA_PRONUNCIATIONS, written once per process."""
    import pocketsphinx

    base = pathlib.Path(pocketsphinx.get_model_path()) / "en-us" / "cmudict-en-us.dict"
    path = pathlib.Path(tempfile.mkdtemp(prefix="hirobot_stt_")) / "words.dict"
    path.write_text(base.read_text() + "".join(f"{w} {p}\n" for w, p in EXTRA_PRONUNCIATIONS.items()))
    return str(path)


class PocketSphinxEngine:
    name = "pocketsphinx"

    def __init__(self, phrases: list[str] | None = None):
        from pocketsphinx import Decoder

        self.phrases = phrases or expected_phrases()
        self.spoken = {normalize(p): p for p in self.phrases if normalize(p)}
        work = pathlib.Path(tempfile.mkdtemp(prefix="hirobot_stt_"))
        (work / "phrases.arpa").write_text(bigram_arpa(list(self.spoken)))
        (work / "phrases.jsgf").write_text("#JSGF V1.0;\ngrammar robot;\npublic <utterance> = "
                                           + " | ".join(f"( {s} )" for s in self.spoken) + ";\n")
        self.grammar = Decoder(jsgf=str(work / "phrases.jsgf"), dict=_dictionary(), samprate=RATE, loglevel="FATAL")
        self.free = Decoder(lm=str(work / "phrases.arpa"), dict=_dictionary(), samprate=RATE, loglevel="FATAL")
        self.rng = np.random.default_rng(0)

    def _decode(self, decoder, audio: np.ndarray) -> str:
        # a faint dither and a little lead-in: exact digital silence upsets the front end's noise and
        # level estimates, and the first word gets lost
        x = np.clip(audio.astype(np.float64) + self.rng.normal(0, 3.0, len(audio)), -32768, 32767).astype(np.int16)
        x = np.concatenate([self.rng.normal(0, 3.0, RATE // 4).astype(np.int16), x,
                            self.rng.normal(0, 3.0, RATE // 4).astype(np.int16)])
        decoder.start_utt()
        decoder.process_raw(x.tobytes(), full_utt=True)
        decoder.end_utt()
        hyp = decoder.hyp()
        return hyp.hypstr if hyp else ""

    def transcribe(self, audio: np.ndarray) -> tuple[str, float]:
        """(text, confidence in [0, 1]) of 16 kHz int16 audio; ("", 0) when nothing was recognized."""
        forced = self._decode(self.grammar, audio)
        if forced not in self.spoken:  # no complete phrase fits (the search ended inside one): not for us
            return forced, 0.0
        free = self._decode(self.free, audio)
        agreement = difflib.SequenceMatcher(a=forced.split(), b=free.split()).ratio()
        return self.spoken[forced], 0.5 + 0.5 * agreement


ENGINES = {"pocketsphinx": PocketSphinxEngine}


def make_engine(name: str, phrases: list[str] | None = None):
    if name not in ENGINES:
        raise ValueError(f"unknown speech-to-text engine {name!r}; known: {', '.join(ENGINES)}")
    return ENGINES[name](phrases)


def word_accuracy(reference: str, hypothesis: str) -> float:
    """1 - word error rate (edit distance over words), floored at 0."""
    r, h = normalize(reference).split(), normalize(hypothesis).split()
    d = list(range(len(h) + 1))
    for i, rw in enumerate(r, 1):
        prev, d[0] = d[0], i
        for j, hw in enumerate(h, 1):
            prev, d[j] = d[j], min(d[j] + 1, d[j - 1] + 1, prev + (rw != hw))
    return max(0.0, 1.0 - d[len(h)] / max(len(r), 1))
