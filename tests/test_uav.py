"""Kinematic and MJX quadrotor dynamics."""

import dataclasses
import math
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from s2d_jax.configs import UAVConfig  # noqa: E402
from s2d_jax.envs import actions, uav  # noqa: E402

CFG = UAVConfig()
START_YAWS = (0.0, 2.5)  # rad; 2.5 + 30° crosses +π, exercising the yaw wrap


def all_actions_batch():
    """(start poses [B, 4], targets [B, 4], names) for every action of both presets."""
    poses, targets, names = [], [], []
    for preset in ("openfly", "aerialvln"):
        for a in range(actions.num_actions(preset)):
            for yaw in START_YAWS:
                pose = jnp.array([10.0, -5.0, 20.0, yaw])
                poses.append(pose)
                targets.append(actions.target_pose(pose, a, preset))
                names.append(f"{preset}:{actions.ACTION_NAMES[preset][a]}@{yaw}")
    return jnp.stack(poses), jnp.stack(targets), names


@pytest.fixture(scope="module")
def model():
    return uav.make_mjx_model(CFG)


@pytest.fixture(scope="module")
def flown(model):
    """Every action of both presets flown from rest: one jit, one compile."""
    _, mjx_model = model
    poses, targets, names = all_actions_batch()

    @jax.jit
    def fly(poses, targets):
        def one(pose, target):
            data, out = uav.mjx_fly(mjx_model, uav.mjx_reset(mjx_model, pose), target, CFG)
            return out, jnp.linalg.norm(data.qvel[:3]), uav.tilt_angle(data), uav.upright(data)
        return jax.vmap(one)(poses, targets)

    out, speed, tilt, up = fly(poses, targets)
    return dict(poses=np.asarray(poses), targets=np.asarray(targets), names=names,
                out=np.asarray(out), speed=np.asarray(speed), tilt=np.asarray(tilt),
                upright=np.asarray(up))


def test_kinematic_is_set_point():
    pose = jnp.array([1.0, 2.0, 15.0, 0.4])
    for preset in ("openfly", "aerialvln"):
        for a in range(actions.num_actions(preset)):
            target = actions.target_pose(pose, a, preset)
            np.testing.assert_array_equal(np.asarray(uav.kinematic_fly(pose, target)),
                                          np.asarray(target))


def test_model_structure(model):
    m, mjx_model = model
    assert m.nbody == 2 and m.njnt == 1 and m.nq == 7 and m.nv == 6
    assert m.nu == 4 and mjx_model.nu == 4
    assert m.body_mass[1] == pytest.approx(CFG.mass)
    np.testing.assert_allclose(m.body_inertia[1], [CFG.inertia_xy, CFG.inertia_xy,
                                                   CFG.inertia_z], rtol=1e-6)
    assert m.opt.timestep == pytest.approx(CFG.physics_dt)
    # gear: force along body z, yaw torque ±c alternating around the frame
    np.testing.assert_allclose(m.actuator_gear[:, 2], 1.0)
    np.testing.assert_allclose(m.actuator_gear[:, 5], CFG.yaw_torque_coeff *
                               np.array([1, -1, 1, -1]), rtol=1e-5)
    np.testing.assert_allclose(m.actuator_ctrlrange, [[0.0, CFG.max_thrust]] * 4)
    # rotors on the arms: |(x, y)| = arm
    np.testing.assert_allclose(np.linalg.norm(m.site_pos[:, :2], axis=1), CFG.arm, rtol=1e-5)
    assert int(np.sum(m.geom_contype)) == 0 and int(np.sum(m.geom_conaffinity)) == 0


def test_hover_mixer():
    # At the set-point, level and at rest: each rotor carries m g / 4 = 1.5*9.81/4 = 3.67875 N
    qpos = jnp.array([0.0, 0.0, 20.0, 1.0, 0.0, 0.0, 0.0])
    ctrl = jax.jit(lambda q, v, t: uav.controller(q, v, t, CFG))(
        qpos, jnp.zeros(6), jnp.array([0.0, 0.0, 20.0, 0.0]))
    np.testing.assert_allclose(np.asarray(ctrl), 1.5 * 9.81 / 4, rtol=1e-5)


def test_data_pose_round_trip(model):
    _, mjx_model = model
    poses = jnp.array([[0.0, 0.0, 10.0, 0.0], [5.0, -3.0, 20.0, 3.1], [-1.0, 2.0, 30.0, -2.0]])
    out = jax.jit(jax.vmap(lambda p: uav.data_pose(uav.mjx_reset(mjx_model, p))))(poses)
    np.testing.assert_allclose(np.asarray(out), np.asarray(poses), atol=1e-5)


