"""lens-predict: substructure probabilities for lens images in FITS or .npy files.

    lens-predict [--model_dir RUN | --network NAME] [--out DIR] [--center RA DEC] FILE [FILE ...]
    lens-predict --list

Each file holds one 79 x 79 image or a stack of them ((N, 79, 79) or (N, 79, 79, 1)); FITS files
are read from their first HDU that holds an image. A larger FITS image, such as a survey cutout,
needs a celestial WCS: the 79 x 79 pixels around --center (ICRS degrees; default the image's
centre) are cut from it with astropy's Cutout2D, after its pixel scale is checked against the
training data's 0.0633" (within SCALE_TOLERANCE; a warning beyond 1%). Nothing is resampled:
interpolation smooths the noise and moves the arcs by about a subhalo's signal (docs/experiments/
augmentation.md). Flux units do not matter to the shipped networks, which standardise each image
(mean 0, standard deviation 1) first; the noise relative to the arcs does, and the training
lenses have an Einstein radius of 1" and a 0.07" PSF, and no light of the lens galaxy: an image
whose centre is bright, as that light makes it, is still classified, with a warning on stderr
(subtract the lens light first). So is an image to which the network is blind (a whole dense
layer off: its p is a constant, no evidence either way). One line per image goes to stdout:
`file<TAB>index<TAB>p_substructure`. A bad file is reported on stderr with
its name and the problem; the other files are still classified, and the exit status is 1.
`--out DIR` also writes them to DIR/predictions.csv (a path ending in .csv is that file).
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from lens_common.cli import fail
from training import calibration, runs
from training.cli import positive_int
from training.symmetry import TTA_CHOICES, averaged

IMAGE_SHAPE = (79, 79)  # models.INPUT_SHAPE[:2] (tested); not imported, so --help needs no Keras
PIXEL_SCALE = 5.0 / 79  # arcsec, the datasets' (lens_tfds.config; tested)
SCALE_TOLERANCE = 0.06  # relative; admits the common HST drizzle scales 0.06" (5.2% off) and 0.065"
# A lens galaxy's own light, which no training image holds, makes the cutout's centre bright: within
# CENTRE_RADIUS of it (inside every training lens's Einstein ring) the training images hold almost
# only noise. CENTRE_LIMIT lies above every simulated image and below lens light of a tenth of the
# arcs' brightness (docs/REAL_DATA.md, benchmarks/lens_light.py).
CENTRE_RADIUS = 0.3  # arcsec
CENTRE_LIMIT = 0.5
FITS_SUFFIXES = (".fits", ".fit", ".fts", ".fits.gz", ".fit.gz", ".fts.gz")
EXIT_BAD_FILE = 1
EXIT_NO_NETWORK = 2
PREDICTIONS_FILE = "predictions.csv"


class ImageFileError(Exception):
    """A file cannot be classified; the message names the problem (the caller adds the file)."""


def _read_fits(path: Path):
    """(data, header) of the first HDU of FITS file `path` that holds an image (≥ 2 axes)."""
    from astropy.io import fits
    try:
        with fits.open(path, memmap=False) as hdus:
            for hdu in hdus:
                if hdu.is_image and hdu.data is not None and hdu.data.ndim >= 2:
                    return np.array(hdu.data), hdu.header.copy()
    except (OSError, ValueError, TypeError) as err:
        raise ImageFileError(f"not a readable FITS file ({err})") from None
    raise ImageFileError("FITS file has no image HDU with data")


def cut_survey_image(data: np.ndarray, header, center=None) -> tuple[np.ndarray, str]:
    """Returns (the 79 x 79 pixels of 2-D survey image `data` around `center`, a line saying what was
    cut). `center` is (RA, Dec) in ICRS degrees, default the image's central pixel.

    Raises ImageFileError without a celestial WCS, for a pixel scale more than SCALE_TOLERANCE
    from PIXEL_SCALE, or when the cutout does not lie wholly inside the image.
    """
    import warnings

    from astropy import units as u
    from astropy.coordinates import SkyCoord
    from astropy.nddata import Cutout2D
    from astropy.nddata.utils import NoOverlapError, PartialOverlapError
    from astropy.wcs import WCS, FITSFixedWarning
    from astropy.wcs.utils import proj_plane_pixel_scales

    shape = data.shape
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FITSFixedWarning)  # e.g. a date in an old format
        wcs = WCS(header)
    if not wcs.has_celestial:
        raise ImageFileError(f"shape {shape} is not 79x79, and without a celestial WCS in its header "
                             f"its pixel scale cannot be checked ({PIXEL_SCALE:.4f}\" is needed) "
                             "nor a cutout placed")
    wcs = wcs.celestial
    scales = proj_plane_pixel_scales(wcs) * u.Unit(wcs.wcs.cunit[0] or "deg").to(u.arcsec)
    off = np.abs(scales / PIXEL_SCALE - 1).max()
    if off > SCALE_TOLERANCE:
        raise ImageFileError(
            f"pixel scale {scales[0]:.4f}\" x {scales[1]:.4f}\", the networks were trained on "
            f"{PIXEL_SCALE:.4f}\" pixels (within {100 * SCALE_TOLERANCE:g}% is accepted); drizzle "
            "the exposures to that scale")
    if center is None:
        position = ((shape[1] - 1) / 2, (shape[0] - 1) / 2)
    else:
        position = SkyCoord(center[0], center[1], unit="deg", frame="icrs")
    try:
        cut = Cutout2D(data, position, IMAGE_SHAPE, wcs=wcs, mode="strict")
    except (NoOverlapError, PartialOverlapError, ValueError):
        where = "its centre" if center is None else f"RA, Dec = {center[0]:.6f}, {center[1]:.6f}"
        raise ImageFileError(f"the 79x79 cutout at {where} does not lie inside the {shape} image") from None
    sky = wcs.pixel_to_world(*cut.center_original)
    note = (f"79x79 cutout centred on pixel ({cut.center_original[0]:.1f}, {cut.center_original[1]:.1f}), "
            f"RA, Dec = {sky.ra.deg:.6f}, {sky.dec.deg:.6f}; pixel scale {scales[0]:.4f}\" x {scales[1]:.4f}\"")
    if off > 0.01:
        note += (f" (training data: {PIXEL_SCALE:.4f}\"; the lens is {PIXEL_SCALE / scales.mean():.3f} "
                 "times as many pixels across)")
    return np.array(cut.data), note


def _read_npy(path: Path) -> np.ndarray:
    """Array stored in .npy file `path` (pickled objects refused)."""
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise ImageFileError(f"not a readable .npy array ({err})") from None


def _which(indices, n: int) -> str:
    """'image 0, 3, 7 of 12': the images of a stack of n that a message is about (ten at most)."""
    listed = ", ".join(str(i) for i in indices[:10]) + (", ..." if len(indices) > 10 else "")
    return f"image {listed} of {n}"


def read_images(path, center=None, notes: list | None = None) -> np.ndarray:
    """Images of one file as a float32 stack (N, 79, 79, 1).

    Accepts (79, 79), (79, 79, 1), (N, 79, 79) and (N, 79, 79, 1) arrays of real numbers, and a
    larger 2-D FITS image with a celestial WCS, from which `cut_survey_image` cuts 79 x 79 around
    `center` (RA, Dec degrees; default its centre; what it cut is appended to `notes`). Raises
    ImageFileError (message without the file name) for a missing file, an unknown suffix, an
    unreadable or non-image file, a wrong shape, or NaN / inf pixels.
    """
    path = Path(path)
    if not path.exists():
        raise ImageFileError("no such file")
    if not path.is_file():
        raise ImageFileError("not a regular file")
    name = path.name.lower()
    header = None
    if name.endswith(FITS_SUFFIXES):
        data, header = _read_fits(path)
    elif name.endswith(".npy"):
        data = _read_npy(path)
    else:
        raise ImageFileError(f"unsupported file type (want {', '.join(FITS_SUFFIXES)} or .npy)")
    if data.dtype.kind not in "biuf":
        raise ImageFileError(f"holds {data.dtype} values, not real numbers")
    if header is not None and data.ndim == 2 and (center is not None or data.shape != IMAGE_SHAPE):
        data, note = cut_survey_image(data, header, center)
        if notes is not None:
            notes.append(note)
    elif center is not None:
        raise ImageFileError("--center needs a 2-D FITS image with a celestial WCS")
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
        where = f" ({_which(np.flatnonzero(bad.any(axis=(1, 2))), len(data))})" if len(data) > 1 else ""
        raise ImageFileError(f"{int(bad.sum())} NaN or inf pixel(s){where}")
    return data[..., None]


def central_brightness(images: np.ndarray) -> np.ndarray:
    """(N,) for images (N, 79, 79[, 1]): how bright each image's centre is, (mean within CENTRE_RADIUS
    of the centre - median) / (99th percentile - median) of its pixels. Near 0 for the training
    images; about 1 or more where a lens galaxy's light sits at the centre; 0 for a flat image.
    Like the networks, which standardise each image, it ignores flux units and a sky pedestal."""
    flat = images.reshape(len(images), -1)
    rows, cols = np.indices(IMAGE_SHAPE)
    centre = (IMAGE_SHAPE[0] - 1) / 2
    inner = (np.hypot(rows - centre, cols - centre) * PIXEL_SCALE < CENTRE_RADIUS).ravel()
    median = np.median(flat, axis=1)
    top = np.percentile(flat, 99, axis=1) - median
    return np.where(top > 0, (flat[:, inner].mean(axis=1) - median) / np.where(top > 0, top, 1), 0.0)


def _flagged(mask: np.ndarray) -> str | None:
    """'the image' or 'image 0, 3 of 12': the True entries of a stack's (N,) `mask`; None if none."""
    if not mask.any():
        return None
    return _which(np.flatnonzero(mask), len(mask)) if len(mask) > 1 else "the image"


