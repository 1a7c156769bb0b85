"""A sweep's outputs: ``sweep.json``, ``sweep.md`` and the plots.

``sweep.json``: ``{"kind", "title", "protocol", "env_preset", "perception", "seeds",
"splits", "metrics", "rows": [{"name", "label", "paper", "per_seed": {seed: {split: {metric: v}}},
"mean": {split: {metric: v}}, "std": {...}, ...}], "wall_s", "backend", "device", ...}``.
Metrics: NE (m), SR, OSR, SPL, SPLc (%), plus nDTW and SDTW (%) under the AerialVLN
protocol; std is the sample standard deviation over seeds (0 for one seed).
``perception``: ``{"mode": "learned" | "oracle"}`` and, when learned, where the frozen
detector came from and its held-out quality (``ap50``, ``ground_recall``, ...) when known.
A training sweep records its ``preset``; the robustness sweep its ``source`` directory,
``variant`` and ``trained`` (what the evaluated parameters are: a sweep variant or a main
job's checkpoint).

``sweep.md`` lays each sweep out as the paper's tables (mean ± std over seeds) for the
headline split (val_unseen when evaluated), the paper's figures in their own table under a
heading that says they come from a different, real-image benchmark, then every split.
Plots: ``plots/sr_bars.png`` (SR per row, seed error bars) for training sweeps,
``plots/noise.png`` (SR and NE against each noise level) for the robustness sweep.
"""

from __future__ import annotations

import json
import os

import jax
import numpy as np

from s2d_jax.configs import TrainConfig

BASE_METRICS = ("ne", "sr", "osr", "spl", "spl_clipped")
DTW_METRICS = ("ndtw", "sdtw")
NAMES = {"ne": "NE↓", "sr": "SR↑", "osr": "OSR↑", "spl": "SPL↑", "spl_clipped": "SPLc↑",
         "ndtw": "nDTW↑", "sdtw": "SDTW↑"}
PAPER_SOURCE = ("S2D paper, Section 4 and Table 4: AerialVLN-S validation-unseen with real "
                "images, a different benchmark from ours (procedural synthetic cities); the "
                "figures are not comparable, only the direction of each step is.")


def metrics_for(protocol: str) -> tuple[str, ...]:
    return BASE_METRICS + (DTW_METRICS if protocol == "aerialvln" else ())


def row(name: str, label: str, paper: dict, rec: dict, **extra) -> dict:
    """A report row from a variant record (``per_seed`` from its ``eval``)."""
    keep = ("stages", "switches", "reward", "wall_s", "calls_s", "traces", "compiles", "group",
            "members", "reused_from", "fingerprint")
    out = {"name": name, "label": label, "paper": paper, "per_seed": rec["eval"]}
    out.update({k: rec[k] for k in keep if k in rec})
    out.update(extra)
    return out


def _stats(per_seed: dict, splits, metrics) -> tuple[dict, dict]:
    mean, std = {}, {}
    for split in splits:
        vals = {m: [per_seed[s][split][m] for s in per_seed if m in per_seed[s][split]]
                for m in metrics}
        mean[split] = {m: round(float(np.mean(v)), 3) for m, v in vals.items() if v}
        std[split] = {m: round(float(np.std(v, ddof=1)) if len(v) > 1 else 0.0, 3)
                      for m, v in vals.items() if v}
    return mean, std


def sweep_record(kind: str, title: str, note: str, base: TrainConfig, seeds, rows: list,
                 wall_s: float, meta: dict | None = None,
                 perception: dict | None = None, unfinished=()) -> dict:
    """The ``sweep.json`` object (module docstring); ``unfinished``: the variants a
    ``--stop-after`` left for a later ``--resume`` (no row of theirs)."""
    splits = list(base.eval.splits)
    metrics = metrics_for(base.env.protocol)
    for r in rows:
        r["mean"], r["std"] = _stats(r["per_seed"], splits, metrics)
    dev = jax.devices()[0]
    return {"kind": kind, "title": title, "note": note, "protocol": base.env.protocol,
            "env_preset": base.env.preset,
            "perception": dict(perception or {"mode": base.perception}),
            "seeds": list(seeds), "splits": splits,
            "episodes": base.eval.episodes, "metrics": list(metrics), "rows": rows,
            "paper_source": PAPER_SOURCE, "wall_s": round(wall_s, 1),
            "unfinished": list(unfinished),
            "backend": jax.default_backend(), "device": getattr(dev, "device_kind", str(dev)),
            **(meta or {})}


