"""Models of the registry trained alike on the same stored images, judged on the validation split.

Each trains on lens-fit's dataset (`training.data.get_dataset`: the first --train_examples
training images, d4, the same order and transforms for every model), with Adam at 1e-3, batch 64,
no class weights (the splits are balanced) and `jit_compile`. Each epoch prints the validation
AUC; the end prints the true-positive rate at 10% false positives per m_high bin and, for
paper_cnn's family, how many units of each dense layer are alive: positive on at least one of
the first 1,000 validation images (a dead ReLU unit gets no gradient and never fires again).

    python benchmarks/compare.py --data_dir /work/data --config single_p01 \
        --models paper_cnn paper_cnn_bn --train_examples 80000 --epochs 10

`--alive MODEL.keras ...` only counts the alive units of saved networks on those images, and the
share of the images to which each is blind (a whole dense layer off: the output is a constant):

    python benchmarks/compare.py --data_dir /work/data --config single_p01 --alive training/shipped/*/model.keras
"""
from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

PROBE_IMAGES = 1000


def alive_units(model, images) -> dict[str, list[int]]:
    """{dense layer: [units alive, units]} over `images`, for the dense ReLU layers that
    `models.paper_cnn.dense_unit_layers` names ({} for a model without them)."""
    from models.paper_cnn import dense_unit_outputs

    return alive_counts(dense_unit_outputs(model, images, batch_size=500)[1])


def alive_counts(units: dict) -> dict[str, list[int]]:
    """{dense layer: [units alive, units]} of `models.paper_cnn.dense_unit_outputs`' units."""
    return {n: [int((u.max(axis=0) > 0).sum()), int(u.shape[-1])] for n, u in units.items()}


def probe_images(args):
    """The first PROBE_IMAGES validation images of --config, (N, 79, 79, 1) float32."""
    from training import data

    return next(iter(data.load_split(args.config, args.data_dir, "validation").batch(PROBE_IMAGES)))[0].numpy()


def alive_line(alive: dict) -> str:
    """'dense1 11/75, dense2 54/75, ...' of `alive_units`' result."""
    return ", ".join(f"{n} {a}/{u}" for n, (a, u) in alive.items())


def train_alike(names: dict[str, str], args) -> dict:
    """Trains each registry model of {label: name} as the module says; returns {label: {"val_auc"
    per epoch, "params", "tpr_at_fpr_0.1" per m_high bin, "alive_units"}}."""
    import keras

    import models
    from training import data
    from training.evaluate import predict_split
    from training.fit import compile_model
    from training.metrics import MASS_EDGES, roc_auc, tpr_at_fpr

    split = f"train[:{args.train_examples}]"
    probe = probe_images(args)
    results = {}
    for label, name in names.items():
        keras.utils.set_random_seed(args.seed)
        model = compile_model(name, 1e-3, jit_compile=True)
        ds = data.get_dataset(args.config, args.data_dir, split, args.batch_size, training=True,
                              seed=args.seed, augmentation="d4", target=models.target(name))
        curve = []
        for epoch in range(args.epochs):
            t = time.time()
            history = model.fit(ds, epochs=1, verbose=0)
            val = predict_split(model, args.config, args.data_dir, "validation")
            curve.append(roc_auc(val["probs"][:, 1], val["label"]))
            print(f"{label:12s} epoch {epoch}: loss {history.history['loss'][-1]:.4f}, "
                  f"val AUC {curve[-1]:.4f} ({time.time() - t:.0f} s)", flush=True)
        _, bins = tpr_at_fpr(val["probs"][:, 1], val["label"], val["m_high"], MASS_EDGES)
        alive = alive_units(model, probe)
        if alive:
            print(f"{label:12s} alive units: {alive_line(alive)}")
        results[label] = {"val_auc": curve, "params": model.count_params(),
                          "tpr_at_fpr_0.1": [b["tpr_at_fpr"]["0.1"] for b in bins], "alive_units": alive}
    return results


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--data_dir", required=True)
    p.add_argument("--config", default="nsub_p01")
    p.add_argument("--train_examples", type=int, default=40_000)
    p.add_argument("--epochs", type=int, default=8)
    p.add_argument("--batch_size", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    return p


def main(argv=None) -> int:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["paper_cnn", "paper_cnn_bn"])
    p.add_argument("--alive", nargs="+", metavar="MODEL", help="saved networks to count alive units of")
    args = p.parse_args(argv)
    from training.metrics import report_comparison

    if args.alive:
        import keras

        import models  # noqa: F401  (registers the custom layers)
        from models.paper_cnn import blind_images, dense_unit_outputs

        probe = probe_images(args)
        print(f"dense units alive on the first {PROBE_IMAGES} {args.config} validation images, "
              "and the share of those images to which the network is blind")
        for path in args.alive:
            _, units = dense_unit_outputs(keras.models.load_model(path), probe, batch_size=500)
            print(f"{path}: {alive_line(alive_counts(units))}; "
                  f"blind to {100 * blind_images(units, len(probe)).mean():.1f}%")
        return 0

    results = train_alike({name: name for name in args.models}, args)
    title = f"validation AUC per epoch ({args.train_examples} training images, d4, batch {args.batch_size})"
    report_comparison(results, "model", title, args.out, vars(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
