"""The paper's experiments as sweeps: variants (``variants``), seeds vmapped inside one
compiled program per variant (``programs``), the training sweeps (``runner``), robustness
(``robust``) and their outputs (``report``). CLI: ``python -m experiments.sweep``."""