def bright_centre_warning(images: np.ndarray) -> str | None:
    """A warning naming the images of a stack whose centre is bright (`central_brightness` above
    CENTRE_LIMIT), or None."""
    s = central_brightness(images)
    bright = s > CENTRE_LIMIT
    where = _flagged(bright)
    if where is None:
        return None
    return (f"warning: {where} has a bright centre (central_brightness up to {s[bright].max():.2f}; "
            f"training images stay under {CENTRE_LIMIT}), as a lens galaxy's own light makes it: "
            "the networks never saw lens light, so subtract it before classifying (docs/REAL_DATA.md)")


def predict_probabilities(model, images: np.ndarray, temperature: float | None = None,
                          batch_size: int = 256, tta: str = "none") -> tuple[np.ndarray, np.ndarray]:
    """Substructure probability (N,) of each image in `images` (N, 79, 79, 1), and (N,) bool: True
    where the network is blind to the image (`models.paper_cnn.blind_images`: a whole dense layer
    off, so the probability is the one constant it gives every such image).

    With `tta` "d4" the softmax outputs are means over the 8 views of each image
    (`training.symmetry`). With a `temperature`, they are then rescaled by it
    (calibration.apply_temperature).
    """
    from models.paper_cnn import blind_images, dense_unit_outputs

    def predict(views):
        probs, units = dense_unit_outputs(model, views, batch_size)
        return probs.astype(np.float64), blind_images(units, len(views))

    probs, blind = averaged(predict, images, tta)
    if temperature is not None:
        probs = calibration.apply_temperature(calibration.logits_from_probs(probs), temperature)
    return probs[:, 1], blind


