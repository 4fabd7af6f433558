#!/usr/bin/env python
"""Synthetic Gemma/PaliGemma-style tokenizer + expected pi0 prompt tokenisation.

The real PaliGemma tokenizer cannot be downloaded here, so we train a small BPE tokenizer with the
same *structure* as google/paligemma-3b-pt-224's tokenizer.json:
  normalizer    Replace(" " -> "▁")            (no lower-casing, no NFKC, no dummy prefix)
  pre_tokenizer null                           (Gemma has none: BPE runs over the whole string)
  model         BPE, byte_fallback=True, fuse_unk=True, unk "<unk>"; byte tokens <0x00>..<0xFF>
  post_processor TemplateProcessing "<bos> $A"
  decoder       Replace("▁" -> " "), ByteFallback, Fuse
  special ids   <pad>=0, <eos>=1, <bos>=2, <unk>=3; bytes 4..259; learned tokens 260..

expected.json records, per prompt,
  * "lerobot": what LeRobot 0.6.1's pi0 preprocessor steps produce (Pi0NewLineProcessor +
    TokenizerProcessorStep(max_length, padding="max_length", padding_side="right", truncation=True)),
    run through LeRobot's own step classes with this tokenizer loaded as PreTrainedTokenizerFast;
  * "openpi": openpi's rule (strip, "_"->" ", "\\n"->" ", BOS + encode(cleaned) + encode("\\n"),
    right-pad with 0 / mask False to max_len, truncate to max_len).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers  # noqa: E402

SPECIALS = ["<pad>", "<eos>", "<bos>", "<unk>"]
BYTES = [f"<0x{i:02X}>" for i in range(256)]

CORPUS = [
    "pick up the red block and place it on the blue plate",
    "put the bowl on the plate",
    "open the top drawer of the cabinet",
    "close the microwave door",
    "put both the alphabet soup and the tomato sauce in the basket",
    "turn on the stove and put the moka pot on it",
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "put the cream cheese in the bowl",
    "stack the blocks on top of each other",
    "push the plate to the front of the stove",
    "put the wine bottle on top of the cabinet",
    "pick up the ketchup and place it in the basket",
    "open the middle drawer of the cabinet",
    "put the yellow and white mug in the microwave and close it",
    "pick_up_the_cup put_the_cup in_the_sink",
    "Pick Up The Salad Dressing, then the BBQ sauce.",
    "move 3 cubes 10 cm to the left (carefully)!",
    "fold the towel\nthen hang it\n",
    "\n",
    "a b c d e f g h i j k l m n o p q r s t u v w x y z 0 1 2 3 4 5 6 7 8 9 - _ . , : ; ! ? ' \" ( )",
]

PROMPTS = [
    "pick up the red block and place it on the blue plate",
    "  put the bowl on the plate  ",
    "open_the_top_drawer",
    "pick up the cup\nand place it in the sink",
    "stack the blocks\n",
    "Pick  up   the ketchup,  then the BBQ sauce!",
    "put the crème brûlée on the plate",
    "pick up the black bowl between the plate and the ramekin and place it on the plate, then "
    "put both the alphabet soup and the tomato sauce in the basket and close the microwave door",
    "",
]


def train_tokenizer(vocab_size: int) -> Tokenizer:
    """Train BPE, then renumber ids: specials 0..3, byte tokens 4..259, learned tokens after."""
    learned_size = vocab_size - len(BYTES)
    tok = Tokenizer(models.BPE(unk_token="<unk>", byte_fallback=True, fuse_unk=True))
    tok.normalizer = normalizers.Replace(" ", "\u2581")
    # training only: split in front of "▁" so merges stay within words (Gemma-like vocabulary)
    tok.pre_tokenizer = pre_tokenizers.Split("\u2581", behavior="merged_with_next")
    trainer = trainers.BpeTrainer(
        vocab_size=learned_size,
        special_tokens=SPECIALS,
        initial_alphabet=["\u2581", "\n"],
        show_progress=False,
    )
    tok.train_from_iterator(CORPUS * 4, trainer=trainer)
    spec = json.loads(tok.to_str())
    old_vocab = spec["model"]["vocab"]
    ordered = sorted(old_vocab.items(), key=lambda kv: kv[1])
    new_vocab = {}
    for s in SPECIALS + BYTES:
        new_vocab[s] = len(new_vocab)
    for s, _ in ordered:
        if s not in new_vocab:
            new_vocab[s] = len(new_vocab)
    spec["model"]["vocab"] = new_vocab
    spec["model"]["byte_fallback"] = True
    spec["model"]["fuse_unk"] = True
    spec["model"]["unk_token"] = "<unk>"
    for at in spec["added_tokens"]:
        at["id"] = new_vocab[at["content"]]
    spec["pre_tokenizer"] = None
    spec["truncation"] = None
    spec["padding"] = None
    out = Tokenizer.from_str(json.dumps(spec))
    out.post_processor = processors.TemplateProcessing(
        single="<bos> $A",
        pair="<bos> $A <bos>:1 $B:1",
        special_tokens=[("<bos>", new_vocab["<bos>"])],
    )
    out.decoder = decoders.Sequence(
        [decoders.Replace("\u2581", " "), decoders.ByteFallback(), decoders.Fuse()]
    )
    assert out.token_to_id("<pad>") == 0 and out.token_to_id("<eos>") == 1 and out.token_to_id("<bos>") == 2
    return out


def lerobot_tokenize(hf_tok, prompts: list[str], max_length: int):
    """Run LeRobot's own pi0 steps: Pi0NewLineProcessor -> TokenizerProcessorStep."""
    import torch

    from lerobot.policies.pi0.processor_pi0 import Pi0NewLineProcessor
    from lerobot.processor import TokenizerProcessorStep, TransitionKey, create_transition
    from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

    newline = Pi0NewLineProcessor()
    tok_step = TokenizerProcessorStep(
        tokenizer=hf_tok, max_length=max_length, padding_side="right", padding="max_length"
    )
    results = []
    for p in prompts:
        tr = create_transition(
            observation={"observation.state": torch.zeros(1, 1)}, complementary_data={"task": p}
        )
        tr = newline(tr)
        task_after = tr[TransitionKey.COMPLEMENTARY_DATA]["task"]
        tr = tok_step(tr)
        obs = tr[TransitionKey.OBSERVATION]
        ids = obs[OBS_LANGUAGE_TOKENS][0].tolist()
        mask = [int(x) for x in obs[OBS_LANGUAGE_ATTENTION_MASK][0].tolist()]
        results.append({"text_tokenized": task_after, "ids": ids, "mask": mask})
    return results


