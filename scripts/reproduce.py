"""The paper's whole study, resumable: build, train and evaluate every config, then draw Fig. 4.

    python scripts/reproduce.py WORK [--configs C ...] [--status] [--build_workers N] [--fit_args "..."]
        [--ship DIR] [--carry DIR]

For each config (default: the paper's 12 and nsub_p01_dim) three steps (four with --ship), each
skipped when done:
- build: WORK/data/substructure/<config>/<version>/ holds a complete, full-size build;
- fit: WORK/runs/<config>/run.json says "finished" (an interrupted fit resumes); a run of
  another schedule (epochs, fine-tune epochs) is reported and left alone, never mixed in;
- evaluate: WORK/eval/<config>/metrics.json is newer than the run's model.keras;
- ship (with --ship DIR, e.g. training/shipped): DIR/<config> holds the finished run's network
  (its run.json is the run's), made by scripts/ship.py. A config whose network DIR already holds,
  finished with the study's schedule, is done on any machine: its metrics are DIR/<config>'s.
With --carry DIR (e.g. training/progress) each unfinished fit's resume state is copied into
DIR/<config> after each epoch, and put back into a WORK that has no run of that config: commit DIR
to go on with a fit on another machine (the build is remade there, example for example).
A network of RECIPES (e.g. `--configs nsub_p01_best`: nsub_p01 trained with its recipe's lens-fit
arguments) takes the same steps under its own name; its build is its config's.
Then the comparison figures in WORK/figures, and there paper_statements.md: the paper's statements
judged on the evaluations (scripts/paper_statements.py). Before each step it prints what is done, what is
left and the expected time of the rest, from the step times measured in WORK/timings.json (or,
with --carry, those kept in DIR/timings.json, or before any the defaults below; a fit's time per
epoch is measured while it runs). `--status` prints that and exits.
"""
from __future__ import annotations

import argparse
import csv
import functools
import json
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import paper_statements
import ship
from lens_tfds.substructure.substructure_dataset_builder import Builder
from training import fit

PAPER_CONFIGS = ["single_p01", "single_p10", "single_p33", "nsub_p01", "nsub_p10", "nsub_p33",
                 "fsub_p01", "fsub_p10", "fsub_p33", "single_p10_l005", "single_p10_l010",
                 "anywhere_p01"]
CONFIGS = PAPER_CONFIGS + ["nsub_p01_dim"]
# Networks beyond the paper's recipe: name -> (the config it trains on, the lens-fit arguments of its
# recipe). Its build is its config's; its run, evaluation and shipped folder are the name's.
# The cut alone (docs/experiments/recipe_search.md), and the cut with 32 channels, the strongest
# (docs/RESULTS.md, "Beyond the paper's recipe").
RECIPES = {"nsub_p01_cut": ("nsub_p01", {"min_train_m_high": 1e9}),
           "nsub_p01_best": ("nsub_p01", {"min_train_m_high": 1e9, "model": "paper_cnn_wide"})}
NETWORKS = CONFIGS + list(RECIPES)
# A config's own network: every positive, the paper's network (lens-fit's defaults).
PAPER_RECIPE = {"min_train_m_high": None, "model": "paper_cnn"}
VERSION = str(Builder.VERSION)  # a build, fit or evaluation of another builder version is not done
TRAIN_EXAMPLES = 80_000
SCHEDULE = (100, 30)  # lens-fit's default schedule, the paper's: 100 epochs + up to 30
# Step times before any are measured in WORK: on the project's 2-core VM (2026-12-16) a full
# build took 23.5 min (docs/experiments/superseded_builders.md) and lens-fit's 80,000-image epochs about 130 s
# (1 replica, batch 64, d4). An evaluation of a 10,000-image test split takes about a minute.
RESUME_FILES = ("run.json", "metrics.csv", "model.keras", "backup")  # what lens-fit resumes from
DEFAULT_SECONDS = {"build": 23.5 * 60, "epoch": 130.0, "evaluate": 90.0, "ship": 150.0}
# The paper's Fig. 4 panels, and the axes beyond it.
FIGURES = {
    "single_noise": (["single_p01", "single_p10", "single_p33"], ["1%", "10%", "33%"]),
    "nsub_noise": (["nsub_p01", "nsub_p10", "nsub_p33"], ["1%", "10%", "33%"]),
    "fsub_noise": (["fsub_p01", "fsub_p10", "fsub_p33"], ["1%", "10%", "33%"]),
    "single_correlation": (["single_p10", "single_p10_l005", "single_p10_l010"],
                           ["L = 0", 'L = 0.05"', 'L = 0.1"']),
    "null_test": (["nsub_p01", "anywhere_p01"], ["nsub 1%", "anywhere 1% (null)"]),
    # Section III's "very similar in all three data sets", at each noise level.
    **{f"populations_p{p}": ([f"{pop}_p{p}" for pop in ("single", "nsub", "fsub")], ["single", "nsub", "fsub"])
       for p in ("01", "10", "33")},
    "brightness": (["nsub_p01", "nsub_p01_dim"], ["amp 1 per pixel", "amp 1 per arcsec^2"]),
}


