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

import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

HEADS = {"two_class": "paper_cnn", "where": "paper_cnn_where"}  # head -> models registry name


def main(argv=None) -> int:
    from compare import parser, train_alike

    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--heads", nargs="+", default=["two_class", "where"], choices=["two_class", "where"])
    args = p.parse_args(argv)
    from training.metrics import report_comparison

    results = train_alike({head: HEADS[head] for head in args.heads}, args)
    title = f"validation AUC per epoch ({args.train_examples} training images, d4, batch {args.batch_size})"
    report_comparison(results, "head", title, args.out, vars(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
