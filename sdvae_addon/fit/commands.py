"""The fitting commands of `python -m sdvae_addon`: fit-scan, eval-fit (imported only when they run)."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

_BATCH_ONLY = {"index": "--index", "all": "--all", "force": "--force", "list": "--list"}


def cmd_fit_scan(args) -> int:
    """`fit-scan SCAN` (one scan) or `fit-scan --folder DIR` (a folder of scans, one index per farm task)."""
    from ..errors import SdvaeError

    if args.scan and args.folder:
        raise SdvaeError("fit-scan takes a SCAN file or --folder DIR (a folder of scans), not both")
    if args.folder:
        return _fit_folder(args)
    if not args.scan:
        raise SdvaeError("fit-scan needs a SCAN file, or --folder DIR to fit every scan in a folder")
    if not args.out:
        raise SdvaeError("fit-scan needs --out DIR (the output folder)")
    given = [flag for k, flag in _BATCH_ONLY.items() if _given(getattr(args, k))]
    if given:
        raise SdvaeError(f"{', '.join(given)} belong(s) to the batch fit: add --folder DIR, or drop it")
    return _fit_one(args)


def _given(value) -> bool:
    return value is not None and value is not False  # --index 0 is given


def _fit_folder(args) -> int:
    from ..errors import SdvaeError
    from .batch import list_scans, run_folder

    if args.list:
        scans = list_scans(args.folder)
        for i, scan in enumerate(scans):
            print(f"{i}\t{scan.name}")
        print(f"Indices=0-{len(scans) - 1}", file=sys.stderr)
        return 0
    if not args.out:
        raise SdvaeError("fit-scan --folder needs --out DIR (the output folder), or --list to list the inputs")
    if args.landmarks:
        raise SdvaeError(
            "--landmarks is for one scan; with --folder put <stem>.landmarks.json (or .txt, .npy) beside each scan"
        )
    if args.index is not None and args.all:
        raise SdvaeError("give --index I (one input, a farm task) or --all (every input), not both")
    options = {"units": args.units, "iterations": args.iterations, "checkpoint": args.checkpoint,
               "denoise": not args.no_denoise}  # fmt: skip
    if args.age is not None:
        options["age_years"] = args.age
    s = run_folder(args.folder, args.out, index=args.index, options=options, force=args.force, log=_printer())
    print(f"fit-scan --folder: {len(s['done'])} fitted, {len(s['skipped'])} skipped (verified), "
          f"{len(s['failed'])} failed; summary {s['summary_file']}", file=sys.stderr)  # fmt: skip
    if args.json:
        print(json.dumps(s))
    return 1 if s["failed"] else 0


def _fit_one(args) -> int:
    from tqdm import tqdm

    from .landmark_io import read_landmarks
    from .scan import FitConfig, fit_scan, load_scan, write_fit

    scan = load_scan(args.scan, units=args.units)
    landmarks = read_landmarks(args.landmarks) if args.landmarks else None
    bar = tqdm(total=1000, desc="fit-scan", unit="‰", disable=None, bar_format="{l_bar}{bar}| {elapsed}<{remaining}")

    def progress(stage: str, fraction: float):
        bar.set_description(f"fit-scan: {stage}")
        bar.update(max(0, int(1000 * fraction) - bar.n))

    try:
        fit = fit_scan(
            scan, landmarks=landmarks, checkpoint=args.checkpoint, iterations=args.iterations, units=args.units,
            age_years=args.age, progress=progress, config=FitConfig(denoise=not args.no_denoise),
        )  # fmt: skip
    finally:
        bar.close()
    paths = write_fit(fit, args.out)
    for w in fit.warnings:
        print(f"warning: {w}", file=sys.stderr)
    r = fit.report
    d = r["scan_to_surface_mm"]
    times = ", ".join(f"{k} {v:.1f} s" for k, v in r["time_s"].items())
    print(f"units {r['units']}{' (guessed)' if r['units_guessed'] else ''}, coverage {r['coverage']:.1%}, "
          f"age {r['age_years']:.0f}", file=sys.stderr)  # fmt: skip
    if d.get("before_details") and d.get("after_details"):
        b, a = d["before_details"], d["after_details"]
        print(f"scan to surface (mm): median {b['median']:.3f} -> {a['median']:.3f}, p90 {b['p90']:.3f} -> "
              f"{a['p90']:.3f}, p99 {b['p99']:.3f} -> {a['p99']:.3f}", file=sys.stderr)  # fmt: skip
    print(f"time: {times}", file=sys.stderr)
    if args.json:
        print(json.dumps(r, indent=1))
    else:
        print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def cmd_eval_fit(args) -> int:
    if args.what == "image":
        return _eval_image(args)
    from .evaluate import EvalConfig, evaluate_scan_fits, write_report

    cfg = EvalConfig(cases=args.cases, seed=args.seed, levels=args.levels, known_age=args.known_age,
                     pca_corpus=args.pca_corpus)  # fmt: skip
    report = evaluate_scan_fits(cfg, checkpoint=args.checkpoint, progress=_printer())
    out = Path(args.out)
    paths = write_report(report, out)
    print(json.dumps(report["summary"], indent=1))
    print(f"wrote {', '.join(str(p) for p in paths)}", file=sys.stderr)
    return 0


def _eval_image(args) -> int:
    from ..paths import atomic_write_text
    from .evaluate_image import ImageEvalConfig, evaluate_photo_fits

    cfg = ImageEvalConfig(cases=args.cases, sampled_cases=args.sampled_cases, seed=args.seed, corpus=args.corpus,
                          photos=args.photos, landmark_table=args.landmark_table,
                          eyes_and_brows=not args.bare_renders)  # fmt: skip
    if args.effective_pairs is not None:
        cfg = dataclasses.replace(cfg, shading=dataclasses.replace(cfg.shading, effective_pairs=args.effective_pairs))
    report = evaluate_photo_fits(cfg, checkpoint=args.checkpoint, mediapipe_model=args.mediapipe_model,
                                 progress=_printer())  # fmt: skip
    out = Path(args.out)
    if out.suffix != ".json":
        out.mkdir(parents=True, exist_ok=True)
        out = out / "eval-fit-image.json"
    atomic_write_text(out, json.dumps(report, indent=1) + "\n")
    print(json.dumps(report["summary"], indent=1))
    print(f"wrote {out}", file=sys.stderr)
    return 0


def _printer():
    def show(text: str):
        print(text, file=sys.stderr, flush=True)

    return show


def add_parsers(sub, whole) -> None:
    """Register fit-scan and eval-fit on the CLI's subparsers (`whole` is cli._whole)."""

    p = sub.add_parser(
        "fit-scan",
        help="fit the face model and SDVAE to a 3D face scan (paper §4.1)",
        description="Fit similarity, identity and expression of the face model, then the detail model's identity "
        "code, expression and age, to a scan (OBJ, PLY, STL, GLB/glTF; mesh or point cloud), from 68 Multi-PIE "
        "landmarks. Writes OUT/detailed.obj (scan space and unit), extracted_map.exr, denoised_map.exr, "
        "fitted_map.exr and completed_map.exr (mm), "
        "mask.png, params.json and report.json. --folder DIR: every scan of a folder, OUT/<stem>/ each (one "
        "--index per farm task).",
    )
    p.add_argument("scan", nargs="?", help="the scan file (or --folder DIR)")
    p.add_argument("--out", metavar="DIR", help="output folder (with --folder: OUT/<stem>/ per scan)")
    p.add_argument("--landmarks", metavar="FILE", help="68 landmarks in the scan's space (.txt, .npy or .json)")
    p.add_argument("--units", choices=("auto", "mm", "cm", "m", "face"), default="auto",
                   help="the scan's length unit (auto: guessed from the face's size; face: a scan without a real "
                   "unit, scaled by the face model)")  # fmt: skip
    p.add_argument("--checkpoint", default="default", help="detail model: a shipped name, .safetensors or run folder")
    p.add_argument("--iterations", type=whole(1), metavar="N", help="LBFGS iterations per stage (default: built in)")
    from .image_commands import _age  # the CLI's one age rule

    p.add_argument("--age", type=_age, metavar="YEARS",
                   help="the person's age, when known: the detail fit keeps it (default: estimated from the scan's "
                   "detail, fit/age_estimate.py; fitted where the scan's detail is unlike the corpus')")  # fmt: skip
    p.add_argument("--no-denoise", action="store_true",
                   help="keep the scan's extracted detail as measured (default: the scan denoiser, fit/denoise.py, "
                   "takes the scanner's noise out before the detail fit and in the completed map)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the report (with --folder: the summary) as JSON")
    b = p.add_argument_group(
        "batch fit (--folder)",
        "Every scan file of DIR (not its subfolders) sorted by name; input I goes to OUT/<stem>/ with fit_done.json "
        "(SHA-256 of input and outputs), so a rerun skips what verifies. Landmarks: <stem>.landmarks.json/.txt/.npy "
        "beside a scan, else automatic. Summary: OUT/summaries/fit_all.json or fit_<I>.json; exit 1 if any failed.",
    )
    b.add_argument("--folder", metavar="DIR", help="fit every scan in this folder")
    b.add_argument("--index", type=whole(0), metavar="I", help="fit only input I (0-based; one farm task each)")
    b.add_argument("--all", action="store_true", help="fit every input (the default with --folder)")
    b.add_argument("--force", action="store_true", help="refit inputs whose outputs already verify")
    b.add_argument("--list", action="store_true", help="print each input's index and name, fit nothing")
    p.set_defaults(func=cmd_fit_scan)

    p = sub.add_parser(
        "eval-fit",
        help="evaluate scan or photo fitting on synthetic data with ground truth",
        description="Synthetic scans (random identity and expression, a generator detail map of held-out "
        "identities, random pose and unit, noise, holes, decimation) fitted end to end; detail-map RMSE in the "
        "visible and missing regions for the zero map, the extracted map, a PCA-128 prior fit and SDVAE, and the "
        "edit test. Writes REPORT (.json) and a picture beside it (.png). image: synthetic photos rendered by Blender "
        "Cycles (bpy, a child process) of ICT faces with corpus TEST-identity detail maps, fitted end to end; "
        "detail-map RMSE over the visible texels for the zero map, a PCA-128 prior fit and SDVAE, landmark and "
        "vertex errors, and fit-image on every photo of --photos. Writes REPORT (.json, or REPORT/eval-fit-image.json "
        "for a folder).",
    )
    p.add_argument("what", choices=["scan", "image"])
    p.add_argument("--out", required=True, metavar="REPORT", help="report file (.json); the picture goes beside it")
    p.add_argument("--cases", type=whole(1), default=4, help="number of synthetic scans or photos (default 4)")
    p.add_argument("--seed", type=whole(0), default=0, help="seed of the cases (default 0)")
    p.add_argument("--known-age", action="store_true",
                   help="scan: give each fit the scan's true age (fit-scan --age) instead of fitting it")  # fmt: skip
    p.add_argument("--levels", type=whole(1), default=2, help="subdivision of the synthetic scans (default 2)")
    p.add_argument("--pca-corpus", metavar="DIR",
                   help="scan: fit the PCA-128 baseline on this corpus' training maps (the data the checkpoint "
                   "saw; e.g. data/corpus) instead of 320 generator maps")  # fmt: skip
    p.add_argument("--checkpoint", default="default", help="detail model")
    p.add_argument(
        "--corpus",
        default="data/corpus",
        metavar="DIR",
        help="image: the stored detail corpus (its TEST identities give the details; `make corpus`)",
    )
    p.add_argument(
        "--photos", metavar="DIR", help="image: real photos to fit end to end (default ../shared/assets/photos)"
    )
    p.add_argument("--mediapipe-model", metavar="FILE", help="image: face_landmarker.task (default: installed)")
    p.add_argument("--landmark-table", metavar="FILE",
                   help="image: a MediaPipe -> 68 landmark table (default: the photo table, "
                   "sdvae_addon/fit/mediapipe_to_ict68_photo.json)")  # fmt: skip
    p.add_argument("--effective-pairs", type=float, metavar="N",
                   help="image: the detail step's n_eff, what the shading pairs weigh against the prior (default "
                   "20000)")  # fmt: skip
    p.add_argument(
        "--bare-renders",
        action="store_true",
        help="image: render the faces without eyes, eyebrows and lips (the renders before they had them)",
    )
    p.add_argument(
        "--sampled-cases",
        type=whole(0),
        default=2,
        metavar="N",
        help="image: extra cases whose detail map the model decodes from a prior sample (default 2)",
    )
    p.set_defaults(func=cmd_eval_fit)
