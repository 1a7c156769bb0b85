"""UAV dynamics: the benchmarks' kinematic set-point mode and an MJX quadrotor.

Poses are ``[4]`` = (x, y, z, yaw), world z up, yaw about z (DESIGN.md §3).

``mjx`` mode flies an MJCF quadrotor (free-joint body, four rotor sites on the
arms of an X frame, four thrust actuators whose gear (0, 0, 1, 0, 0, ±c) gives
each rotor a force along body z and a drag torque ±c·f about it) to the action's
set-point with a cascaded controller evaluated at every physics step:

1. position: square-root law v_des = ê·min(v_max, √(2 a (|e| − a/2k²)) or k|e|),
   a P controller with velocity saturation and a deceleration-limited tail;
2. velocity: a_des = k_v (v_des − v);
3. thrust vector f = m (a_des + g ẑ), tilt-limited → desired attitude R_d from
   f and the target yaw (geometric construction, body x along the yaw heading);
4. attitude PD on the SO(3) error e_R = ½ vee(R_dᵀR − RᵀR_d) → body torques;
5. mixer: [F, τ] → four rotor thrusts clipped to [0, max_thrust] (yaw torque is
   limited first so that it never eats into thrust or roll/pitch authority).

With the default :class:`UAVConfig` (20 Hz physics, 44 substeps = 2.2 s of flight
an action) every action of both presets (moves up to 9 m, turns of 15°/30°),
flown from rest or from the state the previous action left, ends within
``POS_TOL`` = 0.5 m and ``YAW_TOL`` = 3° of its set-point, with speed below
``SPEED_TOL`` = 0.5 m/s and tilt below ``TILT_TOL`` = 10° (tests/test_uav.py
checks this). The executed pose is what the physics produced; it is never
snapped to the set-point. The attitude gains are checked for discrete-time
stability at ``physics_dt`` (:func:`loop_radius`).
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from s2d_jax.configs import GRAVITY, UAVConfig, loop_radius  # noqa: F401

POS_TOL = 0.5  # m
YAW_TOL = math.radians(3.0)
SPEED_TOL = 0.5  # m/s
TILT_TOL = math.radians(10.0)
_SPIN = (1.0, -1.0, 1.0, -1.0)  # rotor drag-torque signs, alternating around the frame


def kinematic_fly(pose: jnp.ndarray, target: jnp.ndarray) -> jnp.ndarray:
    """Benchmark semantics: the pose [4] becomes the set-point ``target`` [4]."""
    chex.assert_shape(pose, (4,))
    chex.assert_shape(target, (4,))
    return target


def _rotor_xy(cfg: UAVConfig) -> np.ndarray:
    """[4, 2] rotor positions of the X frame (45°, 135°, 225°, 315°)."""
    ang = np.deg2rad([45.0, 135.0, 225.0, 315.0])
    return cfg.arm * np.stack([np.cos(ang), np.sin(ang)], axis=-1)


def quadrotor_xml(cfg: UAVConfig) -> str:
    """MJCF of the quadrotor described by ``cfg`` (no contacts, Euler, dt = physics_dt)."""
    sites, motors = [], []
    for i, ((x, y), s) in enumerate(zip(_rotor_xy(cfg), _SPIN, strict=True)):
        sites.append(f'<site name="rotor{i}" pos="{x:.6f} {y:.6f} 0.02" size="0.05"/>'
                     f'<geom type="cylinder" pos="{x:.6f} {y:.6f} 0.02" size="0.06 0.005" '
                     f'contype="0" conaffinity="0" mass="0" rgba="0.2 0.2 0.2 1"/>')
        motors.append(f'<general name="thrust{i}" site="rotor{i}" ctrllimited="true" '
                      f'ctrlrange="0 {cfg.max_thrust}" '
                      f'gear="0 0 1 0 0 {s * cfg.yaw_torque_coeff:.6f}"/>')
    ixy, iz = cfg.inertia_xy, cfg.inertia_z
    return f"""<mujoco model="s2d_quadrotor">
  <option timestep="{cfg.physics_dt}" integrator="Euler" gravity="0 0 {-GRAVITY}">
    <flag contact="disable" constraint="disable"/>
  </option>
  <worldbody>
    <body name="uav" pos="0 0 1">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="{cfg.mass}" diaginertia="{ixy} {ixy} {iz}"/>
      <geom type="box" size="0.08 0.08 0.03" contype="0" conaffinity="0" mass="0"/>
      <geom type="capsule" fromto="{-cfg.arm:.4f} 0 0 {cfg.arm:.4f} 0 0" size="0.01"
            euler="0 0 45" contype="0" conaffinity="0" mass="0"/>
      <geom type="capsule" fromto="{-cfg.arm:.4f} 0 0 {cfg.arm:.4f} 0 0" size="0.01"
            euler="0 0 -45" contype="0" conaffinity="0" mass="0"/>
      {"".join(sites)}
    </body>
  </worldbody>
  <actuator>{"".join(motors)}</actuator>
