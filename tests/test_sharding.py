"""Data parallelism: the step sharded over a 4-device CPU mesh equals the one-device step."""

import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "tests", "scripts", "sharded_step.py")


def test_sharded_bc_step_matches_single_device():
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cache = os.environ["S2D_TEST_COMPILE_CACHE"]  # set by conftest.py
    out = subprocess.run([sys.executable, SCRIPT, cache], capture_output=True, text=True,
                         timeout=900, cwd=ROOT, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["devices"] == 4
    # The batch axis is split over the mesh, so gradients are summed across devices.
    assert res["all_reduce"]
    assert abs(res["loss_single"] - res["loss_sharded"]) < 1e-4 * max(1.0, res["loss_single"])
    assert res["max_param_diff"] < 1e-4 * max(1.0, res["param_scale"]), res
