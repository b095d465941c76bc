"""T5 encoder, checkpoint loading, tokenizer and frozen-feature cache.

Oracles: ``transformers.T5EncoderModel`` (eager attention) and ``transformers.T5Tokenizer`` on tiny
random checkpoints written to tmp dirs; the cache tests build their checkpoint with numpy only.
"""

import io
import json
import os

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from mambaplace_jax.nn.torch_state import torch_param_table, torch_state_dict
from mambaplace_jax.text.feature_cache import T5FeatureCache
from mambaplace_jax.text.t5 import (T5CheckpointNotFoundError, T5Config, T5Encoder,
                                    load_t5_encoder, relative_position_bucket)
from mambaplace_jax.text.t5_tokenizer import T5Tokenizer

SENTENCES = [
    "The pose is north of a gray pole.",
    "The pose is on top of a dark-green vegetation.",
    "It is west of a white building, about 12 meters away.",
    "The pose is south of a black traffic sign near Kaloter street.",
    "A red parking.",
]


def _corpus(n=400, seed=0):
    rng = np.random.default_rng(seed)
    colours = ["gray", "white", "black", "red", "green", "dark-green", "bright-gray", "yellow"]
    things = ["pole", "building", "traffic sign", "parking", "vegetation", "fence", "lamp", "box"]
    dirs = ["north", "south", "east", "west", "on top"]
    syll = ["ka", "lo", "ter", "mi", "ran", "so", "vel", "du"]
    out = []
    for _ in range(n):
        street = "".join(rng.choice(syll, size=3)).capitalize()
        out.append(f"The pose is {rng.choice(dirs)} of a {rng.choice(colours)} "
                   f"{rng.choice(things)}, about {rng.integers(0, 300)} meters away near "
                   f"{street} street.")
    return out


def _train_spiece(path, vocab_size=200):
    spm = pytest.importorskip("sentencepiece")
    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(_corpus()), model_writer=buf, vocab_size=vocab_size,
        model_type="unigram", pad_id=0, eos_id=1, unk_id=2, bos_id=-1, pad_piece="<pad>",
        eos_piece="</s>", unk_piece="<unk>", character_coverage=1.0, hard_vocab_limit=False,
        minloglevel=2)
    with open(path, "wb") as f:
        f.write(buf.getvalue())


# ---------------------------------------------------------------------------------------------
# Pure-JAX pieces


def test_config_reads_hf_json_and_rejects_unknown_activation(tmp_path):
    d = {"d_model": 32, "d_kv": 8, "d_ff": 64, "num_layers": 2, "num_heads": 4,
         "vocab_size": 99, "feed_forward_proj": "gated-gelu", "layer_norm_epsilon": 1e-5,
         "relative_attention_num_buckets": 16, "relative_attention_max_distance": 64,
         "dropout_rate": 0.1, "model_type": "t5", "architectures": ["T5EncoderModel"]}
    (tmp_path / "config.json").write_text(json.dumps(d))
    cfg = T5Config.from_json(tmp_path / "config.json")
    assert (cfg.d_model, cfg.num_heads, cfg.vocab_size, cfg.relative_attention_num_buckets) == (
        32, 4, 99, 16)
    assert cfg.is_gated and cfg.activation_name == "gelu_new" and cfg.layer_norm_epsilon == 1e-5
    assert not T5Config(feed_forward_proj="relu").is_gated
    with pytest.raises(ValueError, match="feed_forward_proj"):
        T5Config(feed_forward_proj="gated-swish-x")
    with pytest.raises(ValueError, match="feed_forward_proj"):
        T5Config(feed_forward_proj="tanh")


def test_parameter_names_mirror_hf():
    cfg = T5Config(vocab_size=20, d_model=8, d_kv=2, d_ff=16, num_layers=3, num_heads=4)
    table = torch_param_table(T5Encoder(cfg, rngs=nnx.Rngs(0)))
    assert "shared.weight" in table and "encoder.final_layer_norm.weight" in table
    bias = [k for k in table if "relative_attention_bias" in k]
    assert bias == ["encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight"]
    q = table["encoder.block.2.layer.0.SelfAttention.q.weight"]
    assert q.path == ("encoder", "block", 2, "layer", 0, "SelfAttention", "q", "kernel")
    assert q.transform.name == "transpose"
    assert table["shared.weight"] == (("shared", "embedding"), None)
    assert len(table) == 2 + 1 + 3 * 8  # shared, final norm, bias; per block q k v o ln wi wo ln
    gated = torch_param_table(
        T5Encoder(T5Config(vocab_size=20, d_model=8, d_kv=2, d_ff=16, num_layers=1, num_heads=4,
                           feed_forward_proj="gated-gelu"), rngs=nnx.Rngs(0)))
    assert {"encoder.block.0.layer.1.DenseReluDense.wi_0.weight",
            "encoder.block.0.layer.1.DenseReluDense.wi_1.weight"} <= set(gated)


