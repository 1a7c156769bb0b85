import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax import interface
from s2d_jax.configs import ModelConfig
from s2d_jax.envs import language as L

V = L.default_vocabulary()


def test_vocabulary_layout_and_size():
    assert V.words[:4] == ("<pad>", "<unk>", "<bos>", "<eos>")
    assert (L.PAD, L.UNK, L.BOS, L.EOS) == (0, 1, 2, 3)
    assert len(V) <= ModelConfig().vocab_size
    # Deterministic: built again from the same sources gives the same ids.
    L.default_vocabulary.cache_clear()
    assert L.default_vocabulary() == V
    # Multi-word category names are several words; every colour is a word.
    for name in interface.CATEGORIES + interface.COLORS:
        assert all(w in V.index for w in name.split())
    assert "clock tower" not in V.index


def test_encode_decode_round_trip():
    text = "Turn LEFT at the red fountain, then stop above the clock tower."
    ids, mask = V.encode(text, 24)
    assert ids.dtype == np.int32 and ids.shape == (24,) and mask.shape == (24,)
    # BOS + 12 words + "," + "." + EOS = 16 valid positions.
    assert mask.sum() == 16 and ids[0] == L.BOS and ids[15] == L.EOS and np.all(ids[16:] == 0)
    assert V.decode(ids, mask) == "turn left at the red fountain, then stop above the clock tower."
    assert V.decode(ids) == V.decode(ids, mask)  # decoding stops at EOS anyway


def test_unknown_words_and_truncation():
    ids, mask = V.encode("fly over the zeppelin", 8)
    assert ids[4] == L.UNK
    assert V.decode(ids, mask) == "fly over the <unk>"
    ids, mask = V.encode("fly along the road and turn left", 5)  # room for 3 words
    assert ids.tolist() == [L.BOS, V.index["fly"], V.index["along"], V.index["the"], L.EOS]
    assert mask.all()
    with pytest.raises(ValueError, match="max_len"):
        V.encode("fly", 1)
    with pytest.raises(ValueError, match="Vocabulary.words"):
        L.Vocabulary(("a", "b"))


def test_build_vocabulary_from_texts():
    # counts: fly 3, up 2, "," 1, "." 1, left 1 -> by (-count, word): fly, up, ",", ".", left
    vocab = L.build_vocabulary_from_texts(["Fly up, fly", "fly up left."], max_size=7)
    assert vocab.words == L.SPECIALS + ("fly", "up", ",")
    vocab = L.build_vocabulary_from_texts(["Fly up, fly", "fly up left."])
    assert vocab.words == L.SPECIALS + ("fly", "up", ",", ".", "left")
    assert vocab.decode(*vocab.encode("left up down", 6)) == "left up <unk>"


def test_describe_phrases():
    ids, mask = L.describe(jnp.asarray(2), jnp.asarray(0))  # clock tower, red
    assert V.decode(ids, mask) == "red clock tower" and mask.tolist() == [True] * 3
    ids, mask = L.describe(jnp.asarray(1), jnp.asarray(2))  # fountain, blue
    assert V.decode(ids, mask) == "blue fountain" and mask.tolist() == [True, True, False]


