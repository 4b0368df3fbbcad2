"""The paper's "flat VLA trained with synthetic data": the low-level trainer (hirobot_low.train, same
options) on the demos, with the command of ``--share`` of the samples replaced by the user's latest
words of a p_gen conversation under which the sample's skill is what the oracle accepts
(data.flat_words). Evaluated by closed_loop's ``flat_synth`` method, which gives the low level the
user's words directly.

  python -m hirobot_high.train_flat --share 0.5 --domain table_bussing --demos demos \\
      --init checkpoints/low_table_bussing --out checkpoints/low_table_bussing_flat_synth
"""

from __future__ import annotations

import argparse
import functools
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="every other option is hirobot_low.train's (python -m hirobot_low.train -h)")
    ap.add_argument("--share", type=float, default=0.5, help="share of the samples that get user words")
    ap.add_argument("--words-seed", type=int, default=0, help="seed of the p_gen generator")
    args, rest = ap.parse_known_args(argv)
    if not 0.0 < args.share <= 1.0:
        ap.error(f"--share must be in (0, 1], not {args.share}")
    from hirobot_low.train import main as train_low

    from .data import flat_words
    from .pgen import Generator

    words = functools.partial(flat_words, generator=Generator(seed=args.words_seed))
    return train_low(rest, words=words, words_share=args.share)


if __name__ == "__main__":
    sys.exit(main())