def test_missing_directory_and_missing_weights_say_what_to_download(tmp_path):
    with pytest.raises(T5CheckpointNotFoundError) as e:
        load_t5_encoder(tmp_path / "nope")
    msg = str(e.value)
    assert "t5-large" in msg and "--config.model.text.t5_dir" in msg and "model.safetensors" in msg
    assert isinstance(e.value, FileNotFoundError)
    (tmp_path / "config.json").write_text(json.dumps({"d_model": 8}))
    with pytest.raises(T5CheckpointNotFoundError, match="holds no weights"):
        load_t5_encoder(tmp_path)
    with pytest.raises(T5CheckpointNotFoundError, match="tokenizer"):
        T5Tokenizer.from_directory(tmp_path)


# ---------------------------------------------------------------------------------------------
# Parity against transformers (torch)


def _hf_config(ff, **kw):
    from transformers import T5Config as HFConfig

    base = dict(vocab_size=101, d_model=32, num_layers=2, num_heads=4, d_kv=8, d_ff=64,
                dropout_rate=0.0, feed_forward_proj=ff, is_encoder_decoder=False, use_cache=False,
                attn_implementation="eager")
    base.update(kw)
    return HFConfig(**base)


def _hf_encoder(tmp_path, ff, seed=0, **kw):
    torch = pytest.importorskip("torch")
    from transformers import T5EncoderModel

    torch.manual_seed(seed)
    model = T5EncoderModel(_hf_config(ff, **kw)).eval()
    assert model.config._attn_implementation == "eager"  # the cleanest reference
    with torch.no_grad():  # HF inits layer norms to 1; randomize so the norm weights are tested
        for name, p in model.named_parameters():
            if "layer_norm" in name:
                p.uniform_(0.5, 1.5)
    model.save_pretrained(tmp_path)
    return model


def _hf_forward(model, ids, mask):
    import torch

    with torch.no_grad():
        out = model(input_ids=torch.from_numpy(ids).long(),
                    attention_mask=torch.from_numpy(mask).long()).last_hidden_state
    return out.numpy()


def _padded_batch(vocab, length, seed=0):
    rng = np.random.default_rng(seed)
    lengths = [length, length - 3, 1, length // 2]
    ids = rng.integers(3, vocab, size=(len(lengths), length)).astype(np.int32)
    mask = (np.arange(length)[None] < np.array(lengths)[:, None]).astype(np.int32)
    ids[:, -1] = 1
    ids = np.where(mask > 0, ids, 0).astype(np.int32)
    return ids, mask


@pytest.mark.torch
def test_relative_position_bucket_matches_hf():
    pytest.importorskip("torch")
    import torch
    from transformers.models.t5.modeling_t5 import T5Attention

    rel = np.arange(-700, 701)
    for nb, md in [(32, 128), (16, 20), (8, 16), (32, 64), (64, 512)]:
        ours = relative_position_bucket(rel, bidirectional=True, num_buckets=nb, max_distance=md)
        ref = T5Attention._relative_position_bucket(torch.from_numpy(rel), bidirectional=True,
                                                    num_buckets=nb, max_distance=md).numpy()
        np.testing.assert_array_equal(ours, ref, err_msg=f"buckets={nb} max_distance={md}")


@pytest.mark.torch
@pytest.mark.parametrize("ff", ["relu", "gated-gelu"])
def test_encoder_matches_hf_with_padding(tmp_path, ff):
    torch = pytest.importorskip("torch")
    # Small max_distance so that the logarithmic buckets are reached at L=24.
    hf = _hf_encoder(tmp_path, ff, relative_attention_num_buckets=16,
                     relative_attention_max_distance=20, layer_norm_epsilon=1e-5)
    model, cfg = load_t5_encoder(tmp_path)
    assert cfg.is_gated == (ff != "relu") and cfg.layer_norm_epsilon == 1e-5
    ids, mask = _padded_batch(cfg.vocab_size, 24)
    ours = np.asarray(model(jnp.asarray(ids), jnp.asarray(mask)))
    ref = _hf_forward(hf, ids, mask)
    assert ours.shape == (4, 24, 32)
    np.testing.assert_allclose(ours, ref, atol=1e-4, rtol=1e-4)
    # Padded positions are outputs too, and the mask matters (else it would not be tested).
    unmasked = np.asarray(model(jnp.asarray(ids), jnp.ones_like(jnp.asarray(mask))))
    assert np.abs(unmasked - ours)[1, :5].max() > 1e-3
    np.testing.assert_allclose(unmasked, _hf_forward(hf, ids, np.ones_like(mask)),
                               atol=1e-4, rtol=1e-4)
    # Under jit too.
    jitted = nnx.jit(lambda m, i, a: m(i, a))(model, jnp.asarray(ids), jnp.asarray(mask))
    np.testing.assert_allclose(np.asarray(jitted), ref, atol=1e-4, rtol=1e-4)
    del torch


@pytest.mark.torch
def test_pytorch_model_bin_loads_and_full_checkpoints_drop_the_decoder(tmp_path):
    torch = pytest.importorskip("torch")
    hf = _hf_encoder(tmp_path / "st", "relu", seed=1)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "config.json").write_text((tmp_path / "st" / "config.json").read_text())
    state = dict(hf.state_dict())  # includes the tied encoder.embed_tokens.weight
    assert "encoder.embed_tokens.weight" in state
    # A full encoder-decoder checkpoint also has decoder.* and lm_head.weight: ignored.
    state["decoder.block.0.layer.0.SelfAttention.q.weight"] = torch.zeros(32, 32)
    state["decoder.final_layer_norm.weight"] = torch.zeros(32)
    state["lm_head.weight"] = torch.zeros(101, 32)
    torch.save({k: v.clone() for k, v in state.items()}, bin_dir / "pytorch_model.bin")
    model, cfg = load_t5_encoder(bin_dir)
    ids, mask = _padded_batch(cfg.vocab_size, 10, seed=3)
    np.testing.assert_allclose(np.asarray(model(jnp.asarray(ids), jnp.asarray(mask))),
                               _hf_forward(hf, ids, mask), atol=1e-4, rtol=1e-4)