def headline_split(result: dict) -> str:
    return "val_unseen" if "val_unseen" in result["splits"] else result["splits"][0]


def _table(result: dict, split: str, first: str = "Variant") -> list[str]:
    ms = result["metrics"]
    lines = [f"| {first} | " + " | ".join(NAMES[m] for m in ms) + " |",
             "|---|" + "---|" * len(ms)]
    for r in result["rows"]:
        mean, std = r["mean"].get(split, {}), r["std"].get(split, {})
        # One seed has no spread: its figure alone, not "± 0.0" (a sample std needs two).
        many = len(result["seeds"]) > 1
        cells = [f"{mean[m]:.1f}" + (f" ± {std[m]:.1f}" if many else "") if m in mean else "–"
                 for m in ms]
        lines.append(f"| {r['label']} | " + " | ".join(cells) + " |")
    return lines


def _paper_table(result: dict, first: str = "Variant") -> list[str]:
    rows = [r for r in result["rows"] if r.get("paper")]
    if not rows:
        return []
    ms = ("ne", "sr", "osr")
    lines = ["", "### Paper figures: a different, real-image benchmark (AerialVLN-S "
             "validation-unseen)", "", result["paper_source"], "",
             f"| {first} | " + " | ".join(NAMES[m] for m in ms) + " |", "|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['label']} | " + " | ".join(
            f"{r['paper'][m]:.2f}" if m in r["paper"] else "–" for m in ms) + " |")
    return lines


MAIN_PROGRAMS = ("bc_step", "grpo_step", "evaluate", "evaluate_noise")


def _compiles(counts: dict) -> str:
    """The main programs' XLA compilations, then how many small ones (eager ops) beside."""
    main = [f"{k[4:-1]} {v}" for k, v in sorted(counts.items())
            if k[4:-1] in MAIN_PROGRAMS]
    rest = sum(v for k, v in counts.items() if k[4:-1] not in MAIN_PROGRAMS)
    return ", ".join(main + ([f"{rest} small"] if rest else []))


def perception_line(per: dict) -> str:
    """One sentence on what the policy perceived through (``sweep.json``'s perception)."""
    if per.get("mode") == "oracle":
        return ("Perception: oracle (the simulator's exact proposals and grounding; no "
                "detector).")
    src = per.get("detector", "?")
    by = ("trained once for this sweep with seed "
          f"{per.get('seed', '?')}'s detect key ({per.get('steps', '?')} steps)"
          if per.get("trained_by") == "sweep" else f"from {per.get('trained_by', '?')}")
    q = (f", val_unseen AP@0.5 {per['ap50']:.2f}, grounding recall "
         f"{per['ground_recall']:.2f}" if "ap50" in per and "ground_recall" in per else "")
    return (f"Perception: learned (the frozen detector and grounding head `{src}`, {by}{q}; "
            "every seed and row perceives through it).")


def _origin(result: dict) -> str:
    """What the rows were trained from: a robust grid's source (robust.Source's description:
    a sweep variant or a main job's checkpoint), or a sweep's preset."""
    if result["kind"] == "robust":
        return f"trained as {result['trained']}"
    return f"preset `{result.get('preset', '?')}`"