def test_describe_view():
    fn = jax.jit(L.describe_view, static_argnums=3)  # one compile: S = 8, max_len = 20
    cat = jnp.asarray([1, 2, 0, 3, 4, 5, 6, 7])
    col = jnp.asarray([0, 6, 9, 2, 1, 3, 4, 5])
    vis = jnp.asarray([True, True, False, True] + [False] * 4)
    key = jax.random.PRNGKey(3)
    ids, mask = fn(cat, col, vis, 20, key)
    text = V.decode(ids, mask)
    for phrase in ("a red fountain", "an orange clock tower", "a blue billboard"):
        assert phrase in text
    assert "grey" not in text and "building" not in text and text.count(" and ") == 2
    again = fn(cat, col, vis, 20, key)
    np.testing.assert_array_equal(np.asarray(again[0]), np.asarray(ids))
    # All 7 landmarks visible need > 20 slots: whole objects are dropped, never half.
    ids, mask = fn(cat, col, cat > 0, 20, key)
    text = V.decode(ids, mask)
    names = [f"{interface.COLORS[c]} {interface.CATEGORIES[k]}"
             for k, c in zip(cat.tolist(), col.tolist(), strict=True) if k > 0]
    shown = [n for n in names if n in text]
    assert 2 <= len(shown) < len(names) and int(np.asarray(mask).sum()) <= 20
    assert text.count(" and ") == len(shown) - 1
    assert not text.endswith(("a", "an", "and") + tuple(interface.COLORS))
    ids, mask = fn(cat, col, jnp.zeros(8, bool), 20, key)
    assert V.decode(ids, mask) == "only plain buildings"


def test_pack_counts_and_truncation():
    piece = (jnp.asarray([10, 11, 12, 13]), jnp.asarray([True, False, True, True]))
    ids, mask, need = L.pack([piece, piece], 6)
    # 6 valid tokens + BOS + EOS = 8 needed; 6 slots keep BOS, 4 tokens, EOS.
    assert int(need) == 8
    assert np.asarray(ids).tolist() == [L.BOS, 10, 12, 13, 10, L.EOS]
    assert np.asarray(mask).all()


def test_instruction_shortest_phrasing():
    lm = jax.vmap(L.describe)(jnp.asarray([2, 1]), jnp.asarray([2, 0]))
    ids, mask, need = jax.jit(L.instruction, static_argnums=8)(
        None, jnp.asarray(0), jnp.asarray([0, 1]), jnp.asarray([L.RIGHT, L.LEFT]), lm,
        jnp.asarray([True, False]), jnp.asarray(0), L.describe(jnp.asarray(1), jnp.asarray(0)),
        32)
    text = V.decode(ids, mask)
    assert text == ("follow the street then turn right at the blue clock tower then stop "
                    "above the red fountain.")
    # 17 words + "." + BOS + EOS = 20
    assert int(need) == int(np.asarray(mask).sum()) == 20


@pytest.mark.parametrize("turn, variant, prefix", [
    (L.START_AHEAD, 0, ""), (L.START_LEFT, 0, "turn left and "),
    (L.START_RIGHT, 0, "turn right and "), (L.START_RIGHT, 1, "turn to your right and "),
    (L.START_AROUND, 0, "turn around and "), (L.START_AROUND, 1, "turn back and ")])
def test_instruction_states_the_turn_out_of_the_start(turn, variant, prefix):
    """The stated start turn goes before the opening, in the opening's variant; START_AHEAD
    adds nothing (the same tokens as no start turn at all)."""
    lm = jax.vmap(L.describe)(jnp.asarray([2, 1]), jnp.asarray([2, 0]))
    var = jnp.zeros(7, jnp.int32).at[0].set(variant)
    args = (var, jnp.asarray(0), jnp.asarray([0, 1]), jnp.asarray([L.RIGHT, L.LEFT]), lm,
            jnp.asarray([True, False]), jnp.asarray(0),
            L.describe(jnp.asarray(1), jnp.asarray(0)), 40)
    ids, mask, need = L.instruction(*args, start_turn=jnp.asarray(turn))
    # opening variant 0 "follow the street", 1 "fly along the road" (sorted by length)
    opening = ("follow the street", "fly along the road")[variant]
    rest = " then turn right at the blue clock tower then stop above the red fountain."
    assert V.decode(ids, mask) == prefix + opening + rest
    plain = L.instruction(*args)
    assert int(need) == int(plain[2]) + len(prefix.split())
    if turn == L.START_AHEAD:
        np.testing.assert_array_equal(np.asarray(ids), np.asarray(plain[0]))