@pytest.mark.torch
def test_bfloat16_safetensors_load_as_float32(tmp_path):
    torch = pytest.importorskip("torch")
    from safetensors.torch import save_file

    hf = _hf_encoder(tmp_path, "gated-gelu", seed=2)
    bf16 = {k: v.to(torch.bfloat16).contiguous() for k, v in hf.state_dict().items()
            if k != "encoder.embed_tokens.weight"}
    save_file(bf16, tmp_path / "model.safetensors")
    model, _ = load_t5_encoder(tmp_path)
    wo = np.asarray(model.encoder.block[1].layer[1].DenseReluDense.wo.kernel[...])
    assert wo.dtype == np.float32
    np.testing.assert_array_equal(
        wo, bf16["encoder.block.1.layer.1.DenseReluDense.wo.weight"].float().numpy().T)


@pytest.mark.torch
def test_strict_loading_lists_bad_keys_and_shapes(tmp_path):
    torch = pytest.importorskip("torch")
    hf = _hf_encoder(tmp_path / "ok", "relu")
    config = (tmp_path / "ok" / "config.json").read_text()

    def write(name, state):
        d = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text(config)
        torch.save(state, d / "pytorch_model.bin")
        return d

    base = {k: v.clone() for k, v in hf.state_dict().items()}
    extra = dict(base, **{"encoder.block.0.layer.0.SelfAttention.extra.weight": torch.zeros(2)})
    with pytest.raises(ValueError, match=r"unused source keys \(1\):\n +encoder.block.0.layer.0."
                                         r"SelfAttention.extra.weight"):
        load_t5_encoder(write("extra", extra))
    missing = {k: v for k, v in base.items() if "block.1.layer.1.DenseReluDense.wo" not in k}
    with pytest.raises(ValueError, match=r"missing target keys \(1\):\n +encoder.block.1.layer.1."
                                         r"DenseReluDense.wo.weight"):
        load_t5_encoder(write("missing", missing))
    wrong = dict(base, **{"encoder.final_layer_norm.weight": torch.ones(31)})
    with pytest.raises(ValueError, match="encoder.final_layer_norm.weight"):
        load_t5_encoder(write("shape", wrong))
    untied = dict(base, **{"encoder.embed_tokens.weight": torch.zeros(101, 32)})
    with pytest.raises(ValueError, match="tied"):
        load_t5_encoder(write("untied", untied))


# ---------------------------------------------------------------------------------------------
# Tokenizer


def _tricky_sentences():
    return SENTENCES + ["  Two  spaces,and NO-space.", "Zürich café №5 — ½ ", "", "x"]


