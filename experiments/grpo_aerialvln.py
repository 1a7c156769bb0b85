"""AerialVLN-synth job: image–text encoder → behaviour cloning → GRPO → evaluation
(AerialVLN protocol: NE in x/y, SR and OSR at 20 m, nDTW and SDTW).

    python -m experiments.grpo_aerialvln [--preset aerialvln|aerialvln_smoke|...]
        [--run-dir DIR] [--seed N] [--set key=value ...] [--resume] [--stages clip,bc,grpo,eval]
        [--compile-cache DIR]

The main job's command line (``experiments.grpo_openfly``) with the ``aerialvln`` preset as
its default: one GPU, 500-step episodes over ~550 m routes with the harder tasks on, BC on
whole expert trajectories and GRPO rollouts of ``configs.AERIALVLN_HORIZON`` steps.
``--preset aerialvln_smoke`` runs the whole pipeline on a 2-core CPU in under 3 minutes.
"""

from __future__ import annotations

import sys

from experiments.grpo_openfly import main as _main

DEFAULT_PRESET = "aerialvln"


def main(argv=None) -> int:
    return _main(argv, default_preset=DEFAULT_PRESET, prog="python -m experiments.grpo_aerialvln",
                 description=__doc__.splitlines()[0])


if __name__ == "__main__":
    from experiments.entry import prepare_process

    prepare_process()  # huge pages, XLA:CPU's LLVM level (experiments/entry.py)
    sys.exit(main())
