"""Ship a finished lens-fit run with the package, as training/shipped/<config>/.

    python scripts/ship.py RUN --data_dir DATA [--dest DIR] [--allow_unfinished]

The shipped folder holds what lens-predict and lens-evaluate read (training/shipped/README.md):
- model.keras: the run's best network saved without its optimizer state (a third of the size);
- run.json: the run's record, as lens-fit wrote it;
- metrics.csv: the run's training history, as lens-fit wrote it;
- calibration.json: a temperature fitted on the run's validation split for that very file;
- metrics.json: lens-evaluate on the test split of DATA.
Everything is made in a folder beside DEST and moved into place at the end, so a failed or killed
ship leaves DEST as it was. A network over MAX_BYTES is refused.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

# The package carries them all: the paper's networks take 0.85 MB each ("each under a megabyte",
# the study's issue), paper_cnn_wide 1.6 MB.
MAX_BYTES = 2_000_000
HISTORY_FILE = "metrics.csv"  # the training history, one row per epoch (lens-fit's)
SHIPPED_FILES = ("model.keras", "run.json", "calibration.json", "metrics.json", HISTORY_FILE)


class ShipError(Exception):
    """The run cannot be shipped; the message says why."""


def ship(run: Path, data_dir: str, dest: Path | None = None, allow_unfinished: bool = False) -> Path:
    """Writes the shipped folder of `run` at `dest` (default training/shipped/<config>); returns
    dest. Raises ShipError (or runs.RunError) with a message for the user."""
    from training import evaluate, runs

    run, _ = runs.resolve_run(str(run))
    record = json.loads((run / runs.RUN_FILE).read_text())
    config = runs.run_config(run)
    if config is None:
        raise ShipError(f"{run / runs.RUN_FILE} names no config")
    if record.get("status") != "finished" and not allow_unfinished:
        raise ShipError(f"{run}: the run is {record.get('status', 'of unknown status')!r}, not "
                        "finished; finish it with the same lens-fit command, or pass --allow_unfinished")
    if not (run / HISTORY_FILE).is_file():
        raise ShipError(f"{run} has no {HISTORY_FILE}, the training history that lens-fit writes")
    dest = Path(dest) if dest else runs.shipped_dir(config)
    stage = dest.with_name(f".{dest.name}.staging")
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir(parents=True)
    try:
        runs.load_model(run, compile=False).save(stage / runs.MODEL_FILE)
        shutil.copyfile(run / runs.RUN_FILE, stage / runs.RUN_FILE)
        shutil.copyfile(run / HISTORY_FILE, stage / HISTORY_FILE)
        metrics = evaluate.evaluate_run(str(stage), None, data_dir, "test", out=stage / "eval")
        metrics.update(model_dir=str(dest), out=str(dest))
        (stage / evaluate.METRICS_FILE).write_text(json.dumps(metrics, indent=2) + "\n")
        shutil.rmtree(stage / "eval")
        size = sum((stage / f).stat().st_size for f in SHIPPED_FILES)
        if size > MAX_BYTES:
            raise ShipError(f"{run}: the shipped files would take {size:,} bytes, over {MAX_BYTES:,}")
        replace_dir(stage, dest)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return dest


def replace_dir(stage: Path, dest: Path) -> None:
    """Moves the finished folder STAGE into place as DEST, replacing any DEST: a kill at any point
    leaves DEST whole, old or new (or, between the two renames, DEST's old copy beside it)."""
    old = dest.with_name(f".{dest.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    if dest.exists():
        dest.rename(old)
    stage.rename(dest)
    shutil.rmtree(old, ignore_errors=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="a lens-fit run folder")
    p.add_argument("--data_dir", required=True, help="TFDS data_dir holding the run's config")
    p.add_argument("--dest", type=Path, help="default: training/shipped/<config> in the package")
    p.add_argument("--allow_unfinished", action="store_true",
                   help="ship the best network of a run that has not finished its schedule")
    args = p.parse_args(argv)
    from lens_common import cli
    from training import evaluate, runs
    try:
        dest = ship(args.run, args.data_dir, args.dest, args.allow_unfinished)
    except (ShipError, runs.RunError, evaluate.EvaluateError) as err:
        return cli.fail("ship", err, cli.EXIT_FAILED_INPUT)
    print(f"ship: {args.run} shipped as {dest} ({', '.join(SHIPPED_FILES)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
