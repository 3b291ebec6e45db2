"""The corpus commands of `python -m sdvae_addon`: synth (and --stats), synth-map, facescape."""

from __future__ import annotations

import json

from ..cli_util import progress_bar as _progress_bar
from ..errors import SdvaeError


def cmd_synth(args) -> int:
    if args.stats:
        return _synth_stats(args)
    if args.out is None or args.identities is None:
        raise SdvaeError("synth needs --out DIR and --identities N (or --stats DIR to measure a corpus)")
    from ..corpus.synth import SynthConfig, synthesize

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
    from ..corpus.stats import format_stats, measure_corpus

    stats = measure_corpus(args.stats, args.ict_facekit, args.max_maps, args.sample_identities)
    print(json.dumps(stats, indent=2) if args.json else format_stats(stats))
    return 0


def cmd_synth_map(args) -> int:
    import numpy as np

    from ..corpus.expressions import EXPRESSION_NAMES, expression_table, parse_expression_arg
    from ..corpus.generator import DetailGenerator
    from ..detail import mapio
    from ..facemodel.ict import load_ict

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
    from ..corpus.facescape_import import import_facescape
    from ..facemodel.ict import load_ict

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
