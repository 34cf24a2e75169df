"""The quickstart's report: a results table, success plots per task and method, links to media."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from himem.data.store import atomic_write_text

METHOD_NAMES = {
    "expert": "scripted expert",
    "himem": "HiMem-WAM",
    "no_memory": "w/o memory",
    "no_stage2": "w/o Stage II",
    "dense_history": "dense history",
    "paper_literal": "paper-literal",
    "oracle_boundaries": "expert boundaries (oracle)",
    "augmented": "HiMem-WAM, augmented",
    "no_stage2_augmented": "w/o Stage II, augmented",
    "minilm": "HiMem-WAM, MiniLM",
    "no_stage2_minilm": "w/o Stage II, MiniLM",
    "minus_subgoal": "- L_sub",
    "minus_chunk_discount": "- chunk discount",
    "minus_palette": "- palette queries + grounding",
    "minus_pos_weight": "- BCE pos weights",
    "minus_pooled_ratio": "- pooled L_ratio",
}


def additions_table(results: dict[str, Any]) -> str:
    """Markdown table of what each of our additions buys: per memory type, the full model's mean success, then each
    ``minus_<addition>`` variant's and its difference from the full model (points), and the paper-literal row; "" when
    no such variant ran."""
    tasks = results["tasks"]
    rows = [m for m in ("paper_literal", *(k for k in METHOD_NAMES if k.startswith("minus_")))
            if any(m in t["success"] for t in tasks.values())]
    if not rows:
        return ""
    groups = [g for g in ("M1", "Mn", "markov") if any(t["memory"] == g for t in tasks.values())]

    def mean(m: str, g: str) -> float | None:
        vals = [t["success"][m] for t in tasks.values() if t["memory"] == g and m in t["success"]]
        return sum(vals) / len(vals) if vals else None

    out = ["| variant | " + " | ".join(f"mean {g}" for g in groups) + " |", "|---|" + "---|" * len(groups)]
    out.append("| HiMem-WAM (all additions) | " + " | ".join(
        "-" if mean("himem", g) is None else f"{100 * mean('himem', g):.0f}%" for g in groups) + " |")
    for m in rows:
        cells = []
        for g in groups:
            v, full = mean(m, g), mean("himem", g)
            cells.append("-" if v is None else f"{100 * v:.0f}%" + ("" if full is None else f" ({100 * (v - full):+.0f})"))
        out.append(f"| {METHOD_NAMES.get(m, m)} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def results_table(results: dict[str, Any], names: dict[str, str] | None = None) -> str:
    """Markdown table: one row per task, one column per method, success in %, with the memory type. ``names``: column
    titles of methods (default METHOD_NAMES, else the key)."""
    names = {**METHOD_NAMES, **(names or {})}
    tasks = results["tasks"]
    methods: list[str] = []
    for t in tasks.values():
        for m in t["success"]:
            if m not in methods:
                methods.append(m)
    head = "| task | memory | episodes | " + " | ".join(names.get(m, m) for m in methods) + " |"
    sep = "|---|---|---|" + "---|" * len(methods)
    rows = [head, sep]
    for name, t in tasks.items():
        cells = []
        for m in methods:
            v = t["success"].get(m)
            ci = t.get("ci95", {}).get(m)
            cells.append("-" if v is None else (f"{100 * v:.0f}%" + (f" [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]" if ci else "")))
        rows.append(f"| {name} | {t['memory']} | {t['episodes']} | " + " | ".join(cells) + " |")
    # averages per memory type
    for mem in ("M1", "Mn", "markov"):
        group = [t for t in tasks.values() if t["memory"] == mem]
        if not group:
            continue
        cells = []
        for m in methods:
            vals = [t["success"][m] for t in group if m in t["success"]]
            cells.append(f"**{100 * sum(vals) / len(vals):.0f}%**" if vals else "-")
        rows.append(f"| *mean {mem}* | {mem} | | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def seeds_table(results: dict[str, Any], names: dict[str, str] | None = None) -> str:
    """Markdown table over training seeds (results["seeds"], ``himem quickstart --seeds N``): per task and method the
    mean success, in brackets the lowest and highest seed, and the 95% Wilson interval of all seeds' episodes pooled;
    then the means per memory type. "" with one seed."""
    seeds = results.get("seeds")
    if not seeds:
        return ""
    names = {**METHOD_NAMES, **(names or {})}
    methods: list[str] = []
    for t in seeds["tasks"].values():
        methods += [m for m in t["success"] if m not in methods]

    def cell(st: dict | None, bold: bool = False) -> str:
        if st is None:
            return "-"
        mean = f"{100 * st['mean']:.0f}%"
        ci = st.get("pooled", {}).get("ci95")
        pooled = f", CI {100 * ci[0]:.0f}-{100 * ci[1]:.0f}" if ci else ""
        return (f"**{mean}**" if bold else mean) + f" [{100 * st['min']:.0f}-{100 * st['max']:.0f}{pooled}]"

    out = [f"| task | memory | {' | '.join(names.get(m, m) for m in methods)} |", "|---|---|" + "---|" * len(methods)]
    for name, t in seeds["tasks"].items():
        out.append(f"| {name} | {t['memory']} | " + " | ".join(cell(t["success"].get(m)) for m in methods) + " |")
    for g in ("M1", "Mn", "markov"):
        if g in seeds["means"]:
            out.append(f"| *mean {g}* | {g} | " + " | ".join(cell(seeds["means"][g].get(m), True) for m in methods) + " |")
    return "\n".join(out)


def cue_swap_table(results: dict[str, Any], names: dict[str, str] | None = None) -> str:
    """Markdown table of the cue-swap test (``himem.eval.cue_swap``), or "" when none was run."""
    names = {**METHOD_NAMES, **(names or {})}
    rows = [(name, t) for name, t in results["tasks"].items() if t.get("cue_swap")]
    if not rows:
        return ""
    methods: list[str] = []
    for _, t in rows:
        methods += [m for m in t["cue_swap"] if m not in methods]
    out = ["| task | layouts | cue-blind bound | " + " | ".join(names.get(m, m) for m in methods) + " |",
           "|---|---|---|" + "---|" * len(methods)]
    for name, t in rows:
        cs = t["cue_swap"]
        first = next(iter(cs.values()))
        cells = [f"{100 * cs[m]['mean_success']:.0f}% ({cs[m]['multi_cue_layouts']}/{cs[m]['layouts']})" if m in cs else "-"
                 for m in methods]
        out.append(f"| {name} | {first['layouts']} | {100 * first['cue_blind_bound']:.0f}% | " + " | ".join(cells) + " |")
    return "\n".join(out)


def plot_success(results: dict[str, Any], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tasks = list(results["tasks"])
    methods: list[str] = []
    for t in results["tasks"].values():
        for m in t["success"]:
            if m not in methods:
                methods.append(m)
    fig, ax = plt.subplots(figsize=(max(6, 1.4 * len(tasks)), 3.6))
    w = 0.8 / max(1, len(methods))
    x = np.arange(len(tasks))
    for j, m in enumerate(methods):
        vals = [results["tasks"][t]["success"].get(m, np.nan) for t in tasks]
        ax.bar(x + (j - (len(methods) - 1) / 2) * w, vals, w, label=METHOD_NAMES.get(m, m))
    ax.set_xticks(x, [f"{t}\n({results['tasks'][t]['memory']})" for t in tasks], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    ax.legend(fontsize=8, ncol=min(4, len(methods)))
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def _relative(p: Path, out_dir: Path) -> Path:
    """``p`` relative to the report's directory when it lies inside it (links in report.md), else ``p``."""
    try:
        return p.resolve().relative_to(out_dir.resolve())
    except ValueError:
        return p


