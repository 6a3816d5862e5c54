"""Tokenizers: instructions (hashed words, no vocabulary) and reasoning text (a stored vocabulary).

`HashTokenizer`, for the instruction encoder: no vocabulary file and no download, the same string
gives the same ids on every machine (crc32, not Python's salted `hash`). Collisions are harmless
at Meta-World's ~100-word vocabulary with 4096 buckets; a pretrained text encoder ("hf-text")
replaces this for real language.

`WordTokenizer`, for the CoT baseline's decoder (model/cot.py), which must write text back out:
a word-level vocabulary built from the dataset's reasoning labels and stored in the checkpoint's
config (`CoTConfig.vocab`). Numbers stay one word ("-0.12"), so a coordinate costs one token.
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Iterable

import torch

PAD_ID = 0
CLS_ID = 1
_N_SPECIAL = 2
_WORD = re.compile(r"[a-z0-9]+|[^\sa-z0-9]")


class HashTokenizer:
    def __init__(self, vocab_size: int, max_tokens: int):
        if vocab_size <= _N_SPECIAL:
            raise ValueError(f"vocab_size={vocab_size} must exceed the {_N_SPECIAL} special ids")
        self.vocab_size = vocab_size
        self.max_tokens = max_tokens

    def ids(self, text: str) -> list[int]:
        words = _WORD.findall(text.lower())
        ids = [CLS_ID] + [_N_SPECIAL + zlib.crc32(w.encode()) % (self.vocab_size - _N_SPECIAL) for w in words]
        return ids[: self.max_tokens]

    def __call__(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """ids (B, T) long and valid mask (B, T) bool, padded to max_tokens."""
        ids = torch.full((len(texts), self.max_tokens), PAD_ID, dtype=torch.long)
        for i, text in enumerate(texts):
            row = self.ids(text)
            ids[i, : len(row)] = torch.tensor(row)
        return ids, ids != PAD_ID


REASONING_SPECIALS = ("<pad>", "<bos>", "<eos>", "<unk>")
R_PAD, R_BOS, R_EOS, R_UNK = range(len(REASONING_SPECIALS))
IGNORE = -100  # cross-entropy target of positions without one (F.cross_entropy's ignore_index)
_REASONING_WORD = re.compile(r"-?\d+(?:\.\d+)?|[a-z]+(?:-[a-z]+)*|[^\sa-z0-9]")
_GLUED = re.compile(r" ([;,.:!?)])")  # punctuation written against the word before it


class WordTokenizer:
    """Reasoning text <-> ids over a fixed vocabulary; words it does not know become <unk>."""

    def __init__(self, vocab: Iterable[str]):
        self.words = REASONING_SPECIALS + tuple(vocab)
        self.index = {w: i for i, w in enumerate(self.words)}

    def __len__(self) -> int:
        return len(self.words)

    @staticmethod
    def split(text: str) -> list[str]:
        return _REASONING_WORD.findall(text.lower())

    @classmethod
    def vocabulary(cls, texts: Iterable[str]) -> tuple[str, ...]:
        """The sorted distinct words of `texts` (deterministic: every DDP rank builds the same ids)."""
        return tuple(sorted({w for t in texts for w in cls.split(t)}))

    def encode(self, text: str) -> list[int]:
        return [self.index.get(w, R_UNK) for w in self.split(text)]

    def decode(self, ids: Iterable[int]) -> str:
        return _GLUED.sub(r"\1", " ".join(self.words[i] for i in ids if i >= len(REASONING_SPECIALS) or i == R_UNK))

    def teacher_forcing(self, texts: list[str], max_tokens: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """inputs [BOS w_1..w_n EOS] and targets [w_1..w_n EOS -] (B, T) long, padded to the longest, with
        n <= max_tokens; and the position of each row's EOS input (B,), whose state the action is read from."""
        rows = [self.encode(t)[:max_tokens] for t in texts]
        T = max(len(r) for r in rows) + 2
        inputs = torch.full((len(rows), T), R_PAD, dtype=torch.long)
        targets = torch.full((len(rows), T), IGNORE, dtype=torch.long)
        for i, r in enumerate(rows):
            inputs[i, : len(r) + 2] = torch.tensor([R_BOS, *r, R_EOS])
            targets[i, : len(r) + 1] = torch.tensor([*r, R_EOS])
        return inputs, targets, torch.tensor([len(r) + 1 for r in rows])
