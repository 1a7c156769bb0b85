"""The paper's experiments as data: the rows of each sweep and the robustness grid.

A :class:`Variant` is one row: model switches (static: its own compiled programs), the
stages it trains and, for a GRPO variant, the reward weights (traced: GRPO variants that
differ only there share one program). A :class:`Sweep` is an ordered tuple of variants
with the paper's figures for each row (Section 4 and Table 4; AerialVLN-S
validation-unseen, real images: a different benchmark from ours).

The four ablation switches of ``ModelConfig`` (``semantic_enhancement``, ``dta``,
``sparse_grounding``, ``loc``) and ``history_agg`` (what ``dta=False`` aggregates) are the
only model differences between rows; everything else comes from the preset.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from s2d_jax.configs import NoiseParams, RewardParams

SWITCHES = ("semantic_enhancement", "dta", "sparse_grounding", "loc")


@dataclass(frozen=True)
class Variant:
    """One row of a sweep.

    ``switches``: ``ModelConfig`` overrides ((field, value), ...); ``bc``: the variant
    behaviour-clones its own policy (else it starts from ``bc_from``'s BC parameters, a
    variant of the same sweep with the same model); ``grpo``: GRPO after BC; ``reward``:
    ``RewardParams`` overrides of the GRPO knobs; ``paper``: the paper's figures for the row
    (``{"ne", "sr", "osr"}``, any subset).
    """

    name: str
    label: str
    switches: tuple[tuple[str, object], ...] = ()
    bc: bool = True
    grpo: bool = False
    bc_from: str | None = None
    reward: tuple[tuple[str, float], ...] = ()
    paper: tuple[tuple[str, float], ...] = ()

    def __post_init__(self):
        if not self.bc and self.bc_from is None:
            raise ValueError(f"variant {self.name!r}: without its own BC it needs bc_from")
        if self.reward and not self.grpo:
            raise ValueError(f"variant {self.name!r}: reward weights need grpo=True")
        fields = set(RewardParams.__dataclass_fields__)
        for k, _ in self.reward:
            if k not in fields:
                raise ValueError(f"variant {self.name!r}: unknown reward weight {k!r}")

    @property
    def model_overrides(self) -> dict:
        return {f"model.{k}": v for k, v in self.switches}


@dataclass(frozen=True)
class Sweep:
    kind: str
    title: str
    variants: tuple[Variant, ...]
    note: str = ""  # printed under the table (what differs from the paper's protocol)

    def __post_init__(self):
        names = [v.name for v in self.variants]
        if len(set(names)) != len(names):
            raise ValueError(f"sweep {self.kind!r}: repeated variant names {names}")
        for i, v in enumerate(self.variants):
            if v.bc_from is not None and v.bc_from not in names[:i]:
                raise ValueError(f"sweep {self.kind!r}: {v.name!r} starts from {v.bc_from!r}, "
                                 "which must be an earlier variant")

    def variant(self, name: str) -> Variant:
        for v in self.variants:
            if v.name == name:
                return v
        raise ValueError(f"sweep {self.kind!r} has no variant {name!r}; "
                         f"expected one of {[v.name for v in self.variants]}")

    def jobs(self) -> tuple[tuple[str, ...], ...]:
        """Independent units of work in order: each variant with its own BC, with the
        variants that start from its BC parameters (``bc_from``) after it. No job reads
        another's output, so ``--workers`` runs them in separate processes."""
        owner: dict[str, int] = {}
        out: list[list[str]] = []
        for v in self.variants:
            if v.bc:
                owner[v.name] = len(out)
                out.append([v.name])
            else:
                owner[v.name] = owner[v.bc_from]
                out[owner[v.name]].append(v.name)
        return tuple(tuple(j) for j in out)

    def select(self, names: tuple[str, ...]) -> "Sweep":
        """The sweep restricted to ``names`` plus the variants they start from."""
        want = set(names)
        for n in names:
            self.variant(n)
        for v in reversed(self.variants):
            if v.name in want and v.bc_from is not None:
                want.add(v.bc_from)
        return Sweep(self.kind, self.title, tuple(v for v in self.variants if v.name in want),
                     self.note)