def training_steps_line(results: dict[str, Any]) -> str:
    """One line of the optimizer steps each stage trained (from the results' config) and the quickstart's budget scale."""
    c = results["config"]

    def get(section: str, name: str) -> Any:
        return c.get(section, {}).get(name, "?")

    scale = results.get("quickstart", {}).get("budget_scale", 1.0)
    return (f"Training steps: Stage I {get('train1', 'steps')}, skill discovery {get('skills', 'steps')}, grounding warmup "
            f"{get('policy', 'ground_steps')}, Stage II {get('train2', 'steps')}, Stage III {get('train3', 'steps')} "
            f"({get('memory', 'teacher_warmup_steps')} teacher-forced); budget scale {scale:g}.")


def write_report(out_dir: Path, results: dict[str, Any], media: dict[str, list[str]] | None = None, notes: list[str] | None = None) -> Path:
    """Write ``results.json`` and ``report.md`` (+ plots) into ``out_dir``; returns the report path."""
    out_dir = Path(out_dir)
    atomic_write_text(out_dir / "results.json", json.dumps(results, indent=2))
    plot = plot_success(results, out_dir / "plots" / "success.png")
    lines = ["# HiMem-WAM quickstart report", ""]
    m = results.get("machine") or {}
    on = f" on {m['cores']} cores of {m['cpu']} (torch {m['torch']}, CPU kernels {m['torch_cpu_capability']})" if m else ""
    lines += [f"Wall time: {results['wall_seconds'] / 60:.1f} min{on}. Config preset: `{results['config'].get('preset', '?')}`.", ""]
    lines += [training_steps_line(results), ""]
    lines += ["## Closed-loop success", "", results_table(results), "", f"![success per task and method]({plot.relative_to(out_dir)})", ""]
    st = seeds_table(results)
    if st:
        lines += [f"## Over {results['seeds']['n']} training seeds", "",
                  ("Each seed is the whole training (Stage I to III) with config seed k, on the same demonstrations and "
                   "evaluation seeds; the table above is seed 0. Cells: mean success over the seeds [lowest-highest "
                   "seed]; a memory type's mean is taken per seed, then over seeds."), "", st, ""]
    else:
        lines += [(f"One training seed (config `seed` {results['config'].get('seed', 0)}): another seed trains a different "
                   "policy. `himem quickstart --seeds 3` retrains the whole method with two more seeds and reports the "
                   "mean and range over seeds (docs/quickstart.md)."), ""]
    adds = additions_table(results)
    if adds:
        lines += ["## The paper's method and our additions", "",
                  ("The paper-literal row is the method as the paper writes it (no L_sub, a uniform chunk loss, no "
                   "palette queries or grounding warmup, plain BCE, L_ratio per sequence); each '-' row is the full model "
                   "with one addition removed (himem.quickstart.ablations.ADDITIONS). Mean success per memory type, and in "
                   "brackets the difference from the full model in points."), "", adds, ""]
    cs = cue_swap_table(results)
    if cs:
        lines += ["## Does the policy use the cue? (cue swap)", "",
                  ("Every layout is run once per cue value, all else equal. After the cue is hidden those episodes look "
                   "the same, so a policy that ignores the cue succeeds on at most one cue per layout: its mean success "
                   "over cues is at most the cue-blind bound. Where the robot acts while the cue is still visible "
                   "(put_back_block: it carries the block off the cued spot), a policy can leave a trace of the cue in "
                   "the scene, such as where on the mat it put the block, and pass the bound without memory. Cells: "
                   "mean success over layouts and cues (layouts solved for more than one cue)."), "", cs, ""]
    for title, paths in (media or {}).items():
        if not paths:
            continue
        lines += [f"## {title}", ""]
        for p in paths:
            rel = _relative(Path(p), out_dir)
            lines.append(f"![{rel.name}]({rel})" if str(rel).endswith(".png") else f"- [{rel.parent.name}/{rel.name}]({rel})")
        lines.append("")
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    atomic_write_text(out_dir / "report.md", "\n".join(lines))
    return out_dir / "report.md"
