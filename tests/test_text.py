import itertools
import json

import numpy as np
import pytest

from mambaplace_jax.data import scene as sm
from mambaplace_jax.data import text


def test_split_words_keeps_hyphenated_words_and_splits_punctuation():
    s = "The pose is on-top of a Dark-Green traffic light."
    assert text.split_words(s) == [
        "the", "pose", "is", "on-top", "of", "a", "dark-green", "traffic", "light", "."]
    assert text.split_words("a,b  c.") == ["a", ",", "b", "c", "."]


def test_build_is_deterministic_with_special_ids():
    sents = ["The pose is west of a gray pole.", "The pose is north of a beige box."]
    tok = text.WordTokenizer.build(sents)
    assert tok.vocab[text.PAD_ID] == "<pad>" and tok.vocab[text.UNK_ID] == "<unk>"
    assert tok == text.WordTokenizer.build(sents[::-1] + sents)
    assert tok.vocab[2:] == tuple(sorted(set(tok.vocab[2:])))
    assert len(tok) == 2 + len({w for s in sents for w in text.split_words(s)})


def test_encode_round_trip_unknown_and_truncation():
    tok = text.WordTokenizer.build(["The pose is west of a gray pole."])
    ids, mask = tok.encode("The pose is west of a gray pole.", 12)
    assert ids.dtype == np.int32 and ids.shape == (12,) and mask.dtype == bool
    assert mask.sum() == 9 and (ids[~mask] == text.PAD_ID).all()
    assert tok.decode(ids) == text.split_words("The pose is west of a gray pole.")
    ids, mask = tok.encode("The pose is east of a green pole.", 12)
    assert tok.decode(ids) == ["the", "pose", "is", "<unk>", "of", "a", "<unk>", "pole", "."]
    assert (ids[[3, 6]] == text.UNK_ID).all()
    ids, mask = tok.encode("The pose is west of a gray pole.", 4)
    assert mask.all() and tok.decode(ids) == ["the", "pose", "is", "west"]
    ids2, mask2 = tok.encode_batch(["a pole", "pole"], 3)
    assert ids2.shape == (2, 3) and mask2.sum(1).tolist() == [2, 1]


def test_json_round_trip():
    tok = text.WordTokenizer.build(text.all_hint_sentences())
    s = tok.to_json()
    json.loads(s)
    assert text.WordTokenizer.from_json(s) == tok
    assert text.WordTokenizer.from_json(json.loads(s)) == tok
    with pytest.raises(ValueError):
        text.WordTokenizer.from_json('{"type": "t5"}')
    with pytest.raises(ValueError):
        text.WordTokenizer(("a", "b"))


def test_sentence_table():
    table = text.all_hint_sentences()
    assert len(table) == text.NUM_SENTENCES == 770 and len(set(table)) == 770
    for d, c, l in itertools.product(range(5), range(7), range(22)):
        sid = int(text.sentence_id(d, c, l))
        assert table[sid] == sm.hint_sentence(sm.DIRECTIONS[d], sm.COLOR_WORDS[c], sm.CLASSES[l])
        assert tuple(int(x) for x in text.sentence_parts(sid)) == (d, c, l)
    tok = text.WordTokenizer.build(table)
    ht = text.HintTokens.from_tokenizer(tok, 12)
    assert ht.ids.shape == (770, 12) and ht.mask.shape == (770, 12)
    assert ht.mask.sum(1).max() <= 10  # no hint sentence is truncated at T = 12
    assert (ht.ids[ht.mask] != text.UNK_ID).all()
    np.testing.assert_array_equal(ht.ids[17], tok.encode(table[17], 12)[0])
