"""Figures over training seeds (#38): every seed's score, their mean, a 95% interval over
seeds and cases, and the training curves with a band over seeds.

One training seed says little: two checkpoints of one run 200k steps apart differed by 1.7
points on the test set, more than several cells' margin. The field's standard for a claim
is several seeds with an interval that knows about them (Henderson et al. 2018; Agarwal et
al. 2021, rliable). ``over_seeds`` is that interval, a stratified bootstrap at two levels:

1. draw as many seeds as there are, with replacement (how much the figure owes the seed);
2. for each drawn seed, draw its episodes again within each stratum (a goal-angle bin of a
   primitive's evaluation, a cell of Tables II/III), each stratum keeping its count
   (how much it owes the cases). A seed's stratum of ``n`` episodes with ``k`` successes
   is a binomial draw ``Binomial(n, k / n)``: the same as resampling its episodes, so the
   counts a manifest or a table keeps are enough.

The figure is the mean over seeds of each seed's success rate (every seed weighs the same,
as rliable's mean over runs); the interval is the bootstrap's 2.5th to 97.5th percentile.
With one seed it is an interval over cases alone, and says so (``seeds`` = 1).

``python -m trainer seeds-summary`` writes, from what the runs already hold (it runs no
episode):

- every recipe's finished seeds with their report-seed figure (drops as failures, the
  strict read-out: each seed's manifest) and the recipe's figure over seeds;
- with ``--tables K=path`` (a ``paper_tables.json`` per seed's chain, e.g. from
  ``paper-tables --recipe-seed K``), each row's cells per seed and over seeds;
- ``training_curves.png``: each recipe's in-training test success against env steps, a thin
  line a seed, their mean and the band between the lowest and highest seed.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

BOOTSTRAP_REPS = 10_000
"""Bootstrap draws: at 10,000 the percentile interval's ends move between rng seeds by at
most one step of the figure's grain (0.5 points for two seeds of 100 episodes;
tests/test_over_seeds.py)."""
LEVEL = 0.95
DEFAULT_OUT = "runs/seeds"
JSON = "seeds.json"
MARKDOWN = "seeds.md"
PLOT = "training_curves.png"


@dataclass(frozen=True)
class SeedCounts:
    """One seed's successes and episodes per stratum (goal-angle bins, table cells)."""

    seed: int
    successes: tuple[int, ...]
    episodes: tuple[int, ...]

    def __post_init__(self) -> None:
        if not self.episodes or len(self.successes) != len(self.episodes):
            raise ValueError(f"seed {self.seed}: successes and episodes need one count a "
                             f"stratum ({len(self.successes)} against {len(self.episodes)})")
        if any(n <= 0 for n in self.episodes) or any(
                not 0 <= k <= n for k, n in zip(self.successes, self.episodes, strict=True)):
            raise ValueError(f"seed {self.seed}: every stratum needs 0 <= successes <= "
                             f"episodes and at least one episode")

    @property
    def rate(self) -> float:
        return sum(self.successes) / sum(self.episodes)


@dataclass(frozen=True)
class OverSeeds:
    """A figure over seeds: the mean of the seeds' rates and its bootstrap interval."""

    seeds: tuple[int, ...]
    rates: tuple[float, ...]
    mean: float
    lo: float
    hi: float
    episodes: int
    """Episodes over every seed."""

    def to_dict(self) -> dict[str, Any]:
        return {"seeds": list(self.seeds), "rates": list(self.rates), "mean": self.mean,
                "ci95": [self.lo, self.hi], "episodes": self.episodes,
                "interval": "stratified bootstrap over seeds and cases"
                            if len(self.seeds) > 1 else "bootstrap over cases (one seed)"}

    def text(self) -> str:
        """``96.5% [93.0, 98.3] over 2 seeds``."""
        n = len(self.seeds)
        return (f"{100 * self.mean:.1f}% [{100 * self.lo:.1f}, {100 * self.hi:.1f}] over "
                f"{n} seed{'s' if n > 1 else ''}")