def markdown(result: dict) -> str:
    head = headline_split(result)
    first = "Noise setting" if result["kind"] == "robust" else "Variant"
    lines = [f"# {result['title']}", "",
             f"Benchmark: {result['env_preset']}-synth ({result['protocol']} protocol), "
             f"{_origin(result)}, seeds {result['seeds']}, "
             f"{result['episodes']} episodes a split; "
             + ("mean ± std (sample) over seeds" if len(result["seeds"]) > 1
                else "one seed, so no spread is shown")
             + ". NE in "
             "metres; SR, OSR, SPL, SPLc in percent (SPL: OpenFly's unclipped formula; SPLc: "
             "Anderson et al.).", "", perception_line(result.get("perception", {})), "",
             f"## Ours: {head}", ""]
    lines += _table(result, head, first)
    if result.get("unfinished"):
        lines += ["", "Not run yet (stopped by `--stop-after`; `--resume` trains them): "
                  + ", ".join(f"`{n}`" for n in result["unfinished"]) + "."]
    lines += _paper_table(result, first)
    if result.get("note"):
        lines += ["", result["note"]]
    for split in result["splits"]:
        if split != head:
            lines += ["", f"## Ours: {split}", ""] + _table(result, split, first)
    lines += ["", "## Cost", "", f"Total wall time {result['wall_s']:.0f} s on "
              f"{result['backend']} ({result['device']}).", "",
              "| row | wall s | first step call / the other calls, s | compiled programs "
              "(XLA compilations) |", "|---|---|---|---|"]
    for r in result["rows"]:
        w = ", ".join(f"{k} {v:.0f}" for k, v in r.get("wall_s", {}).items())
        c = ", ".join(f"{st} {t['first_s']:.1f} / {t['rest_s']:.1f}"
                      for st, t in r.get("calls_s", {}).items())
        if r.get("reused_from"):
            w = c = f"copied from {r['reused_from']}"
        comp = _compiles(r.get("compiles", {}))
        lines.append(f"| {r['label']} | {w} | {c or '–'} | {comp or '–'} |")
    return "\n".join(lines) + "\n"


def plot_sr_bars(result: dict, path: str) -> None:
    """SR per row (mean, seed std as error bars), one bar group per split."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, splits = result["rows"], result["splits"]
    x = np.arange(len(rows))
    width = 0.8 / len(splits)
    fig, ax = plt.subplots(figsize=(max(6, 1.4 * len(rows)), 4))
    for i, split in enumerate(splits):
        mean = [r["mean"].get(split, {}).get("sr", np.nan) for r in rows]
        std = [r["std"].get(split, {}).get("sr", 0.0) for r in rows]
        ax.bar(x + (i - (len(splits) - 1) / 2) * width, mean, width, yerr=std, capsize=3,
               label=split)
    ax.set_xticks(x, [r["label"] for r in rows], rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("SR (%)")
    ax.set_title(f"{result['title']}: SR, mean ± std over seeds {result['seeds']}", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_noise(result: dict, path: str) -> None:
    """SR and NE against each noise family's level (the clean setting at level 0)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    clean = [r for r in result["rows"] if r["family"] == "clean"]
    fams = [f for f in dict.fromkeys(r["family"] for r in result["rows"]) if f != "clean"]
    fig, axes = plt.subplots(2, len(fams), figsize=(3.2 * len(fams), 5.5), squeeze=False)
    for j, fam in enumerate(fams):
        rows = clean + [r for r in result["rows"] if r["family"] == fam]
        lv = [r["level"] for r in rows]
        for i, m in enumerate(("sr", "ne")):
            ax = axes[i, j]
            for split in result["splits"]:
                ax.errorbar(lv, [r["mean"][split][m] for r in rows],
                            yerr=[r["std"][split][m] for r in rows], marker="o", capsize=3,
                            label=split)
            ax.set_xlabel(fam)
            ax.set_ylabel("SR (%)" if m == "sr" else "NE (m)")
            if i == 0 and j == 0:
                ax.legend(fontsize=7)
    fig.suptitle(f"{result['title']}: mean ± std over seeds {result['seeds']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(run_dir: str, result: dict) -> None:
    """``sweep.json``, ``sweep.md`` and the sweep's plot in ``run_dir``."""
    os.makedirs(os.path.join(run_dir, "plots"), exist_ok=True)
    with open(os.path.join(run_dir, "sweep.json"), "w") as f:
        json.dump(result, f, indent=1, default=float)
    with open(os.path.join(run_dir, "sweep.md"), "w") as f:
        f.write(markdown(result))
    if result["kind"] == "robust":
        plot_noise(result, os.path.join(run_dir, "plots", "noise.png"))
    elif result["rows"]:  # a run stopped before its first row has nothing to draw
        plot_sr_bars(result, os.path.join(run_dir, "plots", "sr_bars.png"))