def config_of(network: str) -> str:
    """Returns the config a network of the study trains on (a config's own network: itself)."""
    return RECIPES[network][0] if network in RECIPES else network


def recipe(network: str) -> dict:
    """Returns the lens-fit arguments (run.json's names and values) that make a network's recipe."""
    return {**PAPER_RECIPE, **RECIPES[network][1]} if network in RECIPES else PAPER_RECIPE


def recipe_args(network: str) -> list[str]:
    """Returns the lens-fit arguments of a network's recipe that differ from lens-fit's defaults
    (none for the paper's)."""
    return [a for k, v in recipe(network).items() if v != PAPER_RECIPE[k]
            for a in (f"--{k}", f"{v:g}" if isinstance(v, float) else str(v))]


def evaluated_on(metrics: Path) -> str | None:
    """The builder version a metrics.json was measured on (`data_version`), None if it has none."""
    try:
        return json.loads(metrics.read_text()).get("data_version")
    except (OSError, ValueError):
        return None


class Study:
    """The files of a study in WORK, and what they say is done."""

    def __init__(self, work: Path, schedule: tuple[int, int] = SCHEDULE, shipped: Path | None = None,
                 carry: Path | None = None):
        self.work = work
        self.schedule = schedule  # (--epochs, --fine_tune_epochs) of the study's fits
        self.shipped = shipped  # where finished networks are shipped; None: not shipped
        self.carry = carry  # where unfinished fits' resume states are kept; None: not kept
        self.data = work / "data"
        self.timings_path = work / "timings.json"
        self._first_epoch = {}  # (config, fit start) -> (epochs, metrics.csv time) when first seen

    def build_done(self, config: str) -> bool:
        """True when the data of `config` (or of the network's config) is built at full size."""
        info = self.data / "substructure" / config_of(config) / VERSION / "dataset_info.json"
        try:
            splits = {s["name"]: sum(int(n) for n in s.get("shardLengths", []))
                      for s in json.loads(info.read_text())["splits"]}
        except (OSError, ValueError, KeyError):
            return False
        return splits.get("train", 0) >= TRAIN_EXAMPLES

    def run(self, config: str) -> Path:
        return self.work / "runs" / config

    def epochs_done(self, config: str) -> int:
        return epochs_in(self.run(config))

    def _run_record(self, config: str) -> dict:
        return run_record(self.run(config))

    def _other(self, record: dict, network: str) -> str | None:
        """Returns what makes a run.json record another run than the study's network (a schedule,
        epochs and fine-tune epochs, that is not the study's, or another recipe), else None (also
        for a record without arguments)."""
        args = record.get("args")
        if not args:
            return None
        recorded = (args.get("epochs"), args.get("fine_tune_epochs"))
        if recorded != self.schedule:
            return (f"a run of {recorded[0]} + {recorded[1]} epochs, not the study's "
                    f"{self.schedule[0]} + {self.schedule[1]}")
        # An argument a record lacks was made before lens-fit had it: the run had its default.
        want = recipe(network)
        recorded = {k: args.get(k, PAPER_RECIPE[k]) for k in want}
        other = {k: v for k, v in recorded.items() if v != want[k]}
        if other:
            shown = ", ".join(f"{k}={v}" for k, v in other.items())
            return f"a run with {shown}, not the recipe of {network} ({' '.join(recipe_args(network)) or 'the paper'})"
        return None

    def other_run(self, config: str) -> str | None:
        """Returns what makes the run in WORK/runs/<config> another run than the study's network
        (lens-fit would refuse to resume it), else None."""
        return self._other(self._run_record(config), config)

    def fit_done(self, config: str) -> bool:
        record = self._run_record(config)
        return (record.get("status") == "finished" and not self.other_run(config)
                and record.get("data_version") == VERSION)

    def shipped_done(self, config: str) -> bool:
        """True when --ship's DIR/<config> holds a network and test metrics (measured on this
        builder version's data) of a finished fit of the study's schedule, and WORK holds no other
        run of the config (a new run is finished and shipped in its place): then nothing of the
        config is left, not even its build."""
        if not self.shipped:
            return False
        shipped = self.shipped / config
        record = run_record(shipped)
        if not (record.get("status") == "finished" and record.get("args") is not None
                and self._other(record, config) is None and evaluated_on(shipped / "metrics.json") == VERSION):
            return False
        try:
            return (self.run(config) / "run.json").read_bytes() == (shipped / "run.json").read_bytes()
        except FileNotFoundError:
            return True

    def evaluation(self, config: str) -> Path:
        return self.work / "eval" / config  # lens-evaluate's --out

    def metrics(self, config: str) -> Path:
        """Returns the path of config's test metrics: WORK's evaluation, or the shipped one when
        WORK has none and the shipped network is done."""
        work = self.evaluation(config) / "metrics.json"
        if not work.is_file() and self.shipped_done(config):
            return self.shipped / config / "metrics.json"
        return work

    def evaluate_done(self, config: str) -> bool:
        model = self.run(config) / "model.keras"
        return (self.metrics(config).is_file() and model.is_file()
                and self.metrics(config).stat().st_mtime >= model.stat().st_mtime)

    def ship_done(self, config: str) -> bool:
        shipped = self.shipped / config
        try:
            return ((shipped / "model.keras").is_file() and (shipped / "run.json").read_bytes()
                    == (self.run(config) / "run.json").read_bytes())
        except OSError:
            return False

    def restorable(self, config: str) -> bool:
        """True when --carry's DIR/<config> holds a resume state of a fit on this builder version's
        data and WORK no run of the config."""
        return (self.carry / config / "run.json").is_file() and not self.run(config).exists() \
            and self.stale_carry(config) is None

    def stale_carry(self, config: str) -> str | None:
        """What the fit kept in --carry's DIR/<config> was trained on ("builder 2.0.0 data") when
        that is not this builder version's data, else None. Such a fit is not restored: resuming
        it would continue training on other data."""
        record = run_record(self.carry / config) if self.carry else {}
        if not record or record.get("data_version") == VERSION:
            return None
        version = record.get("data_version")  # none: made before lens-fit recorded it
        return f"builder {version} data" if version else "data of an unrecorded builder version"

    def restore(self, config: str) -> bool:
        """Puts the resume state kept in --carry's DIR/<config> into WORK/runs/<config> when WORK
        holds no run of the config; returns whether it did."""
        kept, run = self.carry / config, self.run(config)
        if not self.restorable(config):
            return False
        stage = run.with_name(f".{config}.restoring")
        shutil.rmtree(stage, ignore_errors=True)
        shutil.copytree(kept, stage)
        stage.rename(run)
        return True

    def keep(self, config: str) -> bool:
        """Copies the resume state of config's fit (RESUME_FILES) into --carry's DIR/<config> when
        it holds more epochs than the copy there, or a newer run.json; returns whether it did.

        lens-fit writes these files at each epoch's end, so a copy is kept only when it is whole:
        no file changed while it was made, and the backup is at metrics.csv's last epoch. It is
        made beside DIR/<config> and moved into place."""
        run, kept = self.run(config), self.carry / config
        record = run_record(run)
        if not record or (epochs_in(run) <= epochs_in(kept) and run_record(kept) == record):
            return False
        before = file_stats(run)
        stage = kept.with_name(f".{config}.keeping")
        shutil.rmtree(stage, ignore_errors=True)
        stage.mkdir(parents=True)
        for name in RESUME_FILES:
            if (run / name).is_dir():
                shutil.copytree(run / name, stage / name)
            elif (run / name).is_file():
                shutil.copy2(run / name, stage / name)
        whole = file_stats(run) == before and (
            run_record(stage).get("status") == "finished" or fit.backup_epoch(str(stage)) == epochs_in(stage))
        if not whole:
            shutil.rmtree(stage)
            return False
        ship.replace_dir(stage, kept)
        return True

    def forget(self, config: str) -> None:
        """Removes the resume state kept for config (its network is shipped)."""
        shutil.rmtree(self.carry / config, ignore_errors=True)

    def steps(self) -> tuple[str, ...]:
        return ("build", "fit", "evaluate") + (("ship",) if self.shipped else ())

    def _timing_paths(self) -> list[Path]:
        """WORK/timings.json, then, with --carry, DIR/timings.json: the times measured travel with
        the resume states, so that a new WORK's estimate starts from this machine's."""
        return [self.timings_path] + ([self.carry / "timings.json"] if self.carry else [])

    def timings(self) -> dict:
        """Returns the seconds of each step: the defaults, updated by the carried times, then by
        WORK's."""
        t = dict(DEFAULT_SECONDS)
        for path in reversed(self._timing_paths()):
            try:
                t.update(json.loads(path.read_text()))
            except (OSError, ValueError):
                pass
        return t

    def record(self, step: str, seconds: float) -> None:
        """Keeps the latest measured time of a step (per epoch for fits), in WORK and, with
        --carry, in DIR."""
        for path in self._timing_paths():
            measured = {}
            if path.is_file():
                measured = json.loads(path.read_text())
            measured[step] = seconds
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(measured, indent=2))

    def record_epoch_time(self, config: str, before: int, start: float) -> None:
        """Records the seconds per epoch of the fit of `config` begun at `start` (time.time()) with
        `before` epochs done, once it has finished more: from the end of the first epoch seen to
        the latest (metrics.csv's times), so that start-up and the first pass over the data, which
        fills the cache, do not count; until a second is seen, the mean since `start`."""
        if (epochs := self.epochs_done(config) - before) <= 0:
            return
        written = (self.run(config) / "metrics.csv").stat().st_mtime
        first_epochs, first_written = self._first_epoch.setdefault((config, start), (epochs, written))
        if epochs > first_epochs:
            self.record("epoch", (written - first_written) / (epochs - first_epochs))
        else:
            self.record("epoch", (time.time() - start) / epochs)

    def fit_progress(self, config: str, before: int, start: float) -> None:
        """Records the epoch time of the fit of `config` (as record_epoch_time) and, with --carry,
        keeps its resume state."""
        self.record_epoch_time(config, before, start)
        if self.carry:
            self.keep(config)

    def fine_tune_epochs(self) -> tuple[float, int]:
        """Returns (the expected fine-tuning epochs of a fit, the number of finished study fits
        that gave it, from WORK's or the shipped training history): their mean, or the schedule's
        maximum before any has finished (early stopping usually ends fine-tuning well before it)."""
        histories = [max(self.epochs_done(c), epochs_in(self.shipped / c) if self.shipped else 0)
                     for c in CONFIGS if self.fit_done(c) or self.shipped_done(c)]
        done = [min(e - self.schedule[0], self.schedule[1]) for e in histories if e >= self.schedule[0]]
        return (sum(done) / len(done), len(done)) if done else (float(self.schedule[1]), 0)

    def left(self, configs: list[str]) -> list[tuple[str, str, float]]:
        """Returns the steps not done as (config, step, expected seconds)."""
        t = self.timings()
        fit_epochs = self.schedule[0] + self.fine_tune_epochs()[0]
        steps, building = [], set()
        for c in configs:
            if self.shipped_done(c):
                continue  # nothing of it is left, not even its build
            if not self.build_done(c) and config_of(c) not in building:  # one build per config
                building.add(config_of(c))
                steps.append((c, "build", t["build"]))
            if self.other_run(c):
                continue  # its network is not the study's: neither resumed nor evaluated
            if not self.fit_done(c):
                steps.append((c, "fit", max(fit_epochs - self.epochs_done(c), 1) * t["epoch"]))
            if not self.evaluate_done(c):
                steps.append((c, "evaluate", t["evaluate"]))
            if self.shipped and not self.ship_done(c):
                steps.append((c, "ship", t["ship"]))
        return steps


