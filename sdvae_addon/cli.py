"""`python -m sdvae_addon SUBCOMMAND`: info, fetch. A project error prints one line and exits 2."""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import logging
import os
import platform
import sys

from . import version
from .errors import SdvaeError

log = logging.getLogger("sdvae_addon")


def _whole(minimum: int):
    """An argparse type: a whole number >= minimum, refused at parsing (before anything is written)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if value < minimum:
            what = "negative" if minimum == 0 else f"below {minimum}"
            raise argparse.ArgumentTypeError(f"{value} is {what}: give a whole number >= {minimum}")
        return value

    return parse


def _age(text: str) -> float:
    """An argparse type: an age in years under the one rule (sdvae_addon.model.check_age)."""
    from .model import check_age

    try:
        return check_age(float(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of years") from None
    except SdvaeError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


MAP_FORMATS = ".exr (float mm) or .png (16-bit, FaceScape)"


def _map_out(text: str) -> str:
    """An argparse type: an output map file name, .exr or .png, that is not a folder."""
    from pathlib import Path

    p = Path(text)
    if p.is_dir():
        raise argparse.ArgumentTypeError(f"{p} is a folder: give a file name ending in {MAP_FORMATS}")
    if p.suffix.lower() not in (".exr", ".png"):
        raise argparse.ArgumentTypeError(f"{p}: maps are written as {MAP_FORMATS}; give a name ending in one of them")
    return text


def _pkg_version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def cmd_info(args) -> int:
    from .facemodel import ict

    info: dict = {
        "sdvae": version(),
        "python": platform.python_version(),
        "packages": {
            p: _pkg_version(p)
            for p in ("numpy", "torch", "bpy", "openexr", "onnxruntime", "trimesh", "safetensors", "scipy", "pillow")
        },
        "cache_dir": str(ict.user_cache_dir()),
    }
    try:
        located = ict.locate_ict(args.ict_facekit)
        model = ict.load_ict(located.path)
        info["ict_facekit"] = {
            "found": True,
            "path": str(located.path),
            "how": located.how,
            "vertices": model.num_vertices,
            "polygons": model.topology.num_polygons,
            "identity_modes": model.num_identities,
            "expressions": list(model.expression_names),
            "num_expressions": model.num_expressions,
            "landmarks": int(len(model.landmark_vertices)),
            "skin_vertices": int(len(model.skin_vertices)),
        }
    except SdvaeError as e:
        info["ict_facekit"] = {"found": False, "error": str(e)}
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"sdvae {info['sdvae']} (Python {info['python']})")
    for k, v in info["packages"].items():
        print(f"  {k:12s} {v or 'not installed'}")
    f = info["ict_facekit"]
    if f["found"]:
        print(
            f"ICT-FaceKit: {f['path']} ({f['how']}): {f['vertices']} vertices, {f['identity_modes']} identity "
            f"modes, {f['num_expressions']} expressions"
        )
    else:
        print(f"ICT-FaceKit: not found: {f['error']}")
    return 0


def cmd_fetch(args) -> int:
    from .facemodel.fetch import fetch_ict_facekit
    from .fit.mediapipe_model import fetch_face_landmarker

    bar = None
    fetch = fetch_ict_facekit if args.asset == "ict-facekit" else fetch_face_landmarker

    def progress(done, total):
        nonlocal bar
        if bar is None:
            from tqdm import tqdm

            bar = tqdm(total=total, unit="B", unit_scale=True, desc=args.asset, disable=not sys.stderr.isatty())
        bar.update(done - bar.n)

    try:
        path = fetch(from_file=args.from_file, progress=progress, force=args.force)
    finally:
        if bar is not None:
            bar.close()
    print(path)
    return 0


def cmd_bench(args) -> int:
    import importlib

    mod = importlib.import_module(f".bench.{args.name.replace('-', '_')}", __package__)
    result = mod.run(repeat=args.repeat)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for k, v in result.items():
            print(f"{k:36s} {v}")
    return 0


def _corpus(name: str):
    """A command in corpus/commands.py, imported only when it runs (the CLI starts fast)."""

    def run(args):
        from .corpus import commands

        return getattr(commands, name)(args)

    return run


def _age_estimator(args) -> int:
    from pathlib import Path

    from .cli_util import progress_bar
    from .corpus.store import Corpus
    from .errors import InputFileError
    from .fit.age_estimate import fit_on_corpus

    if not (Path(args.data) / "manifest.json").is_file():
        raise InputFileError(f"{args.data} is not a stored corpus (no manifest.json): run `make corpus` first")
    bar = progress_bar("age estimator", "map")
    est = fit_on_corpus(Corpus(args.data), every=args.every, progress=bar)
    path = est.save(args.out)
    m = est.meta
    guess = m["test_mae_mean_guess_years"]
    print(f"wrote {path}: test MAE {m['test_mae_years']:.1f} years on {m['test_maps']} TEST maps (always guessing "
          f"the training mean: {guess:.1f}), correlation {m['test_correlation']:.2f}")  # fmt: skip
    if "test_expected_mae_years" in m:
        print(f"  on their expected maps (no capture noise): MAE {m['test_expected_mae_years']:.1f} years, "
              f"bias {m['test_expected_bias_years']:+.1f}")  # fmt: skip
    return 0


def _scan_denoiser(args) -> int:
    from pathlib import Path

    from .cli_util import progress_bar
    from .fit.denoise import TrainConfig, simulate_pairs, train_denoiser

    cfg = TrainConfig(scans=args.scans, steps=args.steps, seed=args.seed)
    pairs = simulate_pairs(cfg, cache=Path(args.cache) if args.cache else None,
                           progress=progress_bar("synthetic scans", "scan"))  # fmt: skip
    bar = progress_bar("training", "step")
    den = train_denoiser(pairs, cfg, progress=lambda i, n, loss: bar(i, n))
    path = den.save(args.out)
    v = den.meta["validation_rmse_mm"]
    print(f"wrote {path}: on {cfg.validation} validation scans the extracted map's RMSE {v['extracted']:.4f} -> "
          f"{v['denoised']:.4f} mm ({v['denoised'] / v['extracted']:.3f}x)")  # fmt: skip
    return 0


def _model(name: str):
    """A command in model/commands.py (imports torch when it runs)."""

    def run(args):
        from .model import commands

        return getattr(commands, name)(args)

    return run


_BATCH_ONLY = {"frames": "--frames", "scene": "--scene", "summary": "--summary", "extension_zip": "--zip"}


def cmd_export(args) -> int:
    """`export --run` (a checkpoint) or `export --blend` (a .blend's frames, through Blender in a child process)."""
    if args.run and args.blend:
        raise SdvaeError("export takes --run (a checkpoint) or --blend (a scene's frames), not both")
    if args.blend:
        from .farm import launch, options

        return launch.run(options.config_from_args(args), debug=args.debug)
    if not args.run:
        raise SdvaeError(
            "export needs --run RUN (export a trained checkpoint) or --blend FILE (export a scene's frames)"
        )
    given = [flag for k, flag in _BATCH_ONLY.items() if getattr(args, k) is not None]
    if given or args.print_json:
        raise SdvaeError(f"{', '.join(given) or '--json'} belong(s) to the batch export: add --blend FILE, or drop it")
    from .model import commands

    return commands.cmd_export(args)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m sdvae_addon", description="SDVAE facial detail for Blender: command-line tools of the core."
    )
    ap.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("info", help="versions, where each asset was found, and the face model's counts")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--ict-facekit", metavar="PATH", help="FaceXModel folder or archive (default: the search order)")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser(
        "fetch",
        help="download and verify an asset into the user cache",
        description="ict-facekit: download the ICT-FaceKit repository archive at the pinned commit, verify every "
        "FaceXModel file against embedded SHA-256 sums and install it into the user cache. "
        "mediapipe: download MediaPipe's face_landmarker.task (automatic scan landmarks) and verify its SHA-256. "
        "Offline, pass --from-file with that archive (or an archive of FaceXModel/), or that .task file.",
    )
    p.add_argument("asset", choices=["ict-facekit", "mediapipe"])
    p.add_argument("--from-file", metavar="ARCHIVE", help="use a local archive instead of downloading")
    p.add_argument("--force", action="store_true", help="reinstall even if a verified copy is installed")
    p.set_defaults(func=cmd_fetch)

    p = sub.add_parser(
        "synth",
        help="generate a synthetic detail corpus (or --stats DIR: measure one)",
        description="Generate N synthetic identities x the 20 FaceScape expressions as 256x256 detail "
        "maps in mm in ICT-FaceKit's UV layout, with per-map identity, age, expression "
        "code and seed; misregistered and re-aligned with DIS optical flow as the paper "
        "preprocesses real scans; sharded float16 with a manifest and a 90/10 split by "
        "identity. Deterministic for a seed; rerun the same command to resume. "
        "--stats DIR prints the statistics measured on real FaceScape maps, side by side.",
    )
    p.add_argument("--out", metavar="DIR", help="corpus folder to write (or resume)")
    p.add_argument("--identities", type=_whole(1), metavar="N", help="number of identities (the paper: 605)")
    p.add_argument("--seed", type=_whole(0), default=0, help="corpus seed (default 0)")
    p.add_argument("--size", type=int, default=256, help="map size in texels (default 256)")
    p.add_argument("--misalign-px", type=float, default=2.2, help="UV misregistration to apply and correct, texels")
    p.add_argument(
        "--align",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="align expressions to neutral with DIS optical flow (default on)",
    )
    p.add_argument("--workers", type=int, default=max(1, min(2, os.cpu_count() or 1)), help="worker processes")
    p.add_argument("--stats", metavar="DIR", help="print statistics of the corpus in DIR instead of generating")
    p.add_argument("--max-maps", type=int, default=0, help="with --stats: use at most this many maps (0: all)")
    p.add_argument(
        "--sample-identities",
        type=int,
        default=10,
        help="with --stats: regenerate this many of the corpus' identities to measure them as captured (before "
        "alignment) and their misregistration (0: skip)",
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--ict-facekit", metavar="PATH", help="FaceXModel folder or archive (default: the search order)")
    p.set_defaults(func=_corpus("cmd_synth"))

    p = sub.add_parser(
        "synth-map",
        help="render one synthetic identity at any expression and age (ground truth)",
        description="Render identity I of the corpus with --seed S at any expression code and any age (also outside "
        "16-68, and coefficient mixes outside the 20 expressions): the ground truth the corpus' maps come from. "
        "Writes EXR (float mm) or 16-bit PNG.",
    )
    p.add_argument("--identity", type=_whole(0), default=0, help="identity index (default 0)")
    p.add_argument("--seed", type=_whole(0), default=0, help="corpus seed (default 0)")
    p.add_argument("--age", type=_age, help="age in years, 0-120 (default: the identity's own)")
    p.add_argument("--preset", help="one of the 20 FaceScape expressions, e.g. smile")
    p.add_argument("--expression", help="blendshape coefficients, e.g. jawOpen=0.5,mouthSmile_LR=0.8 (added)")
    p.add_argument("--size", type=int, default=256, help="map size in texels (default 256)")
    p.add_argument("--out", required=True, type=_map_out, help="output map (.exr or .png)")
    p.add_argument("--ict-facekit", metavar="PATH", help="FaceXModel folder or archive")
    p.set_defaults(func=_corpus("cmd_synth_map"))

    p = sub.add_parser(
        "facescape",
        help="convert FaceScape TU displacement maps (licence holders) into a corpus",
        description="Read FaceScape's TU-model displacement PNGs (<root>/<id>/dpmap/<k>_<name>.png, "
        "4096^2 uint16, mm = (px - 32768)/32768 x 0.914) and the ages of info_list_v1.txt; "
        "crop to the face, resize to --size, high-pass and align each expression to the "
        "neutral map; write the same corpus format as `synth`. The face crop of "
        "FaceScape's UV layout could not be verified here: look at your maps and set "
        "--crop.",
    )
    p.add_argument("--root", required=True, help="the TU models folder (one folder per subject id)")
    p.add_argument("--info", required=True, help="info_list_v1.txt (subject ages)")
    p.add_argument("--out", required=True, help="corpus folder to write (or resume)")
    p.add_argument(
        "--crop",
        type=float,
        nargs=4,
        default=[0.0, 0.0, 1.0, 1.0],
        metavar=("U0", "V0", "U1", "V1"),
        help="face box in UV fractions, v up (default: the whole map)",
    )
    p.add_argument("--size", type=int, default=256, help="map size in texels (default 256)")
    p.add_argument(
        "--align",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="align expressions to neutral with DIS optical flow (default on)",
    )
    p.add_argument("--ict-facekit", metavar="PATH", help="face model whose 53 blendshape names code expressions")
    p.set_defaults(func=_corpus("cmd_facescape"))

    p = sub.add_parser(
        "train",
        help="train the SDVAE detail model on a corpus",
        description="Train the SDVAE (encoder, conditional decoder, expression and age discriminators behind an "
        "annealed gradient-reversal layer) on a corpus from `synth` or `facescape`. Writes RUN/checkpoint.safetensors "
        "(weights, optimizer, config; never pickle), history.json and curves.png; --resume continues a killed run at "
        "the same step with the same result. Runs unchanged under torchrun --nproc-per-node N.",
    )
    p.add_argument("--data", required=True, help="corpus folder")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--latent", type=int, default=128, help="identity latent size (4-256; default 128)")
    p.add_argument("--size", type=int, default=256, help="map size (must match the corpus)")
    p.add_argument("--steps", type=int, default=20000, help="training steps (upper bound)")
    p.add_argument("--minutes", type=float, default=0.0, help="wall-clock budget; stops and checkpoints (0: none)")
    p.add_argument("--batch", type=int, default=12, help="batch size per process (8-16 run fastest on this CPU)")
    p.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate")
    p.add_argument("--anneal-steps", type=int, default=4000, help="steps over which the reversal factor rises 0 -> 9")
    p.add_argument(
        "--disentangle",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="train with the discriminators (L_dis); --no-disentangle is the ablation",
    )
    p.add_argument(
        "--bf16",
        choices=["auto", "on", "off"],
        default="auto",
        help="bfloat16 autocast: auto (default) times it against fp32 once and uses it only where it is faster",
    )
    p.add_argument("--no-bf16", dest="bf16", action="store_const", const="off", help=argparse.SUPPRESS)
    p.add_argument("--kl-weight", type=float, default=0.01, help="weight of the KL term (default 0.01)")
    p.add_argument("--lambda-max", type=float, default=9.0, help="gradient-reversal factor after annealing (9)")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--decoder-channels",
        type=int,
        nargs="+",
        metavar="C",
        help="decoder widths per level, fine (256²) to coarse (default: 8 16 32 64 128 256, as the encoder)",
    )
    g.add_argument("--fine-channels", type=int, metavar="N", help="decoder width of the 128² and 256² stages (8)")
    p.add_argument(
        "--channels",
        type=int,
        nargs="+",
        metavar="C",
        help="encoder (and default decoder) widths per level, fine to coarse (default: 8 16 32 64 128 256)",
    )
    p.add_argument(
        "--basis",
        default="0",
        metavar="K",
        help="a linear path of K basis maps beside the convolutions, initialised from the training maps' PCA "
        "(the untrained model is PCA-K); 'latent': K = --latent; 0 (default): none",
    )
    p.add_argument(
        "--train-basis",
        action="store_true",
        help="let training move the linear path's PCA weights too (default: they stay PCA; the rest trains)",
    )
    p.add_argument(
        "--stream",
        action="store_true",
        help="train on identities generated without end (the corpus' generator settings); --data still validates",
    )
    p.add_argument(
        "--stream-seed",
        type=_whole(0),
        help="generator seed of the stream (default: 1000 + the corpus seed; never a corpus seed)",
    )
    p.add_argument("--stream-reuse", type=int, default=4, help="uses of each generated map (default 4)")
    p.add_argument("--stream-window", type=int, default=16, help="identities in training at once (default 16)")
    p.add_argument("--stream-workers", type=int, default=1, help="generator processes (0: in the training process)")
    p.add_argument("--ict-facekit", metavar="PATH", help="face model for --stream's generator (default: search order)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: all cores less the stream's workers)")
    p.add_argument("--seed", type=_whole(0), default=0)
    p.add_argument("--val-every", type=int, default=500, help="validation RMSE every N steps")
    p.add_argument("--ckpt-every", type=int, default=500, help="checkpoint every N steps")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--json", action="store_true", help="print the last statistics as JSON")
    p.set_defaults(func=_model("cmd_train"))

    p = sub.add_parser(
        "prior",
        help="fit the latent prior (a Gaussian mixture) of a run and store it with it",
        description="Encode every training map of the corpus with the run's encoder and fit a "
        "Gaussian mixture (scikit-learn) to the codes; stored inside the checkpoint, with "
        "a torch log_prob usable as the fitting regulariser.",
    )
    p.add_argument("--run", required=True, help="run folder or checkpoint")
    p.add_argument("--data", required=True, help="the corpus the run was trained on")
    p.add_argument("--components", type=_whole(1), default=8)
    p.add_argument("--covariance", choices=["full", "diag"], default="full", help="mixture covariances (default full)")
    p.add_argument("--seed", type=_whole(0), default=0)
    p.set_defaults(func=_model("cmd_prior"))

    p = sub.add_parser(
        "encode",
        help="encode a displacement map (EXR or 16-bit PNG, mm) to an identity code",
        description="Write the identity code (posterior mean) of MAP as JSON.",
    )
    p.add_argument("map", help="displacement map in mm (EXR, or 16-bit PNG in FaceScape's convention)")
    p.add_argument("--run", default="default", help="checkpoint: a name ('default'), file or run folder")
    p.add_argument("--out", required=True, help="CODES.json")
    p.set_defaults(func=_model("cmd_encode"))

    p = sub.add_parser(
        "generate",
        help="decode an identity at an age and expression into a map",
        description="Decode an identity code (from `encode`, or sampled from the prior with --seed) "
        "at --age years and --expression name=value,... into MAP.exr (float mm) or a "
        "16-bit PNG, as the add-on shows a sampled face: decoded neutral at the reference age and moved "
        "there by the checkpoint's edit head (to edit a map of your own, use the API's edit). Ages "
        "outside 16-68 extrapolate.",
    )
    p.add_argument("--run", default="default", help="checkpoint: a name ('default'), file or run folder")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--codes", help="CODES.json written by `encode`")
    g.add_argument("--seed", type=_whole(0), help="sample an identity from the prior")
    p.add_argument("--age", type=_age, default=30.0, help="age in years, 0-120 (default 30)")
    p.add_argument("--expression", default="", help="blendshape coefficients, e.g. jawOpen=0.5,mouthSmile_LR=0.8")
    p.add_argument("--out", required=True, type=_map_out, help="MAP.exr or MAP.png")
    p.set_defaults(func=_model("cmd_generate"))

    p = sub.add_parser(
        "export",
        help="export a trained run as a checkpoint (--run), or a .blend's frames for a render farm (--blend)",
        description="Two exports, told apart by their input. --run RUN: write RUN's weights (float16, the basis int8, "
        "unless --no-half), prior and configuration as NAME.safetensors, and its decoder as NAME.decoder.onnx "
        "(decoding without torch), into the package's checkpoints folder (loadable by NAME) or --out; an existing "
        "NAME.safetensors is kept unless --force. --blend FILE: run the saved .blend through Blender (the bpy "
        "module, scripts/farm_export.py) and write, per frame, each SDVAE face's detail map (EXR, mm), normal map, "
        "detailed mesh and Cycles frame into --out; work whose outputs verify against OUT/manifest/ (SHA-256 and "
        "the inputs' hashes) is skipped, so reruns are idempotent and resume after a kill; --force redoes it. "
        "Exit 0: every frame done; 1: a frame failed (OUT/summaries/*.json lists it); 2: bad input.",
    )
    p.add_argument("--run", help="checkpoint export: the run folder or checkpoint")
    p.add_argument("--name", default="default", help="checkpoint export: checkpoint name (default: default)")
    p.add_argument(
        "--out",
        help="checkpoint export: folder (default: the package's checkpoints folder); "
        "--blend: the output folder (required)",
    )
    p.add_argument(
        "--half",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="store float16 weights, the linear path's basis as int8 rows with power-of-two scales (default: on)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace an existing checkpoint of that name; with --blend: redo work whose outputs already verify",
    )
    from .farm import options as farm_options

    farm_options.add_arguments(p, blend_required=False)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser(
        "eval",
        help="evaluate runs against PCA and bilinear baselines on held-out identities",
        description="Reproduce the paper's Table 1 / Fig. 4 (test RMSE against latent size, RMSE "
        "under noise), Table 2 (disentanglement with and without L_dis) and an age-"
        "disentanglement score, and editing scores (a neutral map encoded and moved to the 20 expressions and to "
        "±20 years, directly and as a residual edit, against the generator's truth); writes OUT/eval.json, eval.md "
        "and eval.png.",
    )
    p.add_argument("--run", required=True, help="the main run (with L_dis)")
    p.add_argument("--data", required=True, help="the corpus")
    p.add_argument("--out", required=True, help="report folder")
    p.add_argument("--sweep", nargs="*", help="runs at other latent sizes")
    p.add_argument("--without", help="the ablation run trained without L_dis")
    p.add_argument("--latent-sizes", type=int, nargs="*", help="baseline latent sizes (default: the runs' sizes)")
    p.add_argument("--json", action="store_true", help="print eval.json")
    p.add_argument("--ict-facekit", metavar="PATH", help="face model for the generator (age and editing scores)")
    p.add_argument(
        "--only",
        choices=("all", "edits"),
        default="all",
        help="edits: only the editing scores (direct and residual edits against the generator's truth and "
        "simple predictors), Table 2 normalised and the code swap, for --run; skips the baselines' fits, the "
        "sweep and the noise tables (a few minutes for 60 test identities). Default: all",
    )
    p.add_argument(
        "--max-identities", type=int, metavar="N", help="evaluate the first N test identities only (quick checks)"
    )
    p.add_argument("--edit-head", metavar="FILE", help="edit head to score (default: the one beside the checkpoint)")
    p.set_defaults(func=_model("cmd_eval"))

    p = sub.add_parser(
        "edit-head",
        help="fit the edit head (the local part of residual edits) on fresh identities",
        description="Fit, in closed form, the edit head that residual edits add beside the decoder's change: per "
        "preset expression and 4x4-texel block, a linear function of the source map's 3x3 neighbourhood (and its "
        "product with the age) predicting that expression's change from the neutral capture, over identities drawn "
        "from the corpus' training stream (never a corpus identity). Write it beside a checkpoint as "
        "NAME.edit.safetensors (e.g. sdvae_addon/checkpoints/default.edit.safetensors) and the runtime, the API "
        "and the add-on use it. About 0.6 s an identity to fit, plus generation (~1 s an identity per worker).",
    )
    p.add_argument("--data", required=True, help="the corpus (its generator settings, seed and expressions)")
    p.add_argument("--out", required=True, metavar="FILE", help="the head to write (.edit.safetensors)")
    p.add_argument("--identities", type=_whole(2), default=1000, metavar="N", help="stream identities (default 1000)")
    p.add_argument("--workers", type=_whole(0), default=1, metavar="N", help="generator processes (default 1)")
    p.add_argument("--stream-seed", type=int, metavar="S", help="the stream's seed (default 1000 + the corpus seed)")
    p.add_argument(
        "--targets",
        choices=("expected", "captured"),
        default="expected",
        help="what each preset's change is learnt towards: the generator's expected map (default: the truth an "
        "edit should reach) or the captured map as the corpus stores it",
    )
    p.add_argument(
        "--sources",
        choices=("both", "expected", "capture"),
        default="both",
        help="with --targets expected: learn from clean neutral maps, neutral captures, or both (default: an "
        "edit then moves a clean map and a scan's alike)",
    )
    p.add_argument(
        "--maps", metavar="NPY", help="captured identities generated before (`scripts/model_bounds.py generate`)"
    )
    p.set_defaults(func=_model("cmd_edit_head"))

    p = sub.add_parser(
        "refine",
        help="fit the decoder's local output stage on fresh identities (after training, before export)",
        description="Add to a trained checkpoint the decoder's local output stage and fit it in closed form: each "
        "decoded texel becomes a linear function of the decoded map's (2R+1)^2 neighbourhood, signed square and "
        "magnitude, with weights per block of an LxL grid (bilinear between block centres), least squares over "
        "identities drawn from the corpus' training stream (never a corpus identity): what corrects the linear "
        "path's reconstruction (blurred, with grain that is not the person's). Prints the reconstruction error "
        "on further held-out stream identities without and with it. About 1.5 s an identity here, generation included.",
    )
    p.add_argument("--run", required=True, help="the trained checkpoint (a run folder or .safetensors file)")
    p.add_argument("--data", required=True, help="the corpus (its generator settings, seed and face mask)")
    p.add_argument("--out", required=True, metavar="FILE", help="the refined checkpoint to write (.safetensors)")
    p.add_argument("--identities", type=_whole(1), default=200, metavar="N", help="stream identities (default 200)")
    p.add_argument("--heldout", type=_whole(1), default=20, metavar="N", help="identities scored after (default 20)")
    p.add_argument("--radius", type=_whole(1), default=2, metavar="R", help="neighbourhood radius (default 2: 5x5)")
    p.add_argument("--blocks", type=_whole(1), default=16, metavar="L", help="blocks per side (default 16)")
    p.add_argument("--ridge", type=float, default=1e-3, help="pull of each block towards the pooled weights")
    p.add_argument("--workers", type=_whole(0), default=1, metavar="N", help="generator processes (default 1)")
    p.add_argument("--stream-seed", type=int, metavar="S", help="the stream's seed (default 1000 + the corpus seed)")
    p.set_defaults(func=_model("cmd_refine"))

    p = sub.add_parser(
        "age-estimator",
        help="fit the age estimator fit-scan uses when no age is given",
        description="Fit the age-from-detail estimator (sdvae_addon/fit/age_estimate.py: per region and band, the "
        "log energy of the measured detail; ridge regression) on a stored corpus' TRAIN maps and, for a synthetic "
        "corpus, the generator's expected map of each (a scan's skin has no capture noise), and score it on its "
        "TEST identities. Write it beside a checkpoint as NAME.age.json (e.g. "
        "sdvae_addon/checkpoints/default.age.json): fit-scan and Fit to Scan then hold the detail fit's age at the "
        "estimate. About 8 minutes on 2 cores (the expected maps are rendered).",
    )
    p.add_argument("--data", required=True, help="the stored corpus (`make corpus`)")
    p.add_argument("--out", required=True, metavar="FILE", help="the estimator to write (.age.json)")
    p.add_argument("--every", type=_whole(1), default=3, metavar="K", help="use every K-th map (default 3)")
    p.set_defaults(func=_age_estimator)

    p = sub.add_parser(
        "scan-denoiser",
        help="train the CNN that takes the scanner's noise out of fit-scan's extracted map",
        description="Simulate synthetic scans (the face model at random identity and expression, detail of "
        "generator persons of the training seed, 0-0.06 mm noise a vertex, decimation, holes), extract each on its "
        "true surface with fit-scan's 2 x 2 rays a texel, and train the residual CNN of sdvae_addon/fit/denoise.py "
        "against the true maps; the last 4 scans score it. fit-scan and Fit to Scan use "
        "sdvae_addon/checkpoints/scan_denoiser.safetensors (`make scan-denoiser`: 48 scans of about 8 s each, then "
        "about 15 minutes of training on 2 cores).",
    )
    p.add_argument("--out", required=True, metavar="FILE", help="the denoiser to write (.safetensors)")
    p.add_argument("--scans", type=_whole(6), default=48, metavar="N", help="synthetic scans (default 48; 4 validate)")
    p.add_argument("--steps", type=_whole(1), default=4000, metavar="N", help="Adam steps (default 4000)")
    p.add_argument("--seed", type=_whole(0), default=1, help="seed of the scans and the training (default 1)")
    p.add_argument("--cache", metavar="DIR", help="keep the simulated scans' maps here (a rerun reuses them)")
    p.set_defaults(func=_scan_denoiser)

    p = sub.add_parser(
        "bench",
        help="measure and print figures (medians)",
        description="decode: median ms per 256² map at batch 1 through torch and onnxruntime, and GFLOP/s against a "
        "matmul peak. facemodel: first (cold-cache) and cached load of ICT-FaceKit, vertices() and "
        "detail composition, numpy and torch. synth: corpus generation in maps/s (60 "
        "identities, 2 workers, alignment included; the median of --repeat whole runs) and the time of its parts. "
        "frame: 48 frames of an animated face (Subsurf 1) with live details and with them off, their ratio, and the "
        "age / shape-key slider latency to the updated mesh (needs bpy). farm: frames/minute exporting 48 frames at "
        "Subdivision 2, one process against openjd run with two workers (needs bpy, openjd; one pass). fit: "
        "fit-scan on a synthetic 50k-vertex scan, the time of each stage (target 60 s). fit-image: a real photo end "
        "to end, the time of each stage (landmarks, shape, light, detail, write; target 20 s). track: video tracking "
        "on 60 frames of the real clip, seconds per frame by stage (target 0.62 s after the identity fit). Medians "
        "over --repeat runs.",
    )
    p.add_argument("name", choices=["facemodel", "synth", "decode", "frame", "farm", "fit", "fit-image", "track"])
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--repeat", type=int, default=5, help="runs per timing (median reported)")
    p.set_defaults(func=cmd_bench)

    from .fit.commands import add_parsers as add_fit_parsers  # light: the commands import their modules when run

    add_fit_parsers(sub, _whole)
    from .fit.image_commands import add_parsers as add_image_parsers

    add_image_parsers(sub, _whole)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.INFO, format="%(levelname)s %(message)s")
    try:
        return int(args.func(args) or 0)
    except SdvaeError as e:
        if args.debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
