"""Word-level vocabulary, instruction templates and jittable phrase builders.

Host side: :class:`Vocabulary` (frozen) encodes text to ``(ids [N], mask [N])``
wrapped in BOS … EOS and decodes it back. Normalisation lowercases and splits
punctuation into tokens; words outside the vocabulary map to UNK.

JAX side: the templates of the instruction grammar (and of view descriptions)
are static token-id tables over :func:`default_vocabulary`. A template holds
word ids and two slot codes, ``SLOT_LM`` ("<colour> <category>", 2-3 words) and
``SLOT_DIR`` ("left"/"right"); :func:`render` expands one template row into a
fixed ``[3·L]`` buffer with a validity mask, and :func:`pack` packs any number
of such buffers into ``[max_len]`` tokens under jit/vmap.
"""

from __future__ import annotations

import collections
import functools
import re
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from s2d_jax import interface

SPECIALS = ("<pad>", "<unk>", "<bos>", "<eos>")
PAD, UNK, BOS, EOS = 0, 1, 2, 3
PUNCT = (".", ",", ";", ":", "!", "?")
SLOT_LM, SLOT_DIR = -1, -2  # template slot codes (never real ids)
LEFT, RIGHT = 0, 1
_TOKEN_RE = re.compile(r"[a-z0-9]+(?:'[a-z]+)?|[.,;:!?]")

# Instruction grammar. Each clause kind lists phrasings; they are sorted by length at
# table build time, so variant 0 is the shortest (the fallback when a text is too long).
TEMPLATES: dict[str, tuple[str, ...]] = {
    "open_level": ("fly along the road", "follow the street", "fly straight along the street",
                   "head down the road"),
    "open_climb": ("climb and fly along the road", "take off and fly along the road",
                   "go up and follow the street", "ascend a little and fly along the street"),
    "open_descend": ("descend and fly along the road", "go down and follow the street",
                     "lower your altitude and fly along the street"),
    # The turn out of the start heading, before the opening (TaskConfig.stated_heading)
    "start_side": ("turn {dir} and", "turn to your {dir} and"),
    "start_back": ("turn around and", "turn back and"),
    "turn": ("turn {dir} at the {lm}", "at the {lm} , turn {dir}", "make a {dir} turn at the {lm}",
             "when you reach the {lm} , turn {dir}"),
    "pass": ("pass the {lm} on your {dir}", "go straight past the {lm} on your {dir}",
             "keep the {lm} on your {dir} and go straight",
             "fly past the {lm} , keeping it on your {dir}"),
    "arrive": ("fly to the {lm}", "head to the {lm}", "go on until you reach the {lm}"),
    "then": ("then", ", then", "and then", ". then"),
    "goal_above": ("stop above the {lm}", "stop over the {lm}", "fly over the {lm} and stop there"),
    "goal_climb": ("climb above the {lm} and stop", "fly up and stop over the {lm}",
                   "rise above the {lm} and hover there", "climb up and stop above the {lm}"),
    "goal_lower": ("descend and stop above the {lm}", "go down and stop over the {lm}"),
    "goal_beside": ("stop beside the {lm}", "stop next to the {lm}", "hover beside the {lm}",
                    "your destination is next to the {lm}"),
    "view": ("", "a view of", "you can see"),
    "view_empty": ("only plain buildings",),
    "end": (".",),
}
OPEN_KINDS = ("open_level", "open_climb", "open_descend")
START_KINDS = ("start_side", "start_back")
# start_turn codes of :func:`instruction` (TaskConfig.stated_heading)
START_AHEAD, START_LEFT, START_RIGHT, START_AROUND = 0, 1, 2, 3
MOVE_KINDS = ("turn", "pass", "arrive")
GOAL_KINDS = ("goal_above", "goal_climb", "goal_lower", "goal_beside")
_VIEW_WORDS = ("a", "an", "and")