def blind_warning(blind: np.ndarray, p: np.ndarray) -> str | None:
    """A warning naming the images of a stack to which the network is blind (`blind`, with their
    probabilities `p`, from `predict_probabilities`), or None."""
    where = _flagged(blind)
    if where is None:
        return None
    # Each layer that can be off fixes its own constant, so a stack may hold several.
    constants = ", ".join(f"{c:.6f}" for c in np.unique(np.round(p[blind], 6)))
    return (f"warning: the network is blind to {where}: one of its dense layers is off in every "
            f"unit, so p_substructure is fixed by the layers after it ({constants}), whatever the "
            "image holds; it is no evidence either way (docs/REAL_DATA.md)")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lens-predict",
        description="Probability that each 79x79 lens image (FITS or .npy, single or stacked) "
                    "holds dark-matter substructure. One line per image on stdout: "
                    "file, index in the file, p_substructure (tab-separated).",
        epilog="Exit status: 0 all files classified, 1 some file was bad (the good ones are "
               "still printed), 2 no usable network or bad arguments.")
    parser.add_argument("files", nargs="*", metavar="FILE", help="FITS or .npy files")
    parser.add_argument("--model_dir", default=None,
                        help="lens-fit run folder (model.keras, optional calibration.json)")
    parser.add_argument("--network", default=None, metavar="NAME",
                        help="a network shipped with the package (see --list); default: "
                             f"{runs.DEFAULT_SHIPPED}, the paper's network")
    parser.add_argument("--list", action="store_true",
                        help="list the shipped networks with their test metrics and the builder "
                             "versions of the data they were trained on and evaluated on, and exit")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help=f"also write DIR/{PREDICTIONS_FILE} with columns file, index, "
                             "p_substructure (a path ending in .csv is that file)")
    parser.add_argument("--no_calibration", action="store_true",
                        help="ignore RUN/calibration.json and print the raw softmax probability")
    parser.add_argument("--center", nargs=2, type=float, default=None, metavar=("RA", "DEC"),
                        help="cut 79x79 pixels around this position (ICRS degrees) from each FITS "
                             "image with a celestial WCS (default for a larger image: its centre)")
    parser.add_argument("--tta", choices=TTA_CHOICES, default="none",
                        help="d4: the mean probability over each image's 8 quarter turns and flips, "
                             "calibrated by RUN/calibration_d4.json (`lens-evaluate --tta d4` fits "
                             "it); more sensitive, 8 times the work (docs/RESULTS.md)")
    parser.add_argument("--batch_size", type=positive_int, default=256)
    return parser


