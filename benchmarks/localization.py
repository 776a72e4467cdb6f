"""Does telling the network *where* the subhalo is make it learn faster? `paper_cnn` against
`paper_cnn_where` (models/where_cnn.py): the same network with a 145-way head, 144 cells of a
12 x 12 grid over the image for "the most massive subhalo is here", plus one class for "no
substructure"; P(substructure) = 1 - P(none).

Both train on lens-fit's datasets (`training.data.get_dataset`, target "label" or "cell"): the
same images, in the same order, with the same d4 transforms (the cell moves with its image), Adam
at 1e-3, batch 64, no class weights (the splits are balanced). Each epoch prints the validation
AUC of P(substructure) for both; the end prints the true-positive rate at 10% false positives per
m_high bin on the validation split.

    python benchmarks/localization.py --data_dir /work/data --config nsub_p01 --train_examples 40000 --epochs 8
"""
from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

HEADS = {"two_class": "paper_cnn", "where": "paper_cnn_where"}  # head -> models registry name


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data_dir", required=True)
    p.add_argument("--config", default="nsub_p01")
    p.add_argument("--train_examples", type=int, default=40_000)
    p.add_argument("--epochs", type=int, default=8)
    p.add_argument("--batch_size", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--heads", nargs="+", default=["two_class", "where"], choices=["two_class", "where"])
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)

    import keras

    import models
    from training import data
    from training.evaluate import predict_split
    from training.metrics import MASS_EDGES, report_comparison, roc_auc, tpr_at_fpr
    from training.fit import compile_model

    split = f"train[:{args.train_examples}]"
    results = {}
    for head in args.heads:
        name = HEADS[head]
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
            print(f"{head:9s} epoch {epoch}: loss {history.history['loss'][-1]:.4f}, "
                  f"val AUC {curve[-1]:.4f} ({time.time() - t:.0f} s)", flush=True)
        _, bins = tpr_at_fpr(val["probs"][:, 1], val["label"], val["m_high"], MASS_EDGES)
        results[head] = {"val_auc": curve, "params": model.count_params(),
                         "tpr_at_fpr_0.1": [b["tpr_at_fpr"]["0.1"] for b in bins]}

    title = f"validation AUC per epoch ({args.train_examples} training images, d4, batch {args.batch_size})"
    report_comparison(results, "head", title, args.out, vars(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
