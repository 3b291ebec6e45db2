"""The model commands of `python -m sdvae_addon`: train, prior, export, eval, encode, generate."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path


def cmd_train(args) -> int:
    from ..model.net import ModelConfig
    from ..model.train import TrainConfig, train

    mcfg = ModelConfig(
        size=args.size,
        latent=args.latent,
        decoder_channels=args.decoder_channels,
        basis=args.latent if args.basis == "latent" else int(args.basis),
        **({"channels": tuple(args.channels)} if args.channels else {}),
    )
    if args.fine_channels is not None:
        mcfg = mcfg.with_fine_channels(args.fine_channels)
    tcfg = TrainConfig(
        steps=args.steps,
        minutes=args.minutes,
        batch=args.batch,
        lr=args.lr,
        kl_weight=args.kl_weight,
        lambda_max=args.lambda_max,
        disentangle=args.disentangle,
        bf16=args.bf16,
        seed=args.seed,
        val_every=args.val_every,
        ckpt_every=args.ckpt_every,
        anneal_steps=args.anneal_steps,
        stream=args.stream,
        stream_seed=args.stream_seed,
        stream_reuse=args.stream_reuse,
        stream_window=args.stream_window,
        stream_workers=args.stream_workers,
        threads=args.threads,
        freeze_basis=not args.train_basis,
    )
    _check_corpus(args.data)  # before the progress bar: a missing corpus is one line, not a bar and a traceback
    import torch
    from tqdm import tqdm

    if int(os.environ.get("RANK", "0")) == 0:
        from ..model.net import SDVAE

        net = SDVAE(mcfg)
        print(
            f"SDVAE: {net.parameter_count() / 1e6:.2f} M parameters (encoder "
            f"{net.parameter_count('encoder') / 1e6:.2f} M, decoder {net.parameter_count('decoder') / 1e6:.2f} M, "
            f"discriminators {net.parameter_count('discriminators') / 1e6:.2f} M); torch {torch.__version__}, "
            f"{'CUDA' if torch.cuda.is_available() else 'CPU'}",
            file=sys.stderr,
        )
    bar = tqdm(total=args.steps, desc="train", unit="step", disable=None or int(os.environ.get("RANK", "0")) != 0)
    last, post = None, {}  # validation figures stay shown until the next validation
    for row in train(args.data, args.out, mcfg, tcfg, resume=args.resume, face_model=args.ict_facekit):
        if bar.n == 0 and row["step"] > 1:
            bar.update(row["step"] - 1)
        bar.update(1)
        post["rec"] = f"{row['rec']:.3f}"
        if "stream_identities" in row:
            post["identities"] = row["stream_identities"]
            post["uses"] = f"{row['stream_uses_per_map']:.1f}"
            post["wait_s"] = f"{row['stream_wait_s']:.0f}"
        for key in ("train_rmse_mm", "val_rmse_mm"):
            if key in row:
                post[key] = f"{row[key]:.4f}"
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


def _check_corpus(data) -> None:
    """Open the corpus once, so that a missing or unfinished one is reported in the CLI's terms."""
    from ..corpus.store import MANIFEST, Corpus
    from ..errors import InputFileError

    if not (Path(data) / MANIFEST).is_file():
        raise InputFileError(
            f"no corpus in {data} (no {MANIFEST}): generate one with `python -m sdvae_addon synth --out {data} "
            "--identities N` (rerun the same command to finish an interrupted one), or pass --data with a corpus folder"
        )
    try:
        Corpus(data)
    except InputFileError as e:  # the store advises in its API's terms; say the same in the CLI's
        raise InputFileError(
            str(e).replace("CorpusWriter.open", "`python -m sdvae_addon synth` (the command that wrote it)")
        ) from None