def openpi_tokenize(tok: Tokenizer, prompt: str, max_len: int):
    cleaned = prompt.strip().replace("_", " ").replace("\n", " ")
    bos = tok.token_to_id("<bos>")
    body = tok.encode(cleaned, add_special_tokens=False).ids
    nl = tok.encode("\n", add_special_tokens=False).ids
    tokens = [bos] + body + nl
    n = len(tokens)
    if n < max_len:
        mask = [1] * n + [0] * (max_len - n)
        tokens = tokens + [0] * (max_len - n)
    else:
        tokens = tokens[:max_len]
        mask = [1] * max_len
    return {"cleaned": cleaned, "ids": tokens, "mask": mask, "untruncated_len": n}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--vocab", type=int, default=512)
    ap.add_argument("--max-length", type=int, default=48)
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)

    tok = train_tokenizer(a.vocab)
    path = a.out / "tokenizer.json"
    tok.save(str(path))
    tok = Tokenizer.from_file(str(path))  # everything below uses the file as written

    from transformers import PreTrainedTokenizerFast

    hf_tok = PreTrainedTokenizerFast(
        tokenizer_file=str(path), bos_token="<bos>", eos_token="<eos>", pad_token="<pad>", unk_token="<unk>"
    )
    lr = lerobot_tokenize(hf_tok, PROMPTS, a.max_length)
    cases = []
    for p, r in zip(PROMPTS, lr, strict=True):
        o = openpi_tokenize(tok, p, a.max_length)
        full = tok.encode(r["text_tokenized"]).ids  # with <bos>, untruncated
        cases.append(
            {
                "prompt": p,
                "lerobot": {
                    "text": r["text_tokenized"],
                    "ids": r["ids"],
                    "mask": r["mask"],
                    "untruncated_len": len(full),
                    "tokens": [tok.id_to_token(i) for i in r["ids"][: sum(r["mask"])]],
                },
                "openpi": {
                    "cleaned": o["cleaned"],
                    "ids": o["ids"],
                    "mask": o["mask"],
                    "untruncated_len": o["untruncated_len"],
                    "tokens": [tok.id_to_token(i) for i in o["ids"][: sum(o["mask"])]],
                },
                "same": r["ids"] == o["ids"] and r["mask"] == o["mask"],
            }
        )
    doc = {
        "max_length": a.max_length,
        "tokenizer": "tokenizer.json",
        "pad_id": 0,
        "eos_id": 1,
        "bos_id": 2,
        "newline_ids": tok.encode("\n", add_special_tokens=False).ids,
        "lerobot_rule": "task if task.endswith('\\n') else task + '\\n'; tokenizer(text, max_length, "
        "truncation=True, padding='max_length', padding_side='right') with the post-processor adding "
        "<bos>; truncation keeps the first max_length ids (incl. <bos>); pad id 0, mask 0",
        "openpi_rule": "cleaned = strip().replace('_',' ').replace('\\n',' '); [bos] + encode(cleaned) + "
        "encode('\\n'); right-pad with 0 / mask 0 to max_length; truncate to max_length",
        "cases": cases,
    }
    (a.out / "expected.json").write_text(json.dumps(doc, indent=1, ensure_ascii=False) + "\n")
    for c in cases:
        print(repr(c["prompt"])[:60], "same" if c["same"] else "DIFF",
              sum(c["lerobot"]["mask"]), sum(c["openpi"]["mask"]))


if __name__ == "__main__":
    main()