def _off(*names: str) -> tuple[tuple[str, object], ...]:
    return tuple((n, n not in names) for n in SWITCHES)


def _paper(ne=None, sr=None, osr=None) -> tuple[tuple[str, float], ...]:
    return tuple((k, v) for k, v in (("ne", ne), ("sr", sr), ("osr", osr)) if v is not None)


FULL = _off()  # every switch on
LADDER = Sweep("ladder", "Cumulative ablation (paper Table 4)", (
    Variant("baseline", "Baseline", _off(*SWITCHES), paper=_paper(72.10, 35.85, 59.92)),
    Variant("semantic", "+ Semantic enhancement", _off("dta", "sparse_grounding", "loc"),
            paper=_paper(67.84, 40.96, 62.88)),
    Variant("dta", "+ DTA", _off("sparse_grounding", "loc"), paper=_paper(62.11, 46.74, 66.41)),
    Variant("sparse", "+ Sparse grounding", _off("loc"), paper=_paper(58.27, 51.32, 68.45)),
    Variant("loc", "+ LOC", FULL, paper=_paper(54.06, 56.47, 69.94)),
    Variant("full", "+ GRPO (Full)", FULL, bc=False, grpo=True, bc_from="loc",
            paper=_paper(50.69, 61.38, 71.01)),
), note="Each row is behaviour-cloned with the same budget; the last row fine-tunes the "
        "+ LOC row's BC policy (the full model) with GRPO. Rows without DTA aggregate the "
        "mean of the history (ModelConfig.history_agg='mean').")

# Leave-one-out: every row is BC then GRPO at the same budget, each BC policy a row of its
# own (its SR beside its GRPO row's), so that rows which are the ladder's computations
# ("full_bc" is the ladder's "loc", "no_loc_bc" its "sparse", "full" its "full") are
# shared by fingerprint: `--reuse` copies them, and the `ablation` sweep trains them once.
_NO_DTA = (("dta", False), ("history_agg", "none"))
_NO_LOC = (("loc", False),)
_MEAN_HISTORY = (("dta", False),)
_LOO_NOTE = ("Every row is BC then GRPO at the same budget; each BC policy is reported "
             "beside its GRPO row. 'Full - DTA' keeps the sparse grounding branch (its key "
             "frames still ranked by the relevance weights) and drops the weighted history "
             "term; 'DTA -> mean' replaces the relevance weights by the uniform mean.")
LOO = Sweep("loo", "Leave-one-out and history alternatives (paper Section 4)", (
    Variant("full_bc", "Full, BC only", FULL),
    Variant("full", "Full (BC + GRPO)", FULL, bc=False, grpo=True, bc_from="full_bc",
            paper=_paper(sr=61.38)),
    Variant("no_dta_bc", "Full - DTA, BC only", _NO_DTA),
    Variant("no_dta", "Full - DTA (no history aggregation)", _NO_DTA, bc=False, grpo=True,
            bc_from="no_dta_bc", paper=_paper(sr=46.74)),
    Variant("no_loc_bc", "Full - LOC, BC only", _NO_LOC),
    Variant("no_loc", "Full - LOC", _NO_LOC, bc=False, grpo=True, bc_from="no_loc_bc",
            paper=_paper(sr=50.90)),
    Variant("mean_history_bc", "DTA -> mean of history, BC only", _MEAN_HISTORY),
    Variant("mean_history", "DTA -> mean of history", _MEAN_HISTORY, bc=False, grpo=True,
            bc_from="mean_history_bc", paper=_paper(sr=55.43)),
), note=_LOO_NOTE)

