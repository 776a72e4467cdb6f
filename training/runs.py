"""Find and open a trained network: a RUN folder from `lens-fit`, or one shipped with the package.

A RUN folder holds `model.keras`, `run.json` (with at least {"config": name}) and optionally
`calibration.json`. Shipped networks are RUN folders inside the package, at
`training/shipped/<config>/`; `lens-predict` and `lens-evaluate` use `DEFAULT_SHIPPED` when no
`--model_dir` is given. Nothing is shipped until a network has been trained and checked, so the
absence of one is reported as such rather than replaced by an untrained network.
"""
from __future__ import annotations

import hashlib
import json
import os
from importlib import resources
from pathlib import Path

MODEL_FILE = "model.keras"
RUN_FILE = "run.json"
DEFAULT_SHIPPED = "nsub_p01"


class RunError(Exception):
    """A RUN folder (or the shipped network) is missing or unusable; the message says why."""


def shipped_dir(config: str = DEFAULT_SHIPPED) -> Path:
    """Path of the package-data folder where the shipped network of `config` lives (or would)."""
    return Path(str(resources.files("training").joinpath("shipped", config)))


def shipped_networks() -> list[str]:
    """Returns the names of the networks shipped with the package (folders with a model.keras)."""
    root = shipped_dir(DEFAULT_SHIPPED).parent
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if (p / MODEL_FILE).is_file())


def resolve_run(model_dir: str | None, network: str | None = None) -> tuple[Path, str]:
    """(RUN folder, description) for `model_dir`, or for the shipped network `network` (default
    DEFAULT_SHIPPED) when model_dir is None.

    The description names the network for messages ("RUN" or "the shipped nsub_p01 network at
    ..."). Raises RunError when both are given, for an unknown network, or when the folder has
    no model.keras, saying how to get one.
    """
    if model_dir is not None and network is not None:
        raise RunError("give --model_dir or --network, not both")
    if model_dir is None:
        name = network or DEFAULT_SHIPPED
        run = shipped_dir(name)
        if not (run / MODEL_FILE).is_file():
            available = shipped_networks()
            raise RunError(
                f"no network {name!r} is shipped with this package (looked for {run / MODEL_FILE}; "
                f"shipped: {', '.join(available) if available else 'none'}); train one with "
                f"lens-fit and pass --model_dir RUN")
        return run, f"the shipped {name} network at {run}"
    run = Path(model_dir)
    if not run.is_dir():
        raise RunError(f"--model_dir {run}: no such folder")
    if not (run / MODEL_FILE).is_file():
        raise RunError(f"--model_dir {run}: no {MODEL_FILE} in it (is it a lens-fit run folder?)")
    return run, str(run)


def network_summary(name: str) -> dict:
    """Returns what `lens-predict --list` shows of shipped network `name`: {name, config, model,
    split, n, accuracy, roc_auc, macro_only, trained_data_version (run.json's data_version),
    evaluated_data_version (metrics.json's)}; None where its files lack them."""
    run = shipped_dir(name)
    metrics, record = _read_json(run / "metrics.json"), _read_json(run / RUN_FILE)
    args = record.get("args") if isinstance(record.get("args"), dict) else {}
    return {"name": name, "config": run_config(run), "model": args.get("model"),
            "split": metrics.get("split"), "n": metrics.get("n"),
            "accuracy": metrics.get("accuracy"), "roc_auc": metrics.get("roc_auc"),
            "macro_only": (metrics.get("macro_only") or {}).get("accuracy"),
            "trained_data_version": record.get("data_version"),
            "evaluated_data_version": metrics.get("data_version")}


def _read_json(path: Path) -> dict:
    """Returns the JSON object in `path`, or {} when it is missing, unreadable or not an object."""
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def run_config(run: Path) -> str | None:
    """The dataset config name recorded in `RUN/run.json`, or None when absent or unreadable.

    Read from the top-level "config" key, or from "args" → "config" as lens-fit records it.
    """
    try:
        record = json.loads((Path(run) / RUN_FILE).read_text())
        return record.get("config") or record.get("args", {}).get("config")
    except (OSError, ValueError, AttributeError):
        return None


def model_digest(run: Path) -> str:
    """SHA-256 (hex) of `RUN/model.keras`: identifies the network a calibration was fitted for."""
    return hashlib.sha256((Path(run) / MODEL_FILE).read_bytes()).hexdigest()


def load_model(run: Path, compile: bool = True):
    """The keras.Model of `RUN/model.keras`, checked to map models.INPUT_SHAPE images to
    models.NUM_CLASSES outputs; with compile=False, without its optimizer state.

    Raises RunError when the file cannot be loaded or has the wrong shape.
    """
    # TensorFlow's C++ start-up notes (oneDNN, CPU features) would bury the tools' own
    # messages on stderr; users can still ask for them by setting the variable themselves.
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    import keras

    import models  # registers the project's custom layers before deserialising
    path = Path(run) / MODEL_FILE
    try:
        model = keras.models.load_model(path, compile=compile)
    except Exception as err:  # keras raises many types; any of them means "unusable file"
        raise RunError(f"{path}: cannot load the network ({type(err).__name__}: {err})") from None
    in_shape, out_shape = tuple(model.input_shape[1:]), tuple(model.output_shape[1:])
    want_in, want_out = tuple(models.INPUT_SHAPE), (models.NUM_CLASSES,)
    if in_shape != want_in or out_shape != want_out:
        raise RunError(f"{path}: network maps {in_shape} to {out_shape}, want {want_in} to {want_out}")
    return model