def test_tilt_angle(model):
    _, mjx_model = model
    data = uav.mjx_reset(mjx_model, jnp.array([0.0, 0.0, 10.0, 0.7]))
    assert float(uav.tilt_angle(data)) == pytest.approx(0.0, abs=1e-3)
    # 20° roll about x: q = (cos 10°, sin 10°, 0, 0) -> tilt 20°
    h = math.radians(10.0)
    rolled = data.replace(qpos=data.qpos.at[3:7].set(jnp.array([math.cos(h), math.sin(h), 0, 0])))
    assert float(uav.tilt_angle(rolled)) == pytest.approx(math.radians(20.0), abs=1e-4)
    assert not bool(uav.upright(rolled)) and bool(uav.upright(data))


def test_every_action_reaches_set_point(flown):
    # Tolerances (also in the uav module docstring): 0.5 m, 3°, 0.5 m/s, tilt < 10°.
    out, targets = flown["out"], flown["targets"]
    pos_err = np.linalg.norm(out[:, :3] - targets[:, :3], axis=1)
    yaw_err = np.abs(np.asarray(actions.wrap_angle(jnp.asarray(out[:, 3] - targets[:, 3]))))
    for i, name in enumerate(flown["names"]):
        assert pos_err[i] < uav.POS_TOL, (name, pos_err[i])
        assert yaw_err[i] < uav.YAW_TOL, (name, math.degrees(yaw_err[i]))
        assert flown["speed"][i] < uav.SPEED_TOL, (name, flown["speed"][i])
        assert flown["tilt"][i] < uav.TILT_TOL and flown["upright"][i], name


def test_physics_not_snapped(flown):
    # The executed pose is what the physics produced: never bit-equal to the set-point
    # for a move, and a 9 m move really travels about 9 m.
    out, targets, poses = flown["out"], flown["targets"], flown["poses"]
    moved = np.linalg.norm(targets[:, :3] - poses[:, :3], axis=1) > 0
    assert np.all(np.any(out[moved, :3] != targets[moved, :3], axis=1))
    i = flown["names"].index(f"openfly:forward_9@{START_YAWS[0]}")
    assert np.linalg.norm(out[i, :3] - poses[i, :3]) == pytest.approx(9.0, abs=uav.POS_TOL)


def test_chained_actions_from_flown_state(model):
    # Each action starts where the physics left the previous one (not at rest):
    # 8 envs x 6 actions (ids fixed below), every end within tolerance of its set-point.
    _, mjx_model = model
    seq = jnp.array([[9, 2, 8, 4, 3, 1], [1, 3, 9, 5, 2, 7], [6, 7, 9, 2, 2, 8],
                     [4, 5, 3, 9, 6, 1], [1, 1, 2, 7, 4, 3], [7, 6, 5, 4, 3, 2],
                     [2, 9, 3, 8, 5, 6], [3, 3, 1, 6, 9, 5]])
    presets = ("openfly", "aerialvln")

    @jax.jit
    def run(seq):
        def one(acts, which):
            pose = jnp.array([0.0, 0.0, 20.0, 0.3])

            def step(carry, a):
                data, pose = carry
                tgt = jax.lax.switch(which, [lambda p=p: actions.target_pose(pose, a, p)
                                             for p in presets])
                data, pose = uav.mjx_fly(mjx_model, data, tgt, CFG)
                err = jnp.stack([jnp.linalg.norm(pose[:3] - tgt[:3]),
                                 jnp.abs(actions.wrap_angle(pose[3] - tgt[3])),
                                 jnp.linalg.norm(data.qvel[:3]), uav.tilt_angle(data)])
                return (data, pose), err

            return jax.lax.scan(step, (uav.mjx_reset(mjx_model, pose), pose), acts)[1]
        # aerialvln ids stop at 7: map 8, 9 to 1 (forward) for the odd rows
        which = jnp.arange(seq.shape[0]) % 2
        seq = jnp.where((which[:, None] == 1) & (seq > 7), 1, seq)
        return jax.vmap(one)(seq, which)

    err = np.asarray(run(seq)).reshape(-1, 4)
    assert np.all(err[:, 0] < uav.POS_TOL), err[:, 0].max()
    assert np.all(err[:, 1] < uav.YAW_TOL), err[:, 1].max()
    assert np.all(err[:, 2] < uav.SPEED_TOL), err[:, 2].max()
    assert np.all(err[:, 3] < uav.TILT_TOL), err[:, 3].max()


def test_bad_config():
    with pytest.raises(ValueError, match="substeps"):
        uav.quadrotor_xml(dataclasses.replace(CFG, substeps=0))
    with pytest.raises(ValueError, match="max_thrust"):
        uav.quadrotor_xml(dataclasses.replace(CFG, max_thrust=3.0))  # 4*3 N < 1.5 kg * g
    with pytest.raises(ValueError, match="att_freq"):
        uav.quadrotor_xml(dataclasses.replace(CFG, att_freq=200.0))  # unstable at this dt
