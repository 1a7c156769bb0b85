"""The full S2D policy: ``step(params, carry, obs) -> (carry, logits, aux)``.

One step (paper §3.3-3.4): f_base = CNN(I_t); φ of every proposal and grounding box from
D_t; f̂ (grounding); graph update from q̂_t; h_t = LN(f̂ + MHA(f̂, U_t)); node embeddings
written from h_t; DTA over the buffer B_t of frames τ < t (h̃_t, key frames, prompt,
m_t); LOC (stagnation, frontier v*, e_loc); logits = head(Fuse_dec(h̃, m, e_loc, H_tok));
finally frame t (h_t, q̂_t, its grounding tuples with φ) is pushed into the buffer.

Node embeddings: a visited node gets W_node h_t (rewritten on every visit); a frontier
opened at step t gets W_node h_t + b_j, a learned bias of its primitive j (forward,
left, right). Nodes opened this step enter the GCN with a zero embedding (their geometry
and flags are still seen) and receive their embedding right after h_t.

The policy knows the env only through its static ``interface.EnvSpec`` (action count,
camera, perception capacities) and reads only ``interface.Observation``s.
"""

from __future__ import annotations

from dataclasses import dataclass

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from s2d_jax.configs import ModelConfig, check_model_env
from s2d_jax.interface import EnvSpec, Observation
from s2d_jax.models import dta as dta_lib
from s2d_jax.models import loc as loc_lib
from s2d_jax.models import topology as topo
from s2d_jax.models.decoder import Decoder
from s2d_jax.models.encoders import DTYPES, TextEncoder, VisionEncoder
from s2d_jax.models.grounding import GroundingModule, spatial_encoding_batch


@struct.dataclass
class PolicyCarry:
    """instr_tok [N, d], instr_mask [N], instr_emb [d] (once per episode); hist (last H
    frames); graph (topology); loc_ring [Δ] explored counts; t [] steps taken."""

    instr_tok: jax.Array
    instr_mask: jax.Array
    instr_emb: jax.Array
    hist: dta_lib.HistoryBuffer
    graph: topo.GraphState
    loc_ring: jax.Array
    t: jax.Array


