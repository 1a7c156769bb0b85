"""Stage checkpoints against configurations that gained a field since they were written."""

import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax.rl.checkpoint import Checkpointer, with_defaults

DEFAULTS = {"seed": 0, "bc": {"steps": 300, "image_sigma": 0.0}, "env": {"max_steps": 100}}


def test_with_defaults_fills_only_missing_keys_at_any_depth():
    saved = {"seed": 3, "bc": {"steps": 700}, "env": {"max_steps": 40}, "gone": 1}
    assert with_defaults(saved, DEFAULTS) == {
        "seed": 3, "bc": {"steps": 700, "image_sigma": 0.0}, "env": {"max_steps": 40},
        "gone": 1}  # a saved value wins; a key the defaults lack stays
    assert with_defaults(saved, None) == saved


def test_a_field_added_since_the_save_reads_as_its_default(tmp_path):
    state = {"w": jnp.arange(3.0)}
    # Written by code that had no bc.image_sigma yet (nor an env section).
    Checkpointer(str(tmp_path / "bc"), {"seed": 0, "bc": {"steps": 700}}).save(5, state)
    env = {"max_steps": 100}
    now = {"seed": 0, "bc": {"steps": 700, "image_sigma": 0.0}, "env": env}
    restored, _ = Checkpointer(str(tmp_path / "bc"), now, defaults=DEFAULTS).restore(state)
    np.testing.assert_array_equal(np.asarray(restored["w"]), [0.0, 1.0, 2.0])
    # The same run asked for with the new field away from its default is another run.
    noisy = {"seed": 0, "bc": {"steps": 700, "image_sigma": 0.1}, "env": env}
    with pytest.raises(ValueError, match=r"key 'bc.image_sigma': saved 0.0, current 0.1"):
        Checkpointer(str(tmp_path / "bc"), noisy, defaults=DEFAULTS).restore(state)
    # Without defaults (the generic Checkpointer) a missing key is a difference.
    with pytest.raises(ValueError, match=r"key 'bc.image_sigma': saved None, current 0.0"):
        Checkpointer(str(tmp_path / "bc"), now).restore(state)
    # An older run's own config.json (no bc.image_sigma either) reads the same checkpoint,
    # as a tool restoring a finished run does, and so does a checkpoint written under it.
    old = {"seed": 0, "bc": {"steps": 700}, "env": env}
    restored, _ = Checkpointer(str(tmp_path / "bc"), old, defaults=DEFAULTS).restore(state)
    np.testing.assert_array_equal(np.asarray(restored["w"]), [0.0, 1.0, 2.0])
    Checkpointer(str(tmp_path / "bc2"), now, defaults=DEFAULTS).save(1, state)
    Checkpointer(str(tmp_path / "bc2"), old, defaults=DEFAULTS).restore(state)
    # A changed existing field still stops the restore.
    with pytest.raises(ValueError, match=r"key 'bc.steps': saved 700, current 800"):
        Checkpointer(str(tmp_path / "bc"), {"seed": 0, "bc": {"steps": 800, "image_sigma": 0.0},
                                            "env": env}, defaults=DEFAULTS).restore(state)


def test_frozen_parameters_saved_on_another_device_load_here(tmp_path):
    """Parameters written where they lived on a device this process lacks (a GPU run read
    on a laptop; here the fourth of four host devices, in a subprocess) load onto this
    process's device; a checkpoint of other sizes still gets the clear message."""
    import os
    import subprocess
    import sys

    import jax

    from s2d_jax.rl.checkpoint import load_params

    path = str(tmp_path / "params")
    code = ("import jax, jax.numpy as jnp\n"
            "from s2d_jax.rl.checkpoint import save_params\n"
            "d = jax.devices()[3]\n"
            "save_params(%r, {'w': jax.device_put(jnp.arange(6.0).reshape(2, 3), d),\n"
            "                 'meta': {'n': jax.device_put(jnp.int32(3), d)}})\n" % path)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=root,
               XLA_FLAGS="--xla_force_host_platform_device_count=4")
    subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd=root)
    got = load_params(path, {"w": np.zeros((2, 3), np.float32), "meta": {"n": np.int32(3)}},
                      "test")
    np.testing.assert_array_equal(np.asarray(got["w"]), [[0, 1, 2], [3, 4, 5]])
    assert got["w"].devices() == {jax.devices()[0]} and len(jax.devices()) == 1
    with pytest.raises(ValueError, match=r"written for another configuration: n is 3, "
                                         r"expected 4"):
        load_params(path, {"w": np.zeros((2, 3), np.float32), "meta": {"n": np.int32(4)}},
                    "test")


def test_one_file_parameters_round_trip_and_name_what_differs(tmp_path):
    """A ``.msgpack`` path (the shipped pretrained perception) holds the same tree as an
    orbax directory does, with the same checks on load: the sizes under "meta" first,
    then each parameter's shape, every message naming the file."""
    from s2d_jax.rl.checkpoint import load_params, save_params

    path = str(tmp_path / "enc.msgpack")
    w = np.arange(6.0, dtype=np.float32).reshape(2, 3)
    tree = {"layer": {"w": w, "b": np.array([0.5, -1.0], np.float32)},
            "meta": {"n": np.int32(3)}}
    assert save_params(path, tree) == path and not (tmp_path / "enc.msgpack.tmp").exists()
    want = {"layer": {"w": np.zeros((2, 3), np.float32), "b": np.zeros(2, np.float32)},
            "meta": {"n": np.int32(3)}}
    got = load_params(path, want, "ENC")
    np.testing.assert_array_equal(got["layer"]["w"], w)
    np.testing.assert_array_equal(got["layer"]["b"], [0.5, -1.0])
    with pytest.raises(ValueError, match=r"ENC checkpoint .*enc\.msgpack.*n is 3, expected 4"):
        load_params(path, dict(want, meta={"n": np.int32(4)}), "ENC")
    bad = dict(want, layer={"w": np.zeros((3, 2), np.float32), "b": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match=r"\['layer'\]\['w'\] has shape \(2, 3\), expected "
                                         r"\(3, 2\)"):
        load_params(path, bad, "ENC")
    with pytest.raises(FileNotFoundError, match="ENC parameter file .*missing.msgpack"):
        load_params(str(tmp_path / "missing.msgpack"), want, "ENC")
    (tmp_path / "junk.msgpack").write_bytes(b"\x00not msgpack")
    with pytest.raises(ValueError, match="ENC parameter file .*junk.msgpack.*could not be"):
        load_params(str(tmp_path / "junk.msgpack"), want, "ENC")
