"""The high-level VLM: masking, the KV-cached decoder matches the full forward pass, it learns, its
commands stay inside the skill vocabulary, and checkpoints reload or fail clearly."""

from __future__ import annotations

import collections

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


def make_model(seed=0, utterances=UTTERANCES, **overrides):
    torch.manual_seed(seed)
    vocab = build_vocab(SKILLS + utterances)
    cfg = HiVLMConfig(vocab=vocab, **{**SMALL, **overrides})
    return HiVLM(cfg, encoder().word.weight[torch.tensor(vocab)].detach()), cfg


def sample(cfg, turns, command, utterance, seed=0):
    g = torch.Generator().manual_seed(seed)
    item = encode_turns(turns, cfg)
    item["images"] = torch.rand(3, cfg.image_size, cfg.image_size, generator=g)
    item["suffix"] = answer_tokens(command, utterance, cfg, {t: i for i, t in enumerate(cfg.vocab)})
    return item


def overfit_runner(model, data, path):
    """Fit ``model`` to the batch ``data`` (150 AdamW steps), save it at ``path``: (its runner, without
    affordances, and the batch's first image as the (H, W, 3) uint8 a camera would give)."""
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, betas=(0.9, 0.95), weight_decay=0.0)
    for _ in range(150):
        loss, _ = model(data)
        opt.zero_grad()
        loss.backward()
        opt.step()
    save_checkpoint(model, path, "hi_vlm", meta={"skills": {"table_bussing": SKILLS}})
    image = (data["images"][0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    return HighLevelRunner(path, "table_bussing", affordances=False), image


def full_answer_logits(model, batch) -> torch.Tensor:
    """(B, S, V) logits of every answer position in one pass, written out from the blockwise mask
    (prefix bidirectional, answer causal and seeing the prefix, prefix not seeing the answer)."""
    prefix, pmask, _ = model.embed_prefix(batch)
    answer = batch["suffix"]
    x = torch.cat([prefix, model.embed_answer(answer[:, :-1])], dim=1)
    p, s = prefix.shape[1], answer.shape[1] - 1
    mask = torch.zeros(len(answer), p + s, p + s, dtype=torch.bool)
    mask[:, :, :p] = pmask[:, None]
    mask[:, p:, p:] = torch.ones(s, s, dtype=torch.bool).tril()
    for layer in model.layers:
        x, _ = layer(x, mask[:, None])
    return model.logits(x[:, p:])


@pytest.mark.parametrize("scene_labels", [(), ("pick up the red bowl", "pick up the blue plate")])
def test_cached_decoding_matches_the_full_blockwise_masked_forward_pass(scene_labels):
    model, cfg = make_model(scene_labels=scene_labels)  # with a grounding head: its scene token in the prefix
    model.eval()
    batch = collate([sample(cfg, [["user", "clean the table"]], SKILLS[0], UTTERANCES[0])])
    full = full_answer_logits(model, batch)
    answer = batch["suffix"]
    s = answer.shape[1] - 1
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


def test_utterances_are_decoded_inside_p_gens_replies(tmp_path):
    """Untrained, free decoding writes word salad; constrained, every utterance is one of p_gen's replies
    (or nothing), written as p_gen writes it."""
    from hirobot_high.data import token_ids
    from hirobot_high.pgen import CLARIFY, replies
    from hirobot_high.policy import tidy

    said = replies("table_bussing")
    model, _ = make_model(seed=5, utterances=said)
    save_checkpoint(model, tmp_path / "ck", "hi_vlm", meta={"skills": {"table_bussing": SKILLS}})
    constrained = HighLevelRunner(tmp_path / "ck", "table_bussing", affordances=False)
    free = HighLevelRunner(tmp_path / "ck", "table_bussing", affordances=False, constrain_utterances=False)
    rng = np.random.default_rng(0)
    free_said, constrained_said = [], []
    for words in ["clean the table", "don't touch the spoon", "I also want the fork", "that's not trash"]:
        image = rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)
        constrained_said.append(constrained.decide(image, [["user", words]]).utterance)
        free_said.append(free.decide(image, [["user", words]]).utterance)
    assert all(u in said or u == "" for u in constrained_said), constrained_said
    assert not all(u in said or u == "" for u in free_said), free_said
    # the free path's tidying gives back what was taught, word for word
    for domain in ("table_bussing", "sandwich", "grocery"):
        for reply in replies(domain):
            assert tidy(encoder().tokenizer.decode(token_ids(reply))) == reply
    assert CLARIFY in said


def test_the_reply_is_the_likeliest_sentence_not_the_likeliest_first_word(tmp_path):
    """Taught to answer the same moment "Ok, I'll stop here." (and go home) 2 times in 5 and three
    "Sorry, ..." (each with a pick) once each, the first word is more likely "Sorry", the sentence
    "Ok, I'll stop here.": greedy says a "Sorry" one, the beam the sentence. The answer is written
    utterance first, so the command decoded next shows that it was given the reply the beam chose."""
    from hirobot_high.pgen import replies

    model, _ = make_model(seed=7, utterances=replies("table_bussing"), utterance_first=True)
    answers = [("Ok, I'll stop here.", SKILLS[3])] * 2 + [
        (f"Sorry, there is no {thing} on the table.", skill)
        for thing, skill in (("fork", SKILLS[0]), ("spoon", SKILLS[1]), ("plate", SKILLS[2]))]
    turns = [["user", "clean the table"], ["user", "that's enough"]]
    data = collate([sample(model.cfg, turns, skill, reply, seed=0) for reply, skill in answers])  # one moment
    runner, image = overfit_runner(model, data, tmp_path / "ck")
    greedy = HighLevelRunner(tmp_path / "ck", "table_bussing", affordances=False, utterance_beams=1)
    best = runner.decide(image, turns)
    assert (best.utterance, best.command) == answers[0]
    first_word = greedy.decide(image, turns)
    assert (first_word.utterance, first_word.command) in answers[2:], first_word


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


def test_scene_targets_follow_the_skill_history_of_a_demo():
    from hirobot_high.data import scene_labels, scene_targets
    from hirobot_sim.episodes import Episode
    from hirobot_sim.expert import pick_label, place_label
    from hirobot_sim.scene import sample_layout
    from hirobot_sim.tasks import make_task

    layout = sample_layout("table_bussing", 3)
    a, b = layout.objects[0].id, layout.objects[1].id
    pick_a, pick_b = pick_label(layout, a), pick_label(layout, b)
    segments = [{"label": pick_a, "start": 0, "end": 100}, {"label": pick_a, "start": 100, "end": 200},  # retried grasp
                {"label": "go higher", "start": 200, "end": 240},
                {"label": place_label(layout, a, "trash_bin"), "start": 240, "end": 340},
                {"label": pick_b, "start": 340, "end": 440}]
    steps = np.arange(0, 500, 5)
    ep = Episode(name="e", domain="table_bussing", seed=3, task=make_task(layout, "bus_all"), success=True,
                 images={}, image_steps=steps, state=np.zeros((500, 7)), action=np.zeros((500, 7)),
                 labels=[""] * 500, segments=segments)
    labels = scene_labels(["table_bussing", "grocery"])
    mine = set(scene_labels(["table_bussing"]))
    k = len(labels)
    targets = scene_targets(ep, labels)
    assert set(targets) == set(range(len(steps)))

    def at(step):
        target, weight = targets[int(step // 5)]
        return {labels[i] for i in range(k) if target[i]}, {labels[i] for i in range(k) if weight[i] == 0 and labels[i] in mine}

    everything = {pick_label(layout, o.id) for o in layout.objects}
    assert at(50) == (everything, {pick_a})        # its own pick under way: unknown
    assert at(150) == (everything, {pick_a})       # the first grasp failed: still there
    assert at(220) == (everything - {pick_a}, set())   # in the gripper through the corrective motion
    assert at(400) == (everything - {pick_a}, {pick_b})   # put away
    assert at(460) == (everything - {pick_a, pick_b}, set())
    kitkat = labels.index("pick up the KitKat")  # another domain's: not this scene's business
    assert not targets[0][0][kitkat] and targets[0][1][kitkat] == 0


def test_scene_head_learns_which_object_the_image_shows():
    torch.manual_seed(0)
    vocab = build_vocab(SKILLS + UTTERANCES)
    cfg = HiVLMConfig(vocab=vocab, scene_labels=("pick up the red bowl", "pick up the blue plate"), **SMALL)
    model = HiVLM(cfg, encoder().word.weight[torch.tensor(vocab)].detach())
    rng = np.random.default_rng(0)

    def scene_batch(n):
        items = []
        for _ in range(n):
            present = rng.integers(0, 2, 2)
            item = sample(cfg, [["user", "clean the table"]], SKILLS[0], "")
            img = torch.full((3, 32, 32), 0.5)
            for j, color in enumerate(([1.0, 0.1, 0.1], [0.1, 0.1, 1.0])):
                if present[j]:  # a patch of that color somewhere
                    y, x = rng.integers(0, 24, 2)
                    img[:, y:y + 8, x:x + 8] = torch.tensor(color)[:, None, None]
            item["images"] = img
            item["scene"] = torch.tensor(present, dtype=torch.float32)
            item["scene_weight"] = torch.ones(2)
            items.append(item)
        return collate(items)

    test = scene_batch(64)
    model.eval()
    with torch.no_grad():
        before = ((model.scene_logits(model.see(test["images"])[1]) > 0).float() == test["scene"]).float().mean()
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, betas=(0.9, 0.95), weight_decay=0.0)
    for _ in range(150):
        loss, info = model(scene_batch(16))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert {"scene_loss", "next_token_loss"} <= set(info)
    model.eval()
    with torch.no_grad():
        after = ((model.scene_logits(model.see(test["images"])[1]) > 0).float() == test["scene"]).float().mean()
    assert after > 0.9 and after > before + 0.2, (before, after)


def test_commands_keep_to_what_the_grounding_head_sees(tmp_path):
    from hirobot_high.policy import affordable_skills, put_object

    labels = ("pick up the red bowl", "pick up the blue plate", "pick up one slice of bread")
    skills = [*labels, "put the bowl in the bussing box", "put the plate in the bussing box",
              "put the bread on top", "go back to home position"]
    assert put_object("put the roast beef on the bread") == "roast beef" and put_object(labels[0]) is None
    # the bowl is gone, the plate is there, nothing picked yet: pick the plate or go home
    scene = torch.tensor([0.1, 0.9, 0.2])
    assert affordable_skills(skills, labels, scene) == ["pick up the blue plate", "go back to home position"]
    # the command under way stays allowed whatever the head says (its own pick hides the object)
    assert "pick up the red bowl" in affordable_skills(skills, labels, scene, issued=["pick up the red bowl"])
    # after picking a slice of bread: its puts, not the plate's
    after_bread = affordable_skills(skills, labels, scene, issued=["pick up the blue plate", "put the plate in the bussing box",
                                                                   "pick up one slice of bread"])
    assert after_bread == ["pick up the blue plate", "pick up one slice of bread", "put the bread on top",
                           "go back to home position"]
    # with the put gate: the plate's put, even under way, only once the head no longer sees the plate
    tried = ["pick up the blue plate", "put the plate in the bussing box"]
    assert "put the plate in the bussing box" in affordable_skills(skills, labels, scene, issued=tried)
    missed = affordable_skills(skills, labels, scene, issued=tried, gate_puts=True)
    assert "put the plate in the bussing box" not in missed and "pick up the blue plate" in missed
    held = affordable_skills(skills, labels, torch.tensor([0.1, 0.2, 0.2]), issued=tried, gate_puts=True)
    assert "put the plate in the bussing box" in held and "pick up the blue plate" not in held
    # the gripper's object detection, where the robot has one, decides the gate in place of the head,
    # which lags the grasp: holding, the put even while the head still sees the plate, and no pick at
    # all (not the one under way either); empty, no put even once the head sees the plate gone
    full = affordable_skills(skills, labels, scene, issued=tried[:1], gate_puts=True, holding=True)
    assert full == ["put the plate in the bussing box", "go back to home position"]
    empty = affordable_skills(skills, labels, torch.tensor([0.1, 0.2, 0.2]), issued=tried, gate_puts=True, holding=False)
    assert "put the plate in the bussing box" not in empty and "go back to home position" in empty
    assert affordable_skills(skills, labels, scene, issued=tried, gate_puts=True, holding=None) == missed
    # without the gate (domains where it was not measured) the gripper changes nothing
    assert affordable_skills(skills, labels, scene, issued=tried, holding=True) == \
        affordable_skills(skills, labels, scene, issued=tried)

    # wired into decoding: a head that sees no red bowl never lets the model ask for it
    torch.manual_seed(1)
    vocab = build_vocab(SKILLS + UTTERANCES)
    cfg = HiVLMConfig(vocab=vocab, scene_labels=("pick up the red bowl", "pick up the blue plate"), **SMALL)
    model = HiVLM(cfg, encoder().word.weight[torch.tensor(vocab)].detach())
    with torch.no_grad():
        model.scene_head.proj[-1].weight.zero_()
        model.scene_head.proj[-1].bias.copy_(torch.tensor([-9.0, 9.0]))   # no bowl, a plate
        for word in ("pick", "up", "the", "red", "bowl"):  # and it wants the red bowl
            model.out_bias[model.vocab_ids.tolist().index(encoder().tokenizer.token_to_id(word))] = 50.0
    save_checkpoint(model, tmp_path / "ck", "hi_vlm", meta={"skills": {"table_bussing": SKILLS}})
    image = np.zeros((64, 64, 3), np.uint8)
    free = HighLevelRunner(tmp_path / "ck", "table_bussing", affordances=False)
    grounded = HighLevelRunner(tmp_path / "ck", "table_bussing")
    save_checkpoint(model, tmp_path / "gated", "hi_vlm", meta={"skills": {"table_bussing": SKILLS},
                                                                 "put_gate_domains": ["table_bussing"]})
    assert HighLevelRunner(tmp_path / "gated", "table_bussing").gate_puts and not grounded.gate_puts
    for words in ["clean the table", "get the bowl", "stop"]:
        assert free.decide(image, [["user", words]]).command == "pick up the red bowl"
        assert grounded.decide(image, [["user", words]]).command in ("pick up the blue plate", "go back to home position")


def test_image_dropout_hides_the_image_tokens_in_training_only_and_keeps_the_scene_token():
    labels = ("pick up the red bowl", "pick up the blue plate")
    model, cfg = make_model(scene_labels=labels, image_dropout=1.0)
    batch = collate([sample(cfg, [["user", "clean the table"]], SKILLS[0], UTTERANCES[0], seed=i) for i in range(3)])
    n = cfg.image_grid ** 2
    model.train()
    _, mask, _ = model.embed_prefix(batch)
    assert not mask[:, :n].any() and mask[:, n].all()   # the image tokens hidden, the scene token seen
    model.eval()
    _, mask, _ = model.embed_prefix(batch)
    assert mask[:, :n + 1].all()


def test_the_joint_state_token_tells_a_held_object_from_none_and_an_unknown_state_is_left_out(tmp_path):
    from hirobot_high.data import robot_state

    model, cfg = make_model(state_dim=8)
    turns = [["user", "clean the table"], ["command", SKILLS[0]]]
    held, empty = np.zeros(7, np.float32), np.zeros(7, np.float32)
    held[6], empty[6] = 0.7, 0.0  # the gripper closed on an object / open
    # same image and words: only the gripper tells a pick done (put it away) from one under way
    items = []
    for state, command in ((held, SKILLS[2]), (empty, SKILLS[0])):
        item = sample(cfg, turns, command, "", seed=0)
        item["state"], item["state_known"] = robot_state(state, cfg.state_dim), True
        items.append(item)
    data = collate(items)
    runner, image = overfit_runner(model, data, tmp_path / "ck")
    assert runner.decide(image, turns, state=held).command == SKILLS[2]
    assert runner.decide(image, turns, state=empty).command == SKILLS[0]
    # no state, or a NaN one: the token is masked, exactly as if the model had none to read
    assert robot_state(np.array([np.nan] * 7), 8) is None and robot_state(None, 8) is None
    assert runner.decide(image, turns, state=[np.nan] * 7).command in SKILLS
    model.eval()
    masked = {**data, "state_mask": torch.zeros(2, dtype=torch.bool)}
    unknown = {k: v for k, v in data.items() if k not in ("state", "state_mask")}
    (c1, _), (c2, _) = model.prefill(masked), model.prefill(unknown)
    n = cfg.image_grid ** 2
    assert all(torch.allclose(a[0][:, :, :n], b[0][:, :, :n], atol=1e-5) for a, b in zip(c1, c2))
    with pytest.raises(ValueError, match="does not fit the model's state_dim"):
        robot_state(np.zeros(16), 8)


def test_an_utterance_first_model_says_its_answer_and_then_commands(tmp_path):
    """HiVLMConfig.utterance_first: the answer is written utterance, then command; the runner decodes
    them in that order, the command still inside the skill trie, handed out as soon as it is decoded."""
    from hirobot_high.data import token_ids

    model, cfg = make_model(utterance_first=True)
    index = {t: i for i, t in enumerate(cfg.vocab)}
    tokens = answer_tokens(SKILLS[1], UTTERANCES[1], cfg, index).tolist()
    utt, cmd = [index[t] for t in token_ids(UTTERANCES[1])], [index[t] for t in token_ids(SKILLS[1])]
    assert tokens[1:1 + len(utt)] == utt and tokens[2 + len(utt):-1] == cmd
    conversations = [([["user", "clean the table"]], SKILLS[0], UTTERANCES[0]),
                      ([["user", "clean the table"], ["user", "don't touch the red bowl"]], SKILLS[1], UTTERANCES[1])]
    data = collate([sample(cfg, turns, command, said, 0) for turns, command, said in conversations])
    runner, image = overfit_runner(model, data, tmp_path / "ck")
    for turns, command, said in conversations:
        handed = []
        d = runner.decide(image, turns, on_command=handed.append)
        assert (d.command, d.utterance) == (command, said) and handed == [command]
        assert d.command_tokens == len(token_ids(command)) + 1 and d.utterance_tokens == len(token_ids(said)) + 1


def test_batched_text_features_equal_the_ones_computed_one_at_a_time():
    from hirobot_high.data import precompute_text_features, sentence_features, user_features
    from hirobot_high.pgen import Example

    cfg = HiVLMConfig(vocab=(0,), **SMALL)
    texts = ["wipe down every dish", "Sure, I'll clean up the table.", "keep the grey fork out of the box, please",
             "pick up the yellow plate"]
    alone = {t: (encoder().encode([t])[0][0][:cfg.user_tokens], encoder()([t])[0]) for t in texts}
    ex = Example("table_bussing", 0, [["user", t] for t in texts], SKILLS[0], "", "task_prompt", "none", "plain", {}, [])
    assert precompute_text_features([ex], cfg) == len(texts)
    assert precompute_text_features([ex], cfg) == 0  # cached: nothing encoded twice
    for t in texts:
        assert torch.allclose(user_features(t, cfg.user_tokens), alone[t][0], atol=1e-5)
        assert torch.allclose(sentence_features(t), alone[t][1], atol=1e-5)


def test_the_user_sentence_token_ends_each_user_turn_and_brings_paraphrases_close():
    from hirobot_high.data import sentence_features, user_features

    turns = [["user", "clean up the table"], ["robot", "Sure, I'll clean up the table."], ["user", "hang on"]]
    plain = encode_turns(turns, HiVLMConfig(vocab=(0,), **SMALL))
    cfg = HiVLMConfig(vocab=(0,), user_sentence_token=True, **SMALL)
    item = encode_turns(turns, cfg)
    assert len(item["ctx"]) == len(plain["ctx"]) + 2  # one more token per user turn, none for the robot
    last = len(user_features("hang on", cfg.user_tokens))
    assert torch.equal(item["ctx"][-1], sentence_features("hang on"))
    assert item["ctx_pos"][-1] == cfg.user_tokens and item["ctx_pos"][-3 - last] == cfg.user_tokens  # the first user turn's, before the robot's one token
    # the pooled token puts a held-out phrasing nearest its meaning, not nearest a shared word
    v = {t: sentence_features(t) for t in ("hang on", "hold on", "carry on", "that's all, no more")}
    assert v["hang on"] @ v["hold on"] > max(v["hang on"] @ v["carry on"], v["hang on"] @ v["that's all, no more"])
    model, model_cfg = make_model(user_sentence_token=True)
    batch = collate([sample(model_cfg, turns, SKILLS[3], "")])
    assert torch.isfinite(model(batch)[0]).all()


@pytest.mark.parametrize("utterance_first", [False, True])
def test_command_loss_weight_weighs_the_command_tokens_in_either_answer_order(utterance_first):
    """HiVLMConfig.command_loss_weight: the command's tokens and its [SEP] count k times in the mean
    next-token loss, wherever the command stands in the answer."""
    import torch.nn.functional as F
    from hirobot_high.data import token_ids

    batch = None
    losses = {}
    for k in (1.0, 4.0):
        model, cfg = make_model(utterance_first=utterance_first, command_loss_weight=k)
        model.eval()
        if batch is None:
            batch = collate([sample(cfg, [["user", "clean the table"]], SKILLS[0], UTTERANCES[0], 0),
                             sample(cfg, [["user", "not the red bowl"]], SKILLS[1], UTTERANCES[2], 1)])
        losses[k] = model(batch)[0].item()
    # by hand: per-token cross-entropy of the same (seeded, identical) model, command positions known
    model, cfg = make_model(utterance_first=utterance_first)
    model.eval()
    logits = full_answer_logits(model, batch)
    ce = F.cross_entropy(logits.transpose(1, 2), batch["suffix"][:, 1:], reduction="none").detach()
    total = weight = 0.0
    for row, (command, said) in enumerate([(SKILLS[0], UTTERANCES[0]), (SKILLS[1], UTTERANCES[2])]):
        n_cmd, n_utt = len(token_ids(command)) + 1, len(token_ids(said)) + 1
        w = [4.0] * n_cmd + [1.0] * n_utt if not utterance_first else [1.0] * n_utt + [4.0] * n_cmd
        total += float((ce[row, :len(w)] * torch.tensor(w)).sum())
        weight += sum(w)
    assert losses[4.0] == pytest.approx(total / weight, rel=1e-5)
    assert losses[4.0] != pytest.approx(losses[1.0], rel=1e-3)


def test_whole_label_scores_are_the_same_batched_as_one_at_a_time(tmp_path):
    """The teacher-forced command log-likelihoods the demo-order choice compares: labels of different
    lengths in one padded batch score as each does alone, and as the step-by-step decoder's own."""
    model, cfg = make_model(seed=3)
    save_checkpoint(model, tmp_path / "ck", "hi_vlm", meta={"skills": {"table_bussing": SKILLS}})
    runner = HighLevelRunner(tmp_path / "ck", "table_bussing", affordances=False)
    image = np.random.default_rng(0).integers(0, 255, (48, 48, 3), dtype=np.uint8)
    cache, mask, _ = runner.prefill(image, [["user", "clean the table"]])
    together = runner._label_log_likelihoods(SKILLS, cache, mask)
    for label in SKILLS:
        alone = runner._label_log_likelihoods([label], cache, mask)[label]
        assert abs(alone - together[label]) < 1e-4
    # by hand, for the longest label: the decoder's log-probabilities of its tokens and its [SEP]
    from hirobot_high.data import token_ids
    from hirobot_high.modeling_hi_vlm import SEP
    label = max(SKILLS, key=lambda s: len(token_ids(s)))
    ids = [runner.index[t] for t in token_ids(label)] + [runner.index[SEP]]
    token, total, c, m = torch.tensor([runner.index[CLS]]), 0.0, cache, mask
    with torch.no_grad():
        for pos, target in enumerate(ids):
            logits, c, m = model.step(token, pos, c, m)
            total += float(torch.log_softmax(logits[0], -1)[target])
            token = torch.tensor([target])
    assert abs(total - together[label]) < 1e-4
    assert max(together.values()) < 0.0


def test_a_new_pick_goes_to_the_object_the_demos_take_first():
    """The shipped VLM in rendered held-out layouts: with the demo-order choice, a new pick is the
    afforded one the grounding head sees lowest in the front image, which is the farthest object (the
    one every demo takes first) far more often than the VLM's own choice; a pick under way is kept."""
    import os
    os.environ.setdefault("MUJOCO_GL", "egl")
    from hirobot_sim.expert import pick_label
    from hirobot_sim.world import World

    plain = HighLevelRunner("checkpoints/high", "table_bussing", demo_order_margin=0.0)
    ordered = HighLevelRunner("checkpoints/high", "table_bussing", demo_order_margin=50.0)  # every afforded pick
    farthest = {"plain": 0, "ordered": 0}
    for seed in range(1000, 1012):
        world = World("table_bussing", seed)
        image, state = world.render("front"), world.state()
        first = pick_label(world.layout, max(world.layout.objects, key=lambda o: o.pos[0]).id)
        turns = [["user", "clean up the table"]]
        for name, runner in (("plain", plain), ("ordered", ordered)):
            farthest[name] += runner.decide(image, turns, state=state, holding=False).command == first
        # under way (the last command), the VLM's pick is not moved to another object
        mine = plain.decide(image, turns, state=state, holding=False).command
        under_way = turns + [["robot", "Sure, I'll clean up the table."], ["command", mine]]
        assert ordered.decide(image, under_way, state=state, holding=False).command == \
            plain.decide(image, under_way, state=state, holding=False).command
        world.close()
    assert farthest["ordered"] >= 7 and farthest["ordered"] >= farthest["plain"] + 3, farthest  # measured 8 and 3 of 12
    with pytest.raises(ValueError, match="no demo order"):
        HighLevelRunner("checkpoints/high", "sandwich", demo_order_margin=1.0)


def test_the_demo_order_weighs_every_pick_the_words_do_not_push_down():
    """The shipped VLM in rendered held-out layouts. Under the plain task's words nothing is pushed down,
    so the words margin weighs every afforded pick (the same choice as an unbounded demo-order margin);
    under "only the trash, not the dishes" the dishes it pushes down stay out, where an unbounded margin
    lets them in."""
    import os
    os.environ.setdefault("MUJOCO_GL", "egl")
    from hirobot_high.configuration_hi_vlm import PLAIN_TASK
    from hirobot_sim.expert import pick_label
    from hirobot_sim.world import World

    weighed = HighLevelRunner("checkpoints/high", "table_bussing", words_margin=0.5)
    unbounded = HighLevelRunner("checkpoints/high", "table_bussing", demo_order_margin=50.0, words_margin=0.0)
    dishes = {"weighed": 0, "unbounded": 0}
    for seed in range(1000, 1012):
        world = World("table_bussing", seed)
        image, state = world.render("front"), world.state()
        plain = [["user", PLAIN_TASK["table_bussing"]]]
        assert weighed.decide(image, plain, state=state, holding=False).command == \
            unbounded.decide(image, plain, state=state, holding=False).command
        trash = {pick_label(world.layout, o.id) for o in world.layout.objects if o.kind_info.category == "trash"}
        only_trash = [["user", "clean up only the trash, not the dishes"]]
        for name, runner in (("weighed", weighed), ("unbounded", unbounded)):
            dishes[name] += runner.decide(image, only_trash, state=state, holding=False).command not in trash
        world.close()
    assert dishes["weighed"] <= dishes["unbounded"] - 3, dishes  # measured 1 and 5 of 12 (1 with the margin off)
    with pytest.raises(ValueError, match="no plain task"):
        HighLevelRunner("checkpoints/high", "sandwich", words_margin=0.5)
    with pytest.raises(ValueError, match="demo_order_margin 0 turns off"):
        HighLevelRunner("checkpoints/high", "table_bussing", demo_order_margin=0.0, words_margin=0.5)
    assert HighLevelRunner("checkpoints/high", "table_bussing", demo_order_margin=0.0).words_margin == 0.0


def test_a_put_under_way_when_the_user_speaks_goes_after_their_words():
    """The node's history holds a command from the moment it is sent, so a put still under way when the
    user speaks sits before their words, where p_gen only ever has commands already done: the shipped
    VLM then went home with the object in its hand after "don't touch the ..." or "that's all". Moved
    after the words (as p_gen has a command under way), it finishes the put; "wait" still goes home."""
    import os
    os.environ.setdefault("MUJOCO_GL", "egl")
    from hirobot_high.policy import put_under_way_last
    from hirobot_sim.expert import plan
    from hirobot_sim.tasks import make_task
    from hirobot_sim.world import World

    turns = [["user", "clean up the table"], ["command", "pick up the red cup"], ["command", "put the cup in the trash bin"],
             ["user", "that's all"], ["robot", "Ok, I'll stop here."]]
    assert put_under_way_last(turns, True) == turns[:2] + turns[3:] + [turns[2]]
    assert put_under_way_last(turns, False) == put_under_way_last(turns, None) == turns  # done, or not known
    assert put_under_way_last(turns[:3], True) == turns[:3]  # nothing said since: it is last already
    picked = turns[:2] + [["user", "that's all"]]
    assert put_under_way_last(picked, True) == picked  # the latest command is a pick: held, so it is done

    moved = HighLevelRunner("checkpoints/high", "table_bussing")
    as_sent = HighLevelRunner("checkpoints/high", "table_bussing", put_last=False)
    puts = {"moved": collections.Counter(), "as_sent": collections.Counter()}
    answered = 0
    for seed in range(1000, 1008):
        world = World("table_bussing", seed)
        (pick, _, obj), (put, *_) = plan(world.layout, make_task(world.layout, "bus_all"))[:2]
        world.hold(0, obj)  # the put under way: the object in the gripper
        other = next(o for o in world.layout.objects if o.id != obj)
        image, state = world.render("front"), world.state()
        for said, reply in ((f"don't touch the {other.color} {other.kind}", f"Ok, I'll leave the {other.color} {other.kind}."),
                            ("that's all, thanks", "Ok, I'll stop here."), ("wait a moment", "Ok, I'll wait.")):
            history = [["user", "clean up the table"], ["robot", "Sure, I'll clean up the table."], ["command", pick],
                       ["command", put], ["user", said], ["robot", reply]]
            for name, runner in (("moved", moved), ("as_sent", as_sent)):
                puts[name][said.split()[0]] += runner.decide(image, history, state=state, holding=True).command == put
            # at the words themselves: the put goes on, and they are answered as they came (with the put
            # last, p_gen's order says no reply is due)
            if said.startswith("don't"):
                history = history[:-1]
                answer = moved.decide(image, history, state=state, holding=True)
                answered += answer.command == put and answer.utterance == reply
        world.close()
    # measured: don't / that's / wait 8 / 8 / 0 of 8 moved, 0 / 0 / 0 as sent (the oracle: put, put, home)
    assert puts["moved"]["don't"] >= 7 and puts["moved"]["that's"] >= 7 and puts["moved"]["wait"] <= 1, puts
    assert puts["as_sent"]["don't"] <= 2 and puts["as_sent"]["that's"] <= 2, puts
    assert answered >= 7, answered  # measured 8


def test_the_robots_word_rules_out_picks():
    """word_rules_out: "Ok, I'll leave the X." rules out X's pick until "Ok, I'll get the X too."; the
    domain's stop reply every new pick but what a finish keeps (intent: the top slice, the basket) until
    the put that ends it has been commanded, and what it says it will get after; only the robot's own words count."""
    from hirobot_high.policy import word_rules_out

    picks = ["pick up the red plastic cup", "pick up the blue plastic cup", "pick up the roast beef", "go back to home position"]
    left = [["user", "don't touch the red plastic cup"], ["robot", "Ok, I'll leave the red plastic cup."]]
    assert word_rules_out(left, picks, "table_bussing") == {"pick up the red plastic cup"}
    got = left + [["user", "take it after all"], ["robot", "Ok, I'll get the red plastic cup too."]]
    assert word_rules_out(got, picks, "table_bussing") == set()
    assert word_rules_out([["robot", "Ok, I'll leave the plastic cup."]], picks, "table_bussing") == set(picks[:2])
    assert word_rules_out([["robot", "Ok, I'll leave the brown roast beef."]], picks, "sandwich") == {"pick up the roast beef"}
    assert word_rules_out([["user", "Ok, I'll leave the red plastic cup."]], picks, "table_bussing") == set()

    stop = [["user", "that's all"], ["robot", "Ok, I'll stop here."], ["command", "go back to home position"]]
    assert word_rules_out(stop, picks, "table_bussing") == set(picks[:3])
    also = stop + [["user", "oh, the roast beef too"], ["robot", "Ok, I'll get the roast beef too."]]
    assert word_rules_out(also, picks, "table_bussing") == set(picks[:2])
    assert word_rules_out(stop, picks, "sandwich") == set()  # another domain's stop reply
    sandwich = ["pick up one slice of bread", "pick up the ham", "put the ham on the bread", "put the bread on top"]
    finish = [["user", "ok we're done"], ["robot", "Ok, I'll finish the sandwich now."]]
    assert word_rules_out(finish, sandwich, "sandwich") == {"pick up the ham"}
    bottom = finish + [["command", "pick up one slice of bread"], ["command", "put the bread on the cutting board"]]
    assert word_rules_out(bottom, sandwich, "sandwich") == {"pick up the ham"}  # the top slice is still to come
    closed = bottom + [["command", "pick up one slice of bread"], ["command", "put the bread on top"]]
    assert word_rules_out(closed, sandwich, "sandwich") == {"pick up the ham", "pick up one slice of bread"}
    top_first = [["command", "put the bread on top"]] + finish  # closed before the stop: the finish keeps no pick
    assert word_rules_out(top_first, sandwich, "sandwich") == {"pick up the ham", "pick up one slice of bread"}
    assert word_rules_out([["command", "put the bread on top"]], sandwich, "sandwich") == set()  # no stop, no rule
    grocery = ["pick up the basket", "pick up the KitKat", "go to the table"]
    checkout = [["robot", "Ok, let's go to the checkout."]]
    assert word_rules_out(checkout, grocery, "grocery") == {"pick up the KitKat"}
    assert word_rules_out(checkout + [["command", "put the basket on the table"]], grocery, "grocery") == set(grocery[:2])


def test_the_gripper_gates_picks_and_puts_in_every_domain():
    """gripper_allows: holding something, no pick; holding nothing, no put; not known, everything. The
    sandwich VLM (no grounding head gate there) with the grip read never asks for a put with an empty
    hand nor a pick with a full one."""
    import os
    os.environ.setdefault("MUJOCO_GL", "egl")
    from hirobot_high.policy import gripper_allows
    from hirobot_sim.world import World

    labels = ["pick up the ham", "put the ham on the bread", "go back to home position"]
    assert gripper_allows(labels, True) == labels[1:]
    assert gripper_allows(labels, False) == [labels[0], labels[2]]
    assert gripper_allows(labels, None) == labels

    runner = HighLevelRunner("checkpoints/high", "sandwich")
    assert not runner.affordances  # the gate is the gripper's alone here
    world = World("sandwich", 1000)
    image, state = world.render("base"), world.state()
    turns = [["user", "make me a ham sandwich"], ["robot", "Sure, I'll make you a ham and cheese sandwich."],
             ["command", "pick up one slice of bread"]]
    plain = HighLevelRunner("checkpoints/high", "sandwich", grip_gate=False)
    broken = 0
    for holding in (True, False):
        for history in (turns, turns + [["command", "put the bread on the cutting board"], ["command", "pick up the ham"]]):
            command = runner.decide(image, history, state=state, holding=holding).command
            assert not command.startswith("pick up " if holding else "put "), (holding, history[-1], command)
            broken += plain.decide(image, history, state=state, holding=holding).command.startswith("pick up " if holding else "put ")
    assert broken >= 1, broken  # measured 2 of 4: holding the grasped slice or ham, it kept the pick
    world.close()


def test_the_robot_does_not_pick_what_it_said_it_would_leave():
    """The shipped VLM, told "don't touch" the object the demos take next, says it will leave it and
    still picks it in some rendered held-out layouts: its word said before (in the history) and said
    with the command (the reply decoded after it) both bind the command with keep_word, never without."""
    import os
    os.environ.setdefault("MUJOCO_GL", "egl")
    from hirobot_sim.expert import pick_label, plan
    from hirobot_sim.tasks import make_task
    from hirobot_sim.world import World

    keeps = HighLevelRunner("checkpoints/high", "table_bussing", keep_word=True)
    plain = HighLevelRunner("checkpoints/high", "table_bussing", keep_word=False)
    broken = {"keeps": 0, "plain": 0, "keeps now": 0, "plain now": 0}
    for seed in range(1000, 1012):
        world = World("table_bussing", seed)
        steps = plan(world.layout, make_task(world.layout, "bus_all"))
        (pick, _, obj), (put, _, _, dest), nxt = steps[0][:3], steps[1][:4], steps[2][2]
        bin_ = world.layout.container(dest)
        world.set_object_position(obj, (bin_.pos[0], bin_.pos[1], 0.03))  # the first put done
        world.settle(0.5)
        thing = f"{world.layout.object(nxt).color} {world.layout.object(nxt).kind}"
        words = [["user", "clean up the table"], ["robot", "Sure, I'll clean up the table."], ["command", pick],
                 ["command", put], ["user", f"don't touch the {thing}"]]
        image, state = world.render("front"), world.state()
        for name, runner in (("keeps", keeps), ("plain", plain)):
            history = runner.decide(image, words + [["robot", f"Ok, I'll leave the {thing}."]], state=state, holding=False)
            broken[name] += history.command == pick_label(world.layout, nxt)
            now = runner.decide(image, words, state=state, holding=False)
            broken[name + " now"] += now.command == pick_label(world.layout, nxt) and now.utterance == f"Ok, I'll leave the {thing}."
        world.close()
    # measured 0 / 6 of 12 with the reply in the history, 0 / 8 with the reply said with the command
    assert broken["keeps"] == 0 and broken["keeps now"] == 0 and broken["plain"] >= 3 and broken["plain now"] >= 4, broken


def test_a_first_home_needs_a_margin_over_the_likeliest_pick():
    """home_margin: a first "go back to home position" while picks are afforded is sent only where the
    VLM scores it (whole label) that many nats above the likeliest of them, else that pick; a home
    already under way is kept. The shipped checkpoint sets 1 nat in table bussing (its meta)."""
    import os
    os.environ.setdefault("MUJOCO_GL", "egl")
    from hirobot_high.intent import HOME
    from hirobot_high.policy import affordable_skills
    from hirobot_sim.world import World

    world = World("table_bussing", 1000)
    image, state = world.render("front"), world.state()
    stop = [["user", "clean up the table"], ["robot", "Sure, I'll clean up the table."], ["user", "that's all, thanks"]]
    off = HighLevelRunner("checkpoints/high", "table_bussing", home_margin=0.0, demo_order_margin=0.0)
    huge = HighLevelRunner("checkpoints/high", "table_bussing", home_margin=100.0, demo_order_margin=0.0, keep_word=False)
    assert HighLevelRunner("checkpoints/high", "table_bussing").home_margin == 1.0
    assert off.decide(image, stop, state=state, holding=False).command == HOME  # the user asked: sure of it
    cache, mask, scene = huge.prefill(image, stop, state)
    afforded = [label for label in affordable_skills(huge.skills, huge.cfg.scene_labels, scene[0], [],
                                                     huge.affordance_threshold, huge.gate_puts, False)
                if label.startswith("pick up ")]
    scores = huge._label_log_likelihoods([HOME] + afforded, cache, mask)
    assert afforded and scores[HOME] - max(scores[p] for p in afforded) < 100.0
    margin = huge.decide(image, stop, state=state, holding=False)
    assert margin.command == max(afforded, key=scores.get) and margin.utterance == "Ok, I'll stop here."
    under_way = stop + [["robot", "Ok, I'll stop here."], ["command", HOME]]
    assert huge.decide(image, under_way, state=state, holding=False).command == HOME
    # its word said with the command outranks the margin: "Ok, I'll stop here." rules the picks out
    kept = HighLevelRunner("checkpoints/high", "table_bussing", home_margin=100.0, demo_order_margin=0.0)
    assert kept.decide(image, stop, state=state, holding=False).command == HOME
    world.close()


def test_a_drive_under_way_allows_no_pick_or_put_before_its_stop():
    """drive_allows: the latest command a drive, the base short of its stop: no pick or put; at the
    stop (any yaw turn count), after a pick, or with no usable state: everything. The shipped grocery
    VLM, posed as in a closed-loop episode (seed 1002, 1 s into "go to the shelf", 0.27 m short, the
    low level's grippers a fifth and a third shut), asks for the juice without the gate, and keeps
    driving with it."""
    import os
    os.environ.setdefault("MUJOCO_GL", "egl")
    from hirobot_high.policy import drive_allows
    from hirobot_sim.expert import SHELF_STOP, TABLE_STOP
    from hirobot_sim.world import World

    labels = ["go to the shelf", "go to the table", "pick up the juice", "pick up the basket",
              "put the juice in the basket", "put the basket on the table", "go back to home position"]
    drives = ["go to the shelf", "go to the table", "go back to home position"]
    arms = np.zeros(14)
    def at(*pose):
        return np.concatenate([arms, pose])
    assert drive_allows(labels, ["go to the shelf"], at(0.47, -0.02, 0.04)) == drives
    assert drive_allows(labels, ["go to the shelf"], at(*SHELF_STOP)) == labels
    assert drive_allows(labels, ["go to the table"], at(*SHELF_STOP)) == drives  # the other drive's stop
    assert drive_allows(labels, ["go to the table"], at(TABLE_STOP[0], TABLE_STOP[1], TABLE_STOP[2] - 2 * np.pi)) == labels
    assert drive_allows(labels, ["go to the shelf", "pick up the juice"], at(0.47, 0.0, 0.0)) == labels
    assert drive_allows(labels, ["go to the shelf"], None) == labels
    assert drive_allows(labels, ["go to the shelf"], at(np.nan, 0.0, 0.0)) == labels
    assert drive_allows(labels, [], at(0.0, 0.0, 0.0)) == labels

    world = World("grocery", 1002)
    world.set_base_pose(0.466, -0.017, 0.041)
    for arm, (q, grip) in enumerate([((0.016, -1.619, 1.649, 1.202, 0.0, -0.006), 0.205),
                                     ((-0.017, -1.604, 1.664, 1.206, 0.0, -0.062), 0.357)]):
        world.set_arm_configuration(arm, np.array(q))
        world.close_gripper(arm, grip)
    image, state = world.render("base"), world.state()
    world.close()
    turns = [["user", "get all the drinks"], ["robot", "Sure, I'll get all the drinks."], ["command", "go to the shelf"]]
    plain = HighLevelRunner("checkpoints/high", "grocery", drive_gate=False)
    assert plain.decide(image, turns, state=state, holding=False).command.startswith("pick up ")
    assert HighLevelRunner("checkpoints/high", "grocery").decide(image, turns, state=state, holding=False).command in drives


def test_the_basket_is_afforded_only_near_the_checkout_table():
    """place_allows: the basket's skills within 0.3 m of the table's stop (any yaw: the base creeps during
    arm skills), every other skill anywhere; no usable state, everything."""
    from hirobot_high.policy import place_allows
    from hirobot_sim.expert import SHELF_STOP, TABLE_STOP

    labels = ["go to the table", "pick up the juice", "put the juice in the basket", "pick up the basket",
              "put the basket on the table", "go back to home position"]
    basket = ["pick up the basket", "put the basket on the table"]
    def at(*pose):
        return np.concatenate([np.zeros(14), pose])
    assert place_allows(labels, at(*SHELF_STOP)) == [label for label in labels if label not in basket]
    assert place_allows(labels, at(0.0, 0.0, 0.0)) == [label for label in labels if label not in basket]
    assert place_allows(labels, at(*TABLE_STOP)) == labels
    assert place_allows(labels, at(TABLE_STOP[0] + 0.2, 0.1, 2.0)) == labels  # crept off the stop, still there
    assert place_allows(labels, None) == labels
    assert place_allows(labels, at(np.nan, 0.0, 0.0)) == labels