def cmd_encode(args) -> int:
    import numpy as np

    from ..api import DetailModel
    from ..detail import mapio
    from ..errors import CheckpointError
    from ..paths import atomic_write_text
    from ..runtime import resize_map

    model = DetailModel.load(args.run)
    # Larger maps are box-filtered down by a whole factor, as Blender's From Map does.
    m = resize_map(mapio.read_map(args.map), model.size)
    z = model.encode(m)
    if not np.isfinite(z).all():
        raise CheckpointError(
            f"{model.source} encodes {args.map} to NaN or infinity (the map's largest value is "
            f"{float(np.abs(m).max()):.3g} mm): check the map, else the checkpoint is damaged"
        )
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

    from ..api import DetailModel
    from ..detail import mapio
    from ..errors import InputFileError

    model = DetailModel.load(args.run)
    if args.codes:
        try:
            z = np.asarray(json.loads(open(args.codes).read())["identity"], np.float32)
        except (OSError, KeyError, ValueError, TypeError) as e:
            raise InputFileError(f"{args.codes}: cannot read an identity code ({e}); write one with `encode`") from None
    else:
        z = model.sample(1, args.seed)[0]
    m = model.generate(z, args.expression, args.age)
    if str(args.out).lower().endswith(".png"):
        mapio.write_png16(args.out, m)
    else:
        mapio.write_exr(args.out, m)
    note = " (extrapolated: outside the trained 16-68)" if not 16 <= args.age <= 68 else ""
    print(f"{args.out}: {m.shape[0]}x{m.shape[1]} map at {args.age:g} years{note}, std {float(m.std()):.3f} mm")
    return 0


def cmd_prior(args) -> int:
    import numpy as np

    from ..corpus.store import Corpus
    from ..errors import CheckpointError
    from ..model import checkpoint
    from ..model.prior import fit_gmm

    try:
        loaded = checkpoint.load(args.run, with_optimizer=True)
    except CheckpointError:  # a run's best.safetensors holds no optimizer state
        loaded = checkpoint.load(args.run)
    corpus = Corpus(args.data)
    rows = corpus.indices("train")
    import torch

    codes = []
    with torch.no_grad():
        for k in range(0, len(rows), 64):
            x = torch.from_numpy(corpus.maps(rows[k : k + 64])).float()[:, None]
            codes.append(loaded.model.encode(x)[0].numpy())
    prior = fit_gmm(np.concatenate(codes), components=args.components, covariance=args.covariance, seed=args.seed)
    opt = None
    if loaded.optimizer_state is not None:
        opt = torch.optim.Adam(loaded.model.parameters())
        opt.load_state_dict(loaded.optimizer_state)
    checkpoint.save(
        loaded.path, loaded.model, optimizer=opt, train_state=loaded.train_state, prior=prior, meta=loaded.meta
    )
    print(f"{loaded.path}: Gaussian mixture prior ({args.components} components) over {len(rows)} training codes")
    return 0


def cmd_export(args) -> int:
    from ..errors import CheckpointError
    from ..model import checkpoint
    from ..model.onnx_decode import export_onnx

    out_dir = checkpoint.PACKAGE_CHECKPOINTS if args.out is None else Path(args.out)
    target = out_dir / f"{args.name}.safetensors"
    if target.exists() and not args.force:
        shipped = " (the checkpoint the package ships)" if target.parent == checkpoint.PACKAGE_CHECKPOINTS else ""
        raise CheckpointError(
            f"{target} exists{shipped}: pass --force to replace it, or choose another --name or --out"
        )
    loaded = checkpoint.load(args.run)
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = dict(loaded.meta, exported_from=str(loaded.path), train_budget=loaded.train_state)
    st = checkpoint.save(
        target,
        loaded.model,
        prior=loaded.prior,
        half=args.half,
        train_state={"step": loaded.train_state.get("step", 0)},
        meta=meta,
    )
    # Export the decoder from the weights as shipped (float16-rounded), so both paths decode the same maps.
    from ..runtime import export_metadata

    shipped = checkpoint.load(st).model
    onnx = [
        export_onnx(shipped, out_dir / f"{args.name}.{part}.onnx", part=part, metadata=export_metadata(st))
        for part in ("decoder", "encoder")
    ]
    for p in (st, *onnx):
        print(f"wrote {p} ({p.stat().st_size / 1e6:.1f} MB)")
    load_as = args.name if out_dir == checkpoint.PACKAGE_CHECKPOINTS else str(st)
    print(f"load it with --run {load_as}")
    return 0


