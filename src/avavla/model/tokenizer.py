"""Built-in instruction tokenizer: lower-cased words hashed into a fixed vocabulary.

No vocabulary file and no download: the same string gives the same ids on every machine
(crc32, not Python's salted `hash`). Collisions are harmless at Meta-World's ~100-word vocabulary
with 4096 buckets; a pretrained text encoder ("hf-text") replaces this for real language.
"""

from __future__ import annotations

import re
import zlib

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
