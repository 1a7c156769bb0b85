"""experiments/profile.py: HLO op names to scopes, and a traced breakdown on this backend."""

import jax
import jax.numpy as jnp
import pytest

from experiments.profile import PHASES, op_names, profile_breakdown, scope_of

HLO = "\n".join([  # three instructions of an optimised HLO module, as XLA prints them
    '  %fusion.3 = f32[8]{0} fusion(f32[8]{0} %p), kind=kLoop, calls=%fc, metadata={op_name='
    '"jit(run)/while/body/vmap(S2DNet.step)/spatial_encoding/sort" source_file="x.py"}',
    '  ROOT %sort.1 = (f32[8]{0}, s32[8]{0}) sort(%a, %b), dimensions={0}, metadata={op_name='
    '"jit(g)/update/transpose(jvp(agent))/dta/dot_general"}',
    "  %copy.2 = f32[8]{0} copy(f32[8]{0} %p)",
])


def test_op_names_read_the_name_stack_of_each_instruction():
    names = op_names(HLO)
    assert names == {
        "fusion.3": "jit(run)/while/body/vmap(S2DNet.step)/spatial_encoding/sort",
        "sort.1": "jit(g)/update/transpose(jvp(agent))/dta/dot_general",
    }  # copy.2 has no metadata: it is charged to "other"


def test_scope_is_the_innermost_known_part_and_phase_the_outermost():
    op = "jit(g)/update/transpose(jvp(agent))/dta/dot_general"
    assert scope_of(op) == "dta"  # a policy part wins over the phase around it
    assert scope_of(op, PHASES) == "update"  # PHASES lists update before agent
    assert scope_of("jit(run)/while/body/env_step/mul") == "env_step"
    assert scope_of("jit(run)/mul") == "other"
    assert scope_of("jit(run)/vision_extra/mul") == "other"  # whole path components only


def test_breakdown_charges_device_time_to_the_named_scopes(tmp_path):
    @jax.jit
    def f(x):
        with jax.named_scope("vision"):
            y = jnp.sort(jnp.sin(x) * 2.0, axis=-1)
        with jax.named_scope("decoder"):
            return (y @ y.T).sum()

    x = jnp.ones((128, 128))
    out = profile_breakdown("toy", f, lambda: (x,), str(tmp_path), runs=2)
    assert (tmp_path / "toy_breakdown.json").exists()
    assert out["device_ms"] > 0.0 and out["kernels_per_call"] >= 2
    assert {"vision", "decoder"} <= set(out["scopes"])
    assert abs(sum(out["scopes"].values()) - out["device_ms"]) < 1e-2 + 1e-3 * out["device_ms"]
    assert out["top_kernels"][0]["scope"] in ("vision", "decoder", "other")
    # no training phase is named here: every scope lands under phase "other"
    assert set(out["scopes_by_phase"]) == {"other"}
    assert out["scopes_by_phase"]["other"] == pytest.approx(out["scopes"], abs=1e-3)