def over_seeds(counts: Sequence[SeedCounts], reps: int = BOOTSTRAP_REPS, rng_seed: int = 0,
               level: float = LEVEL) -> OverSeeds:
    """The mean success over ``counts``' seeds and its stratified bootstrap interval."""
    if not counts:
        raise ValueError("over_seeds needs at least one seed")
    strata = {len(c.episodes) for c in counts}
    if len(strata) != 1:
        raise ValueError(f"every seed needs the same strata; got {sorted(strata)} of them")
    if len({c.seed for c in counts}) != len(counts):
        raise ValueError("a seed is given twice")
    n = np.array([c.episodes for c in counts], dtype=np.int64)  # (S, K)
    p = np.array([c.successes for c in counts], dtype=np.float64) / n
    rng = np.random.default_rng(rng_seed)
    drawn = rng.integers(0, len(counts), size=(reps, len(counts)))  # seeds, with replacement
    wins = rng.binomial(n[drawn], p[drawn])  # (reps, S, K): each seed's cases again
    means = (wins.sum(-1) / n[drawn].sum(-1)).mean(-1)
    tail = 100 * (1 - level) / 2
    lo, hi = np.percentile(means, [tail, 100 - tail])
    rates = tuple(c.rate for c in counts)
    mean = float(np.mean(rates))
    return OverSeeds(tuple(c.seed for c in counts), rates, mean, min(mean, float(lo)),
                     max(mean, float(hi)), int(n.sum()))


# ------------------------------------------------------------------ what the runs hold
def evaluation_counts(seed: int, evaluation: Mapping[str, Any]) -> SeedCounts:
    """A manifest's evaluation (``held_out``) as counts per goal-angle bin."""
    bins = evaluation["bins"]
    return SeedCounts(seed, tuple(round(b["success_rate"] * b["episodes"]) for b in bins),
                      tuple(int(b["episodes"]) for b in bins))


def recipe_seeds(models_dir: Path) -> list[dict[str, Any]]:
    """Every recipe: its finished seeds' report-seed figures and the figure over them."""
    from trainer.evaluation.held_out import report_evaluation
    from trainer.recipes import RECIPES

    out = []
    for recipe in RECIPES.values():
        per_seed, counts = [], []
        for seed in recipe.seeds:
            manifest = recipe.run_dir(seed, models_dir) / "manifest.json"
            if not manifest.is_file():
                continue
            ev = report_evaluation(json.loads(manifest.read_text()), str(manifest.parent))
            counts.append(evaluation_counts(seed, ev))
            per_seed.append({"seed": seed, "success": ev["success_rate"],
                             "episodes": ev["episodes"], "drop_rate": ev["drop_rate"],
                             "sha256": ev["sha256"]})
        out.append({"recipe": recipe.name, "task": recipe.task, "seeds": per_seed,
                    "over_seeds": over_seeds(counts).to_dict() if counts else None})
    return out


