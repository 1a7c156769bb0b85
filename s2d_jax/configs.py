"""Typed, frozen configuration: the one source of truth for every knob.

Two kinds of configuration (DESIGN.md §1.2):

* static structure (shapes, counts, table choices, ablation switches, learning rates and
  their schedules, GRPO's γ and ε_A) lives in frozen dataclasses that are hashable and
  closed over by ``jax.jit``: a new value compiles new programs;
* continuous knobs are traced pytree leaves, so a sweep over them is a ``vmap`` rather
  than a recompile: ``NoiseParams`` (an argument of the evaluation and reset functions)
  and ``RewardParams`` with ``GRPOConfig.clip_eps``, ``.beta`` and ``.temperature``, which the
  trainer passes to its compiled GRPO step as ``rl.grpo_step.GRPOKnobs`` (the config
  holds their default values). ``rl.train.static_config`` names, for the trainer, the
  fields its programs are built from.

The run's seed, cadences and evaluation section are read by the Python loop only
(``s2d_jax.experiment``); no compiled step sees them.

Presets are looked up by name with :func:`preset`; overrides are applied with
:func:`apply_overrides`, which names the offending key on bad input.

Every rule on a field's range or closed set of values lives here, once, in the
``__post_init__`` of the dataclass that owns the field (rules that relate two sections
in :meth:`TrainConfig.__post_init__` and :func:`check_model_env`): a config that exists is
valid, so a bad ``--set`` stops before any work starts, with one message naming the field.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import typing
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np
from flax import struct

ACTION_PRESETS = ("openfly", "aerialvln")
DYNAMICS = ("kinematic", "mjx")
PROTOCOLS = ("openfly", "aerialvln")
SPLITS = ("train", "val_seen", "val_unseen", "test")  # the split table: envs/splits.py
COMPUTE_DTYPES = ("float32", "bfloat16")  # models.encoders.DTYPES maps them to jnp dtypes
GRPO_REPLAYS = ("recurrent", "stored")  # see GRPOConfig.replay and rl/bc.stored_logits
SEMANTIC_REWARDS = ("delta", "absolute")  # see TrainConfig.semantic_reward
PATH_REWARDS = ("step", "episode")  # see TrainConfig.path_reward
HISTORY_AGGS = ("mean", "none")  # see ModelConfig.history_agg
HISTORY_RETENTIONS = ("recent", "relevance")  # see ModelConfig.history_retention
PERCEPTION_MODES = ("learned", "oracle")  # see TrainConfig.perception
GRAVITY = 9.81  # m/s²


def _require(ok: bool, where: str, want: str, got) -> None:
    """One clear ``ValueError`` naming the field ``where`` (``Class.field``)."""
    if not ok:
        raise ValueError(f"{where} must be {want}, got {got!r}")


def _one_of(value, choices, where: str) -> None:
    _require(value in choices, where, f"one of {choices}", value)


def _positive(obj, names: str) -> None:
    for name in names.split():
        _require(getattr(obj, name) > 0, f"{type(obj).__name__}.{name}", "positive",
                 getattr(obj, name))


def _at_least(obj, names: str, low) -> None:
    for name in names.split():
        _require(getattr(obj, name) >= low, f"{type(obj).__name__}.{name}", f">= {low}",
                 getattr(obj, name))


def _in_range(obj, name: str, lo, hi, closed=(True, True)) -> None:
    v = getattr(obj, name)
    ok = (v >= lo if closed[0] else v > lo) and (v <= hi if closed[1] else v < hi)
    brackets = ("[" if closed[0] else "(") + f"{lo}, {hi}" + ("]" if closed[1] else ")")
    _require(ok, f"{type(obj).__name__}.{name}", f"in {brackets}", v)


def loop_radius(freq: float, damping: float, dt: float) -> float:
    """Spectral radius of a PD-controlled double integrator under MuJoCo's
    semi-implicit Euler step (ω' = ω + dt·α(θ, ω), θ' = θ + dt·ω'); < 1 is stable."""
    a = freq * dt
    step = np.array([[1 - 2 * damping * a, -freq * a], [dt * (1 - 2 * damping * a), 1 - a * a]])
    return float(np.max(np.abs(np.linalg.eigvals(step))))

# ----------------------------------------------------------------------------- env


@dataclass(frozen=True)
class SceneConfig:
    """Procedural city on a street grid (static).

    Street centre lines run at x = i·pitch and y = j·pitch for i, j in
    [0, grid]; blocks fill the squares between them, leaving ``street_width``
    free. Intersections are the (grid+1)² crossings.
    """

    num_objects: int = 64  # S_max: padded number of boxes
    grid: int = 4  # blocks per side
    block_size: float = 40.0  # m, side of a block
    street_width: float = 20.0  # m, free width of a street
    min_building_height: float = 8.0
    max_building_height: float = 60.0
    num_landmarks: int = 20  # landmark objects placed at block corners
    landmark_distractor_frac: float = 0.5
    setback: float = 1.0  # m, every box keeps this gap to its block (and quadrant) edges
    empty_lot_frac: float = 0.15  # probability that a building lot stays empty

    def __post_init__(self):
        lots = 4 * self.grid**2
        _at_least(self, "grid", 1)
        _in_range(self, "num_landmarks", 1, lots)
        _at_least(self, "num_objects", max(self.num_landmarks, self.grid**2 + 1))
        _positive(self, "street_width min_building_height")
        _at_least(self, "setback", 0.0)
        _require(self.block_size > 4.0 * self.setback + 2.0, "SceneConfig.block_size",
                 f"> 4 setback + 2 = {4.0 * self.setback + 2.0} m (room for lots)",
                 self.block_size)
        _at_least(self, "max_building_height", self.min_building_height)
        _in_range(self, "landmark_distractor_frac", 0.0, 1.0)
        _in_range(self, "empty_lot_frac", 0.0, 1.0, (True, False))

    @property
    def pitch(self) -> float:
        return self.block_size + self.street_width


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera (static). Square pixels, principal point at the centre."""

    width: int = 32
    height: int = 32
    fov_deg: float = 90.0  # horizontal field of view
    pitch_deg: float = 0.0  # positive looks down
    d_sens: float = 100.0  # m, sensor range; depth >= d_sens means no return
    object_chunk: int = 8  # ray caster: boxes tested per scan step (speed knob only)

    def __post_init__(self):
        _require(self.width > 0 and self.height > 0, "CameraConfig.width/height",
                 "positive (resolution must be positive)", (self.width, self.height))
        _in_range(self, "fov_deg", 0.0, 180.0, (False, False))
        _in_range(self, "pitch_deg", -90.0, 90.0)
        _positive(self, "d_sens")
        _at_least(self, "object_chunk", 1)


@dataclass(frozen=True)
class PerceptionConfig:
    """Simulated detector / grounding stand-ins (static shapes)."""

    k_max: int = 8  # K_max detector proposals per view
    m_max: int = 4  # M_max grounding outputs per view
    min_pixels: int = 2  # an object needs this many pixels to be proposed

    def __post_init__(self):
        _at_least(self, "k_max m_max min_pixels", 1)


@dataclass(frozen=True)
class UAVConfig:
    """MJX quadrotor and its cascaded controller (static)."""

    mass: float = 1.5  # kg
    arm: float = 0.2  # m, rotor arm length
    physics_dt: float = 0.05  # s, MJX timestep (20 Hz physics and control)
    substeps: int = 44  # physics steps per action (2.2 s of flight)
    yaw_torque_coeff: float = 0.016  # rotor drag torque per newton of thrust
    max_thrust: float = 15.0  # N per rotor
    max_speed: float = 8.0  # m/s, velocity command saturation
    inertia_xy: float = 0.015  # kg m², roll/pitch principal inertia
    inertia_z: float = 0.027  # kg m², yaw principal inertia
    pos_gain: float = 3.2  # 1/s, linear region of the square-root position law
    max_accel: float = 9.5  # m/s², acceleration the position law plans with
    vel_gain: float = 9.7  # 1/s, velocity-loop gain (desired acceleration per m/s)
    max_tilt_deg: float = 50.0  # tilt limit of the commanded thrust vector
    att_freq: float = 20.6  # rad/s, roll/pitch loop natural frequency
    yaw_freq: float = 7.4  # rad/s, yaw loop natural frequency
    att_damping: float = 0.55  # damping ratio of the attitude loops

    def __post_init__(self):
        _positive(self, "mass arm physics_dt yaw_torque_coeff max_thrust max_speed inertia_xy "
                        "inertia_z pos_gain max_accel vel_gain att_freq yaw_freq att_damping")
        _at_least(self, "substeps", 1)
        _in_range(self, "max_tilt_deg", 0.0, 80.0, (False, False))
        for name in ("att_freq", "yaw_freq"):
            r = loop_radius(getattr(self, name), self.att_damping, self.physics_dt)
            _require(r <= 0.95, f"UAVConfig.{name}", f"a stable loop at physics_dt="
                     f"{self.physics_dt} s and att_damping={self.att_damping} (spectral radius "
                     f"{r:.3f} > 0.95; lower it or the timestep)", getattr(self, name))
        _require(4.0 * self.max_thrust > 1.2 * self.mass * GRAVITY, "UAVConfig.max_thrust",
                 f"> 1.2 m g / 4 = {1.2 * self.mass * GRAVITY / 4:.2f} N per rotor (lift the "
                 f"mass={self.mass} kg with margin)", self.max_thrust)


@dataclass(frozen=True)
class EnvConfig:
    """Navigation environment (static)."""

    preset: str = "openfly"  # action table: "openfly" | "aerialvln"
    protocol: str = "openfly"  # metric protocol: "openfly" | "aerialvln"
    dynamics: str = "kinematic"  # "kinematic" | "mjx"
    max_steps: int = 100
    success_radius: float = 20.0
    terminate_on_collision: bool = False
    collision_margin: float = 1.0  # m, clearance kept from box faces
    scene: SceneConfig = field(default_factory=SceneConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    uav: UAVConfig = field(default_factory=UAVConfig)
    task: "TaskConfig" = field(default_factory=lambda: TaskConfig())

    def __post_init__(self):
        _one_of(self.preset, ACTION_PRESETS, "EnvConfig.preset (unknown action preset)")
        _one_of(self.protocol, PROTOCOLS, "EnvConfig.protocol (unknown protocol)")
        _one_of(self.dynamics, DYNAMICS, "EnvConfig.dynamics (unknown dynamics)")
        _at_least(self, "max_steps", 1)
        _positive(self, "success_radius")
        _at_least(self, "collision_margin", 0.0)
        # Task rules that involve the env's own fields.
        t = self.task
        _require(t.goal_height_above > self.collision_margin + 2.0,
                 "TaskConfig.goal_height_above",
                 f"> collision_margin + 2 m = {self.collision_margin + 2.0}",
                 t.goal_height_above)
        sc = self.scene
        n_dist = min(int(round(sc.landmark_distractor_frac * sc.num_landmarks)),
                     sc.num_landmarks - 1)  # envs/scene.max_duplicates
        _require(t.duplicate_landmarks <= n_dist, "TaskConfig.duplicate_landmarks",
                 f"<= the scene's distractor landmarks = {n_dist}", t.duplicate_landmarks)
        _require(t.min_start_goal >= self.success_radius, "TaskConfig.min_start_goal",
                 f">= EnvConfig.success_radius = {self.success_radius} (no episode starts "
                 "inside the success radius)", t.min_start_goal)


@struct.dataclass
class NoiseParams:
    """Traced sensor-noise knobs; vmap over them for robustness sweeps."""

    image_sigma: jnp.ndarray | float = 0.0  # Gaussian RGB noise (image in [0, 1])
    pose_drift_sigma: jnp.ndarray | float = 0.0  # m (and rad/10) random walk per step
    miss_rate: jnp.ndarray | float = 0.0  # detector miss probability per object
    label_noise: jnp.ndarray | float = 0.0  # prob. a proposal's category is replaced


# ----------------------------------------------------------------------------- tasks


@dataclass(frozen=True)
class TaskConfig:
    """Episodes, routes and instructions (static)."""

    max_subgoals: int = 4  # 1..max_subgoals intermediate sub-goals
    min_subgoals: int = 1
    max_ref_len: int = 128  # R: padded reference path rows
    max_tokens: int = 48  # N: instruction tokens incl. BOS/EOS
    altitude_min: float = 10.0
    altitude_max: float = 30.0
    goal_height_above: float = 6.0  # goal sits this far above the landmark top
    min_start_goal: float = 25.0  # strictly more than the success radius
    num_train_scenes: int = 64
    num_eval_scenes: int = 32
    # Harder tasks (envs/task_rules.py; all off by default, on in the aerialvln presets).
    # duplicate_landmarks: landmarks a city holds that repeat another's category and colour
    # (at most the scene's distractor count); a route landmark is then the first of its
    # pair reached after the previous clause, said "the next ..." when one was passed before.
    duplicate_landmarks: int = 0
    min_repeats: int = 0  # route landmarks an episode must refer to as "the next ..."
    pass_then_turn: bool = False  # every route passes a landmark before turning at a later one
    hide_first_landmark: bool = False  # the first sub-goal's landmark is not in the start views
    # The opening clause's climb or descent (envs/routes.py). 0: the cruise altitude z_c is
    # drawn uniformly in [altitude_min, altitude_max] whatever z₀, so "climb" says nothing of
    # how far and a "level" opening may still hide one vertical step. > 0: "climb" and
    # "descend" mean exactly this many metres and a level opening keeps z₀
    # (z_c ∈ {z₀ − s, z₀, z₀ + s} within the altitude range), so the words decide it.
    stated_climb: float = 0.0
    # The opening also says which way to leave the start (envs/routes.py): "turn left and",
    # "turn right and" or "turn around and" when the route's first leg lies more than 45°
    # from the start heading (left / right: 45°–135°; around: beyond 135°), nothing when it
    # lies within 45°. Without it the start heading is drawn at random and "fly along the
    # road" does not say which way along it: with hide_first_landmark nothing in view says
    # it either, and the first leg is a guess the expert never has to make. Real AerialVLN
    # and OpenFly instructions are written from the start view and say so.
    stated_heading: bool = False

    def __post_init__(self):
        _at_least(self, "duplicate_landmarks min_repeats", 0)
        _require(self.min_repeats == 0 or self.duplicate_landmarks > 0,
                 "TaskConfig.min_repeats", "0 unless duplicate_landmarks > 0", self.min_repeats)
        _require(self.min_repeats <= self.min_subgoals, "TaskConfig.min_repeats",
                 f"<= min_subgoals = {self.min_subgoals}", self.min_repeats)
        _require(not self.pass_then_turn or self.max_subgoals >= 2, "TaskConfig.pass_then_turn",
                 "False unless max_subgoals >= 2 (a pass and a later turn)", self.pass_then_turn)
        _at_least(self, "min_subgoals", 1)
        _at_least(self, "max_subgoals", self.min_subgoals)
        _positive(self, "altitude_min")
        _at_least(self, "altitude_max", self.altitude_min)
        _in_range(self, "stated_climb", 0.0, self.altitude_max - self.altitude_min)
        _at_least(self, "max_tokens", 16)
        _at_least(self, "max_ref_len", 8)
        _at_least(self, "num_train_scenes num_eval_scenes", 1)


# ----------------------------------------------------------------------------- model


@dataclass(frozen=True)
class ModelConfig:
    """S2D policy (static)."""

    d_h: int = 64
    history: int = 8  # H
    key_frames: int = 2  # K_r
    num_heads: int = 4
    decoder_layers: int = 2
    text_layers: int = 1
    vocab_size: int = 512
    max_nodes: int = 64  # V_max of the topology graph
    node_spacing: float = 6.0  # δ, m
    stagnation_window: int = 6  # Δ
    loc_eps: float = 1e-6
    prompt_len: int = 40  # tokens of the serialised structured prompt
    semantic_enhancement: bool = True
    dta: bool = True  # False: history_agg in place of DTA's relevance weights α
    # What the main temporal branch aggregates when dta=False (read only then): "mean", the
    # uniform mean of the valid history; "none", no history term (h̃ = LN(h_t)). Key frames of
    # the sparse grounding branch are still ranked by α in both.
    history_agg: str = "mean"
    # Which H frames the history buffer B_t retains. The paper's DTA weights the full history
    # (§3.3); a fixed buffer of H slots approximates it. "recent": the last H frames (a ring),
    # enough where routes are a few dozen steps (openfly-synth: 28 expert actions). "relevance":
    # once full, a new frame replaces the frame of lowest relevance logit (W_q ē)ᵀ W_h h_τ if
    # it scores at least as high. ē is the instruction's, so the logits are fixed for an
    # episode and the buffer holds the top-H frames of the whole history: the key frames of
    # the sparse grounding branch are exactly the full history's, and α drops only the
    # lowest-weighted tail. Frames the buffer drops are gone from α and the prompt (the
    # topology graph still remembers where the agent flew). On `quick` (8 seeds of BC, one
    # H200) "relevance" gave val_unseen SR 21.1 % against 24.2 %, test 23.8 against 23.8,
    # with longer episodes, 3-4x the LOC firings and collisions: it keeps old landmark
    # frames and loses the last few (docs/RESULTS.md, "DTA's history"). Not yet measured
    # on aerialvln, the long routes it is meant for.
    history_retention: str = "recent"
    # With history_retention="relevance": the newest R frames are always kept (a ring of R
    # slots' worth), the other H - R slots hold the older frames of highest relevance logit,
    # so the policy keeps its last moves beside the episode's landmark frames. 0: all H by
    # relevance. On `quick` (R 4 of H 8, seeds 0 and 2, a 2-core CPU) val_unseen SR 21.1 %
    # against the ring's 25.0 on the same seeds; not yet measured on a card or on aerialvln.
    history_recent: int = 0
    sparse_grounding: bool = True
    loc: bool = True
    compute_dtype: str = "float32"  # "float32" | "bfloat16"
    cnn_width: int = 16  # channels of the first conv of the vision encoder (then 2x, 2x)
    lm_dim: int = 64  # width of the structured-prompt encoder LMEnc
    lm_layers: int = 1
    frontier_bearing_deg: float = 30.0  # left/right motion primitives of the topology graph

    def __post_init__(self):
        _one_of(self.compute_dtype, COMPUTE_DTYPES, "ModelConfig.compute_dtype")
        _one_of(self.history_agg, HISTORY_AGGS, "ModelConfig.history_agg")
        _one_of(self.history_retention, HISTORY_RETENTIONS, "ModelConfig.history_retention")
        _in_range(self, "history_recent", 0, self.history - 1)
        _require(self.history_recent == 0 or self.history_retention == "relevance",
                 "ModelConfig.history_recent", "0 unless history_retention='relevance' (the "
                 "'recent' ring keeps the last H frames anyway)", self.history_recent)
        _require(not self.dta or self.history_agg == "mean", "ModelConfig.history_agg",
                 "'mean' (its default) while dta=True: it names what replaces DTA",
                 self.history_agg)
        _at_least(self, "num_heads history max_nodes stagnation_window decoder_layers "
                        "cnn_width vocab_size", 1)
        _at_least(self, "max_nodes", 2)
        for name in ("d_h", "lm_dim"):
            v = getattr(self, name)
            _require(v > 0 and v % self.num_heads == 0, f"ModelConfig.{name}",
                     f"positive and divisible by num_heads={self.num_heads}", v)
        _in_range(self, "key_frames", 1, self.history)
        _at_least(self, "text_layers lm_layers", 0)
        _positive(self, "node_spacing loc_eps")
        _at_least(self, "frontier_bearing_deg", 0.0)


# ----------------------------------------------------------------------------- training


@struct.dataclass
class RewardParams:
    """Weights and thresholds of the composite reward (paper §3.4), traced: the compiled
    GRPO step takes them as an argument (``GRPOKnobs.reward``), so a new value reuses it.
    The window w (``TrainConfig.reward_window``) and the semantic term's form are static.

    The goal term's radius ε_g is the env's success radius (``EnvConfig.success_radius``),
    as the paper defines it, so it has no field of its own here.
    """

    lam_p: jnp.ndarray | float = 1.0
    lam_g: jnp.ndarray | float = 1.0
    lam_s: jnp.ndarray | float = 0.05
    lam_r: jnp.ndarray | float = 0.05
    lam_c: jnp.ndarray | float = 0.1
    eps_n: jnp.ndarray | float = 1.0
    eps_d: jnp.ndarray | float = 0.5
    delta_r: jnp.ndarray | float = 3.0
    delta_h: jnp.ndarray | float = 2.0
    rho_v: jnp.ndarray | float = 0.9
    mu: jnp.ndarray | float = 0.5
    # Not in the paper: r_col = −λ_col for each blocked move (rl/rewards.py). 0 keeps the
    # paper's composite exactly; the paper's terms charge nothing for a collision.
    lam_col: jnp.ndarray | float = 0.0


@dataclass(frozen=True)
class ClipConfig:
    d_embed: int = 64
    steps: int = 300
    batch: int = 128
    lr: float = 5e-3  # peak of a 10 % warm-up + cosine decay to lr / 10
    temperature: float = 0.25  # fixed InfoNCE temperature (0.07 learns far slower here)
    image_width: int = 16  # channels of the first conv layer of ψ_I
    text_width: int = 64  # token width of ψ_T
    min_pixels: int = 4  # an object is "visible" in a training view from this many pixels
    # Convolutions of the frozen ψ_I inside the reward and the revisit test: "float32" |
    # "bfloat16" (parameters stay float32; pre-training always runs in float32).
    compute_dtype: str = "float32"
    # "" trains ψ_I, ψ_T in the run's clip stage; otherwise the stage loads them, frozen, from
    # pretrained perception: a name shipped in s2d_jax/assets ("quick": the quick preset's)
    # or the path of a NAME_clip.msgpack file (rl/pretrained.py; made by
    # experiments.pretrain_perception). steps, batch and lr then describe nothing run here.
    pretrained: str = ""

    def __post_init__(self):
        _at_least(self, "steps d_embed image_width text_width min_pixels", 1)
        _at_least(self, "batch", 2)
        _positive(self, "lr temperature")
        _one_of(self.compute_dtype, COMPUTE_DTYPES, "ClipConfig.compute_dtype")


@dataclass(frozen=True)
class DetectConfig:
    """Learned detector + grounding head (models/detector.py; trained by rl/detect.py)."""

    width: int = 16  # channels of the detector's first conv (2x at 1/2, 4x at 1/4 resolution)
    d_ground: int = 32  # width of the grounding head's token and proposal embeddings
    steps: int = 300
    batch: int = 32  # rendered views a step
    lr: float = 1e-2  # peak of a 10 % warm-up + cosine decay to lr / 10 (quick: 3e-3 learnt less)
    episodes: int = 128  # pool of train-split episodes whose routes and instructions give views
    score_threshold: float = 0.3  # a centre peak becomes a proposal from this heat score
    grounding_threshold: float = 0.5  # a landmark proposal is grounded from this probability
    landmarks_only: bool = True  # Proposals: landmark detections only (as the oracle's)
    # "" trains the detector in the run's detect stage; otherwise the stage loads it, frozen,
    # from pretrained perception (as ClipConfig.pretrained: a shipped name or a path).
    pretrained: str = ""

    def __post_init__(self):
        _at_least(self, "width d_ground steps batch episodes", 1)
        _require(self.d_ground % 4 == 0, "DetectConfig.d_ground",
                 "a multiple of the grounding head's 4 attention heads", self.d_ground)
        _positive(self, "lr")
        _in_range(self, "score_threshold", 0.0, 1.0, (False, False))
        _in_range(self, "grounding_threshold", 0.0, 1.0, (False, False))


@dataclass(frozen=True)
class BCConfig:
    steps: int = 300
    batch: int = 32
    lr: float = 1e-3
    dagger_beta: float = 0.0  # prob. of executing the policy's action instead of the expert's
    horizon: int = 0  # rollout length for BC (0: env.max_steps); expert episodes end earlier
    # Length of the learning-rate schedule in updates (0: steps). A run may stop before its
    # schedule ends: it then takes the first ``steps`` updates of the longer schedule, at
    # the rates the full-length run would use (the smoke preset below).
    schedule_steps: int = 0
    # How the loss re-evaluates the policy on the expert's trajectory: "recurrent" replays it
    # through its carry from the first frame (T sequential steps, the gradient through the
    # whole history); "stored" lets the policy run beside the expert in the rollout (its own
    # carry, from the current parameters, recorded before each step) and evaluates all T·B
    # steps as one batch, the gradient through the current step only (rl/bc.py). With the
    # policy running anyway, DAgger mixing (dagger_beta > 0) costs nothing extra there.
    replay: str = "recurrent"
    # Inflection weighting (Krantz et al., VLN-CE 2020): a step whose expert action differs
    # from the previous step's (every turn onset and every STOP) weighs this much in the
    # loss. 1.0 is the paper's plain L_BC; rl/bc.py, inflection_weights.
    inflection_weight: float = 1.0
    # Streamed BC: 0 samples ``batch`` fresh episodes every step and rolls them out for the
    # horizon, so the steps after an expert's STOP are padding (a third of them at the
    # quick preset's horizon 40; the gradient then runs through whole episodes).
    # ``chunk`` > 0 keeps ``batch`` episodes running across steps instead: each step rolls
    # every slot on for ``chunk`` actions, trains on them (replay "stored": through the
    # stored carries; "recurrent": truncated BPTT from the carry the chunk started with) and
    # gives a slot whose episode ended a fresh one; an episode runs to its expert's STOP (or
    # env.max_steps), never cut at a horizon. Needs horizon 0 (rl/bc_step.py).
    chunk: int = 0
    # Gaussian RGB noise on BC's training episodes' views (the env's traced
    # NoiseParams.image_sigma, image in [0, 1]), each episode's σ drawn from
    # U[0, image_sigma] as CLIP's and the detector's views draw theirs from U[0, 0.03]: a
    # domain-randomisation augmentation, not in the paper, whose encoders are pre-trained on
    # real images. Ours are trained from scratch on renders: evaluated at σ = 0.1 the quick
    # preset's three-split SR fell from 14.1 to 6.1 % (seeds 0-2), and the full preset's
    # policy falls as far with exact (oracle) detections as with its own, so it is the
    # policy's image encoder that breaks, not the detector (docs/RESULTS.md). With a fixed
    # σ = 0.1 for every episode (the code before σ was drawn), quick seeds 0 and 1 lost 4.7
    # and 6.8 points on clean views and only seed 0 gained under noise ("Robustness of the
    # quick preset"). 0 trains on clean views, as before.
    image_sigma: float = 0.0

    def __post_init__(self):
        _one_of(self.replay, GRPO_REPLAYS, "BCConfig.replay")
        _at_least(self, "steps batch", 1)
        _at_least(self, "horizon schedule_steps chunk", 0)
        if self.chunk > 0:
            _require(self.horizon == 0, "BCConfig.horizon",
                     f"0 with chunk={self.chunk} (a streamed episode runs until the expert "
                     "stops)", self.horizon)
        _at_least(self, "inflection_weight", 1.0)
        _positive(self, "lr")
        _in_range(self, "dagger_beta", 0.0, 1.0)
        _at_least(self, "image_sigma", 0.0)


@dataclass(frozen=True)
class GRPOConfig:
    """GRPO (paper §3.4). Every field is static except ``clip_eps``, ``beta`` and
    ``temperature``: they are the defaults of the step's traced ``GRPOKnobs`` (with
    ``TrainConfig.reward``)."""

    iterations: int = 20
    episodes_per_iter: int = 8  # G
    group_size: int = 8  # M
    epochs: int = 2  # E
    minibatches: int = 2
    lr: float = 3e-4
    clip_eps: float = 0.2
    beta: float = 0.02
    # Sampling temperature τ of the GRPO rollout. The policy GRPO samples and optimises is
    # π_τ = softmax(z / τ) of the policy's logits z: the rollout draws from it, and the
    # ratio, π_old and the KL to π_ref are all taken at the same τ, so the update stays
    # on-policy. τ = 1 is the paper's π_θ. τ < 1 samples closer to the greedy policy that
    # evaluation runs (argmax z, which τ does not change): where the sampled policy rarely
    # succeeds, most groups hold no success and their advantages rank only the dense
    # shaping terms (docs/RESULTS.md, "`quick` with BC 875 × 8 × 32").
    temperature: float = 1.0
    eps_adv: float = 1e-6
    gamma: float = 1.0
    max_grad_norm: float = 1.0
    horizon: int = 0  # training rollout length (0: env.max_steps); evaluation always uses max_steps
    # How the update re-evaluates π_θ on the rollout: "recurrent" replays the policy through
    # its carry from the first frame (exact, T sequential steps); "stored" evaluates every
    # step at once from the carry recorded at rollout time (history and graph from π_old;
    # the gradient flows through the current step only). See rl/bc.py, stored_logits.
    replay: str = "recurrent"
    eval_every: int = 5  # iterations between quick val_unseen evaluations (and the last one)

    def __post_init__(self):
        _at_least(self, "iterations episodes_per_iter epochs minibatches eval_every", 1)
        # A group of one has zero advantage (A = (R − μ) / (σ + ε) = 0): nothing to learn.
        _at_least(self, "group_size", 2)
        _require(self.episodes_per_iter % self.minibatches == 0, "GRPOConfig.episodes_per_iter",
                 f"divisible by minibatches={self.minibatches}", self.episodes_per_iter)
        _positive(self, "lr eps_adv max_grad_norm temperature")
        _in_range(self, "clip_eps", 0.0, 1.0, (False, False))
        _at_least(self, "beta", 0.0)
        _in_range(self, "gamma", 0.0, 1.0, (False, True))
        _at_least(self, "horizon", 0)
        _one_of(self.replay, GRPO_REPLAYS, "GRPOConfig.replay")


@dataclass(frozen=True)
class EvalConfig:
    episodes: int = 64  # per split
    splits: tuple[str, ...] = ("val_seen", "val_unseen", "test")
    # With learned perception, also evaluate the final policy on the simulator's exact
    # detections and grounding: the results' row "S2D, oracle perception (same policy)",
    # the gap the detector costs it. One more evaluation program to compile: on in the GPU
    # presets and the tests' smoke, off by default (and in quick, for its 2-core budget).
    oracle_row: bool = False
    # Evaluate the policy rows in blocks of this many episodes (0: each split at once). A
    # block the size of the in-training evaluation's episodes (min(32, episodes)) runs its
    # already compiled program: on a 2-core CPU that saves the final evaluation's own
    # compile (about 25 s of CPU in the quick preset); on a GPU one call per split is faster.
    block: int = 0

    def __post_init__(self):
        _at_least(self, "episodes", 1)
        _at_least(self, "block", 0)
        _require(self.block == 0 or self.episodes % self.block == 0, "EvalConfig.block",
                 f"0 or a divisor of EvalConfig.episodes ({self.episodes})", self.block)
        _require(isinstance(self.splits, tuple) and len(self.splits) > 0, "EvalConfig.splits",
                 "a non-empty tuple of split names", self.splits)
        for name in self.splits:
            _one_of(name, SPLITS, "EvalConfig.splits (unknown split)")
        _require(len(set(self.splits)) == len(self.splits), "EvalConfig.splits",
                 "free of repeats", self.splits)


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    clip: ClipConfig = field(default_factory=ClipConfig)
    detect: DetectConfig = field(default_factory=DetectConfig)
    bc: BCConfig = field(default_factory=BCConfig)
    grpo: GRPOConfig = field(default_factory=GRPOConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    reward: RewardParams = field(default_factory=RewardParams)
    reward_window: int = 8  # w: revisit window and deviation-counter cap
    log_every: int = 10  # BC steps between log records (GRPO logs every iteration)
    # BC steps between quick val_unseen evaluations, on logged steps (GRPO: grpo.eval_every)
    eval_every: int = 100
    checkpoint_every: int = 50  # BC steps (GRPO: iterations) between checkpoints
    # How r_sem is paid (paper Eq. r_sem; see rl/rewards.py): "delta" pays the change
    # λ_s (cos_{t+1} − cos_t), so its episode sum telescopes to λ_s (cos_T − cos_1) and
    # hovering earns nothing; "absolute" pays λ_s cos_{t+1} every step, as the equation reads.
    semantic_reward: str = "delta"
    # How r_path is paid (paper Eq. r_path; see rl/rewards.py): "step" pays both penalties
    # at every step as the equation reads, so their episode sum grows with the horizon T;
    # "episode" pays them divided by the GRPO horizon T, so the sum stays within
    # −(λ_c + λ_r / (e^μ − 1)) whatever the route's length (the aerialvln presets).
    path_reward: str = "step"
    # Where the policy's proposals and grounding Γ come from (s2d_jax/rl/perception.py):
    # "learned" runs the detector and grounding head the 'detect' stage trains on the
    # rendered RGB inside the rollout; "oracle" takes the simulator's exact labels (the
    # upper bound: Γ then even knows which instances the route uses).
    perception: str = "learned"

    def __post_init__(self):
        _require(isinstance(self.seed, numbers.Integral), "TrainConfig.seed", "an int",
                 self.seed)
        _at_least(self, "reward_window log_every eval_every checkpoint_every", 1)
        _one_of(self.semantic_reward, SEMANTIC_REWARDS, "TrainConfig.semantic_reward")
        _one_of(self.path_reward, PATH_REWARDS, "TrainConfig.path_reward")
        _one_of(self.perception, PERCEPTION_MODES, "TrainConfig.perception")
        check_reward_params(self.reward)
        check_model_env(self.model, fov_deg=self.env.camera.fov_deg,
                        m_max=self.env.perception.m_max)
        for sec in ("bc", "grpo"):
            h = getattr(self, sec).horizon
            _require(h <= self.env.max_steps, f"{sec}.horizon",
                     f"<= env.max_steps = {self.env.max_steps} (0: max_steps)", h)


def check_reward_params(p: RewardParams) -> None:
    """Range rules of the reward knobs that hold plain numbers (traced values pass)."""
    rules = {"lam_p": (0.0, math.inf), "lam_g": (0.0, math.inf), "lam_s": (0.0, math.inf),
             "lam_r": (0.0, math.inf), "lam_c": (0.0, math.inf), "lam_col": (0.0, math.inf),
             "eps_d": (0.0, math.inf),
             "delta_h": (0.0, math.inf), "mu": (0.0, math.inf), "rho_v": (0.0, 1.0)}
    for name in ("eps_n", "delta_r"):
        v = getattr(p, name)
        if isinstance(v, numbers.Real):
            _require(v > 0, f"RewardParams.{name}", "positive", v)
    for name, (lo, hi) in rules.items():
        v = getattr(p, name)
        if isinstance(v, numbers.Real):
            _require(lo <= v <= hi, f"RewardParams.{name}", f"in [{lo}, {hi}]", v)


def check_model_env(c: ModelConfig, *, fov_deg: float, m_max: int) -> None:
    """Rules of ModelConfig that involve the env: its camera's ``fov_deg`` and its
    grounding capacity ``m_max`` (checked by TrainConfig on the EnvConfig and by
    ``models.policy.make_policy`` on the env's ``interface.EnvSpec``)."""
    half_fov = fov_deg / 2
    _require(c.frontier_bearing_deg < half_fov, "ModelConfig.frontier_bearing_deg",
             f"< camera.fov_deg / 2 = {half_fov}", c.frontier_bearing_deg)
    # The structured prompt's fixed layout: BOS, K_r × (6 + 3 M_max), EOS (models/dta.py).
    need = 2 + c.key_frames * (6 + 3 * m_max)
    _require(c.prompt_len >= need, "ModelConfig.prompt_len",
             f">= {need} (2 + key_frames * (6 + 3 * perception.m_max))", c.prompt_len)


# ----------------------------------------------------------------------------- presets

OPENFLY_ENV = EnvConfig()
# openfly-synth as the quick and full presets train and evaluate it: the opening's climb is
# a stated 9 m (three 3 m steps), so that how far to climb is in the words. With z_c drawn
# freely, 68-79 % of the expert's labels along a cloned policy's own path were vertical
# moves (15 % along the expert's route), and DAgger with that expert halved the SR; with
# the climb stated BC alone reached val_unseen SR 14.1-18.8 % over seeds 0-2 against
# 10.9-15.6 % (docs/RESULTS.md, "The quick preset with the climb stated"). The registry's
# "openfly-synth" (OPENFLY_ENV) and the smoke preset keep the rule-free sampler.
OPENFLY_TASK = dataclasses.replace(OPENFLY_ENV.task, stated_climb=9.0)
AERIALVLN_ENV = EnvConfig(
    preset="aerialvln", protocol="aerialvln", max_steps=500,
    task=TaskConfig(max_subgoals=4, min_subgoals=3, max_ref_len=256, max_tokens=64),
    scene=SceneConfig(grid=6, num_objects=96, num_landmarks=32),
)

# The aerialvln-synth benchmark with the harder tasks on (envs/task_rules.py): 4 landmarks
# of a city repeat another's category and colour, every route passes a landmark before it
# turns at a later one, and the first landmark is out of the start views. The opening's
# climb is a fixed 10 m (5 vertical steps), so that how far to climb is in the words: with
# z_c unstated a cloned policy left the route's altitude in its first steps (docs/RESULTS.md,
# "AerialVLN on one NVIDIA H200"). The opening states the turn out of the start heading
# (TaskConfig.stated_heading): with the first landmark hidden, nothing else says which way
# along the street the route begins.
AERIALVLN_TASK = dataclasses.replace(AERIALVLN_ENV.task, duplicate_landmarks=4,
                                     pass_then_turn=True, hide_first_landmark=True,
                                     stated_climb=10.0, stated_heading=True)
# Horizon of BC and GRPO on aerialvln: covers the 95th percentile of the expert's actions
# over train episodes (measured with rl.route_report.expert_steps; README, "AerialVLN").
AERIALVLN_HORIZON = 200
# LOC's stagnation window Δ on aerialvln (steps with no newly explored node before I_loc
# fires, Eq. loc_score): 6, openfly's, and ModelConfig's default. Its 15° turns make a
# right-angle corner 6 steps in place, so at 6 I_loc fires at the expert's own corners:
# flown by the expert (val_unseen, 64 episodes) 9.75 times an episode, 92 % of the 6 steps
# before a firing being turns; at 12 only 0.11 times, as openfly's expert at 6
# (tests/test_loc.py). 12 was the preset's window for that reason, but a trained policy did
# better at 6: one H100, seed 0, stated heading, the same run but for Δ, BC val_unseen SR
# 22.3 % against 18.8 %, after GRPO 19.9 against 15.6, higher on 5 of the 6 split rows
# (docs/RESULTS.md, "AerialVLN with the start's turn stated"). At 6, LOC acts on aerialvln
# as a cue at the end of a turn in place as well as when the agent is stuck.
AERIALVLN_STAGNATION = 6

_PRESETS: dict[str, TrainConfig] = {
    # 2-core CPU (docs/RESULTS.md has the wall clock and the seed range); 32x32 views, d_h 64.
    # BC replays each expert episode through the policy's carry from its first frame (the
    # paper's L_BC, the gradient through the history buffer and DTA), over fresh batches of
    # 8 episodes and a 32-step horizon (the expert's train routes: p50 27 actions, p90 41;
    # a longer route is cut, its first 32 labels kept). What buys SR on a CPU is updates,
    # not episodes: at about one CPU cost (875 x 8 x 32, 700 x 8 x 40, 583 x 12 x 32,
    # 445 x 16 x 32) seeds 0-7 on one H200 gave val_unseen SR 20.9 / 18.6 / 19.5 / 19.8 %
    # (256 episodes a split); 16 episodes at 700 updates gave 23.9 % but cost a 2-core CPU
    # twice the step (docs/RESULTS.md, "BC's budget at the quick size"). A step
    # of 8 x 32 costs 0.75 of one of 8 x 40 on machine D. The notes below were measured at
    # 700 x 8 x 40. On machine D (2-core AMD EPYC) a step cost 0.52 s, as one of the
    # earlier 16 streamed episodes through stored carries did (0.49 s), and over seeds 0-2
    # val_unseen SR after GRPO went from 14.1-25.0 % (mean 19.3) to 23.4-26.6 % (mean 25.5),
    # BC alone from a mean of 20.3 to 25.5 %. That margin is within float order: the same
    # seeds under XLA:CPU's LLVM level 1 gave BC 25.0 / 15.6 / 23.4 % (seed 1 from 29.7), so
    # one seed's SR moves by up to 14 points with the order of its sums (docs/RESULTS.md,
    # "quick at LLVM level 1"). The stored carries cut the gradient at every
    # step, so the history and DTA never learned what to keep: on one H100 the recurrent
    # replay of 16 episodes gave BC 8.3 points more SR over the three splits; truncated at
    # 20-action streamed chunks it gave none on machine D; 500 steps instead of 700 cost
    # val_unseen SR (17.2-23.4 %, mean 20.8, seeds 0-2) and saved 1.5-2 minutes
    # (docs/RESULTS.md, "Recurrent BC in the quick preset"). The detector trains 2,400
    # steps when not pretrained (AP@0.5 0.30 at 1,200, 0.38 at 2,400 on one H100); a
    # detector step costs about 0.05 s on a 2-core Zen. BC weighs the steps where the
    # expert's action changes 3.2 times (inflection weighting, VLN-CE's value: +4.5 points
    # of BC's three-split SR with the stored replay, "Inflection weighting"). DAgger mixing
    # (0.3) cost BC 6-8 points of val_unseen SR. GRPO at this size moves the greedy policy
    # by noise, and lately down: 16 x (4 x 4) gave -6.3 to +6.3 points of val_unseen
    # against BC over seeds 0-2, then -14.1 on seed 0 under XLA:CPU's level-1 float order
    # (its KL to BC 0.07-0.10 by iteration 12); 8 iterations gave -6.2, -3.1 and +1.6 on
    # seeds 0-2 (docs/RESULTS.md, "quick at LLVM level 1"); over seeds 0-7 on one H200
    # (256 episodes a split) +0.6 val_unseen, -0.7 val_seen, -1.0 test: no effect. The
    # stage stays, halved, so that the pipeline a newcomer runs is the paper's; its effect
    # is measured at full.
    # Perception is pretrained, as the paper's CLIP and detectors are: the clip and detect
    # stages load s2d_jax/assets/quick_*.msgpack (quick.json says how they were made: the
    # detector 10,000 x 64 views, CLIP 600 x 128, on the 2-core machine D) instead of
    # spending about 7.5 of a 2-core CPU's minutes on them; the budgets below are what
    # --set clip.pretrained= --set detect.pretrained= trains in the run (README, "What the
    # job does"; docs/RESULTS.md, "Pretrained frozen perception").
    "quick": TrainConfig(
        env=dataclasses.replace(OPENFLY_ENV, task=OPENFLY_TASK),
        clip=ClipConfig(steps=150, batch=64, pretrained="quick"),
        detect=DetectConfig(steps=2400, batch=32, episodes=64,  # episodes = eval.episodes
                            pretrained="quick"),
        # BC's peak learning rate 2e-3 (3e-3 before): over seeds 0-7 on one H200 +1.4 / +2.2
        # / +1.0 points of BC SR (val_unseen / test / val_seen), positive on 17 of 24
        # seed-splits; seeds 0-2 on machine E gave val_unseen SR 24.5 % after GRPO (21.9-26.6)
        # and 29.2 % for BC (25.0-32.8), against 21.4 and 25.0 at 3e-3; seeds 3 and 4 gave
        # 14.1 and 25.0 % (BC 18.8, 25.0), so over seeds 0-4 22.5 % after GRPO, 26.3 % BC
        # (docs/RESULTS.md, "`quick` with BC's learning rate 2e-3"). With the replay's
        # perception ahead of its scan (the same loss, another float order) seeds 0-2 gave
        # 26.5 % (20.3-31.2), BC 25.0; 1,050 steps left BC's five-seed mean at 26.2 % and
        # took up to 9 min 41 s ("`quick` after the replay's perception moved ahead").
        bc=BCConfig(steps=875, batch=8, lr=2e-3, horizon=32, replay="recurrent",
                    inflection_weight=3.2),
        grpo=GRPOConfig(iterations=8, episodes_per_iter=4, group_size=4, epochs=2,
                        minibatches=2, lr=1e-4, horizon=40, eval_every=2),
        eval=EvalConfig(episodes=64, block=32),  # blocks: the quick evaluation's program
        log_every=25, eval_every=175, checkpoint_every=175,
    ),
    # One GPU (learned perception; 4 min 36 s and 5 min 23 s on two fresh H100 machines,
    # commits 9f0f2c6 and 52e39de; docs/PERFORMANCE.md): 64x64 views, d_h 128,
    # H 16. On an H100 a BC step of 64 episodes took 0.103 s, bound by the 40 sequential
    # time steps rather than by the batch, so BC runs half the steps at twice the batch;
    # GRPO takes 2 minibatches for the same reason. BC's episodes run under image noise
    # σ ~ U[0, 0.1]: trained on clean views, seeds 0-2 kept 0.4-2.0 % val_unseen SR at
    # σ = 0.1 (11-29 % at 0.05); with the noise, seed 2 kept 52.3 % at 0.1 and 57.4 % at
    # 0.05, and its clean SR was 62.5 % against 61.3 % (docs/RESULTS.md).
    # Perception is pretrained (s2d_jax/assets/full_*, full.json: the detector 15,000 x 128
    # views, CLIP 3,000 x 256, on one H100 in 403 s; held-out AP@0.5 0.54, grounding
    # recall 0.76-0.81); the budgets below are what --set clip.pretrained= --set
    # detect.pretrained= trains in the run (docs/RESULTS.md, "The full preset with shipped
    # perception").
    "full": TrainConfig(
        env=EnvConfig(camera=CameraConfig(width=64, height=64), task=OPENFLY_TASK),
        model=ModelConfig(d_h=128, history=16, max_nodes=96),
        clip=ClipConfig(steps=1000, batch=256, pretrained="full"),
        detect=DetectConfig(steps=1500, batch=128, episodes=256, pretrained="full"),
        bc=BCConfig(steps=1000, batch=128, lr=2e-3, horizon=40, image_sigma=0.1),
        grpo=GRPOConfig(iterations=60, episodes_per_iter=32, group_size=8, epochs=2,
                        minibatches=2, lr=1e-4, horizon=60),
        eval=EvalConfig(episodes=256, oracle_row=True),
        log_every=50, eval_every=250, checkpoint_every=500,
    ),
    # Tiny end-to-end configuration for the tests (compiles in about a minute on CPU).
    # Its 4 BC steps are the first 4 updates of a 200-step schedule (still warming up, from
    # lr/10), the schedule tests/test_train.py runs in full with the same trainer.
    "smoke": TrainConfig(
        env=EnvConfig(camera=CameraConfig(width=16, height=16), max_steps=30),
        model=ModelConfig(d_h=32, history=4, max_nodes=32, decoder_layers=1),
        clip=ClipConfig(steps=10, batch=16),
        detect=DetectConfig(width=8, d_ground=16, steps=10, batch=8, episodes=8),
        bc=BCConfig(steps=4, batch=8, lr=3e-3, horizon=24, schedule_steps=200),
        grpo=GRPOConfig(iterations=2, episodes_per_iter=2, group_size=2, epochs=1,
                        minibatches=1, horizon=12),
        eval=EvalConfig(episodes=8, oracle_row=True),
        log_every=2,
        eval_every=2,
        checkpoint_every=2,
    ),
    # aerialvln-synth on one GPU: 64x64 views, d_h 128, H 16; BC streams 128 expert
    # episodes in chunks of 50 actions (each runs whole, to the expert's STOP) and GRPO rolls
    # out AERIALVLN_HORIZON steps through stored carries (memory plan: docs/PERFORMANCE.md,
    # "AerialVLN memory"). On an H200 (seed 0, 256 episodes a split) streaming
    # 1800 x 128 x 50 gave BC val_unseen SR 7.0 % where 600 fresh batches of 64 episodes
    # over T 200 (twice the steps per update at four times the sequential depth, a third of
    # the updates) gave 2.0 % (docs/RESULTS.md, "AerialVLN, streamed BC"). BC's loss is
    # truncated BPTT over each 50-action chunk (replay "recurrent": the gradient reaches the
    # history buffer and DTA through the chunk's carries) with inflection weighting 3.2: on
    # an H200 (seed 0, the same detector) BC's SR went from 14.5 / 10.2 / 10.5 % (stored
    # carries, unweighted) to 18.0 / 13.3 / 16.0 % on val_seen / val_unseen / test and
    # nDTW from 19.4 / 13.1 / 18.5 to 29.8 / 24.7 / 26.1; DAgger mixing (0.3, weighted)
    # gave 15.2 / 6.6 / 12.1 % (docs/RESULTS.md, "AerialVLN: BC's loss").
    "aerialvln": TrainConfig(
        env=dataclasses.replace(AERIALVLN_ENV, camera=CameraConfig(width=64, height=64),
                                task=AERIALVLN_TASK),
        model=ModelConfig(d_h=128, history=16, max_nodes=128,
                          stagnation_window=AERIALVLN_STAGNATION),
        clip=ClipConfig(steps=1000, batch=256),
        detect=DetectConfig(steps=1500, batch=128, episodes=256),
        bc=BCConfig(steps=1800, batch=128, lr=2e-3, chunk=50, replay="recurrent",
                    inflection_weight=3.2),
        grpo=GRPOConfig(iterations=40, episodes_per_iter=16, group_size=8, epochs=2,
                        minibatches=2, lr=1e-4, horizon=AERIALVLN_HORIZON, replay="stored",
                        eval_every=10),
        eval=EvalConfig(episodes=256, oracle_row=True),
        log_every=25, eval_every=100, checkpoint_every=200,
        # Path penalties paid per episode, not per step: with the paper's per-step form GRPO
        # collapsed to an immediate STOP on this benchmark (rl/rewards.py; docs/RESULTS.md,
        # "AerialVLN on one NVIDIA H200").
        path_reward="episode",
    ),
    # The whole aerialvln pipeline on a 2-core CPU in under 3 minutes (a test): the
    # benchmark's city, routes, rules and horizons at tiny model and image sizes, and
    # 250-step episodes (every expert route measured took at most 213 actions) so that
    # the evaluation rollouts take half the time.
    "aerialvln_smoke": TrainConfig(
        env=dataclasses.replace(AERIALVLN_ENV, camera=CameraConfig(width=16, height=16),
                                task=AERIALVLN_TASK, max_steps=250),
        model=ModelConfig(d_h=32, history=4, max_nodes=32, decoder_layers=1,
                          stagnation_window=AERIALVLN_STAGNATION),
        clip=ClipConfig(steps=10, batch=16),
        detect=DetectConfig(width=8, d_ground=16, steps=10, batch=8, episodes=8),
        bc=BCConfig(steps=2, batch=2, lr=3e-3, chunk=50, replay="recurrent",
                    inflection_weight=3.2, schedule_steps=200),
        grpo=GRPOConfig(iterations=2, episodes_per_iter=1, group_size=2, epochs=1,
                        minibatches=1, horizon=AERIALVLN_HORIZON, replay="stored",
                        eval_every=2),
        eval=EvalConfig(episodes=4, splits=("val_unseen",)),
        log_every=1, eval_every=2, checkpoint_every=2, path_reward="episode",
    ),
}

# The paper's sweeps on one GPU (experiments.sweep ablation|ladder|loo --preset sweep):
# `full`'s model, views, perception and batch shapes at half its BC updates (500, the
# schedule over them) and half its GRPO iterations (30), so that the ablation sweep's 7
# BC and 4 GRPO rows of three seeds fit #23's 25 GPU-minutes. At `full` a BC row of
# three seeds kept an H100 94-99 % busy for about 250 s and the whole ablation came to
# about 57 minutes (docs/PERFORMANCE.md, "The second card run"). Measured on one H100
# (three seeds, --workers 2): 24 min 30 s, but the full method's val_unseen SR 41.8 % is
# 11.6 points below `full`'s ladder, every BC row about 10 below: half the BC updates is
# too few at this size (docs/RESULTS.md, "The ablation at the `sweep` preset"). BC at
# 1,000 x 64 (the same episodes in twice the updates) gave the full method 46.4 %, 7.0
# below `full`, but cost 1.4x a BC row (about 35 minutes for the sweep): not adopted
# ("The ablation with BC at 1,000 x 64").
_FULL = _PRESETS["full"]
_PRESETS["sweep"] = dataclasses.replace(
    _FULL, bc=dataclasses.replace(_FULL.bc, steps=500),
    grpo=dataclasses.replace(_FULL.grpo, iterations=30), eval=EvalConfig(episodes=256))

PRESET_NAMES = tuple(_PRESETS)


def preset(name: str) -> TrainConfig:
    """Return the named training preset."""
    if name not in _PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {PRESET_NAMES}")
    return _PRESETS[name]


# ----------------------------------------------------------------------------- overrides


def _coerce(value, annotation, key: str):
    """Coerce a (possibly string) value to the field's declared scalar type."""
    ann = annotation
    origin = typing.get_origin(ann)
    if float in typing.get_args(ann):  # traced knobs: ``jnp.ndarray | float``
        ann, origin = float, None
    if isinstance(value, str):
        text = value
        if ann in (bool, "bool"):
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError(f"config key {key!r}: expected a bool, got {text!r}")
        try:
            if ann in (int, "int"):
                return int(text)
            if ann in (float, "float"):
                return float(text)
        except ValueError:
            raise ValueError(f"config key {key!r}: expected {getattr(ann, '__name__', ann)}, "
                             f"got {text!r}") from None
        if origin is tuple or ann in ("tuple[str, ...]",):
            return tuple(s for s in text.split(",") if s)
        return text
    if ann in (bool, "bool") and not isinstance(value, bool):
        raise ValueError(f"config key {key!r}: expected a bool, got {value!r}")
    if ann in (int, "int") and (isinstance(value, bool) or not isinstance(value, int)):
        raise ValueError(f"config key {key!r}: expected an int, got {value!r}")
    if ann in (float, "float"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"config key {key!r}: expected a float, got {value!r}")
        return float(value)
    if ann in (str, "str") and not isinstance(value, str):
        raise ValueError(f"config key {key!r}: expected a string, got {value!r}")
    return value


def apply_overrides(cfg, overrides: dict | None, _prefix: str = ""):
    """Return ``cfg`` with dotted-key overrides applied (``{"model.d_h": 32}``).

    Unknown keys and values of the wrong type raise one ``ValueError`` that
    names the full dotted key.
    """
    if not overrides:
        return cfg
    hints = typing.get_type_hints(type(cfg))
    names = {f.name for f in dataclasses.fields(cfg)}
    nested: dict[str, dict] = {}
    flat: dict[str, object] = {}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        full = _prefix + key
        if head not in names:
            raise ValueError(f"unknown config key {full!r}; valid keys at this level: "
                             f"{sorted(names)}")
        sub = getattr(cfg, head)
        if rest:
            if not dataclasses.is_dataclass(sub):
                raise ValueError(f"unknown config key {full!r}: {_prefix + head!r} is not "
                                 "a section")
            nested.setdefault(head, {})[rest] = value
        else:
            if dataclasses.is_dataclass(sub):
                raise ValueError(f"config key {full!r} is a section; set one of its fields, "
                                 f"e.g. {full}.{dataclasses.fields(sub)[0].name}=...")
            flat[head] = _coerce(value, hints[head], full)
    for head, sub_over in nested.items():
        flat[head] = apply_overrides(getattr(cfg, head), sub_over, _prefix + head + ".")
    try:  # construction runs the section's __post_init__ rules
        return dataclasses.replace(cfg, **flat)
    except ValueError as err:
        if "(after --set" in str(err) or not flat:
            raise
        keys = ", ".join(sorted(_prefix + k for k in overrides))
        raise ValueError(f"{err} (after --set {keys})") from None


def to_dict(cfg) -> dict:
    """Plain-JSON view of a config (for ``config.json``)."""
    return dataclasses.asdict(cfg)


def from_dict(data: dict, base: TrainConfig | None = None) -> TrainConfig:
    """The config a ``config.json`` describes (the inverse of :func:`to_dict`).

    Every field is applied as an override of ``base`` (default ``TrainConfig()``), so an
    unknown or ill-typed key stops with the same one-line message as a bad ``--set``.
    """
    flat: dict[str, object] = {}

    def walk(d, prefix):
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, prefix + k + ".")
            else:
                flat[prefix + k] = ",".join(v) if isinstance(v, list) else v

    walk(data, "")
    return apply_overrides(TrainConfig() if base is None else base, flat)