# Frequent words of OpenFly / AerialVLN instructions (kept so that real text mostly encodes).
COMMON_WORDS = """
a about above across after again ahead along an and another approach approximately are area
around arrive as ascend at away back backward be before behind below beside between big
black block blocks blue boat brick bridge brown buildings but by can car cars center
church circle circular climb close closer come continue corner cross crossing crossroad
dark descend destination direction distance do down drone edge end enter entrance far
field final find first flat floor fly following for forward from front gate glass go gray
green grey ground hand has have head height high highway hill hover house houses in
intersection into is it its just keep land landing large left level lift light line long
look lot low lower make meters middle move near nearby next north of off on once one onto
opposite or orange other over park parking past path pass pink point position proceed
reach rectangular red reaching right rise river road roof rooftop rooftops round route
same see short side sign slightly small so south square stay stop straight street streets
structure take tall target than that the then there this three through to top toward
towards tower trees tree turn two under until up upward use very view wall water way west
east when where which white will window with yellow you your
adjust altitude alongside antenna arrived ascending bit building's chimney continuing
court crosswalk degrees descending dome face facing fence five flying garden going grass
heading higher lake lawn lights little meter metres moving narrow ninety parallel passing
pole poles pond rotate roundabout sidewalk skyscraper skyscrapers ten tennis traffic
turning twenty wide yourself
""".split()


def tokenize(text: str) -> list[str]:
    """Lowercase and split into words and punctuation tokens (other characters dropped)."""
    return _TOKEN_RE.findall(text.lower())


def detokenize(words: list[str]) -> str:
    """Join words with spaces, attaching punctuation to the preceding word."""
    out = ""
    for w in words:
        out += w if (w in PUNCT and out) else ((" " if out else "") + w)
    return out


def normalize(text: str) -> str:
    return detokenize(tokenize(text))


@dataclass(frozen=True)
class Vocabulary:
    """Frozen word list; ids are positions. ``words[:4]`` are PAD, UNK, BOS, EOS."""

    words: tuple[str, ...]

    def __post_init__(self):
        if tuple(self.words[:4]) != SPECIALS:
            raise ValueError(f"Vocabulary.words must start with {SPECIALS}")
        if len(set(self.words)) != len(self.words):
            raise ValueError("Vocabulary.words holds duplicate entries")

    @functools.cached_property
    def index(self) -> dict[str, int]:
        return {w: i for i, w in enumerate(self.words)}

    @property
    def size(self) -> int:
        return len(self.words)

    def __len__(self) -> int:
        return len(self.words)

    def word_id(self, word: str) -> int:
        return self.index.get(word, UNK)

    def encode(self, text: str, max_len: int) -> tuple[np.ndarray, np.ndarray]:
        """``(ids [max_len] int32, mask [max_len] bool)``: BOS words EOS, PAD after.

        Text longer than ``max_len − 2`` words is truncated (EOS is kept).
        """
        if max_len < 2:
            raise ValueError(f"max_len must be >= 2 (BOS and EOS), got {max_len}")
        body = [self.word_id(w) for w in tokenize(text)][: max_len - 2]
        seq = [BOS, *body, EOS]
        ids = np.full((max_len,), PAD, np.int32)
        ids[: len(seq)] = seq
        return ids, np.arange(max_len) < len(seq)

    def decode(self, ids, mask=None) -> str:
        """Text of ``ids`` [N] (rows where ``mask`` is False skipped); stops at EOS."""
        ids = np.asarray(ids).reshape(-1)
        keep = np.ones(ids.shape, bool) if mask is None else np.asarray(mask).reshape(-1)
        words = []
        for i, k in zip(ids.tolist(), keep.tolist(), strict=True):
            if not k or i in (PAD, BOS):
                continue
            if i == EOS:
                break
            words.append(self.words[i] if 0 <= i < len(self.words) else SPECIALS[UNK])
        return detokenize(words)


