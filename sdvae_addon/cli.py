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

    bar = None

    def progress(done, total):
        nonlocal bar
        if bar is None:
            from tqdm import tqdm

            bar = tqdm(total=total, unit="B", unit_scale=True, desc="ICT-FaceKit", disable=not sys.stderr.isatty())
        bar.update(done - bar.n)

    try:
        path = fetch_ict_facekit(from_file=args.from_file, progress=progress, force=args.force)
    finally:
        if bar is not None:
            bar.close()
    print(path)
    return 0


def _progress_bar(desc: str, unit: str):
    from tqdm import tqdm

    bar = None

    def update(done, total):
        nonlocal bar
        if bar is None:
            bar = tqdm(total=total, initial=done, desc=desc, unit=unit, disable=None)
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    return update


def cmd_synth(args) -> int:
    if args.stats:
        return _synth_stats(args)
    if args.out is None or args.identities is None:
        raise SdvaeError("synth needs --out DIR and --identities N (or --stats DIR to measure a corpus)")
    from .corpus.synth import SynthConfig, synthesize

    config = SynthConfig(
        identities=args.identities,
        seed=args.seed,
        size=args.size,
        misalign_px=args.misalign_px,
        align=args.align,
        workers=args.workers,
        face_model=args.ict_facekit,
    )
    report = synthesize(args.out, config, progress=_progress_bar("identities", "id"))
    out = {k: (str(v) if k == "path" else v) for k, v in vars(report).items()}
    print(
        json.dumps(out, indent=2)
        if args.json
        else f"{report.path}: {report.identities} identities ({report.generated} generated now), {report.maps} maps in "
        f"{report.seconds:.1f} s = {report.maps_per_s:.0f} maps/s; misalignment "
        f"{report.epe_before_px or 0:.2f} px -> {report.epe_after_px or 0:.3f} px after alignment"
    )
    return 0


def _synth_stats(args) -> int:
    import numpy as np

    from .corpus.anatomy import uv_anatomy
    from .corpus.stats import corpus_stats, format_stats
    from .corpus.store import Corpus
    from .facemodel.ict import load_ict

    corpus = Corpus(args.stats)
    anatomy = uv_anatomy(load_ict(args.ict_facekit), corpus.size)
    idx = np.arange(len(corpus))
    if args.max_maps and len(idx) > args.max_maps:  # whole identities, evenly spread
        ids = np.unique(corpus.identity)
        keep = ids[:: max(1, int(np.ceil(len(idx) / args.max_maps)))]
        idx = idx[np.isin(corpus.identity, keep)]
    stats = corpus_stats(
        (corpus.map(int(i)) for i in idx),
        anatomy.core_mask,
        corpus.identity[idx],
        corpus.expression[idx],
        tuple(corpus.expression_names),
    )
    print(json.dumps(stats, indent=2) if args.json else format_stats(stats))
    return 0


def cmd_synth_map(args) -> int:
    import numpy as np

    from .corpus.expressions import EXPRESSION_NAMES, expression_table, parse_expression_arg
    from .corpus.generator import DetailGenerator
    from .detail import mapio
    from .facemodel.ict import load_ict

    model = load_ict(args.ict_facekit)
    gen = DetailGenerator(model, args.size)
    ident = gen.identity(args.seed, args.identity)
    code = np.zeros(model.num_expressions, np.float32)
    if args.preset:
        if args.preset not in EXPRESSION_NAMES:
            raise SdvaeError(f"unknown preset {args.preset!r}: use one of {', '.join(EXPRESSION_NAMES)}")
        code += expression_table(model.expression_names)[EXPRESSION_NAMES.index(args.preset)]
    if args.expression:
        code += parse_expression_arg(args.expression, model.expression_names)
    age = ident.age if args.age is None else args.age
    m = gen.render(ident, code, age)
    if str(args.out).lower().endswith(".png"):
        mapio.write_png16(args.out, m)
    else:
        mapio.write_exr(args.out, m)
    print(
        f"{args.out}: identity {args.identity} (seed {args.seed}) at {age:.1f} years, "
        f"{int((code != 0).sum())} active blendshapes"
    )
    return 0