def run_record(run: Path) -> dict:
    """Returns RUN/run.json, {} if there is none or it cannot be read."""
    try:
        return json.loads((run / "run.json").read_text())
    except (OSError, ValueError):
        return {}


def epochs_in(run: Path) -> int:
    """Returns the number of epochs in RUN/metrics.csv (0 without one)."""
    try:
        with open(run / "metrics.csv", newline="") as f:
            return sum(1 for _ in csv.DictReader(f))
    except OSError:
        return 0


def file_stats(folder: Path) -> dict[str, tuple[int, int]]:
    """Returns {path: (modification time in ns, size in bytes)} of every file under FOLDER."""
    return {str(f): (f.stat().st_mtime_ns, f.stat().st_size) for f in folder.rglob("*") if f.is_file()}


def hours(seconds: float) -> str:
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.0f} min"


def report(study: Study, configs: list[str]) -> list[tuple[str, str, float]]:
    """Prints one line per config (done / left per step) and the expected time left; returns
    the steps left."""
    left = study.left(configs)
    pending = {(c, s) for c, s, _ in left}
    blocked = []
    for c in configs:
        if study.shipped_done(c):
            print(f"  {c:<16} done: shipped in {study.shipped / c}")
            continue
        marks = []
        other = study.other_run(c)
        for step in study.steps():
            if step != "build" and other:
                marks.append(f"{step} blocked")
            elif (c, step) not in pending:
                marks.append(f"{step} done")
            elif step == "fit" and study.epochs_done(c):
                marks.append(f"fit {study.epochs_done(c)}/{sum(study.schedule)} epochs")
            else:
                marks.append(f"{step} left")
        if other:
            blocked.append(c)
            marks.append(f"{study.run(c)} holds {other}: move it away to train this network")
        print(f"  {c:<16} " + ", ".join(marks))
    total = sum(s for _, _, s in left)
    if left:
        epochs, fits = study.fine_tune_epochs()
        basis = (f"fine-tuning taken as {epochs:.0f} epochs, the mean of {fits} finished fit(s)" if fits
                 else f"fine-tuning taken as its {epochs:.0f} epochs at most")
        print(f"  {len(left)} step(s) left, about {hours(total)} ({basis})", flush=True)
    elif blocked:
        print(f"  nothing runs; blocked by runs of another schedule or recipe: {', '.join(blocked)}", flush=True)
    else:
        print("  everything is done", flush=True)
    return left


