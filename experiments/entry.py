"""What every training entry point does first, under ``if __name__ == "__main__":``, before
JAX starts its backend: re-execute with huge pages for XLA:CPU's buffers where that helps
(:mod:`experiments.host_memory`), then, in the process that stays, XLA:CPU's LLVM at level 1
where the process runs on the CPU (:mod:`s2d_jax.compile_options`)."""

from __future__ import annotations


def prepare_process() -> None:
    from experiments.host_memory import reexec_with_huge_pages
    from s2d_jax.compile_options import use_cpu_level

    reexec_with_huge_pages()  # returns only where it re-executes nothing
    use_cpu_level()