# The ladder and the leave-one-out rows as one run: the loo rows that are ladder rows
# (the full model's BC and GRPO, the BC of full - LOC, which is "+ sparse grounding") are
# trained once, so the run is 7 BC rows and 4 GRPO rows, scheduled together by --workers.
_LADDER_ROWS = {"full_bc": "loc", "no_loc_bc": "sparse", "full": "full"}
ABLATION = Sweep("ablation", "Cumulative ablation (paper Table 4) and leave-one-out", (
    LADDER.variants + tuple(
        replace(v, bc_from=_LADDER_ROWS.get(v.bc_from, v.bc_from))
        for v in LOO.variants if v.name not in _LADDER_ROWS)
), note=LADDER.note + " " + _LOO_NOTE)

# Reward ablation: every GRPO variant starts from the one BC policy of variant "bc" and
# trains side by side with the others in one compiled program (the weights are traced).
_ZERO = {"lam_p": 0.0, "lam_s": 0.0, "lam_r": 0.0, "lam_c": 0.0}


def _reward(**on: float) -> tuple[tuple[str, float], ...]:
    d = dict(_ZERO, **on)
    return tuple(sorted(d.items()))


_DEFAULT = RewardParams()
REWARD = Sweep("reward", "Reward ablation (paper Section 4)", (
    Variant("bc", "BC policy (the common start)", FULL),
    Variant("basic", "Basic GRPO (goal/stop reward only)", FULL, bc=False, grpo=True,
            bc_from="bc", reward=_reward(), paper=_paper(sr=57.42)),
    Variant("semantic", "+ semantic only", FULL, bc=False, grpo=True, bc_from="bc",
            reward=_reward(lam_s=_DEFAULT.lam_s), paper=_paper(sr=58.52)),
    Variant("progress", "+ progress only", FULL, bc=False, grpo=True, bc_from="bc",
            reward=_reward(lam_p=_DEFAULT.lam_p), paper=_paper(sr=59.52)),
    Variant("path", "+ path compliance only", FULL, bc=False, grpo=True, bc_from="bc",
            reward=_reward(lam_r=_DEFAULT.lam_r, lam_c=_DEFAULT.lam_c),
            paper=_paper(sr=58.91)),
    Variant("composite", "Full composite", FULL, bc=False, grpo=True, bc_from="bc",
            reward=(), paper=_paper(sr=61.38)),
), note="Our goal term r_goal (STOP within the success radius) is the success/goal reward of "
        "basic GRPO, so the paper's 'goal/stop-only' row (58.24 SR) coincides with basic GRPO "
        "here and is not run twice. Path compliance is the revisit and deviation penalties "
        "together (lam_r, lam_c).")

SWEEPS = {s.kind: s for s in (LADDER, LOO, ABLATION, REWARD)}


# ----------------------------------------------------------------------------- robustness


@dataclass(frozen=True)
class NoiseSetting:
    """One point of the robustness grid: ``family`` (the knob varied) at ``level``."""

    family: str  # "clean" | "image_sigma" | "pose_drift_sigma" | "miss_rate" | "label_noise"
    level: float

    @property
    def name(self) -> str:
        return "clean" if self.family == "clean" else f"{self.family}={self.level:g}"

    def params(self) -> NoiseParams:
        return NoiseParams() if self.family == "clean" else NoiseParams(**{self.family:
                                                                             self.level})


NOISE_LEVELS = {
    "image_sigma": (0.05, 0.10, 0.20),  # Gaussian RGB noise, image in [0, 1]
    "pose_drift_sigma": (0.1, 0.3, 1.0),  # m (and rad/10) of random walk per moving step
    "miss_rate": (0.1, 0.3, 0.5),  # detector miss probability per object
    "label_noise": (0.1, 0.3, 0.5),  # probability a proposal's category is replaced
}
NOISE_GRID = (NoiseSetting("clean", 0.0),) + tuple(
    NoiseSetting(f, lv) for f, levels in NOISE_LEVELS.items() for lv in levels)
# The paper's robustness figures (full model, AerialVLN-S val-unseen, real images).
PAPER_ROBUST = {"clean": _paper(50.69, 61.38, 71.01),
                "image_sigma=0.1": _paper(58.40, 55.10, 64.85),
                "moderate pose drift": _paper(56.71, 56.98, 66.23)}
