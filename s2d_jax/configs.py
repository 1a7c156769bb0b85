"""Typed, frozen configuration: the one source of truth for every knob.

Two kinds of configuration (DESIGN.md §1.2):

* static structure (shapes, table choices, ablation switches) lives in frozen
  dataclasses that are hashable and closed over by ``jax.jit``;
* continuous knobs (noise levels, reward weights, clip ε, β) live in
  ``flax.struct`` pytrees (``NoiseParams``, ``RewardParams``) whose leaves are
  traced, so a sweep over them is a ``vmap`` rather than a recompile.

Presets are looked up by name with :func:`preset`; overrides are applied with
:func:`apply_overrides`, which names the offending key on bad input.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field

import jax.numpy as jnp
from flax import struct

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


@dataclass(frozen=True)
class PerceptionConfig:
    """Simulated detector / grounding stand-ins (static shapes)."""

    k_max: int = 8  # K_max detector proposals per view
    m_max: int = 4  # M_max grounding outputs per view
    min_pixels: int = 2  # an object needs this many pixels to be proposed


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
    dta: bool = True  # False: mean of history
    sparse_grounding: bool = True
    loc: bool = True
    compute_dtype: str = "float32"  # "float32" | "bfloat16"
    cnn_width: int = 16  # channels of the first conv of the vision encoder (then 2x, 2x)
    lm_dim: int = 64  # width of the structured-prompt encoder LMEnc
    lm_layers: int = 1
    frontier_bearing_deg: float = 30.0  # left/right motion primitives of the topology graph


# ----------------------------------------------------------------------------- training


@struct.dataclass
class RewardParams:
    """Traced weights and thresholds of the composite reward (paper §3.4)."""

    lam_p: jnp.ndarray | float = 1.0
    lam_g: jnp.ndarray | float = 1.0
    lam_s: jnp.ndarray | float = 0.05
    lam_r: jnp.ndarray | float = 0.05
    lam_c: jnp.ndarray | float = 0.1
    eps_n: jnp.ndarray | float = 1.0
    eps_g: jnp.ndarray | float = 20.0
    eps_d: jnp.ndarray | float = 0.5
    delta_r: jnp.ndarray | float = 3.0
    delta_h: jnp.ndarray | float = 2.0
    rho_v: jnp.ndarray | float = 0.9
    mu: jnp.ndarray | float = 0.5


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


@dataclass(frozen=True)
class BCConfig:
    steps: int = 300
    batch: int = 32
    lr: float = 1e-3
    dagger_beta: float = 0.0  # prob. of executing the policy's action instead of the expert's
    horizon: int = 0  # rollout length for BC (0: env.max_steps); expert episodes end earlier
    schedule_steps: int = 0  # length of the learning-rate schedule (0: steps)


@dataclass(frozen=True)
class GRPOConfig:
    iterations: int = 20
    episodes_per_iter: int = 8  # G
    group_size: int = 8  # M
    epochs: int = 2  # E
    minibatches: int = 2
    lr: float = 3e-4
    clip_eps: float = 0.2
    beta: float = 0.02
    eps_adv: float = 1e-6
    gamma: float = 1.0
    max_grad_norm: float = 1.0
    horizon: int = 0  # training rollout length (0: env.max_steps); evaluation always uses max_steps
    # How the update re-evaluates π_θ on the rollout: "recurrent" replays the policy through
    # its carry from the first frame (exact, T sequential steps); "stored" evaluates every
    # step at once from the carry recorded at rollout time (history and graph from π_old;
    # the gradient flows through the current step only). See rl/bc.py, stored_logits.
    replay: str = "recurrent"


@dataclass(frozen=True)
class EvalConfig:
    episodes: int = 64  # per split
    splits: tuple[str, ...] = ("val_seen", "val_unseen", "test")


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    clip: ClipConfig = field(default_factory=ClipConfig)
    bc: BCConfig = field(default_factory=BCConfig)
    grpo: GRPOConfig = field(default_factory=GRPOConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    reward: RewardParams = field(default_factory=RewardParams)
    reward_window: int = 8  # w: revisit window and deviation-counter cap
    log_every: int = 10  # BC steps between log records (GRPO logs every iteration)
    eval_every: int = 100  # BC steps between quick val_unseen evaluations (GRPO: every 5 iters)
    checkpoint_every: int = 50  # BC steps (GRPO: iterations) between checkpoints


# ----------------------------------------------------------------------------- presets

ACTION_PRESETS = ("openfly", "aerialvln")
DYNAMICS = ("kinematic", "mjx")
PROTOCOLS = ("openfly", "aerialvln")


def validate_env_config(cfg: EnvConfig) -> EnvConfig:
    """Raise one clear ``ValueError`` naming the bad field."""
    if cfg.preset not in ACTION_PRESETS:
        raise ValueError(f"EnvConfig.preset: unknown action preset {cfg.preset!r}; "
                         f"expected one of {ACTION_PRESETS}")
    if cfg.protocol not in PROTOCOLS:
        raise ValueError(f"EnvConfig.protocol: unknown protocol {cfg.protocol!r}; "
                         f"expected one of {PROTOCOLS}")
    if cfg.dynamics not in DYNAMICS:
        raise ValueError(f"EnvConfig.dynamics: unknown dynamics {cfg.dynamics!r}; "
                         f"expected one of {DYNAMICS}")
    cam = cfg.camera
    if cam.width <= 0 or cam.height <= 0:
        raise ValueError(f"CameraConfig: resolution must be positive, got "
                         f"width={cam.width}, height={cam.height}")
    if not 0.0 < cam.fov_deg < 180.0:
        raise ValueError(f"CameraConfig.fov_deg must lie in (0, 180), got {cam.fov_deg}")
    if cfg.max_steps <= 0:
        raise ValueError(f"EnvConfig.max_steps must be positive, got {cfg.max_steps}")
    if cfg.scene.num_objects < (cfg.scene.grid**2) + 1:
        raise ValueError(f"SceneConfig.num_objects={cfg.scene.num_objects} is too small "
                         f"for a {cfg.scene.grid}x{cfg.scene.grid} grid")
    return cfg


OPENFLY_ENV = EnvConfig()
AERIALVLN_ENV = EnvConfig(
    preset="aerialvln", protocol="aerialvln", max_steps=500,
    task=TaskConfig(max_subgoals=4, min_subgoals=3, max_ref_len=256, max_tokens=64),
    scene=SceneConfig(grid=6, num_objects=96, num_landmarks=32),
)

_PRESETS: dict[str, TrainConfig] = {
    # 2-core CPU: 6 min 36 s on one machine, 22 min 16 s on a 3.2x slower one (docs/RESULTS.md);
    # 32x32 views, d_h 64, BC 700 x 8 expert episodes.
    "quick": TrainConfig(
        clip=ClipConfig(steps=150, batch=64),
        bc=BCConfig(steps=700, batch=8, lr=3e-3, horizon=40),
        grpo=GRPOConfig(iterations=20, episodes_per_iter=4, group_size=4, epochs=2,
                        minibatches=2, lr=1e-4, horizon=40),
        eval=EvalConfig(episodes=64),
        log_every=20, eval_every=100, checkpoint_every=100,
    ),
    # One GPU (H200: 5 min 24 s with background compilation; H100: 8 min 42 s before it;
    # see docs/PERFORMANCE.md): 64x64 views, d_h 128,
    # H 16. On an H100 a BC step of 64 episodes took 0.103 s, bound by the 40 sequential
    # time steps rather than by the batch, so BC runs half the steps at twice the batch;
    # GRPO takes 2 minibatches for the same reason.
    "full": TrainConfig(
        env=EnvConfig(camera=CameraConfig(width=64, height=64)),
        model=ModelConfig(d_h=128, history=16, max_nodes=96),
        clip=ClipConfig(steps=1000, batch=256),
        bc=BCConfig(steps=1000, batch=128, lr=2e-3, horizon=40),
        grpo=GRPOConfig(iterations=60, episodes_per_iter=32, group_size=8, epochs=2,
                        minibatches=2, lr=1e-4, horizon=60),
        eval=EvalConfig(episodes=256),
        log_every=50, eval_every=250, checkpoint_every=500,
    ),
    # Tiny end-to-end configuration for the tests (compiles in about a minute on CPU).
    # The LR schedule length is fixed so that runs with more BC steps reuse the program.
    "smoke": TrainConfig(
        env=EnvConfig(camera=CameraConfig(width=16, height=16), max_steps=30),
        model=ModelConfig(d_h=32, history=4, max_nodes=32, decoder_layers=1),
        clip=ClipConfig(steps=10, batch=16),
        bc=BCConfig(steps=4, batch=8, lr=3e-3, horizon=24, schedule_steps=200),
        grpo=GRPOConfig(iterations=2, episodes_per_iter=2, group_size=2, epochs=1,
                        minibatches=1, horizon=12),
        eval=EvalConfig(episodes=8),
        log_every=2,
        eval_every=2,
        checkpoint_every=2,
    ),
}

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
    return dataclasses.replace(cfg, **flat)


def to_dict(cfg) -> dict:
    """Plain-JSON view of a config (for ``config.json``)."""
    return dataclasses.asdict(cfg)
