"""The benches' goals and the paper's figures they are held against, stated once.

Each `Goal` names the figure a bench checks, its bound and unit, and where the bound comes
from: the paper (Yoo et al., *MOE-Care*; its Tables I-III and Section IV) or a project target
set beside a figure of the paper. The benches' pass/fail (`moecare bench ... ` exits 1 when
a goal is missed) and the results page (`moecare results`) read them from here.
"""

from __future__ import annotations

from dataclasses import dataclass

PAPER = "Yoo et al., MOE-Care"

# Table I of the paper: (condition, markers per finger) -> (avg CD, max CD), mm.
PAPER_TABLE_I_MM = {
    ("side", 7): (1.16, 3.19),
    ("side", 4): (1.23, 3.47),
    ("back", 7): (1.17, 3.18),
    ("back", 4): (1.19, 3.35),
}

# Table II of the paper: (subject, method) -> (avg CD, max CD), mm.
PAPER_TABLE_II_MM = {
    ("bald", "ours"): (6.58, 13.88),
    ("bald", "baseline"): (7.76, 12.81),
    ("wig", "ours"): (12.22, 21.54),
    ("wig", "baseline"): (13.73, 23.74),
    ("arm", "ours"): (6.24, 16.56),
    ("arm", "baseline"): (6.88, 14.45),
}

# Table III of the paper: (subject, method) -> (avg CD, max CD) over the whole head, mm;
# gp_prior is the GP with the task-dependent prior, gp_sphere the GP with a spherical prior,
# sphere the non-probabilistic method (a fitted sphere).
PAPER_TABLE_III_MM = {
    ("bald", "gp_prior"): (3.64, 16.15),
    ("wig", "gp_prior"): (3.62, 16.36),
    ("bald", "gp_sphere"): (13.83, 35.75),
    ("wig", "gp_sphere"): (14.41, 37.78),
    ("bald", "sphere"): (16.01, 36.59),
    ("wig", "sphere"): (16.05, 38.38),
}


@dataclass(frozen=True)
class Goal:
    """One bound a bench checks.

    Attributes:
        bench: the bench that checks it (`moecare bench NAME`).
        what: the figure, in words.
        op: '<=' (at most) or '>=' (at least).
        value: the bound, in `unit`.
        unit: SI unit or '' for counts and ratios.
        source: where the bound comes from.
    """

    bench: str
    what: str
    op: str
    value: float
    unit: str
    source: str

    def met(self, figure: float) -> bool:
        """Whether `figure` (in `unit`) meets the bound."""
        return figure <= self.value if self.op == "<=" else figure >= self.value

    @property
    def bound(self) -> str:
        """The bound as text, e.g. '<= 2.5 mm'."""
        return f"{self.op} {self.value:g}{' ' + self.unit if self.unit else ''}"


