"""T5 tokenizer read from a local checkpoint directory: ``tokenizer.json`` or ``spiece.model``.

Ids follow the T5 convention (pad 0, eos 1, unk 2): ``tokenizer.json`` is read with the
``tokenizers`` library; a bare ``spiece.model`` with ``sentencepiece``, whose raw piece ids are
already T5's ids (T5's sentencepiece model reserves 0/1/2 for pad/eos/unk). Either way ``</s>`` is
appended to every sentence, as ``transformers.T5Tokenizer`` does. The ``<extra_id_*>`` sentinels
that transformers adds are never produced from plain text, so they are not needed here.
"""

from __future__ import annotations

import os
from typing import Callable, Sequence

import numpy as np

from mambaplace_jax.text.t5 import T5CheckpointNotFoundError, missing_checkpoint_message

TOKENIZER_JSON = "tokenizer.json"
SPIECE_MODEL = "spiece.model"


class T5Tokenizer:
    """Sentence -> T5 token ids with ``</s>``, batched and padded.

    Build it with ``T5Tokenizer.from_directory``.
    """

    def __init__(self, encode_fn: Callable[[list[str]], list[list[int]]], *, pad_id: int,
                 eos_id: int, source: str):
        """encode_fn maps sentences to raw ids (no special tokens)."""
        self._encode_fn = encode_fn
        self.pad_id = pad_id
        self.eos_id = eos_id
        self.source = source  # the file it was read from, part of the feature-cache identity

    @classmethod
    def from_directory(cls, directory: str | os.PathLike) -> "T5Tokenizer":
        """Reads ``tokenizer.json`` (preferred) or ``spiece.model`` from ``directory``.

        Raises:
          T5CheckpointNotFoundError: neither file exists; the message says what to download.
        """
        directory = os.fspath(directory)
        tok_json = os.path.join(directory, TOKENIZER_JSON)
        spiece = os.path.join(directory, SPIECE_MODEL)
        if os.path.isfile(tok_json):
            return cls._from_tokenizer_json(tok_json)
        if os.path.isfile(spiece):
            return cls._from_spiece(spiece)
        problem = ("does not exist" if not os.path.isdir(directory)
                   else f"has no tokenizer ({TOKENIZER_JSON} or {SPIECE_MODEL})")
        raise T5CheckpointNotFoundError(missing_checkpoint_message(directory, problem))

    @classmethod
    def _from_tokenizer_json(cls, path: str) -> "T5Tokenizer":
        from tokenizers import Tokenizer

        tok = Tokenizer.from_file(path)
        tok.no_padding()  # padding and truncation are done here, in one place
        tok.no_truncation()
        pad_id, eos_id = tok.token_to_id("<pad>"), tok.token_to_id("</s>")
        if pad_id is None or eos_id is None:
            raise ValueError(f"{path}: no '<pad>' or '</s>' token; not a T5 tokenizer")

        def encode(sentences: list[str]) -> list[list[int]]:
            return [e.ids for e in tok.encode_batch(sentences, add_special_tokens=False)]

        return cls(encode, pad_id=pad_id, eos_id=eos_id, source=path)

    @classmethod
    def _from_spiece(cls, path: str) -> "T5Tokenizer":
        import sentencepiece as spm

        sp = spm.SentencePieceProcessor(model_file=path)
        pad_id, eos_id = sp.pad_id(), sp.eos_id()
        if pad_id < 0 or eos_id < 0:
            raise ValueError(f"{path}: the sentencepiece model defines no pad or eos id "
                             f"(pad={pad_id}, eos={eos_id}); not a T5 spiece.model")

        def encode(sentences: list[str]) -> list[list[int]]:
            return sp.encode(list(sentences), out_type=int)

        return cls(encode, pad_id=pad_id, eos_id=eos_id, source=path)

    def encode(self, sentences: Sequence[str], max_length: int | None = None) -> list[list[int]]:
        """Unpadded ids per sentence, ``</s>`` last; truncated to ``max_length`` (``</s>`` kept)."""
        if isinstance(sentences, str):
            raise TypeError("encode takes a sequence of sentences, not one string")
        if max_length is not None and max_length < 1:
            raise ValueError(f"max_length must be >= 1, got {max_length}")
        out = []
        for ids in self._encode_fn(list(sentences)):
            if max_length is not None:
                ids = ids[:max_length - 1]
            out.append(list(ids) + [self.eos_id])
        return out

    def encode_batch(self, sentences: Sequence[str], max_length: int | None = None,
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Tokenizes and pads a batch.

        Args:
          sentences: B strings.
          max_length: None pads to the longest sentence; an int truncates longer sentences (their
            last token stays ``</s>``) and pads every row to exactly ``max_length``.
        Returns:
          input_ids: (B, L) int32, padded with ``pad_id`` (0).
          attention_mask: (B, L) int32, 1 for tokens, 0 for padding.
        """
        rows = self.encode(sentences, max_length)
        length = max_length if max_length is not None else max((len(r) for r in rows), default=0)
        ids = np.full((len(rows), length), self.pad_id, np.int32)
        mask = np.zeros((len(rows), length), np.int32)
        for i, r in enumerate(rows):
            ids[i, :len(r)] = r
            mask[i, :len(r)] = 1
        return ids, mask