def cmd_facescape(args) -> int:
    from .corpus.facescape_import import import_facescape
    from .facemodel.ict import load_ict

    names = load_ict(args.ict_facekit).expression_names
    report = import_facescape(
        args.root,
        args.info,
        args.out,
        names,
        size=args.size,
        crop=tuple(args.crop),
        align=args.align,
        progress=_progress_bar("subjects", "subject"),
    )
    print(
        f"{args.out}: {report.subjects} subjects, {report.maps} maps ({report.skipped_expressions} expressions missing)"
    )
    return 0


def cmd_train(args) -> int:
    from .model.net import ModelConfig
    from .model.train import TrainConfig, train

    mcfg = ModelConfig(size=args.size, latent=args.latent)
    tcfg = TrainConfig(
        steps=args.steps,
        minutes=args.minutes,
        batch=args.batch,
        lr=args.lr,
        disentangle=args.disentangle,
        bf16=args.bf16,
        seed=args.seed,
        val_every=args.val_every,
        ckpt_every=args.ckpt_every,
        anneal_steps=args.anneal_steps,
    )
    import torch
    from tqdm import tqdm

    if int(os.environ.get("RANK", "0")) == 0:
        from .model.net import SDVAE

        net = SDVAE(mcfg)
        print(
            f"SDVAE: {net.parameter_count() / 1e6:.2f} M parameters (encoder "
            f"{net.parameter_count('encoder') / 1e6:.2f} M, decoder {net.parameter_count('decoder') / 1e6:.2f} M, "
            f"discriminators {net.parameter_count('discriminators') / 1e6:.2f} M); torch {torch.__version__}, "
            f"{'CUDA' if torch.cuda.is_available() else 'CPU'}",
            file=sys.stderr,
        )
    bar = tqdm(total=args.steps, desc="train", unit="step", disable=None or int(os.environ.get("RANK", "0")) != 0)
    last = None
    for row in train(args.data, args.out, mcfg, tcfg, resume=args.resume):
        if bar.n == 0 and row["step"] > 1:
            bar.update(row["step"] - 1)
        bar.update(1)
        post = {"rec": f"{row['rec']:.3f}"}
        if "val_rmse_mm" in row:
            post["val_rmse_mm"] = f"{row['val_rmse_mm']:.4f}"
        bar.set_postfix(post)
        last = row
    bar.close()
    if last is not None and int(os.environ.get("RANK", "0")) == 0:
        print(
            json.dumps(last)
            if args.json
            else f"stopped at step {last['step']} ({last['samples']} samples, {last['elapsed_s'] / 60:.1f} min)"
        )
    return 0


def cmd_encode(args) -> int:
    from .api import DetailModel
    from .detail import mapio
    from .paths import atomic_write_text

    model = DetailModel.load(args.run)
    z = model.encode(mapio.read_map(args.map, size=model.size))
    atomic_write_text(
        args.out,
        json.dumps(
            {
                "identity": [float(v) for v in z],
                "latent": model.latent,
                "checkpoint": model.source,
                "map": str(args.map),
            },
            indent=1,
        ),
    )
    print(f"{args.out}: identity code ({model.latent} values) of {args.map}")
    return 0


def cmd_generate(args) -> int:
    import numpy as np

    from .api import DetailModel
    from .detail import mapio
    from .errors import InputFileError

    model = DetailModel.load(args.run)
    if args.codes:
        try:
            z = np.asarray(json.loads(open(args.codes).read())["identity"], np.float32)
        except (OSError, KeyError, ValueError, TypeError) as e:
            raise InputFileError(f"{args.codes}: cannot read an identity code ({e}); write one with `encode`") from None
    else:
        z = model.sample(1, args.seed)[0]
    m = model.decode(z, args.expression, args.age)
    if str(args.out).lower().endswith(".png"):
        mapio.write_png16(args.out, m)
    else:
        mapio.write_exr(args.out, m)
    note = " (extrapolated: outside the trained 16-68)" if not 16 <= args.age <= 68 else ""
    print(f"{args.out}: {m.shape[0]}x{m.shape[1]} map at {args.age:g} years{note}, std {float(m.std()):.3f} mm")
    return 0