def table_over_seeds(docs: Mapping[int, Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Each row of per-seed ``paper_tables.json`` documents, cell by cell over seeds: the
    rows every seed's table holds (by suite and variant), with the same cells."""
    if not docs:
        return []
    seeds = sorted(docs)
    first = docs[seeds[0]]
    out = []
    for suite, rows in first["tables"].items():
        for row in rows:
            key = (suite, row["variant"], row.get("sequence"))
            matches = {}
            for seed in seeds:
                found = [r for r in docs[seed]["tables"].get(suite, [])
                         if (suite, r["variant"], r.get("sequence")) == key]
                if found:
                    matches[seed] = found[0]
            if len(matches) != len(seeds):
                log.warning("%s %s: not in every seed's table; left out", suite, row["label"])
                continue
            cells = {}
            for cell in row["cells"]:
                if any(not m["cells"].get(cell, {}).get("episodes")
                       or m["cells"][cell].get("success") is None for m in matches.values()):
                    continue  # a cell some seed did not run (--limit, a missing model)
                cells[cell] = over_seeds([
                    SeedCounts(seed, (round(m["cells"][cell]["success"]
                                            * m["cells"][cell]["episodes"]),),
                               (int(m["cells"][cell]["episodes"]),))
                    for seed, m in matches.items()]).to_dict()
            out.append({"suite": suite, "label": row["label"], "variant": row["variant"],
                        "sequence": row.get("sequence"), "paper": row.get("paper"),
                        "cells": cells})
    return out


def read_curve(progress: Path) -> tuple[np.ndarray, np.ndarray]:
    """(env steps, in-training test success) from a run's ``progress.csv``."""
    with progress.open() as f:
        rows = list(csv.DictReader(f))
    return (np.array([float(r["env_steps"]) for r in rows]),
            np.array([float(r["test_success"]) for r in rows]))


def plot_curves(models_dir: Path, path: Path) -> bool:
    """Each recipe with a seed's curve: a thin line a seed, the mean over the seeds that
    reached each step and the band between their lowest and highest; False when none."""
    from trainer.recipes import RECIPES

    panels = []
    for recipe in RECIPES.values():
        curves = {seed: read_curve(recipe.run_dir(seed, models_dir) / "progress.csv")
                  for seed in recipe.seeds
                  if (recipe.run_dir(seed, models_dir) / "progress.csv").is_file()}
        if curves:
            panels.append((recipe, curves))
    if not panels:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
    for ax, (recipe, curves) in zip(axes[0], panels, strict=True):
        for seed, (x, y) in sorted(curves.items()):
            ax.plot(x / 1e6, 100 * y, lw=0.8, alpha=0.6, label=f"seed {seed}")
        grid = np.unique(np.concatenate([x for x, _ in curves.values()]))
        stack = np.array([np.where(grid <= x[-1], np.interp(grid, x, y), np.nan)
                          for x, y in curves.values()])
        reached = ~np.isnan(stack).all(0)
        with np.errstate(invalid="ignore"):
            ax.plot(grid[reached] / 1e6, 100 * np.nanmean(stack[:, reached], 0), color="k",
                    lw=1.6, label="mean")
            ax.fill_between(grid[reached] / 1e6, 100 * np.nanmin(stack[:, reached], 0),
                            100 * np.nanmax(stack[:, reached], 0), color="0.6", alpha=0.3,
                            label="lowest-highest seed")
        ax.axvline(recipe.own_steps / 1e6, color="0.7", ls=":", lw=1)
        ax.set_title(f"{recipe.name} ({recipe.own_steps / 1e6:g}M)")
        ax.set_xlabel("env steps (M)")
        ax.set_ylim(0, 103)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("in-training test success (%)")
    axes[0][0].legend(fontsize=7, loc="lower right")
    fig.suptitle("Recipes' training curves over seeds (each epoch's deterministic test "
                 "episodes, not the report seeds)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def markdown(primitives: Sequence[Mapping[str, Any]],
             tables: Sequence[Mapping[str, Any]]) -> str:
    lines = ["# Results over seeds (#38)", "",
             "Each recipe's finished seeds on their own task's report seeds (5,000,000-"
             "5,000,199, which chose nothing; held read-out, drops as failures), and the mean "
             "over seeds with its 95% interval (stratified bootstrap over seeds and goal-angle "
             "bins: `trainer.evaluation.over_seeds`).", "",
             "| recipe | " + " | ".join(f"seed {k}" for k in (0, 1, 2)) + " | over seeds |",
             "|---|---|---|---|---|"]
    for r in primitives:
        by = {s["seed"]: s for s in r["seeds"]}
        cells = [f"{100 * by[k]['success']:.1f}% ({100 * by[k]['drop_rate']:.1f}% drops)"
                 if k in by else "-" for k in (0, 1, 2)]
        over = r["over_seeds"]
        k = 0 if over is None else len(over["seeds"])
        summary = "-" if over is None else (
            f"**{100 * over['mean']:.1f}%** [{100 * over['ci95'][0]:.1f}, "
            f"{100 * over['ci95'][1]:.1f}] over {k} seed{'s' if k > 1 else ''}")
        lines.append(f"| `{r['recipe']}` | {' | '.join(cells)} | {summary} |")
    if tables:
        lines += ["", "## Tables II/III over seeds", "",
                  "| suite | row | 1 rotation | 2 rotations | 3 rotations |",
                  "|---|---|---|---|---|"]
        for t in tables:
            cells = []
            for n in ("1", "2", "3"):
                c = t["cells"].get(n)
                cells.append("-" if c is None else
                             f"{100 * c['mean']:.1f}% [{100 * c['ci95'][0]:.1f}, "
                             f"{100 * c['ci95'][1]:.1f}] ("
                             + " / ".join(f"{100 * x:.1f}" for x in c["rates"]) + ")")
            lines.append(f"| {t['suite']} | {t['label']} | {' | '.join(cells)} |")
        lines += ["", "A cell: the mean over seeds [95% interval] (each seed's own)."]
    return "\n".join(lines) + "\n"


def parse_tables(spec: str | None) -> dict[int, Path]:
    """``0=path,1=path`` -> {seed: path}."""
    out: dict[int, Path] = {}
    for part in (spec or "").split(","):
        if not part.strip():
            continue
        seed, sep, path = part.partition("=")
        if not sep or not seed.strip().isdigit():
            raise ValueError(f"--tables takes seed=path pairs, not {part!r}")
        if int(seed) in out:
            raise ValueError(f"--tables names seed {seed} twice")
        out[int(seed)] = Path(path.strip())
    return out


def cmd_seeds_summary(args: argparse.Namespace) -> int:
    from trainer.evaluation.robustness import tracked_by_git

    out = Path(args.out)
    files = [out / n for n in (JSON, MARKDOWN, PLOT)]
    committed = [p.name for p in files if p.exists() and tracked_by_git(p)]
    if committed and not args.force:
        raise FileExistsError(f"{out}: {', '.join(committed)} committed; give --force to "
                              f"replace them, or another --out")
    models_dir = Path(args.models)
    primitives = recipe_seeds(models_dir)
    table_files = parse_tables(args.tables)
    docs = {seed: json.loads(p.read_text()) for seed, p in table_files.items()}
    tables = table_over_seeds(docs)
    out.mkdir(parents=True, exist_ok=True)
    (out / JSON).write_text(json.dumps({"recipes": primitives, "tables": tables,
                                        "table_files": {str(k): str(v) for k, v in
                                                        table_files.items()},
                                        "bootstrap_reps": BOOTSTRAP_REPS}, indent=1) + "\n")
    (out / MARKDOWN).write_text(markdown(primitives, tables))
    drew = plot_curves(models_dir, out / PLOT)
    log.info("wrote %s, %s%s", out / JSON, out / MARKDOWN, f", {out / PLOT}" if drew else "")
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "seeds-summary", help="every recipe's seeds, the figure over seeds with its interval, "
        "and the training curves' band (#38); runs nothing", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", default="models", help="models directory (recipe runs under "
                   "<model>/seed-<k>/)")
    p.add_argument("--tables", default=None,
                   help="seed=paper_tables.json pairs, comma-separated: a row's cells over seeds")
    p.add_argument("--out", default=DEFAULT_OUT,
                   help=f"output directory ({DEFAULT_OUT}; a committed results/ only with --force)")
    p.add_argument("--force", action="store_true", help="replace committed output files")
    p.set_defaults(func=cmd_seeds_summary)
    return p
