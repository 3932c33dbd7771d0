"""The row families of the paper's tables: how every test-set case of a row is run.

A row family (``Variant``) is a name and the few choices that turn a test-set case into
an episode request: chained or end to end, open loop or converging, the large-rotation
split, who runs the stages that start tilted, whose plan. ``paper-tables`` runs the
families its flags or ``--rows`` name, ``budget-curves`` one of them at every point, and
``python -m service paper-tables`` parses the same flags; they all take the families
from here, so a row's name in a results file (``"variant"`` of every per-case row and
table row) means one thing everywhere. This module runs nothing and loads no model.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from trainer.chain.request import AUTO_TILTED, AWARE_TILTED, CHAINED, PLAIN_TILTED

SUITE_E2E_TASK = {"xyz": "rotate-xyz", "parallel": "rotate-parallel"}
"""suite -> the end-to-end task whose model runs that suite's end-to-end (and hybrid) rows."""
BY_E2E = "e2e"
"""``Variant.tilted`` of a hybrid row: the suite's end-to-end model runs the tilted stages."""


@dataclass(frozen=True)
class Variant:
    """One row family: how every case is run (chained rows split by the case's sequence)."""

    name: str
    policy: str = CHAINED
    """"chained", or "e2e": then the suite's end-to-end model."""
    mode: str = "open_loop"
    split_large: bool = False
    stages: int = 3
    """End-to-end budget in stage budgets (3 = the chain's total, 1 = one stage's)."""
    tilted: str = PLAIN_TILTED
    """Who runs a chained stage that starts tilted or after the first
    (``EpisodeRequest.tilted_stages``): "plain" (the paper's chain), "aware" (the loaded
    chain-aware variants, #12), "auto"
    (those, else ``rotate-xyz``: what ``/episode`` does by default) or ``BY_E2E`` (the
    suite's end-to-end model: a hybrid, charged its budget too)."""
    plan: str | None = None
    """The first plan's sequence in place of the case's: "auto" lets the planner choose it
    (``planner.measured_rule``); the case's sequence then only names the cell its goal is
    drawn for. None: the case's own sequence, as the paper's rows run."""

    def label(self, sequence: str, steps_per_stage: int) -> str:
        """The row's name in the tables: the sequence and what this family changes."""
        if self.policy != CHAINED:
            return f"End-to-end HER ({self.stages * steps_per_stage} steps)"
        extras = [t for t, on in (("converging", self.mode == "converge"),
                                  ("split large", self.split_large),
                                  ("chain-aware on tilted stages",
                                   self.tilted == AWARE_TILTED),
                                  ("auto on tilted stages", self.tilted == AUTO_TILTED),
                                  ("e2e on tilted stages", self.tilted == BY_E2E),
                                  ("planner's sequence", self.plan == "auto")) if on]
        name = "-".join(sequence)
        return f"{name} ({', '.join(extras)})" if extras else name


OPEN = Variant("open")
SPLIT = Variant("split", split_large=True)
CONVERGE = Variant("converge", mode="converge")
CONVERGE_SPLIT = Variant("converge+split", mode="converge", split_large=True)
OPEN_AWARE = Variant("open+aware", tilted=AWARE_TILTED)
CONVERGE_AWARE = Variant("converge+aware", mode="converge", tilted=AWARE_TILTED)
CONVERGE_AUTO = Variant("converge+auto", mode="converge", tilted=AUTO_TILTED)
"""Chain-aware variants, and rotate-xyz where its stage table measured the axis."""
CONVERGE_PLANNED = Variant("converge+aware+planned", mode="converge", tilted=AWARE_TILTED,
                           plan="auto")
"""``converge+aware`` with ``sequence: auto``: the planner's choice of the first plan's
sequence against the case's fixed one."""
OPEN_HYBRID = Variant("open+e2e", tilted=BY_E2E)
CONVERGE_HYBRID = Variant("converge+e2e", mode="converge", tilted=BY_E2E)
E2E_FULL = Variant("e2e-3", policy="e2e", stages=3)
E2E_ONE = Variant("e2e-1", policy="e2e", stages=1)
VARIANTS = {v.name: v for v in (OPEN, SPLIT, CONVERGE, CONVERGE_SPLIT, OPEN_AWARE,
                                CONVERGE_AWARE, CONVERGE_AUTO, CONVERGE_PLANNED, OPEN_HYBRID,
                                CONVERGE_HYBRID, E2E_FULL, E2E_ONE)}
"""Every row family by name, for ``--rows``."""


def choose_variants(split_large: bool = False, all_variants: bool = False,
                    converge: bool = False, hybrid: bool = False,
                    aware: bool = False) -> list[Variant]:
    """Open loop and both end-to-end budgets always; the rest when flagged."""
    out = [OPEN]
    if split_large or all_variants:
        out.append(SPLIT)
    if converge or all_variants:
        out.append(CONVERGE)
    if all_variants:
        out.append(CONVERGE_SPLIT)
    if aware or all_variants:
        out += [OPEN_AWARE, CONVERGE_AWARE, CONVERGE_AUTO]
    if hybrid or all_variants:
        out += [OPEN_HYBRID, CONVERGE_HYBRID]
    return [*out, E2E_FULL, E2E_ONE]


def parse_rows(text: str) -> list[Variant]:
    """``--rows``: comma-separated row family names, exactly those and in that order."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in VARIANTS]
    if bad or not names:
        raise ValueError(f"--rows takes some of {', '.join(VARIANTS)}, not {text!r}")
    return [VARIANTS[n] for n in dict.fromkeys(names)]


def variants_from_args(args: argparse.Namespace) -> list[Variant]:
    """The rows ``paper-tables`` (here or through the service) was asked for: ``--rows``
    exactly, else the flags' families."""
    if args.rows is not None:
        return parse_rows(args.rows)
    return choose_variants(args.split_large, args.all_variants, args.converge, args.hybrid,
                           args.aware)
