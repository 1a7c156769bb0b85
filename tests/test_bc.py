"""BC loss: inflection weighting against hand-computed numbers."""

import math

import jax.numpy as jnp
import numpy as np
from flax import struct

from s2d_jax.rl import bc


@struct.dataclass
class _Carry:
    instr_emb: jnp.ndarray  # [] (the replay hands it to perceive; unused here)


class _LogitPolicy:
    """A stand-in policy whose logits are the recorded 'observation' times the parameter,
    computed as its perception (what the replay runs for all frames before its scan)."""

    def initial_carry(self, params, obs):
        return _Carry(jnp.zeros(()))

    def perceive(self, params, obs, instr_emb, view=None):
        return obs["logits"] * params

    def step(self, params, carry, obs, view=None, perceived=None):
        if perceived is None:
            perceived = self.perceive(params, obs, carry.instr_emb, view)
        return carry, perceived, None


def test_inflection_weights_by_hand():
    # labels over T = 5 for B = 2: [F, F, L, L, STOP] and [STOP, ...] (0 = STOP, 1 = F, 2 = L)
    labels = jnp.array([[1, 0], [1, 0], [2, 0], [2, 0], [0, 0]])
    w = bc.inflection_weights(labels, 3.0)
    # column 0 changes at t = 0 (always), 2 (F -> L) and 4 (L -> STOP); column 1 only at t = 0
    np.testing.assert_array_equal(np.asarray(w), [[3, 3], [1, 1], [3, 1], [1, 1], [3, 1]])
    np.testing.assert_array_equal(np.asarray(bc.inflection_weights(labels, 1.0)), 1.0)


def test_weighted_bc_loss_by_hand():
    # T = 3, B = 1, A = 2; labels 0, 0, 1. Step logits [0, 0], [ln 3, 0], [0, 0]:
    # nll = ln 2, ln(4/3), ln 2. Weights with ι = 3: 3, 1, 3 (t = 0 and the 0 -> 1 change).
    logits = jnp.array([[[0.0, 0.0]], [[math.log(3.0), 0.0]], [[0.0, 0.0]]])
    labels = jnp.array([[0], [0], [1]])
    mask = jnp.ones((3, 1), bool)
    ln2, ln43 = math.log(2.0), math.log(4.0 / 3.0)
    loss, m = bc.bc_loss(_LogitPolicy(), jnp.float32(1.0), {"logits": logits}, labels, mask,
                         inflection_weight=3.0)
    assert abs(float(loss) - (3 * ln2 + ln43 + 3 * ln2) / 7) < 1e-5  # 0.63523
    plain, _ = bc.bc_loss(_LogitPolicy(), jnp.float32(1.0), {"logits": logits}, labels, mask)
    assert abs(float(plain) - (2 * ln2 + ln43) / 3) < 1e-5  # 0.55799
    # accuracy stays unweighted: argmax is 0 at every step (ties -> 0), right at t = 0, 1
    assert abs(float(m["bc/accuracy"]) - 2 / 3) < 1e-6
    # a masked step carries no weight: masking t = 2 leaves (3 ln 2 + ln 4/3) / 4
    loss_m, _ = bc.bc_loss(_LogitPolicy(), jnp.float32(1.0), {"logits": logits}, labels,
                           mask.at[2].set(False), inflection_weight=3.0)
    assert abs(float(loss_m) - (3 * ln2 + ln43) / 4) < 1e-5
