"""The high-level VLM: masking, the KV-cached decoder matches the full forward pass, it learns, its
commands stay inside the skill vocabulary, and checkpoints reload or fail clearly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hirobot_common.checkpoint import CheckpointError, save_checkpoint
from hirobot_high.configuration_hi_vlm import HiVLMConfig
from hirobot_high.data import answer_tokens, build_vocab, collate, encode_turns, encoder
from hirobot_high.modeling_hi_vlm import CLS, HiVLM
from hirobot_high.policy import HighLevelRunner, load_high_level

SKILLS = ["pick up the red bowl", "pick up the blue plate", "put the bowl in the bussing box", "go back to home position"]
UTTERANCES = ["Sure, I'll clean up the table.", "Ok, I'll leave the red bowl.", ""]
SMALL = dict(d_model=64, n_heads=4, layers=2, image_size=32, image_grid=2)


def make_model(seed=0):
    torch.manual_seed(seed)
    vocab = build_vocab(SKILLS + UTTERANCES)
    cfg = HiVLMConfig(vocab=vocab, **SMALL)
    return HiVLM(cfg, encoder().word.weight[torch.tensor(vocab)].detach()), cfg


def sample(cfg, turns, command, utterance, seed=0):
    g = torch.Generator().manual_seed(seed)
    item = encode_turns(turns, cfg)
    item["images"] = torch.rand(3, cfg.image_size, cfg.image_size, generator=g)
    item["suffix"] = answer_tokens(command, utterance, cfg, {t: i for i, t in enumerate(cfg.vocab)})
    return item


def test_cached_decoding_matches_the_full_blockwise_masked_forward_pass():
    model, cfg = make_model()
    model.eval()
    batch = collate([sample(cfg, [["user", "clean the table"]], SKILLS[0], UTTERANCES[0])])
    prefix, pmask = model.embed_prefix(batch)
    # full pass: logits of every answer position
    answer = batch["suffix"]
    x = torch.cat([prefix, model.embed_answer(answer[:, :-1])], dim=1)
    p, s = prefix.shape[1], answer.shape[1] - 1
    mask = torch.zeros(1, p + s, p + s, dtype=torch.bool)
    mask[:, :, :p] = pmask[:, None]
    mask[:, p:, p:] = torch.ones(s, s, dtype=torch.bool).tril()
    mask[:, :p, p:] = False
    h = x
    for layer in model.layers:
        h, _ = layer(h, mask[:, None])
    full = model.logits(h[:, p:])
    # incremental: prefix once, then token by token through the KV cache
    cache, m = model.prefill(batch)
    steps = []
    for i in range(s):
        logits, cache, m = model.step(answer[:, i], i, cache, m)
        steps.append(logits)
    assert torch.allclose(torch.stack(steps, 1), full, atol=1e-4)
    # and the answer's first token sees the words: another conversation, other logits
    other = collate([sample(cfg, [["user", "stop right now"]], SKILLS[0], UTTERANCES[0])])
    cache2, m2 = model.prefill(other)
    assert not torch.allclose(model.step(answer[:, 0], 0, cache2, m2)[0], steps[0])


def test_loss_decreases_on_a_tiny_overfit_set_and_depends_on_the_words():
    model, cfg = make_model()
    data = collate([sample(cfg, [["user", "clean the table"]], SKILLS[0], UTTERANCES[0], 0),
                    sample(cfg, [["user", "clean the table"], ["user", "don't touch the red bowl"]], SKILLS[1],
                           UTTERANCES[1], 0)])  # same image: only the words tell them apart
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, betas=(0.9, 0.95), weight_decay=0.0)
    losses = []
    for _ in range(150):
        loss, _ = model(data)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-10:]) < 0.1 * np.mean(losses[:10]), (losses[:3], losses[-3:])


def test_runner_decodes_only_skills_and_checkpoints_reload_or_fail_clearly(tmp_path):
    model, cfg = make_model(seed=3)  # untrained: free decoding would write anything
    skills = {"table_bussing": SKILLS}
    save_checkpoint(model, tmp_path / "ok", "hi_vlm", meta={"skills": skills})
    loaded, meta = load_high_level(tmp_path / "ok")
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), loaded.state_dict().values()))
    runner = HighLevelRunner(tmp_path / "ok", "table_bussing")
    image = np.random.default_rng(0).integers(0, 255, (224, 224, 3), dtype=np.uint8)
    seen_early = []
    for words in ["clean the table", "", "x" * 5000, "¿qué?"]:
        d = runner.decide(image, [["user", words]], on_command=seen_early.append)
        assert d.command in SKILLS and isinstance(d.utterance, str)
        assert seen_early[-1] == d.command and d.command_s <= d.total_s
    with pytest.raises(ValueError, match="no skills of domain"):
        HighLevelRunner(tmp_path / "ok", "grocery")
    with pytest.raises(CheckpointError, match="no high-level checkpoint"):
        load_high_level(tmp_path / "missing")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text((tmp_path / "ok" / "config.json").read_text().replace('"hi_vlm"', '"flow_vla"'))
    (tmp_path / "bad" / "model.safetensors").write_bytes((tmp_path / "ok" / "model.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="not a hi_vlm config"):
        load_high_level(tmp_path / "bad")


def test_answer_starts_with_cls_and_uses_the_sub_vocabulary():
    _, cfg = make_model()
    index = {t: i for i, t in enumerate(cfg.vocab)}
    tokens = answer_tokens(SKILLS[0], UTTERANCES[1], cfg, index)
    assert tokens[0] == index[CLS] and tokens.max() < len(cfg.vocab)


def test_decoded_wordpieces_read_as_sentences():
    from hirobot_high.pgen import CLARIFY
    from hirobot_high.policy import tidy

    assert tidy("sorry, i didn ' t understand that. could you say it again ?") == CLARIFY
    assert tidy("ok, i ' ll get the kitkat too .") == "Ok, I'll get the KitKat too."


def test_unintelligible_words_are_told_apart_from_what_users_really_say():
    import json
    import pathlib

    from hirobot_high.data import unintelligible
    from hirobot_speech.stt import expected_phrases

    for text in ("blorp zzkx qwv", "¿dónde está la biblioteca?", "zzzz", "", "1234"):
        assert unintelligible(text), text
    rows = [json.loads(line) for line in (pathlib.Path(__file__).parent / "data" / "handwritten_interactions.jsonl").open()]
    real = [s for r in rows if r["scenario"] != "unclear" for s in r["said"]]
    assert real and not [s for s in real if unintelligible(s)]
    assert not [p for p in expected_phrases() if unintelligible(p)]   # every generator phrasing, object names filled in
