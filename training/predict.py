"""lens-predict: substructure probabilities for lens images in FITS or .npy files.

    lens-predict [--model_dir RUN] [--out results.csv] FILE [FILE ...]

Each file holds one 79 x 79 image or a stack of them ((N, 79, 79) or (N, 79, 79, 1)); FITS files
are read from their first HDU that holds an image. Images must be in the units of the training
data (counts/s per pixel, same pixel scale), since the network sees raw pixel values. One line per
image goes to stdout: `file<TAB>index<TAB>p_substructure`. A bad file is reported on stderr with
its name and the problem; the other files are still classified, and the exit status is 1.
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from training import calibration, runs
from training.fit import positive_int

IMAGE_SHAPE = (79, 79)
FITS_SUFFIXES = (".fits", ".fit", ".fts", ".fits.gz", ".fit.gz", ".fts.gz")
EXIT_BAD_FILE = 1
EXIT_NO_NETWORK = 2


class ImageFileError(Exception):
    """A file cannot be classified; the message names the problem (the caller adds the file)."""


def _read_fits(path: Path) -> np.ndarray:
    """Data of the first HDU of FITS file `path` that holds an image (≥ 2 axes)."""
    from astropy.io import fits
    try:
        with fits.open(path, memmap=False) as hdus:
            for hdu in hdus:
                if hdu.is_image and hdu.data is not None and hdu.data.ndim >= 2:
                    return np.array(hdu.data)
    except (OSError, ValueError, TypeError) as err:
        raise ImageFileError(f"not a readable FITS file ({err})") from None
    raise ImageFileError("FITS file has no image HDU with data")


def _read_npy(path: Path) -> np.ndarray:
    """Array stored in .npy file `path` (pickled objects refused)."""
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise ImageFileError(f"not a readable .npy array ({err})") from None


def read_images(path) -> np.ndarray:
    """Images of one file as a float32 stack (N, 79, 79, 1).

    Accepts (79, 79), (79, 79, 1), (N, 79, 79) and (N, 79, 79, 1) arrays of real numbers. Raises
    ImageFileError (message without the file name) for a missing file, an unknown suffix, an
    unreadable or non-image file, a wrong shape, or NaN / inf pixels.
    """
    path = Path(path)
    if not path.exists():
        raise ImageFileError("no such file")
    if not path.is_file():
        raise ImageFileError("not a regular file")
    name = path.name.lower()
    if name.endswith(FITS_SUFFIXES):
        data = _read_fits(path)
    elif name.endswith(".npy"):
        data = _read_npy(path)
    else:
        raise ImageFileError(f"unsupported file type (want {', '.join(FITS_SUFFIXES)} or .npy)")
    if data.dtype.kind not in "biuf":
        raise ImageFileError(f"holds {data.dtype} values, not real numbers")
    shape = data.shape
    if shape[-1:] == (1,) and shape[-3:-1] == IMAGE_SHAPE:
        data = data[..., 0]  # drop a trailing channel axis
    if data.ndim == 2:
        data = data[None]
    if data.ndim != 3 or data.shape[1:] != IMAGE_SHAPE or data.shape[0] == 0:
        raise ImageFileError(
            f"shape {shape} is not a 79x79 image or a stack (N, 79, 79) / (N, 79, 79, 1)")
    data = data.astype(np.float32)
    bad = ~np.isfinite(data)
    if bad.any():
        which = np.flatnonzero(bad.any(axis=(1, 2)))
        listed = ", ".join(str(i) for i in which[:10]) + (", ..." if len(which) > 10 else "")
        where = f" (image {listed} of {len(data)})" if len(data) > 1 else ""
        raise ImageFileError(f"{int(bad.sum())} NaN or inf pixel(s){where}")
    return data[..., None]


def predict_probabilities(model, images: np.ndarray, temperature: float | None = None,
                          batch_size: int = 256) -> np.ndarray:
    """Substructure probability (N,) of each image in `images` (N, 79, 79, 1).

    With a `temperature`, the softmax outputs are rescaled by it (calibration.apply_temperature).
    """
    probs = np.asarray(model.predict(images, batch_size=batch_size, verbose=0), dtype=np.float64)
    if temperature is not None:
        probs = calibration.apply_temperature(calibration.logits_from_probs(probs), temperature)
    return probs[:, 1]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lens-predict",
        description="Probability that each 79x79 lens image (FITS or .npy, single or stacked) "
                    "holds dark-matter substructure. One line per image on stdout: "
                    "file, index in the file, p_substructure (tab-separated).",
        epilog="Exit status: 0 all files classified, 1 some file was bad (the good ones are "
               "still printed), 2 no usable network or bad arguments.")
    parser.add_argument("files", nargs="+", metavar="FILE", help="FITS or .npy files")
    parser.add_argument("--model_dir", default=None,
                        help="lens-fit run folder (model.keras, optional calibration.json); "
                             f"default: the network shipped for {runs.DEFAULT_SHIPPED}")
    parser.add_argument("--out", default=None, metavar="FILE.csv",
                        help="also write a CSV with columns file, index, p_substructure")
    parser.add_argument("--no_calibration", action="store_true",
                        help="ignore RUN/calibration.json and print the raw softmax probability")
    parser.add_argument("--batch_size", type=positive_int, default=256)
    return parser


def main(argv=None) -> int:
    """Run lens-predict on `argv` (default sys.argv[1:]); returns the exit status."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        run, description = runs.resolve_run(args.model_dir)
        temperature = None
        info = None if args.no_calibration else calibration.read_calibration(run)
        if info is not None and not calibration.matches_model(info, runs.model_digest(run)):
            print(f"lens-predict: {run / calibration.CALIBRATION_FILE} was fitted for another "
                  f"model.keras (retrained?); not applying it (re-run lens-evaluate to refit)",
                  file=sys.stderr)
        elif info is not None:
            temperature = info["temperature"]
    except (runs.RunError, ValueError) as err:
        print(f"lens-predict: {err}", file=sys.stderr)
        return EXIT_NO_NETWORK

    # Read every file first: bad ones are reported at once, and no network is loaded if all are.
    stacks, failed = [], 0
    for name in args.files:
        try:
            stacks.append((name, read_images(name)))
        except ImageFileError as err:
            print(f"lens-predict: {name}: {err}", file=sys.stderr)
            failed += 1

    print(f"lens-predict: using {description}", file=sys.stderr)
    if temperature is not None:
        print(f"lens-predict: applying temperature T = {temperature:.4g} from "
              f"{run / calibration.CALIBRATION_FILE}", file=sys.stderr)
    else:
        print("lens-predict: no temperature applied (raw softmax probabilities)", file=sys.stderr)
    rows = []
    if stacks:
        try:
            model = runs.load_model(run)
        except runs.RunError as err:
            print(f"lens-predict: {err}", file=sys.stderr)
            return EXIT_NO_NETWORK
        p = predict_probabilities(model, np.concatenate([s for _, s in stacks]), temperature,
                                  args.batch_size)
        p = iter(p)  # in the order of the concatenation: file by file, image by image
        rows = [(name, i, float(next(p))) for name, stack in stacks for i in range(len(stack))]
    for name, index, prob in rows:
        print(f"{name}\t{index}\t{prob:.6f}")
    if args.out:
        try:
            with open(args.out, "w", newline="") as handle:
                writer = csv.writer(handle)
                writer.writerow(["file", "index", "p_substructure"])
                writer.writerows((name, index, f"{prob:.6f}") for name, index, prob in rows)
        except OSError as err:
            print(f"lens-predict: cannot write --out {args.out}: {err}", file=sys.stderr)
            return EXIT_BAD_FILE
    if failed:
        print(f"lens-predict: {failed} of {len(args.files)} file(s) could not be classified",
              file=sys.stderr)
        return EXIT_BAD_FILE
    return 0


if __name__ == "__main__":
    sys.exit(main())