def build_vocabulary_from_texts(texts, max_size: int = 512, min_count: int = 1) -> Vocabulary:
    """The ``max_size − 4`` most frequent words of ``texts`` (ties alphabetical) + specials."""
    if max_size < len(SPECIALS):
        raise ValueError(f"max_size must be >= {len(SPECIALS)}, got {max_size}")
    counts = collections.Counter(w for t in texts for w in tokenize(t))
    ranked = sorted((w for w, c in counts.items() if c >= min_count and w not in SPECIALS),
                    key=lambda w: (-counts[w], w))
    return Vocabulary(SPECIALS + tuple(ranked[: max_size - len(SPECIALS)]))


@functools.lru_cache(maxsize=1)
def default_vocabulary() -> Vocabulary:
    """Deterministic vocabulary: specials, punctuation, then every template/semantic/common
    word in alphabetical order (multi-word names such as "clock tower" are several words)."""
    words = set(COMMON_WORDS) | set(_VIEW_WORDS) | {"left", "right"}
    for name in interface.CATEGORIES + interface.COLORS:
        words.update(tokenize(name))
    for variants in TEMPLATES.values():
        for t in variants:
            words.update(w for w in tokenize(t.replace("{lm}", "").replace("{dir}", "")))
    words -= set(PUNCT)
    return Vocabulary(SPECIALS + PUNCT + tuple(sorted(words)))


# ----------------------------------------------------------------------------- JAX tables


def _template_rows(variants: tuple[str, ...], vocab: Vocabulary) -> list[list[int]]:
    """Word ids with slot codes per variant, shortest first (stable)."""
    rows = [[SLOT_LM if w == "{lm}" else SLOT_DIR if w == "{dir}" else vocab.index[w]
             for w in t.split()] for t in variants]
    return sorted(rows, key=len)