@pytest.mark.torch
def test_tokenizer_matches_transformers_spiece_and_json(tmp_path):
    pytest.importorskip("transformers")
    from transformers import T5Tokenizer as HFTokenizer

    _train_spiece(tmp_path / "spiece.model")
    hf = HFTokenizer.from_pretrained(str(tmp_path), extra_ids=0)
    json_dir = tmp_path / "json"
    hf.save_pretrained(str(json_dir))
    os.remove(json_dir / "spiece.model") if (json_dir / "spiece.model").exists() else None
    assert (json_dir / "tokenizer.json").exists()
    sents = _tricky_sentences()
    ref = [hf(s)["input_ids"] for s in sents]
    for d in (tmp_path, json_dir):
        tok = T5Tokenizer.from_directory(d)
        assert tok.source.endswith("tokenizer.json" if d == json_dir else "spiece.model")
        assert (tok.pad_id, tok.eos_id) == (0, 1)
        assert tok.encode(sents) == ref
        ids, mask = tok.encode_batch(sents)
        padded = hf(sents, padding="longest", return_tensors="np")
        np.testing.assert_array_equal(ids, padded["input_ids"])
        np.testing.assert_array_equal(mask, padded["attention_mask"])
        assert ids.dtype == np.int32 and mask.dtype == np.int32
        ids, mask = tok.encode_batch(sents, max_length=8)
        trunc = hf(sents, padding="max_length", truncation=True, max_length=8,
                   return_tensors="np")
        np.testing.assert_array_equal(ids, trunc["input_ids"])
        np.testing.assert_array_equal(mask, trunc["attention_mask"])
    assert max(max(r) for r in ref) > 50  # a real vocabulary, not a handful of <unk>


def test_tokenizer_spiece_without_transformers(tmp_path):
    _train_spiece(tmp_path / "spiece.model")
    tok = T5Tokenizer.from_directory(tmp_path)
    ids, mask = tok.encode_batch(SENTENCES[:2] + [""], max_length=12)
    assert ids.shape == mask.shape == (3, 12)
    assert (ids[2, :2].tolist(), mask[2].sum()) == ([1, 0], 1)  # empty sentence: just </s>
    lengths = mask.sum(1)
    assert all(ids[i, lengths[i] - 1] == 1 for i in range(3))  # </s> last, even when truncated
    assert (ids[mask == 0] == 0).all() and 2 not in ids[:2]  # pad 0, no <unk>
    with pytest.raises(TypeError):
        tok.encode("one string")


# ---------------------------------------------------------------------------------------------
# Frozen-feature cache (numpy-built checkpoint: no torch needed)


def _numpy_checkpoint(directory, seed=0, vocab_size=200):
    """A tiny random checkpoint in HF layout (config.json, model.safetensors, spiece.model)."""
    from safetensors.numpy import save_file

    os.makedirs(directory, exist_ok=True)
    cfg = T5Config(vocab_size=vocab_size, d_model=16, d_kv=4, d_ff=32, num_layers=2, num_heads=4)
    model = T5Encoder(cfg, rngs=nnx.Rngs(seed))
    save_file(torch_state_dict(model), os.path.join(directory, "model.safetensors"))
    hf_like = {f: getattr(cfg, f) for f in ("vocab_size", "d_model", "d_kv", "d_ff", "num_layers",
                                             "num_heads", "feed_forward_proj")}
    with open(os.path.join(directory, "config.json"), "w") as f:
        json.dump(dict(hf_like, model_type="t5", dropout_rate=0.1), f)
    _train_spiece(os.path.join(directory, "spiece.model"), vocab_size=vocab_size)
    return model


@pytest.fixture
def ckpt(tmp_path):
    model = _numpy_checkpoint(tmp_path / "t5")
    return tmp_path / "t5", model


def _direct(model, directory, sentences, max_length):
    tok = T5Tokenizer.from_directory(directory)
    ids, mask = tok.encode_batch(sentences, max_length=max_length)
    return np.asarray(model(jnp.asarray(ids), jnp.asarray(mask))), mask


def test_numpy_checkpoint_round_trips_through_load(ckpt):
    directory, model = ckpt
    loaded, _ = load_t5_encoder(directory)
    ids = jnp.asarray(np.arange(24, dtype=np.int32).reshape(2, 12) % 200)
    np.testing.assert_array_equal(np.asarray(loaded(ids)), np.asarray(model(ids)))