class S2DNet(nn.Module):
    """All learned parts of the policy; methods ``encode_instruction`` and ``step``."""

    model_cfg: ModelConfig
    spec: EnvSpec

    def setup(self):
        c, spec = self.model_cfg, self.spec
        dt = DTYPES[c.compute_dtype]
        self.vision = VisionEncoder(c.d_h, c.cnn_width, dtype=dt)
        self.text = TextEncoder(c.vocab_size, c.d_h, c.num_heads, c.text_layers, dtype=dt)
        self.grounding = GroundingModule(c.d_h, c.semantic_enhancement, dtype=dt)
        self.topology = topo.TopologyFusion(c.d_h, c.num_heads, spec.d_sens, dtype=dt)
        self.node_proj = nn.Dense(c.d_h, use_bias=False, dtype=dt)
        self.frontier_bias = self.param("frontier_bias", nn.initializers.normal(0.1),
                                        (3, c.d_h))
        self.dta = dta_lib.DTAModule(c.d_h, c.key_frames, c.prompt_len, c.lm_dim, c.lm_layers,
                                     c.num_heads, spec.d_sens, c.dta, c.sparse_grounding,
                                     dtype=dt, history_agg=c.history_agg)
        self.loc = loc_lib.LocModule(c.d_h, spec.d_sens, c.loc_eps, c.loc, dtype=dt)
        self.decoder = Decoder(spec.num_actions, c.num_heads, c.decoder_layers, dtype=dt)

    def encode_instruction(self, tokens, mask):
        """tokens [N], mask [N] -> (H_tok [N, d], ē [d])."""
        return self.text(tokens, mask.astype(bool))

    def perceive(self, obs: Observation, e_bar, view=None):
        """The part of a step that reads no carry but the episode's instruction embedding
        ē [d_h]: (f̂ [d_h], η [K], φ [K+M, 5], φ valid [K+M]) of the view (paper §3,
        "Fine-grained semantic and spatial enhancement": f^base from ψ_I, p = φ(b, D, C)
        of Eq. spatial_encode, the relevance η and f̂ = LN(W_g f^base + Σ η W_o [v‖p])).
        A replay over recorded frames computes it for all of them at once, outside its
        sequential scan (rl/bc.py, ``replay_from``)."""
        # Named scopes label each part's kernels in profiles (experiments/profile.py).
        with jax.named_scope("vision"):
            f_base = self.vision(obs.rgb)
        k = obs.proposals.box.shape[0]
        with jax.named_scope("spatial_encoding"):
            phi, phi_ok = view_geometry(self.spec, obs) if view is None else view
        with jax.named_scope("grounding"):
            f_hat, eta = self.grounding(f_base, e_bar, obs.proposals.desc, phi[:k], phi_ok[:k],
                                        obs.proposals.valid.astype(bool))
        return f_hat, eta, phi, phi_ok

    def step(self, carry: PolicyCarry, obs: Observation, view=None, perceived=None):
        c = self.model_cfg
        e_bar = carry.instr_emb
        k = obs.proposals.box.shape[0]
        if perceived is None:
            perceived = self.perceive(obs, e_bar, view)
        f_hat, eta, phi, phi_ok = perceived
        with jax.named_scope("graph_update"):
            spec = self.spec
            graph, f_idx, f_new = topo.update_graph(
                carry.graph, obs.pose_est, obs.depth, spacing=c.node_spacing,
                bearings=topo.frontier_bearings(c.frontier_bearing_deg), fov_deg=spec.fov_deg,
                pitch_deg=spec.pitch_deg, d_sens=spec.d_sens)
        with jax.named_scope("topology"):
            h_t = self.topology(f_hat, graph, obs.pose_est)
            node_e = self.node_proj(h_t)
            graph = topo.write_embeddings(graph, node_e, node_e[None] + self.frontier_bias,
                                          f_idx, f_new)
        with jax.named_scope("dta"):
            h_tilde, m_t, alpha, key_idx, key_valid, prompt, query = self.dta(
                h_t, e_bar, carry.hist, obs.pose_est, carry.t)
        with jax.named_scope("loc"):
            ring, stagnant = loc_lib.stagnation_update(carry.loc_ring, carry.t,
                                                       topo.explored_count(graph))
            e_loc, loc_active, loc_target = self.loc(graph, e_bar, obs.pose_est, stagnant)
        with jax.named_scope("decoder"):
            logits = self.decoder(h_tilde, h_t, m_t, e_loc, carry.instr_tok, carry.instr_mask)
        g = obs.grounding
        # key_step: the key frames' times τ, read from the buffer DTA read (before this
        # step's push, which may overwrite a key frame's slot); which frame a slot holds
        # depends on the retention rule
        key_step = carry.hist.step[key_idx]
        with jax.named_scope("history_push"):
            hist = dta_lib.push_history(carry.hist, carry.t, h_t, obs.pose_est, g.category,
                                        g.color, phi[k:], phi_ok[k:], g.valid.astype(bool),
                                        query if c.history_retention == "relevance" else None,
                                        c.history_recent)
        carry = carry.replace(hist=hist, graph=graph, loc_ring=ring, t=carry.t + 1)
        aux = {"alpha": alpha, "key_idx": key_idx, "key_valid": key_valid,
               "key_step": key_step, "eta": eta,
               "loc_active": loc_active, "loc_stagnant": stagnant, "loc_target": loc_target,
               "prompt": prompt, "num_nodes": graph.count, "phi": phi, "phi_ok": phi_ok}
        return carry, logits, aux

    def init_all(self, obs: Observation):
        tok, e_bar = self.encode_instruction(obs.tokens, obs.token_mask)
        carry = empty_carry(self.model_cfg, obs, tok, e_bar)
        return self.step(carry, obs)


def view_geometry(spec: EnvSpec, obs: Observation):
    """φ of this view's boxes, proposals then grounding outputs: (p [K+M, 5], valid [K+M]).

    Parameter-free (boxes and depth only), so a replay can take it from the rollout's
    ``aux["phi"], aux["phi_ok"]`` instead of recomputing the per-view depth sort."""
    boxes = jnp.concatenate([obs.proposals.box, obs.grounding.box]).astype(jnp.float32)
    return spatial_encoding_batch(boxes, obs.depth, spec.fov_deg, spec.d_sens, spec.pitch_deg)