def predictions_path(out: str) -> Path:
    """Returns the CSV that `--out OUT` names: OUT itself if it ends in .csv, else OUT/predictions.csv."""
    out = Path(out)
    return out if out.suffix.lower() == ".csv" else out / PREDICTIONS_FILE


def print_networks() -> None:
    """Prints one line per shipped network: name, config, model, its test metrics, and the builder
    versions of the data it was trained on and evaluated on ("-" where its run.json or
    metrics.json does not say)."""
    def fmt(value):
        return "n/a" if value is None else f"{value:.3f}"

    names = runs.shipped_networks()
    if not names:
        print("no networks are shipped with this package")
        return
    print(f"{'network':<16} {'config':<16} {'model':<16} {'split':<6} {'n':>6} {'accuracy':>8} "
          f"{'AUC':>6} {'macro-only':>10} {'trained on':>10} {'evaluated on':>12}")
    for name in names:
        s = runs.network_summary(name)
        default = "  (default)" if name == runs.DEFAULT_SHIPPED else ""
        print(f"{name:<16} {s['config'] or 'n/a':<16} {s['model'] or 'n/a':<16} "
              f"{s['split'] or 'n/a':<6} {s['n'] if s['n'] is not None else 'n/a':>6} "
              f"{fmt(s['accuracy']):>8} {fmt(s['roc_auc']):>6} {fmt(s['macro_only']):>10} "
              f"{s['trained_data_version'] or '-':>10} {s['evaluated_data_version'] or '-':>12}{default}")


def main(argv=None) -> int:
    """Run lens-predict on `argv` (default sys.argv[1:]); returns the exit status."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.list:
        print_networks()
        return 0
    if not args.files:
        parser.error("give FILE(s) to classify, or --list")
    try:
        run, description = runs.resolve_run(args.model_dir, args.network)
        temperature = None
        cal_path = run / calibration.calibration_file(args.tta)
        info = None if args.no_calibration else calibration.read_calibration(run, args.tta)
        if info is not None and not calibration.matches_model(info, runs.model_digest(run)):
            print(f"lens-predict: {cal_path} was fitted for another "
                  f"model.keras (retrained?); not applying it (re-run lens-evaluate to refit)",
                  file=sys.stderr)
        elif info is not None:
            temperature = info["temperature"]
    except (runs.RunError, ValueError) as err:
        return fail("lens-predict", err, EXIT_NO_NETWORK)

    # Read every file first: bad ones are reported at once, and no network is loaded if all are.
    stacks, failed = [], 0
    for name in args.files:
        notes = []
        try:
            stacks.append((name, read_images(name, args.center, notes)))
            notes.append(bright_centre_warning(stacks[-1][1]))
            for note in filter(None, notes):
                print(f"lens-predict: {name}: {note}", file=sys.stderr)
        except ImageFileError as err:
            print(f"lens-predict: {name}: {err}", file=sys.stderr)
            failed += 1

    print(f"lens-predict: using {description}", file=sys.stderr)
    if temperature is not None:
        print(f"lens-predict: applying temperature T = {temperature:.4g} from {cal_path}",
              file=sys.stderr)
    else:
        print("lens-predict: no temperature applied (raw softmax probabilities)", file=sys.stderr)
    rows = []
    if stacks:
        try:
            model = runs.load_model(run)
        except runs.RunError as err:
            return fail("lens-predict", err, EXIT_NO_NETWORK)
        p, blind = predict_probabilities(model, np.concatenate([s for _, s in stacks]), temperature,
                                         args.batch_size, args.tta)
        start = 0  # in the order of the concatenation: file by file, image by image
        for name, stack in stacks:
            end = start + len(stack)
            note = blind_warning(blind[start:end], p[start:end])
            if note:
                print(f"lens-predict: {name}: {note}", file=sys.stderr)
            rows += [(name, i, float(p[start + i])) for i in range(len(stack))]
            start = end
    for name, index, prob in rows:
        print(f"{name}\t{index}\t{prob:.6f}")
    if args.out:
        out = predictions_path(args.out)
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            with open(out, "w", newline="") as handle:
                writer = csv.writer(handle)
                writer.writerow(["file", "index", "p_substructure"])
                writer.writerows((name, index, f"{prob:.6f}") for name, index, prob in rows)
        except OSError as err:
            return fail("lens-predict", f"cannot write --out {args.out}: {err}", EXIT_BAD_FILE)
        print(f"lens-predict: wrote {out}", file=sys.stderr)
    if failed:
        print(f"lens-predict: {failed} of {len(args.files)} file(s) could not be classified",
              file=sys.stderr)
        return EXIT_BAD_FILE
    return 0


if __name__ == "__main__":
    sys.exit(main())
