"""Hint text: the word tokenizer of the learned-embedding text backbone and the hint sentence table.

A hint sentence is fully determined by (direction, colour word, label) (docs/reference.md, A.4), so every
sentence any augmentation can produce is one of ``len(DIRECTIONS) * len(COLOR_WORDS) *
len(CLASSES)`` = 5 * 7 * 22 = 770 sentences. Batches carry ``sentence_id``s into
``all_hint_sentences()``; a frozen-T5 feature cache is computed once for that table, and the word
ids of a batch are a lookup into ``HintTokens`` (the table encoded once with a ``WordTokenizer``).
"""

from __future__ import annotations

import dataclasses
import json
import re
from typing import Iterable

import numpy as np

from mambaplace_jax.data import scene as sm

PAD_ID = 0
UNK_ID = 1
PAD_TOKEN = "<pad>"
UNK_TOKEN = "<unk>"

# A word is letters/digits, optionally joined by hyphens ("dark-green", "on-top"); any other
# non-space character (".", ",") is a token of its own.
_TOKEN_RE = re.compile(r"[a-z0-9]+(?:-[a-z0-9]+)*|[^\sa-z0-9]")


def split_words(sentence: str) -> list[str]:
    """Lowercased word and punctuation tokens: ``"The pose is on-top."`` -> the pose is on-top ."""
    return _TOKEN_RE.findall(sentence.lower())


@dataclasses.dataclass(frozen=True)
class WordTokenizer:
    """Word-level vocabulary; ``vocab[0]`` is ``<pad>`` (id 0), ``vocab[1]`` is ``<unk>`` (id 1)."""

    vocab: tuple[str, ...]

    def __post_init__(self):
        if self.vocab[:2] != (PAD_TOKEN, UNK_TOKEN) or len(set(self.vocab)) != len(self.vocab):
            raise ValueError("vocab must start with <pad>, <unk> and have no duplicates")
        object.__setattr__(self, "_index", {w: i for i, w in enumerate(self.vocab)})

    @classmethod
    def build(cls, sentences: Iterable[str]) -> "WordTokenizer":
        """Vocabulary of the given (training) sentences; words sorted, so the order is deterministic."""
        words = {w for s in sentences for w in split_words(s)}
        words -= {PAD_TOKEN, UNK_TOKEN}
        return cls((PAD_TOKEN, UNK_TOKEN) + tuple(sorted(words)))

    @property
    def vocab_size(self) -> int:
        return len(self.vocab)

    def __len__(self) -> int:
        return len(self.vocab)

    def ids(self, sentence: str) -> list[int]:
        """Token ids of a sentence, untruncated; unknown words map to UNK_ID."""
        return [self._index.get(w, UNK_ID) for w in split_words(sentence)]

    def encode(self, sentence: str, max_len: int) -> tuple[np.ndarray, np.ndarray]:
        """Fixed-length ids (max_len,) int32 (PAD_ID-padded, truncated) and mask (max_len,) bool."""
        ids = self.ids(sentence)[:max_len]
        out = np.full((max_len,), PAD_ID, np.int32)
        out[: len(ids)] = ids
        mask = np.zeros((max_len,), bool)
        mask[: len(ids)] = True
        return out, mask

    def encode_batch(self, sentences: Iterable[str], max_len: int) -> tuple[np.ndarray, np.ndarray]:
        """``encode`` for many sentences: ids (N, max_len) int32, mask (N, max_len) bool."""
        pairs = [self.encode(s, max_len) for s in sentences]
        if not pairs:
            return np.zeros((0, max_len), np.int32), np.zeros((0, max_len), bool)
        return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])

    def decode(self, ids: Iterable[int]) -> list[str]:
        """Tokens of ids, PAD dropped (for debugging and tests)."""
        return [self.vocab[int(i)] for i in ids if int(i) != PAD_ID]

    def to_json(self) -> str:
        return json.dumps({"type": "word", "vocab": list(self.vocab)})

    @classmethod
    def from_json(cls, text: str | dict) -> "WordTokenizer":
        d = json.loads(text) if isinstance(text, str) else text
        if d.get("type") != "word":
            raise ValueError(f"not a word tokenizer: type {d.get('type')!r}")
        return cls(tuple(d["vocab"]))


# ----------------------------------------------------------------------------- sentence table

NUM_SENTENCES = len(sm.DIRECTIONS) * len(sm.COLOR_WORDS) * len(sm.CLASSES)


def sentence_id(direction_idx, color_idx, label_idx):
    """Index into ``all_hint_sentences()`` (scalars or arrays).

    Args:
      direction_idx: index into DIRECTIONS; color_idx: index into COLOR_WORDS (the 7 distinct colour
        words, as stored in ``hint_color``); label_idx: index into CLASSES.
    """
    return (np.asarray(direction_idx) * len(sm.COLOR_WORDS) + np.asarray(color_idx)) * len(
        sm.CLASSES) + np.asarray(label_idx)


def sentence_parts(sid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of ``sentence_id``: (direction_idx, color_idx, label_idx)."""
    sid = np.asarray(sid)
    label = sid % len(sm.CLASSES)
    rest = sid // len(sm.CLASSES)
    return rest // len(sm.COLOR_WORDS), rest % len(sm.COLOR_WORDS), label


def all_hint_sentences() -> tuple[str, ...]:
    """The 770 hint sentences, ``all_hint_sentences()[sentence_id(d, c, l)]``."""
    return tuple(
        sm.hint_sentence(d, c, l) for d in sm.DIRECTIONS for c in sm.COLOR_WORDS for l in sm.CLASSES)


@dataclasses.dataclass(frozen=True)
class HintTokens:
    """``all_hint_sentences()`` encoded once: ids (770, T) int32, mask (770, T) bool."""

    ids: np.ndarray
    mask: np.ndarray

    @classmethod
    def from_tokenizer(cls, tokenizer: WordTokenizer, max_len: int = 12) -> "HintTokens":
        ids, mask = tokenizer.encode_batch(all_hint_sentences(), max_len)
        return cls(ids, mask)

    @property
    def max_len(self) -> int:
        return self.ids.shape[1]
