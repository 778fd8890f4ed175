"""`moecare bench surface`: the paper's Table III (surface reconstruction) in simulation.

Each subject (a bald head, the same head under a 5 mm wig, an arm under a gown; seeded, not the
default config's subjects) is probed by its task tree on the simulated rig, through the whole
chain (rendered frames, keypoints, ARAP, contacts, the surface model), twice: with active
probing (the next probe where the posterior variance is largest) and with the fixed grid. The
probe budget is spent in full (the variance stop is off), so every run has the same number of
probes. Each run folder keeps its contacts per probe (`probe_contacts.npz`), and these are
replayed into the three surface models, so the methods are compared on the same contacts:

- `gp_prior` (the task prior registered to the contacts; the model the run itself used),
- `gp_sphere` (GP on a fitted sphere), `sphere` (the non-probabilistic baseline).

Figures are Chamfer distances between the reconstruction and the ground-truth bald surface
(mm): `avg_cd_mm` the mean of both directions' means, `max_cd_mm` the larger maximum, over the
whole head above the neck (`whole`) and the task region (`scalp`; for the arm, the covered arm).
The error-against-probes curves replay the gp_prior model at every `curve_every` probes for both
strategies. Run folders are kept under the bench folder, and a finished run is not run again,
so an interrupted bench resumes where it stopped.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from moecare_tasks.benches.goals import GOALS, PAPER_TABLE_III_MM
from moecare_tasks.config import REPO_ROOT, AppConfig, load_config
from moecare_tasks.evaluation import error_picture, evaluate
from moecare_tasks.perception_setup import make_surface_service, surface_settings
from moecare_tasks.progress import progress_bar
from moecare_tasks.sim.subjects import build_subject

SUBJECTS = ("bald", "wig", "arm")
STRATEGIES = ("active", "fixed")
METHODS = ("gp_prior", "gp_sphere", "sphere")
_SELECTION = {"active": "variance", "fixed": "fixed"}


FRICTIONLESS_HAIR = ("subject.friction_coefficient=0.0", "subject.tangles.n_tangles=0")
"""The heads' hair as the bench's figures have always been taken: frictionless, no tangles
(the default config's friction 0.3 has a contact offset of its own; README: haircare)."""


@dataclass(frozen=True)
class SurfaceBenchConfig:
    """Settings of the surface bench.

    Attributes:
        subjects: rows to run, from SUBJECTS.
        strategies: probing strategies to run, from STRATEGIES ('active' is needed for the
            table, 'fixed' for the comparison curve).
        n_probes: probe budget of the active runs (the paper: 30).
        fixed_probes: probe budget of the fixed-grid runs (0: n_probes); the curves compare the
            strategies up to it.
        curve_every: the error-against-probes curves are sampled every this many probes.
        head_seed: the head of the bald and wig rows (the default config uses seed 1).
        arm_seed: the arm of the arm row.
        wig_thickness_m: the wig's hair layer, m.
        workers: probing runs in parallel (one process each, one torch thread each).
        settings: extra `--set` assignments for every run (tree parameters or config keys).
        wig_offset: the wig row's contact-offset calibration file (the bald head and the arm
            run with none).
        variation: every run on a MOE varied with this seed (`sim.variation`); None: the
            template itself.
        factor: with `variation`, vary this factor alone.
        calibrated: perception fits a template calibrated on the (varied) rig first
            (`moecare calibrate template`, kept in the bench folder), and the wig's contact
            offset is calibrated again with it on the head form (a file made with another
            template is refused).
        template: the template calibration the calibrated runs use (set by the bench).
    """

    subjects: tuple[str, ...] = SUBJECTS
    strategies: tuple[str, ...] = STRATEGIES
    n_probes: int = 30
    fixed_probes: int = 0
    curve_every: int = 5
    head_seed: int = 11
    arm_seed: int = 11
    wig_thickness_m: float = 0.005
    workers: int = 1
    settings: tuple[str, ...] = ()
    wig_offset: str = "calibrations/contact_offset_hair_5mm.json"
    variation: int | None = None
    factor: str | None = None
    calibrated: bool = False
    template: str = ""

    def __post_init__(self) -> None:
        for name, values, valid in (
            ("subjects", self.subjects, SUBJECTS),
            ("strategies", self.strategies, STRATEGIES),
        ):
            unknown = [v for v in values if v not in valid]
            if unknown or not values:
                raise ValueError(f"{name} must be some of {', '.join(valid)}; got {values}")
        if self.n_probes < 1 or self.curve_every < 1 or self.workers < 1:
            raise ValueError("n_probes, curve_every and workers must be >= 1")
        if self.fixed_probes < 0:
            raise ValueError("fixed_probes must be >= 0 (0: n_probes)")


@dataclass(frozen=True)
class RunSpec:
    """One probing run of the bench: tree, config file and `--set` assignments."""

    subject: str
    strategy: str
    tree: str
    config_path: str
    assignments: tuple[str, ...]

    @property
    def name(self) -> str:
        return f"{self.subject}-{self.strategy}"


def run_spec(subject: str, strategy: str, config: SurfaceBenchConfig) -> RunSpec:
    """The run of one subject with one probing strategy."""
    budget = config.fixed_probes or config.n_probes if strategy == "fixed" else config.n_probes
    common = (
        f"n_probes={budget}",
        "variance_target=0.0",
        f"perception.surface.selection.strategy={_SELECTION[strategy]}",
        "run.progress=true",
    )
    if subject == "arm":
        tree, path = "dressing", REPO_ROOT / "configs" / "sim_dressing.yaml"
        own = (f"subject.seed={config.arm_seed}", "perception.contact_offset=null")
    else:
        tree, path = "map_scalp", REPO_ROOT / "configs" / "sim.yaml"
        hair = config.wig_thickness_m if subject == "wig" else 0.0
        offset = config.wig_offset if subject == "wig" else "null"
        own = (
            f"subject.seed={config.head_seed}",
            f"subject.hair_thickness_m={hair}",
            *FRICTIONLESS_HAIR,
            f"perception.contact_offset={offset}",
        )
    varied = variation_settings(config)
    return RunSpec(subject, strategy, tree, str(path), (*common, *own, *varied, *config.settings))


def variation_settings(config: SurfaceBenchConfig) -> tuple[str, ...]:
    """The `--set` assignments of the bench's variation and template calibration."""
    out: tuple[str, ...] = ()
    if config.variation is not None:
        out += (f"sim.variation.seed={config.variation}",)
        if config.factor:
            out += (f"sim.variation.factor={config.factor}",)
    if config.calibrated:
        if not config.template:
            raise ValueError("a calibrated surface bench needs its template calibration first")
        out += (f"perception.template={config.template}",)
    return out


def calibrate_first(config: SurfaceBenchConfig, out_dir: Path) -> SurfaceBenchConfig:
    """For a calibrated bench: the template calibration of the (varied) rig and, with the
    wig among the subjects, the wig's contact offset calibrated with it on the head form;
    each kept in `out_dir` once made. Returns the config that names them."""
    from moecare_tasks.calibration import calibrate_contact_offset
    from moecare_tasks.template_calibration import calibrate_template

    if not config.calibrated:
        return config
    sim = str(REPO_ROOT / "configs" / "sim.yaml")
    uncalibrated = dataclasses.replace(config, calibrated=False)
    template = out_dir / "template.json"
    if not template.is_file():
        calibrate_template(sim, list(variation_settings(uncalibrated)), template, _show)
    config = dataclasses.replace(config, template=str(template))
    offset = out_dir / "contact_offset_wig.json"
    if "wig" in config.subjects and not offset.is_file():
        settings = [
            "n_probes=8",
            f"subject.hair_thickness_m={config.wig_thickness_m}",
            *FRICTIONLESS_HAIR,
            *variation_settings(config),
        ]
        calibrate_contact_offset("map_scalp", sim, settings, out_dir / "offset-wig", _show, offset)
    return dataclasses.replace(config, wig_offset=str(offset))


def _show(line: str) -> None:
    print(f"  calibration: {line}", file=sys.stderr, flush=True)


def _finished(folder: Path, spec: RunSpec) -> bool:
    """A run folder holds this run, finished (success or failure, not cut short)."""
    try:
        bench_run = json.loads((folder / "bench_run.json").read_text())
        metrics = json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        return False
    same = bench_run == json.loads(json.dumps(dataclasses.asdict(spec)))
    return same and metrics.get("status") in ("success", "failure")


def probe_subject(spec: RunSpec, folder: Path) -> Path:
    """Run one probing run into `folder` unless it is there already; returns the folder."""
    from moecare_tasks.run_folder import write_atomic
    from moecare_tasks.runner import Session

    if _finished(folder, spec):
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    for stale in folder.iterdir():
        if stale.is_file():
            stale.unlink()

    def show(line: str) -> None:
        print(f"  {spec.name}: {line}", file=sys.stderr, flush=True)

    session = Session(spec.tree, spec.config_path, list(spec.assignments), folder, show)
    session.run()
    write_atomic(folder / "bench_run.json", json.dumps(dataclasses.asdict(spec), indent=2))
    return folder


def _probe_in_worker(spec: RunSpec, folder: Path) -> Path:
    import torch

    torch.set_num_threads(1)
    return probe_subject(spec, folder)


def probe_all(specs: list[RunSpec], out_dir: Path, workers: int) -> dict[str, Path]:
    """Run (or keep) every probing run; returns run folders by run name."""
    folders = {spec.name: out_dir / spec.name for spec in specs}
    bar = progress_bar(len(specs), "surface bench, probing", "run")
    if workers == 1:
        for spec in specs:
            bar.set_postfix_str(spec.name)
            probe_subject(spec, folders[spec.name])
            bar.update(1)
        bar.close()
        return folders
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        futures = {pool.submit(_probe_in_worker, s, folders[s.name]): s for s in specs}
        for future in as_completed(futures):
            future.result()
            bar.set_postfix_str(f"{futures[future].name} done")
            bar.update(1)
    bar.close()
    return folders


@dataclass(frozen=True)
class ProbeContacts:
    """A run's contacts per successful probe, as its surface model was conditioned on."""

    points_m: list[np.ndarray]
    approach: list[np.ndarray]

    @classmethod
    def load(cls, folder: Path) -> ProbeContacts:
        path = folder / "probe_contacts.npz"
        if not path.is_file():
            return cls([], [])
        with np.load(path) as data:
            index, probes = data["probe_index"], data["probes"]
            points = [data["points_m"][index == i] for i in probes]
            return cls(points, list(data["approach"]))

    def __len__(self) -> int:
        return len(self.points_m)


def replay(
    config: AppConfig, contacts: ProbeContacts, method: str, checkpoints: list[int]
) -> dict[int, object]:
    """Condition a fresh surface model of `method` on the contacts, probe by probe; returns
    its reconstruction after each probe count in `checkpoints` that the run reached."""
    surface = dataclasses.replace(surface_settings(config), method=method)
    service = make_surface_service(config, surface)
    reconstructions = {}
    pairs = zip(contacts.points_m, contacts.approach, strict=True)
    for count, (points, approach) in enumerate(pairs, 1):
        service.update_surface(points, approach)
        if count in checkpoints:
            reconstructions[count] = service.reconstruct()
    return reconstructions


def _rows_of(
    subject: str, method: str, strategy: str, n_probes: int, figures: dict, watertight: bool
) -> list[dict]:
    rows = []
    task_region = "covered" if subject == "arm" else "scalp"
    for region, key in (("whole", ""), (task_region, "_scalp")):
        paper = PAPER_TABLE_III_MM.get((subject, method)) if region == "whole" else None
        rows.append(
            {
                "subject": subject,
                "method": method,
                "strategy": strategy,
                "region": region,
                "n_probes": n_probes,
                "avg_cd_mm": figures[f"chamfer{key}_mean_mm"],
                "max_cd_mm": figures[f"chamfer{key}_max_mm"],
                "to_truth_avg_mm": figures[f"chamfer{key}_to_truth_mean_mm"],
                "from_truth_avg_mm": figures[f"chamfer{key}_from_truth_mean_mm"],
                "contact_to_surface_avg_mm": figures.get("contact_to_surface_mean_mm"),
                "watertight": watertight,
                "paper_avg_cd_mm": paper[0] if paper else None,
                "paper_max_cd_mm": paper[1] if paper else None,
            }
        )
    return rows


def evaluate_run(
    spec: RunSpec, folder: Path, config: SurfaceBenchConfig, pictures: bool = True
) -> list[dict]:
    """Table rows (all methods, final probe count) and curve rows (gp_prior, every
    `curve_every` probes) of one finished run; error pictures of its final reconstructions."""
    app = load_config(spec.config_path, _config_overrides(spec))
    ground_truth = build_subject(app.subject).ground_truth
    contacts = ProbeContacts.load(folder)
    n = len(contacts)
    if n == 0:
        return []
    curve = sorted({*range(config.curve_every, n + 1, config.curve_every), n})
    methods = METHODS if spec.strategy == "active" else ("gp_prior",)
    rows: list[dict] = []
    for method in methods:
        wanted = curve if method == "gp_prior" else [n]
        for count, reconstruction in replay(app, contacts, method, wanted).items():
            pooled = np.vstack(contacts.points_m[:count])
            figures = evaluate(ground_truth, reconstruction, pooled)
            rows += _rows_of(
                spec.subject, method, spec.strategy, count, figures, reconstruction.watertight
            )
            if pictures and count == n:
                picture = folder / f"error_{method}.png"
                error_picture(ground_truth, reconstruction, picture)
    varied = {"variation": config.variation, "factor": config.factor}
    return [{**row, **varied, "calibrated": config.calibrated} for row in rows]


def _config_overrides(spec: RunSpec) -> dict[str, str]:
    from moecare_tasks.runner import split_overrides

    return split_overrides(list(spec.assignments))[1]


def table_rows(rows: list[dict], n_probes: int | None = None) -> list[dict]:
    """The table proper: every method's rows at the final probe count of the active runs."""
    final = {}
    for row in rows:
        if row["strategy"] == "active":
            final[row["subject"]] = max(final.get(row["subject"], 0), row["n_probes"])
    return [
        r
        for r in rows
        if r["strategy"] == "active" and r["n_probes"] == (n_probes or final[r["subject"]])
    ]


def _cell(value: float | None, width: int = 6) -> str:
    return f"{value:{width}.2f}" if value is not None else " " * (width - 1) + "—"


def format_table(rows: list[dict]) -> str:
    """Table III as text: ours beside the paper's figures (whole head), mm."""
    lines = [
        "Table III (simulation): reconstruction vs ground-truth bald surface, Chamfer mm",
        f"{'subject':8} {'method':10} {'region':8} {'probes':>6} {'avg':>6} {'max':>6} "
        f"{'paper avg':>9} {'paper max':>9}",
    ]
    for r in table_rows(rows):
        lines.append(
            f"{r['subject']:8} {r['method']:10} {r['region']:8} {r['n_probes']:6d} "
            f"{_cell(r['avg_cd_mm'])} {_cell(r['max_cd_mm'])} "
            f"{_cell(r['paper_avg_cd_mm'], 9)} {_cell(r['paper_max_cd_mm'], 9)}"
        )
    curves = [r for r in rows if r["method"] == "gp_prior" and r["region"] == "whole"]
    if curves:
        lines.append("Error against probes (gp_prior, whole, avg mm):")
        for subject in dict.fromkeys(r["subject"] for r in curves):
            for strategy in STRATEGIES:
                points = [
                    f"{r['n_probes']}: {r['avg_cd_mm']:.2f}"
                    for r in curves
                    if r["subject"] == subject and r["strategy"] == strategy
                ]
                if points:
                    lines.append(f"  {subject:5} {strategy:7} " + ", ".join(points))
    return "\n".join(lines)


def _at(rows: list[dict], subject: str, region: str, strategy: str, n: int) -> dict | None:
    """The gp_prior row of a subject at the largest probe count at most n."""
    found = [
        r
        for r in rows
        if (r["subject"], r["method"], r["region"], r["strategy"])
        == (subject, "gp_prior", region, strategy)
        and r["n_probes"] <= n
    ]
    return max(found, key=lambda r: r["n_probes"]) if found else None


def goals(rows: list[dict]) -> dict[str, bool]:
    """The surface goals (`goals.GOALS['surface.*']`) on the heads, at the active runs' final
    probe count (named in the goal when a failed probe left it short of the budget): the
    whole head's average and maximum CD and the scalp's average, and the whole head's average
    within 10 probes."""
    whole_avg, whole_max, scalp_avg, early_avg = (
        GOALS[f"surface.{k}"] for k in ("whole_avg", "whole_max", "scalp_avg", "avg_10_probes")
    )
    result = {}
    for subject in ("bald", "wig"):
        whole = _at(rows, subject, "whole", "active", 10**6)
        scalp = _at(rows, subject, "scalp", "active", 10**6)
        early = _at(rows, subject, "whole", "active", 10)
        if whole is None or scalp is None:
            continue
        n = f" ({whole['n_probes']} probes)"
        result[f"{subject} whole avg {whole_avg.bound}{n}"] = whole_avg.met(whole["avg_cd_mm"])
        result[f"{subject} whole max {whole_max.bound}{n}"] = whole_max.met(whole["max_cd_mm"])
        result[f"{subject} scalp avg {scalp_avg.bound}{n}"] = scalp_avg.met(scalp["avg_cd_mm"])
        if early is not None:
            result[f"{subject} {early_avg.bound} within 10 probes"] = early_avg.met(
                early["avg_cd_mm"]
            )
    return result


def plot_curves(rows: list[dict], path: Path) -> None:
    """Error against probes, active vs fixed, one panel per subject (whole, gp_prior), PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = [r for r in rows if r["method"] == "gp_prior" and r["region"] == "whole"]
    subjects = list(dict.fromkeys(r["subject"] for r in curves))
    if not subjects:
        return
    figure, axes = plt.subplots(1, len(subjects), figsize=(4 * len(subjects), 3.2), squeeze=False)
    for ax, subject in zip(axes[0], subjects, strict=True):
        for strategy in STRATEGIES:
            points = sorted(
                (r["n_probes"], r["avg_cd_mm"])
                for r in curves
                if r["subject"] == subject and r["strategy"] == strategy
            )
            if points:
                ax.plot(*zip(*points, strict=True), marker="o", label=strategy)
        paper = PAPER_TABLE_III_MM.get((subject, "gp_prior"))
        if paper:
            ax.axhline(paper[0], color="grey", linestyle="--", label="paper, 30 probes")
        ax.set_title(subject)
        ax.set_xlabel("probes")
        ax.set_ylabel("avg Chamfer, mm")
        ax.grid(alpha=0.3)
        ax.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def run_surface_bench(config: SurfaceBenchConfig, out_dir: Path) -> list[dict]:
    """Probe every subject with every strategy (or keep finished runs), replay, and write
    `rows.json` and `error_vs_probes.png` into `out_dir`; returns all rows."""
    from moecare_tasks.run_folder import write_atomic

    out_dir.mkdir(parents=True, exist_ok=True)
    config = calibrate_first(config, out_dir)
    specs = [run_spec(s, k, config) for s in config.subjects for k in config.strategies]
    folders = probe_all(specs, out_dir, config.workers)
    rows: list[dict] = []
    bar = progress_bar(len(specs), "surface bench, replaying", "run")
    for spec in specs:
        bar.set_postfix_str(spec.name)
        rows += evaluate_run(spec, folders[spec.name], config)
        write_atomic(out_dir / "rows.json", json.dumps(rows, indent=2))
        bar.update(1)
    bar.close()
    plot_curves(rows, out_dir / "error_vs_probes.png")
    return rows