</mujoco>"""


def make_mjx_model(cfg: UAVConfig) -> tuple[mujoco.MjModel, mjx.Model]:
    """Compile ``quadrotor_xml(cfg)`` and put it on the default device (MJX JAX impl)."""
    model = mujoco.MjModel.from_xml_string(quadrotor_xml(cfg))
    return model, mjx.put_model(model, impl="jax")


def _yaw_quat(yaw: jnp.ndarray) -> jnp.ndarray:
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


def mjx_reset(mjx_model: mjx.Model, pose: jnp.ndarray) -> mjx.Data:
    """Data with the body at ``pose`` [4] (level, heading yaw), at rest.

    Only qpos/qvel are set; derived fields (xpos, xquat, ...) are filled by the
    first ``mjx.step``.
    """
    chex.assert_shape(pose, (4,))
    data = mjx.make_data(mjx_model)
    qpos = jnp.concatenate([pose[:3], _yaw_quat(pose[3])]).astype(data.qpos.dtype)
    return data.replace(qpos=qpos, qvel=jnp.zeros_like(data.qvel))


def _quat_mat(q: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrix [3, 3] (body → world) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q / jnp.linalg.norm(q)
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def data_pose(data: mjx.Data) -> jnp.ndarray:
    """Pose [4] (x, y, z, yaw) from the free joint; yaw of the body x axis about z."""
    w, x, y, z = data.qpos[3], data.qpos[4], data.qpos[5], data.qpos[6]
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.concatenate([data.qpos[:3], yaw[None]])


def tilt_angle(data: mjx.Data) -> jnp.ndarray:
    """Angle [] (rad) between body z and world z."""
    _, x, y, _ = data.qpos[3:7] / jnp.linalg.norm(data.qpos[3:7])
    return jnp.arccos(jnp.clip(1 - 2 * (x * x + y * y), -1.0, 1.0))


def upright(data: mjx.Data, max_tilt: float = TILT_TOL) -> jnp.ndarray:
    """Bool []: tilt below ``max_tilt`` rad."""
    return tilt_angle(data) < max_tilt


def _normalize(v: jnp.ndarray) -> jnp.ndarray:
    return v / jnp.maximum(jnp.linalg.norm(v), 1e-9)


def _vee(m: jnp.ndarray) -> jnp.ndarray:
    return jnp.stack([m[2, 1], m[0, 2], m[1, 0]])


def controller(qpos: jnp.ndarray, qvel: jnp.ndarray, target: jnp.ndarray,
               cfg: UAVConfig) -> jnp.ndarray:
    """Cascaded controller: free-joint qpos [7], qvel [6] (angular part in the body
    frame), set-point ``target`` [4] → rotor thrusts [4] in [0, max_thrust]."""
    m, fmax, c = cfg.mass, cfg.max_thrust, cfg.yaw_torque_coeff
    pos, rot = qpos[:3], _quat_mat(qpos[3:7])
    vel, omega = qvel[:3], qvel[3:6]
    # 1. position -> desired velocity (square-root law, velocity saturation)
    err = target[:3] - pos
    dist = jnp.linalg.norm(err)
    k, a = cfg.pos_gain, cfg.max_accel
    lin = a / (k * k)
    speed = jnp.where(dist < lin, k * dist, jnp.sqrt(2 * a * jnp.maximum(dist - lin / 2, 0.0)))
    v_des = err / jnp.maximum(dist, 1e-6) * jnp.minimum(speed, cfg.max_speed)
    # 2. velocity -> desired acceleration -> thrust vector (tilt-limited, never inverted)
    f = m * (cfg.vel_gain * (v_des - vel) + jnp.array([0.0, 0.0, GRAVITY]))
    fz = jnp.clip(f[2], 0.3 * m * GRAVITY, 0.85 * 4 * fmax)
    fh = f[:2]
    fh_max = fz * jnp.tan(jnp.deg2rad(cfg.max_tilt_deg))
    fh = fh * jnp.minimum(1.0, fh_max / jnp.maximum(jnp.linalg.norm(fh), 1e-9))
    f = jnp.concatenate([fh, fz[None]])
    # 3. desired attitude from the thrust direction and the target yaw
    z_d = _normalize(f)
    heading = jnp.stack([jnp.cos(target[3]), jnp.sin(target[3]), 0.0 * target[3]])
    y_d = _normalize(jnp.cross(z_d, heading))
    r_d = jnp.stack([jnp.cross(y_d, z_d), y_d, z_d], axis=1)
    thrust = jnp.dot(f, rot[:, 2])
    # 4. attitude PD on SO(3) -> body torques (plus gyroscopic compensation)
    e_r = 0.5 * _vee(r_d.T @ rot - rot.T @ r_d)
    wn = jnp.array([cfg.att_freq, cfg.att_freq, cfg.yaw_freq])
    inertia = jnp.array([cfg.inertia_xy, cfg.inertia_xy, cfg.inertia_z])
    alpha = -wn * wn * e_r - 2 * cfg.att_damping * wn * omega
    tau = inertia * alpha + jnp.cross(omega, inertia * omega)
    # 5. mixer: f_i = F/4 + roll/pitch share + spin_i τ_z / 4c, yaw torque limited first
    xy = _rotor_xy(cfg)
    alloc = np.stack([np.ones(4), xy[:, 1], -xy[:, 0], c * np.asarray(_SPIN)])
    mix = jnp.asarray(np.linalg.inv(alloc), jnp.float32)  # [4, 4]
    base = mix[:, :3] @ jnp.stack([thrust, tau[0], tau[1]])
    room = jnp.maximum(jnp.minimum(jnp.min(base), fmax - jnp.max(base)), 0.0)
    tau_z = jnp.clip(tau[2], -4 * c * room, 4 * c * room)
    return jnp.clip(base + mix[:, 3] * tau_z, 0.0, fmax)


def mjx_fly(mjx_model: mjx.Model, data: mjx.Data, target: jnp.ndarray,
            cfg: UAVConfig) -> tuple[mjx.Data, jnp.ndarray]:
    """Fly ``cfg.substeps`` physics steps towards ``target`` [4]; returns (data, pose [4])."""
    chex.assert_shape(target, (4,))

    def substep(d, _):
        d = d.replace(ctrl=controller(d.qpos, d.qvel, target, cfg).astype(d.ctrl.dtype))
        return mjx.step(mjx_model, d), None

    data, _ = jax.lax.scan(substep, data, None, length=cfg.substeps)
    return data, data_pose(data)