def study_schedule(fit_args: str) -> tuple[int, int]:
    """Returns the (--epochs, --fine_tune_epochs) that `lens-fit` runs with `fit_args`."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--epochs", type=int, default=SCHEDULE[0])
    p.add_argument("--fine_tune_epochs", type=int, default=SCHEDULE[1])
    known, _ = p.parse_known_args(shlex.split(fit_args))
    return known.epochs, known.fine_tune_epochs


def run_logged(cmd: list[str], log: Path, progress=None, every: float = 60.0) -> None:
    """Runs cmd with its output in `log`, calling progress() every `every` seconds while it runs;
    raises SystemExit naming the log if it fails."""
    log.parent.mkdir(parents=True, exist_ok=True)
    print("  $ " + shlex.join(cmd), flush=True)
    with open(log, "a") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT)
        while True:
            try:
                code = proc.wait(timeout=every)
                break
            except subprocess.TimeoutExpired:
                if progress:
                    progress()
    if code:
        raise SystemExit(f"reproduce: failed ({code}): {shlex.join(cmd)}; see {log}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("work", type=Path)
    p.add_argument("--configs", nargs="+", default=CONFIGS, choices=NETWORKS, metavar="NETWORK",
                   help="configs (each trains its own network) or networks of RECIPES: "
                        + ", ".join(f"{n} ({RECIPES[n][0]} with {' '.join(recipe_args(n))})" for n in RECIPES))
    p.add_argument("--status", action="store_true", help="print what is done and left, and exit")
    p.add_argument("--build_workers", type=int, default=2)
    p.add_argument("--fit_args", default="", help="extra lens-fit arguments, e.g. '--cpu_replicas 2'")
    p.add_argument("--ship", type=Path, metavar="DIR",
                   help="ship each finished network into DIR/<config> (e.g. training/shipped)")
    p.add_argument("--carry", type=Path, metavar="DIR",
                   help="keep each unfinished fit's resume state in DIR/<config> (e.g. training/progress) "
                        "and resume from it where WORK has no run: commit DIR to go on on another machine")
    argv = list(sys.argv[1:] if argv is None else argv)
    # argparse takes a value that starts with "--" for an option: `--fit_args "--xla"` would
    # fail, so the value after --fit_args is attached to it.
    for i in range(len(argv) - 1):
        if argv[i] == "--fit_args":
            argv[i:i + 2] = [f"--fit_args={argv[i + 1]}"]
            break
    args = p.parse_args(argv)
    study = Study(args.work, study_schedule(args.fit_args), args.ship, args.carry)
    logs = args.work / "logs"
    for config in args.configs if study.carry else []:
        kept = study.carry / config
        stale = study.stale_carry(config)
        if stale and not study.run(config).exists():
            print(f"{config}: the fit kept in {kept} was trained on {stale}, "
                  f"not builder {VERSION}'s: it is not restored, and the fit starts again")
        elif args.status and study.restorable(config):  # --status changes nothing
            print(f"{config}: a fit of {epochs_in(kept)} epochs is kept in {kept}; the study goes on from it")
        elif not args.status and study.restore(config):
            print(f"{config}: the fit kept in {kept} ({study.epochs_done(config)} epochs) goes on in "
                  f"{study.run(config)}")
    print(f"study in {args.work}:")
    left = report(study, args.configs)
    if args.status:
        return 0
    for config, step, _ in left:
        print(f"== {config}: {step} ({time.strftime('%H:%M:%S')})", flush=True)
        start = time.time()
        if step == "build":
            run_logged(["tfds", "build", "lens_tfds/substructure", "--config", config_of(config),
                        "--data_dir", str(study.data), "--beam_pipeline_options=runner=FnApiRunner,"
                        f"direct_running_mode=multi_processing,direct_num_workers={args.build_workers}"],
                       logs / f"build_{config_of(config)}.log")
        elif step == "fit":
            # While it runs too, so that a fit stopped with its session is timed and kept.
            progress = functools.partial(study.fit_progress, config, study.epochs_done(config), start)
            run_logged(["lens-fit", "--config", config_of(config), "--data_dir", str(study.data),
                        "--out", str(study.run(config)), *recipe_args(config), *shlex.split(args.fit_args)],
                       logs / f"fit_{config}.log", progress=progress)
            progress()
            step = None
        elif step == "evaluate":
            run_logged(["lens-evaluate", "--model_dir", str(study.run(config)), "--data_dir",
                        str(study.data), "--split", "test", "--out", str(study.evaluation(config))],
                       logs / f"evaluate_{config}.log")
        elif step == "ship":
            run_logged([sys.executable, str(Path(__file__).with_name("ship.py")), str(study.run(config)),
                        "--data_dir", str(study.data), "--dest", str(study.shipped / config)],
                       logs / f"ship_{config}.log")
            if study.carry:
                study.forget(config)
        if step:
            study.record(step, time.time() - start)
        report(study, args.configs)
    for name, (configs, labels) in FIGURES.items():
        figure = args.work / "figures" / f"{name}.png"
        files = [study.metrics(c) for c in configs]
        if any(study.other_run(c) for c in configs):
            continue  # a panel of one schedule only
        if all(f.is_file() for f in files) and not (
                figure.is_file() and figure.stat().st_mtime >= max(f.stat().st_mtime for f in files)):
            run_logged(["lens-evaluate", "compare", *map(str, files), "--labels", *labels,
                        "--out", str(figure)], logs / "figures.log")
    statements = args.work / "figures" / "paper_statements.md"
    try:
        text = paper_statements.table(
            lambda c: paper_statements.config_metrics(str(study.metrics(c)), c), CONFIGS)
    except (OSError, KeyError, ValueError) as err:
        raise SystemExit(f"reproduce: the paper's statements: {err}") from None
    statements.parent.mkdir(parents=True, exist_ok=True)
    partial = statements.with_suffix(".md.partial")  # never a half-written table
    partial.write_text(text + "\n")
    partial.replace(statements)
    print(f"figures and the paper's statements judged ({statements.name}) in {args.work / 'figures'}; "
          f"metrics in {args.work / 'eval'}/*/metrics.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