def cmd_prior(args) -> int:
    import numpy as np

    from .corpus.store import Corpus
    from .model import checkpoint
    from .model.prior import fit_gmm

    loaded = checkpoint.load(args.run, with_optimizer=True)
    corpus = Corpus(args.data)
    rows = corpus.indices("train")
    import torch

    codes = []
    with torch.no_grad():
        for k in range(0, len(rows), 64):
            x = torch.from_numpy(corpus.maps(rows[k : k + 64])).float()[:, None]
            codes.append(loaded.model.encode(x)[0].numpy())
    prior = fit_gmm(np.concatenate(codes), components=args.components, seed=args.seed)
    opt = torch.optim.Adam(loaded.model.parameters())
    opt.load_state_dict(loaded.optimizer_state)
    checkpoint.save(
        loaded.path, loaded.model, optimizer=opt, train_state=loaded.train_state, prior=prior, meta=loaded.meta
    )
    print(f"{loaded.path}: Gaussian mixture prior ({args.components} components) over {len(rows)} training codes")
    return 0


def cmd_eval(args) -> int:
    from .model.evaluate import evaluate

    report = evaluate(
        args.run,
        args.data,
        args.out,
        sweep=args.sweep or (),
        without=args.without,
        latent_sizes=args.latent_sizes,
        face_model=args.ict_facekit,
    )
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        from .model.evaluate import markdown

        print(markdown(report))
    return 0