def empty_carry(c: ModelConfig, obs: Observation, instr_tok, instr_emb) -> PolicyCarry:
    dt = DTYPES[c.compute_dtype]
    return PolicyCarry(
        instr_tok=instr_tok.astype(dt), instr_mask=obs.token_mask.astype(bool),
        instr_emb=instr_emb.astype(dt),
        hist=dta_lib.init_history(c.history, c.d_h, obs.grounding.category.shape[0], dt),
        graph=topo.init_graph(c.max_nodes, c.d_h, dt, spill=c.stagnation_window),
        loc_ring=loc_lib.init_ring(c.stagnation_window), t=jnp.zeros((), jnp.int32))


@dataclass(frozen=True)
class S2DPolicy:
    """Static configuration only; params and carry flow through the arguments."""

    model_cfg: ModelConfig
    spec: EnvSpec

    @property
    def net(self) -> S2DNet:
        return S2DNet(self.model_cfg, self.spec)

    @property
    def num_actions(self) -> int:
        return self.spec.num_actions

    def _check_obs(self, obs: Observation) -> None:
        """The observation has the spec's shapes (then ``check_model_env``'s prompt rule,
        run on the spec by ``make_policy``, holds for its M grounding rows too)."""
        s = self.spec
        want = {"rgb": ((s.image_height, s.image_width, 3), obs.rgb.shape),
                "proposals.box": ((s.k_max, 4), obs.proposals.box.shape),
                "grounding.box": ((s.m_max, 4), obs.grounding.box.shape)}
        for name, (shape, got) in want.items():
            if got != shape:
                raise ValueError(f"Observation.{name} has shape {got}; the EnvSpec says "
                                 f"{shape} (pass one unbatched obs of the env the policy "
                                 "was made for)")

    def init(self, key: jax.Array, obs: Observation):
        """Parameters (a pytree of float32 arrays) from one unbatched observation."""
        self._check_obs(obs)
        return self.net.init(key, obs, method=S2DNet.init_all)["params"]

    def initial_carry(self, params, obs: Observation) -> PolicyCarry:
        """Episode start: encodes the instruction once; empty history, graph and LOC ring."""
        tok, e_bar = self.net.apply({"params": params}, obs.tokens, obs.token_mask,
                                    method=S2DNet.encode_instruction)
        return empty_carry(self.model_cfg, obs, tok, e_bar)

    def perceive(self, params, obs: Observation, instr_emb, view=None):
        """-> (f̂ [d_h], η [K], φ [K+M, 5], φ valid [K+M]) of one view under the instruction
        embedding ``instr_emb`` [d_h] (``S2DNet.perceive``): what ``step`` computes from the
        view before it reads the carry's history and graph."""
        chex.assert_rank(obs.rgb, 3)
        return self.net.apply({"params": params}, obs, instr_emb, view,
                              method=S2DNet.perceive)

    def step(self, params, carry: PolicyCarry, obs: Observation, view=None, perceived=None):
        """-> (carry, logits [A] float32, aux dict).

        ``view``: optional ``(aux["phi"], aux["phi_ok"])`` of an earlier step on the same
        ``obs`` (``view_geometry``); the result is the same, without recomputing them.
        ``perceived``: optional ``perceive(params, obs, carry.instr_emb, view)``, computed
        ahead (the same result; ``view`` is then unused)."""
        chex.assert_rank(obs.rgb, 3)
        return self.net.apply({"params": params}, carry, obs, view, perceived,
                              method=S2DNet.step)


def make_policy(model_cfg: ModelConfig, spec: EnvSpec) -> S2DPolicy:
    """The S2D policy for an env of ``spec`` (the simulator builds it: ``spec_from_config``)."""
    check_model_env(model_cfg, fov_deg=spec.fov_deg, m_max=spec.m_max)  # model-env rules
    return S2DPolicy(model_cfg, spec)


def policy_step_batched(policy: S2DPolicy, params, carry: PolicyCarry, obs: Observation):
    """vmap of ``policy.step`` over a leading batch axis of carry and obs (params shared)."""
    return jax.vmap(policy.step, in_axes=(None, 0, 0))(params, carry, obs)


def initial_carry_batched(policy: S2DPolicy, params, obs: Observation) -> PolicyCarry:
    """vmap of ``policy.initial_carry`` over a leading batch axis of obs (params shared)."""
    return jax.vmap(policy.initial_carry, in_axes=(None, 0))(params, obs)


def param_count(params) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(params)))