def test_feature_cache_computes_each_sentence_once_and_reloads(ckpt, tmp_path):
    directory, model = ckpt
    cache_dir = tmp_path / "cache"
    cache = T5FeatureCache(cache_dir, directory, max_length=48, batch_size=2)
    tok, mask = cache.features(SENTENCES[:3] + SENTENCES[:1])  # a repeat is encoded once
    assert (cache.num_encoded, cache.num_encoder_calls) == (3, 2)
    assert tok.shape == (4, 48, 16) and tok.dtype == np.float32 and mask.dtype == np.int32
    np.testing.assert_array_equal(tok[3], tok[0])
    ref, ref_mask = _direct(model, directory, SENTENCES, 48)
    np.testing.assert_allclose(tok[:3], ref[:3], atol=1e-6, rtol=1e-6)
    np.testing.assert_array_equal(mask[:3], ref_mask[:3])
    feats, m = cache.encode_all(SENTENCES)  # only the 2 new ones are computed
    assert cache.num_encoded == 5 and len(cache) == 5 and SENTENCES[4] in cache
    assert (cache.num_encoder_calls, cache.num_traces) == (3, 1)  # fixed shapes: one compile
    np.testing.assert_allclose(feats, ref, atol=1e-6, rtol=1e-6)
    np.testing.assert_array_equal(m, ref_mask)
    with pytest.raises(ValueError, match="unique"):
        cache.encode_all(SENTENCES + SENTENCES[:1])

    again = T5FeatureCache(cache_dir, directory, max_length=48, batch_size=2)
    feats2, m2 = again.encode_all(SENTENCES[::-1])
    assert (again.num_encoded, again.num_encoder_calls, again._encode) == (0, 0, None)
    np.testing.assert_array_equal(feats2, feats[::-1])
    np.testing.assert_array_equal(m2, m[::-1])
    assert not [n for n in os.listdir(again.directory) if n.endswith(".partial")]

    # Another length, dtype or checkpoint is another cache.
    half = T5FeatureCache(cache_dir, directory, max_length=48, dtype="float16")
    f16, _ = half.features(SENTENCES[:2])
    assert half.num_encoded == 2 and f16.dtype == np.float16
    np.testing.assert_allclose(f16.astype(np.float32), ref[:2], atol=1e-2, rtol=1e-2)
    _numpy_checkpoint(directory, seed=1)  # new weights, same file names
    other = T5FeatureCache(cache_dir, directory, max_length=48, batch_size=2)
    assert other.directory != cache.directory and len(other) == 0


def _damage(path, how, arrays):
    """Corrupts a shard file: bytes flipped in place, cut in half, or data changed under an
    intact zip (so that only the shard's own checksum can notice)."""
    if how == "tamper":
        np.savez(path, **dict(arrays, features=arrays["features"] + np.float32(1e-3)))
        return
    with open(path, "rb") as f:
        data = bytearray(f.read())
    if how == "flip":  # sizes and zip directory intact
        mid = len(data) // 2
        data[mid:mid + 8] = bytes(b ^ 0xFF for b in data[mid:mid + 8])
    else:
        data = data[:len(data) // 2]
    with open(path, "wb") as f:
        f.write(data)


@pytest.mark.parametrize("damage", ["flip", "truncate", "tamper"])
def test_feature_cache_detects_a_corrupt_shard(ckpt, tmp_path, damage, caplog):
    directory, model = ckpt
    cache = T5FeatureCache(tmp_path / "cache", directory, max_length=48, batch_size=4,
                           shard_size=2)
    good, _ = cache.encode_all(SENTENCES)
    shards = sorted(n for n in os.listdir(cache.directory) if n.startswith("shard-"))
    assert len(shards) == 3  # 2 + 2 + 1 sentences
    path = os.path.join(cache.directory, shards[0])
    with np.load(path) as z:
        damaged = len(z["sentences"])
        arrays = {k: z[k] for k in z.files}
    _damage(path, damage, arrays)

    fresh = T5FeatureCache(tmp_path / "cache", directory, max_length=48, batch_size=4,
                           shard_size=2)
    with caplog.at_level("WARNING"):
        feats, _ = fresh.encode_all(SENTENCES)
    assert "corrupt" in caplog.text
    assert damage != "tamper" or "checksum mismatch" in caplog.text
    assert fresh.num_encoded == damaged  # exactly the damaged shard's sentences, recomputed
    np.testing.assert_allclose(feats, good, atol=1e-6, rtol=1e-6)
    assert os.path.exists(path + ".corrupt")
    third = T5FeatureCache(tmp_path / "cache", directory, max_length=48, batch_size=4,
                           shard_size=2)
    third.encode_all(SENTENCES)
    assert third.num_encoded == 0


def test_feature_cache_needs_a_checkpoint(tmp_path):
    with pytest.raises(T5CheckpointNotFoundError, match="--config.model.text.t5_dir"):
        T5FeatureCache(tmp_path / "cache", tmp_path / "missing", max_length=8)