@functools.lru_cache(maxsize=None)
def family_table(kinds: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stacked templates of several kinds: ``(table [ΣV, L], offsets [K], counts [K])``."""
    groups = [_template_rows(TEMPLATES[k], default_vocabulary()) for k in kinds]
    rows = [r for g in groups for r in g]
    width = max(1, max(len(r) for r in rows))
    table = np.array([r + [PAD] * (width - len(r)) for r in rows], np.int32)
    counts = np.array([len(g) for g in groups], np.int32)
    return table, np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32), counts


def _semantic_tables(vocab: Vocabulary):
    cats = [tokenize(c) for c in interface.CATEGORIES]
    cat_ids = np.array([[vocab.index[w] for w in c] + [PAD] * (2 - len(c)) for c in cats],
                       np.int32)
    col_ids = np.array([vocab.index[c] for c in interface.COLORS], np.int32)
    return cat_ids, cat_ids != PAD, col_ids


_V = default_vocabulary()
_CAT_IDS, _CAT_MASK, _COL_IDS = _semantic_tables(_V)
_DIR_IDS = np.array([_V.index["left"], _V.index["right"]], np.int32)
_A, _AN, _AND = (_V.index[w] for w in _VIEW_WORDS)


def describe(category: jnp.ndarray, color: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Phrase "<colour> <category>" of one object: ``(ids [3] int32, mask [3] bool)``."""
    ids = jnp.concatenate([jnp.asarray(_COL_IDS)[color][None], jnp.asarray(_CAT_IDS)[category]])
    mask = jnp.concatenate([jnp.ones((1,), bool), jnp.asarray(_CAT_MASK)[category]])
    return ids, mask


_NEXT = _V.index["next"]


def with_next(phrase: tuple[jnp.ndarray, jnp.ndarray], repeat) -> tuple[jnp.ndarray, jnp.ndarray]:
    """``(ids [..., 3], mask [..., 3])`` -> ``[..., 4]``: "next <colour> <category>" where
    ``repeat`` [...] (a landmark of the same pair was passed before), else the phrase as is."""
    ids, mask = phrase
    nxt = jnp.full(ids.shape[:-1] + (1,), _NEXT, jnp.int32)
    return (jnp.concatenate([nxt, ids], -1),
            jnp.concatenate([jnp.asarray(repeat, bool)[..., None], mask], -1))


def render(kinds: str | tuple[str, ...], variant: jnp.ndarray | int,
           lm: tuple[jnp.ndarray, jnp.ndarray] | None = None,
           direction: jnp.ndarray | int = LEFT,
           which: jnp.ndarray | int = 0) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Expand one template into ``(ids [3·L], valid [3·L])`` (L = longest template).

    ``kinds`` (static) names one clause kind or a family; ``which`` (traced) picks
    the kind in the family and ``variant`` (any int ≥ 0, taken modulo the kind's
    count; 0 = shortest) its phrasing. ``lm`` is a :func:`describe` phrase for
    ``{lm}`` (or any ``(ids [W], mask [W])`` phrase, e.g. :func:`with_next`'s W = 4: the
    buffer is then ``[W·L]``); ``direction`` LEFT/RIGHT fills ``{dir}``.
    """
    kinds = (kinds,) if isinstance(kinds, str) else tuple(kinds)
    table, offsets, counts = (jnp.asarray(a) for a in family_table(kinds))
    which = jnp.asarray(which, jnp.int32)
    row = table[offsets[which] + jnp.mod(jnp.asarray(variant, jnp.int32), counts[which])]
    lm_ids, lm_mask = lm if lm is not None else (jnp.zeros(3, jnp.int32), jnp.zeros(3, bool))
    dir_id = jnp.asarray(_DIR_IDS)[direction]
    zeros = jnp.zeros_like(row)
    pad = [zeros] * (lm_ids.shape[-1] - 1)
    single = jnp.stack([jnp.where(row == SLOT_DIR, dir_id, row), *pad], -1)
    single_ok = jnp.stack([row != PAD, *(z != 0 for z in pad)], -1)
    is_lm = (row == SLOT_LM)[:, None]
    ids = jnp.where(is_lm, lm_ids[None, :], single)
    valid = jnp.where(is_lm, lm_mask[None, :], single_ok)
    return ids.reshape(-1), valid.reshape(-1)


def instruction(variants: jnp.ndarray | None, open_kind, move_kind, move_dir, move_lm,
                move_valid, goal_kind, goal_lm, max_len: int, start_turn=None):
    """Tokens of a route instruction: opening, one clause per sub-goal, goal clause, ".".

    open_kind [] index into OPEN_KINDS; move_kind [G] into MOVE_KINDS, move_dir [G]
    LEFT/RIGHT (turn direction or side of the passed landmark), move_lm
    (ids [G, W], mask [G, W]) and move_valid [G] per sub-goal; goal_kind [] into
    GOAL_KINDS, goal_lm (ids [W], mask [W]) (W = 3 for :func:`describe`, 4 for
    :func:`with_next`). ``variants`` [2G+3] int ≥ 0 pick the
    phrasings (opening, G connectors, G moves, goal connector, goal); None = all
    shortest. Clauses are joined by "then" connectors. ``start_turn`` [] int (START_AHEAD,
    START_LEFT, START_RIGHT or START_AROUND) prefixes the opening with the turn out of the
    start heading ("turn left and ...", in the opening's variant; nothing for START_AHEAD);
    None leaves the grammar without it. Returns :func:`pack`'s ``(ids [max_len], mask,
    needed)``.
    """
    g = move_kind.shape[0]
    var = jnp.zeros((2 * g + 3,), jnp.int32) if variants is None else variants
    pieces = []
    if start_turn is not None:
        turn = jnp.asarray(start_turn, jnp.int32)
        ids, ok = render(START_KINDS, var[0], direction=jnp.where(turn == START_RIGHT, RIGHT, LEFT),
                         which=(turn == START_AROUND).astype(jnp.int32))
        pieces.append((ids, ok & (turn != START_AHEAD)))
    pieces.append(render(OPEN_KINDS, var[0], which=open_kind))
    con = jax.vmap(lambda v: render("then", v))(var[1:1 + g])
    mov = jax.vmap(lambda v, i, mk, d, k: render(MOVE_KINDS, v, (i, mk), d, k))(
        var[1 + g:1 + 2 * g], move_lm[0], move_lm[1], move_dir, move_kind)
    both = jnp.concatenate([con[0], mov[0]], -1).reshape(-1)
    both_ok = (jnp.concatenate([con[1], mov[1]], -1) & move_valid[:, None]).reshape(-1)
    pieces.append((both, both_ok))
    pieces.append(render("then", var[2 * g + 1]))
    pieces.append(render(GOAL_KINDS, var[2 * g + 2], goal_lm, which=goal_kind))
    pieces.append(render("end", 0))
    return pack(pieces, max_len)


def pack(pieces, max_len: int) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Pack ``[(ids [L_i], valid [L_i]), ...]`` into BOS body EOS.

    Returns ids [max_len] int32, mask [max_len] bool and ``needed`` [] int32, the
    length the untruncated sequence would take (``needed <= max_len`` iff it fits).
    """
    ids = jnp.concatenate([jnp.asarray(p[0], jnp.int32) for p in pieces])
    valid = jnp.concatenate([jnp.asarray(p[1], bool) for p in pieces])
    pos = jnp.cumsum(valid) - 1 + 1  # slot after BOS
    keep = valid & (pos < max_len - 1)
    out = jnp.full((max_len,), PAD, jnp.int32).at[0].set(BOS)
    out = out.at[jnp.where(keep, pos, max_len)].set(ids, mode="drop")
    n = jnp.sum(valid).astype(jnp.int32)
    n_body = jnp.minimum(n, max_len - 2)
    out = out.at[n_body + 1].set(EOS)
    return out, jnp.arange(max_len) <= n_body + 1, n + 2


def describe_view(categories: jnp.ndarray, colors: jnp.ndarray, mask: jnp.ndarray,
                  max_len: int, key: jax.Array) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Description of the visible landmarks, e.g. "a red fountain and a blue clock tower".

    categories, colors, mask [S]; objects appear in a random order (``key``) and
    whole objects that do not fit ``max_len`` are dropped. No visible object gives
    "only plain buildings". Returns ``(ids [max_len] int32, mask [max_len] bool)``.
    """
    k_order, k_prefix = jax.random.split(key)
    s = categories.shape[0]
    order = jnp.argsort(jnp.where(mask, jax.random.uniform(k_order, (s,)), 2.0))
    cat, col, vis = categories[order], colors[order], mask[order]
    d_ids, d_mask = jax.vmap(describe)(cat, col)  # [S, 3]
    article = jnp.where(col == interface.COLORS.index("orange"), _AN, _A)
    first = jnp.arange(s) == 0
    block = jnp.concatenate([jnp.stack([jnp.full((s,), _AND), article], -1), d_ids], -1)
    block_ok = jnp.concatenate([jnp.stack([~first, jnp.ones((s,), bool)], -1), d_mask], -1)
    prefix = render("view", jax.random.randint(k_prefix, (), 0, len(TEMPLATES["view"])))
    n_prefix = jnp.sum(prefix[1])
    lens = jnp.sum(block_ok, -1)
    fits = n_prefix + jnp.cumsum(lens) + 2 <= max_len
    take = vis & fits  # visible objects come first, so this is a prefix
    any_obj = jnp.any(take)
    empty = render("view_empty", 0)
    ids, out_mask, _ = pack([(prefix[0], prefix[1] & any_obj),
                             (block.reshape(-1), (block_ok & take[:, None]).reshape(-1)),
                             (empty[0], empty[1] & ~any_obj)], max_len)
    return ids, out_mask