def cmd_bench(args) -> int:
    import importlib

    mod = importlib.import_module(f".bench.{args.name}", __package__)
    result = mod.run(repeat=args.repeat)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for k, v in result.items():
            print(f"{k:36s} {v}")
    return 0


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
        description="Download the ICT-FaceKit repository archive at the pinned commit, verify every "
        "FaceXModel file against embedded SHA-256 sums and install it into the user cache. "
        "Offline, pass --from-file with that archive or an archive of FaceXModel/.",
    )
    p.add_argument("asset", choices=["ict-facekit"])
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
    p.add_argument("--identities", type=int, metavar="N", help="number of identities (the paper: 605)")
    p.add_argument("--seed", type=int, default=0, help="corpus seed (default 0)")
    p.add_argument("--size", type=int, default=256, help="map size in texels (default 256)")
    p.add_argument("--misalign-px", type=float, default=1.5, help="UV misregistration to apply and correct, texels")
    p.add_argument(
        "--align",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="align expressions to neutral with DIS optical flow (default on)",
    )
    p.add_argument("--workers", type=int, default=max(1, min(2, os.cpu_count() or 1)), help="worker processes")
    p.add_argument("--stats", metavar="DIR", help="print statistics of the corpus in DIR instead of generating")
    p.add_argument("--max-maps", type=int, default=0, help="with --stats: use at most this many maps (0: all)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--ict-facekit", metavar="PATH", help="FaceXModel folder or archive (default: the search order)")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser(
        "synth-map",
        help="render one synthetic identity at any expression and age (ground truth)",
        description="Render identity I of the corpus with --seed S at any expression code and any age (also outside "
        "16-68, and coefficient mixes outside the 20 expressions): the ground truth the corpus' maps come from. "
        "Writes EXR (float mm) or 16-bit PNG.",
    )
    p.add_argument("--identity", type=int, default=0, help="identity index (default 0)")
    p.add_argument("--seed", type=int, default=0, help="corpus seed (default 0)")
    p.add_argument("--age", type=float, help="age in years (default: the identity's own)")
    p.add_argument("--preset", help="one of the 20 FaceScape expressions, e.g. smile")
    p.add_argument("--expression", help="blendshape coefficients, e.g. jawOpen=0.5,mouthSmile_LR=0.8 (added)")
    p.add_argument("--size", type=int, default=256, help="map size in texels (default 256)")
    p.add_argument("--out", required=True, help="output map (.exr or .png)")
    p.add_argument("--ict-facekit", metavar="PATH", help="FaceXModel folder or archive")
    p.set_defaults(func=cmd_synth_map)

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
    p.set_defaults(func=cmd_facescape)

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
    p.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=True, help="bfloat16 autocast")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-every", type=int, default=500, help="validation RMSE every N steps")
    p.add_argument("--ckpt-every", type=int, default=500, help="checkpoint every N steps")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--json", action="store_true", help="print the last statistics as JSON")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "prior",
        help="fit the latent prior (a Gaussian mixture) of a run and store it with it",
        description="Encode every training map of the corpus with the run's encoder and fit a "
        "Gaussian mixture (scikit-learn) to the codes; stored inside the checkpoint, with "
        "a torch log_prob usable as the fitting regulariser.",
    )
    p.add_argument("--run", required=True, help="run folder or checkpoint")
    p.add_argument("--data", required=True, help="the corpus the run was trained on")
    p.add_argument("--components", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_prior)

    p = sub.add_parser(
        "encode",
        help="encode a displacement map (EXR or 16-bit PNG, mm) to an identity code",
        description="Write the identity code (posterior mean) of MAP as JSON.",
    )
    p.add_argument("map", help="displacement map in mm (EXR, or 16-bit PNG in FaceScape's convention)")
    p.add_argument("--run", default="default", help="checkpoint: a name ('default'), file or run folder")
    p.add_argument("--out", required=True, help="CODES.json")
    p.set_defaults(func=cmd_encode)

    p = sub.add_parser(
        "generate",
        help="decode an identity at an age and expression into a map",
        description="Decode an identity code (from `encode`, or sampled from the prior with --seed) "
        "at --age years and --expression name=value,... into MAP.exr (float mm) or a "
        "16-bit PNG. Ages outside 16-68 extrapolate.",
    )
    p.add_argument("--run", default="default", help="checkpoint: a name ('default'), file or run folder")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--codes", help="CODES.json written by `encode`")
    g.add_argument("--seed", type=int, help="sample an identity from the prior")
    p.add_argument("--age", type=float, default=30.0, help="age in years (default 30)")
    p.add_argument("--expression", default="", help="blendshape coefficients, e.g. jawOpen=0.5,mouthSmile_LR=0.8")
    p.add_argument("--out", required=True, help="MAP.exr or MAP.png")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser(
        "eval",
        help="evaluate runs against PCA and bilinear baselines on held-out identities",
        description="Reproduce the paper's Table 1 / Fig. 4 (test RMSE against latent size, RMSE "
        "under noise), Table 2 (disentanglement with and without L_dis) and an age-"
        "disentanglement score; writes OUT/eval.json, eval.md and eval.png.",
    )
    p.add_argument("--run", required=True, help="the main run (with L_dis)")
    p.add_argument("--data", required=True, help="the corpus")
    p.add_argument("--out", required=True, help="report folder")
    p.add_argument("--sweep", nargs="*", help="runs at other latent sizes")
    p.add_argument("--without", help="the ablation run trained without L_dis")
    p.add_argument("--latent-sizes", type=int, nargs="*", help="baseline latent sizes (default: the runs' sizes)")
    p.add_argument("--json", action="store_true", help="print eval.json")
    p.add_argument("--ict-facekit", metavar="PATH", help="face model for the generator (age scores)")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser(
        "bench",
        help="measure and print figures (medians)",
        description="facemodel: first (cold-cache) and cached load of ICT-FaceKit, vertices() and "
        "detail composition, numpy and torch. synth: corpus generation in maps/s (24 "
        "identities, 2 workers, alignment included) and the time of its parts. Medians "
        "over --repeat runs.",
    )
    p.add_argument("name", choices=["facemodel", "synth", "decode"])
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--repeat", type=int, default=5, help="runs per timing (median reported)")
    p.set_defaults(func=cmd_bench)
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