def cmd_refine(args) -> int:
    import numpy as np

    from ..cli_util import progress_bar
    from ..corpus.store import Corpus
    from ..errors import CheckpointError
    from . import checkpoint
    from . import refine as rf
    from .stream import stream_seed

    _check_corpus(args.data)
    corpus = Corpus(args.data)
    out = Path(args.out)
    if out.resolve() == checkpoint.resolve(args.run).resolve():
        raise CheckpointError(f"--out {out} is the checkpoint being refined: write another file (no optimizer in it)")
    loaded = checkpoint.load(args.run)
    net = rf.with_stage(loaded.model, args.radius, args.blocks)
    mask = np.abs(corpus.maps(corpus.indices("train")[:64])).sum(0) > 0  # the face mask `eval` scores on
    seed = stream_seed(corpus, args.stream_seed)
    fit_bar = progress_bar("output stage", "identity")
    batches = rf.stream_batches(corpus, 0, args.identities, args.workers, seed, fit_bar)
    _, stats = rf.fit_refine(net, batches, mask, args.ridge)
    held_bar = progress_bar("held out", "identity")
    held = rf.score(net, rf.stream_batches(corpus, args.identities, args.heldout, args.workers, seed, held_bar), mask)
    stats |= {"stream_seed": seed, "identities": args.identities, "heldout_identities": args.heldout, "heldout": held}
    meta = dict(loaded.meta, refine=stats, refined_from=str(loaded.path))
    path = checkpoint.save(out, net, prior=loaded.prior, train_state=loaded.train_state, meta=meta)
    print(
        f"held-out stream identities ({held['maps']} maps): reconstruction {held['rmse_without_mm']:.5f} mm without "
        f"the output stage, {held['rmse_with_mm']:.5f} with it ({held['ratio']:.3f}x)"
    )
    print(f"wrote {path} (no optimizer state: export it, or evaluate it; train from the run itself)")
    return 0


def cmd_eval(args) -> int:
    from ..model.evaluate import evaluate

    report = evaluate(
        args.run,
        args.data,
        args.out,
        sweep=args.sweep or (),
        without=args.without,
        latent_sizes=args.latent_sizes,
        face_model=args.ict_facekit,
        only=args.only,
        max_identities=args.max_identities,
        edit_head=args.edit_head,
    )
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        from ..model.evaluate import markdown

        print(markdown(report))
    return 0


def cmd_edit_head(args) -> int:
    from ..cli_util import progress_bar
    from ..corpus.expressions import expression_table
    from ..corpus.store import Corpus
    from ..facemodel.ict import load_ict
    from . import edit_head as eh
    from .stream import stream_seed

    _check_corpus(args.data)
    corpus = Corpus(args.data)
    seed = stream_seed(corpus, args.stream_seed)

    table = expression_table(load_ict().expression_names)
    bar = progress_bar("edit head", "identity")
    if args.maps:
        import numpy as np

        from ..corpus.generator import identity_age

        n = int(np.load(args.maps, mmap_mode="r").shape[0])
        source = eh.npy_identities(args.maps, [identity_age(seed, i) for i in range(n)], bar)
    elif args.targets == "captured":
        source = eh.stream_identities(corpus, args.identities, args.workers, seed, bar)
    else:
        source = eh.expected_identities(corpus, args.identities, args.sources, args.workers, seed, bar)
    meta = {
        "corpus": str(corpus.meta.get("generator", "")),
        "stream_seed": seed,
        "targets": "captured" if args.maps else args.targets,
        "sources": "capture" if args.maps or args.targets == "captured" else args.sources,
    }
    head = eh.fit_edit_head(source, table, corpus.expression_names, corpus.code_names, meta=meta)
    path = head.save(args.out)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB, {head.meta['identities']} identities)")
    return 0