GOALS: dict[str, Goal] = {
    "shape.avg_cd_4_markers": Goal(
        "shape",
        "average Chamfer distance with four markers per finger, every row (hair included)",
        "<=",
        1.0,
        "mm",
        f"project target below {PAPER} Table I (1.19-1.23 mm with four keypoints)",
    ),
    "shape.ms_per_frame": Goal(
        "shape",
        "ARAP fit, median CPU time per frame, every row",
        "<=",
        10.0,
        "ms",
        "project target: a third of the wrist camera's 30 Hz frame period",
    ),
    "shape.speedup_vs_open3d": Goal(
        "shape",
        "open3d's Smoothed ARAP time over ours on the same handles, every row",
        ">=",
        5.0,
        "",
        "project target against the open3d peer in the same run",
    ),
    "contact.avg_cd_vs_paper": Goal(
        "contact",
        "ours' average Chamfer distance as a share of the paper's, every subject",
        "<=",
        0.7,
        "",
        f"project target: 30% below {PAPER} Table II (MOE-Care [Ours])",
    ),
    "contact.ms_per_shape": Goal(
        "contact",
        "contact network, median CPU time per shape",
        "<=",
        50.0,
        "ms",
        "project target: within the perception chain's share of a probe's frames",
    ),
    "surface.whole_avg": Goal(
        "surface",
        "whole head, average Chamfer distance at the active runs' last probe count",
        "<=",
        2.5,
        "mm",
        f"project target below {PAPER} Table III (3.64 bald, 3.62 wig, task prior)",
    ),
    "surface.whole_max": Goal(
        "surface",
        "whole head, maximum Chamfer distance at the active runs' last probe count",
        "<=",
        12.0,
        "mm",
        f"project target below {PAPER} Table III (16.15 bald, 16.36 wig, task prior)",
    ),
    "surface.scalp_avg": Goal(
        "surface",
        "scalp, average Chamfer distance at the active runs' last probe count",
        "<=",
        1.5,
        "mm",
        "project target: the scalp is what the care motions follow",
    ),
    "surface.avg_10_probes": Goal(
        "surface",
        "whole head, average Chamfer distance within 10 probes",
        "<=",
        3.6,
        "mm",
        f"{PAPER} Table III's task-prior figures (3.62-3.64 mm), reached in 10 probes",
    ),
    "pipeline.median_848x480": Goal(
        "pipeline",
        "per-frame perception at 848x480, fast path, median CPU time",
        "<=",
        33.0,
        "ms",
        "the wrist camera's 30 Hz frame period",
    ),
    "pipeline.p95_848x480": Goal(
        "pipeline",
        "per-frame perception at 848x480, fast path, 95th percentile CPU time",
        "<=",
        50.0,
        "ms",
        "project target: one late frame in twenty at most half a period late",
    ),
    "pipeline.shape_agreement": Goal(
        "pipeline",
        "fast against reference path, largest shape difference",
        "<=",
        1e-6,
        "m",
        "project target: the fast path is an optimisation, not an approximation",
    ),
    "pipeline.force_agreement": Goal(
        "pipeline",
        "fast against reference path, largest force difference",
        "<=",
        1e-3,
        "N",
        "project target: the fast path is an optimisation, not an approximation",
    ),
    "solver.replay_deviation": Goal(
        "solver",
        "a run's finger solves replayed with its config, largest fingertip difference",
        "<=",
        0.0,
        "mm",
        "project target: the pipelined rig's processes solve what one process does, bit for bit",
    ),
    "faults.promises_kept": Goal(
        "faults",
        "share of injections meeting every promise, every column",
        ">=",
        1.0,
        "",
        "the Safety promises (README): every fault, every time",
    ),
    "faults.injections": Goal(
        "faults",
        "injections in the campaign",
        ">=",
        200,
        "",
        "project target: about 20 per fault kind",
    ),
    "faults.sim_injections": Goal(
        "faults",
        "injections on the simulated rig",
        ">=",
        20,
        "",
        "project target: every device fault kind on the physics rig too",
    ),
    "haircare.contact": Goal(
        "haircare",
        "strokes on the map: share of the sliding steps in true contact, every head",
        ">=",
        0.95,
        "",
        "issue 16: in contact over the stroke's length",
    ),
    "haircare.force_in_band": Goal(
        "haircare",
        "strokes on the map: in-contact steps with the true normal force within +-50% of the "
        "target, every head",
        ">=",
        0.90,
        "",
        "issue 16: the force held under control",
    ),
    "haircare.max_force": Goal(
        "haircare",
        "strokes on the map: largest true contact force, every head",
        "<=",
        3.0,
        "N",
        f"{PAPER}: forces on the head kept under 3 N",
    ),
    "haircare.scalp_within_3mm": Goal(
        "haircare",
        "strokes on the map: share of the sliding steps with the fingertips within 3 mm of the "
        "true scalp, through 5 mm of hair, every head",
        ">=",
        0.90,
        "",
        "issue 16: the fingers on the scalp, under the hair",
    ),
    "haircare.coverage": Goal(
        "haircare",
        "strokes on the map, every lane combed: share of the true hair region within a "
        "finger's width of a contact path",
        ">=",
        0.80,
        "",
        "issue 16: the whole region combed",
    ),
    "haircare.session": Goal(
        "haircare",
        "the whole session on the map, every lane combed: mapping and combing, robot time",
        "<=",
        300.0,
        "s",
        "issue 16: five minutes of the person's time",
    ),
}
