"""Bad input on purpose (issue 21): every refusal is one clear line and exit 2, written before anything is written;
corrupt checkpoints are caught on load; the CLI and the core agree on ages, formats and map sizes."""

from __future__ import annotations

import inspect
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sdvae_addon.cli import build_parser, main
from sdvae_addon.errors import CheckpointError, ShapeError

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = ROOT / "sdvae_addon" / "checkpoints" / "default.safetensors"


def cli(capsys, *argv) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of `python -m sdvae_addon ARGV`, run in this process; tracebacks propagate."""
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:  # argparse's usage errors
        rc = e.code
    out = capsys.readouterr()
    return rc, out.out, out.err


def refused(rc, err, *words):
    assert rc == 2, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert "error:" in last
    for w in words:
        assert w in last, (w, last)
    return last


# --- 1. negative seeds and identities ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["generate", "--seed", "-1", "--out", "{d}/x.exr"], "--seed"),
        (["synth-map", "--identity", "-1", "--out", "{d}/x.exr"], "--identity"),
        (["synth-map", "--seed", "-3", "--out", "{d}/x.exr"], "--seed"),
        (["synth", "--out", "{d}/D", "--identities", "2", "--seed", "-1"], "--seed"),
        (["synth", "--out", "{d}/D", "--identities", "0"], "--identities"),
        (["train", "--data", "{d}/c", "--out", "{d}/r", "--seed", "-1"], "--seed"),
    ],
)
def test_negative_seeds_and_identities_are_refused_before_anything_is_written(capsys, tmp_path, argv, flag):
    rc, _, err = cli(capsys, *(a.format(d=tmp_path) for a in argv))
    refused(rc, err, flag)
    assert list(tmp_path.iterdir()) == []  # no manifest.json with seed -1 that a correct rerun would then refuse


def test_api_sample_refuses_a_negative_seed():
    from sdvae_addon.api import DetailModel

    with pytest.raises(ShapeError, match=r"seed -1 .*whole number >= 0"):
        DetailModel.load("default").sample(1, -1)


# --- 2. corrupt weights behind an intact header ---------------------------------------------------------------------


def _header_end(path: Path) -> int:
    return 8 + int.from_bytes(path.read_bytes()[:8], "little")


def _smash(src: Path, dst: Path, offset: int, n: int = 100_000, value: int = 0xFF) -> Path:
    data = bytearray(src.read_bytes())
    data[offset : offset + n] = bytes([value]) * n
    dst.write_bytes(bytes(data))
    return dst


def test_nan_weights_are_a_checkpoint_error_naming_the_file(tmp_path, capsys):
    from sdvae_addon import runtime
    from sdvae_addon.model import checkpoint

    bad = _smash(DEFAULT, tmp_path / "that.safetensors", _header_end(DEFAULT) + 2_000_000)
    with pytest.raises(CheckpointError, match=r"that\.safetensors.*(NaN|infinite)"):
        checkpoint.load(bad)
    with pytest.raises(CheckpointError, match=r"that\.safetensors.*(NaN|infinite)"):
        runtime.read_info(bad)  # what Blender and the runtime read first
    rc, _, err = cli(capsys, "generate", "--run", bad, "--seed", "0", "--out", tmp_path / "m.exr")
    last = refused(rc, err, "that.safetensors")
    assert "nan_to_num" not in last and not (tmp_path / "m.exr").exists()
    np.random.seed(0)
    from sdvae_addon.detail.mapio import write_exr

    write_exr(tmp_path / "in.exr", np.zeros((256, 256), np.float32))
    rc, _, err = cli(capsys, "encode", tmp_path / "in.exr", "--run", bad, "--out", tmp_path / "codes.json")
    refused(rc, err, "that.safetensors")
    assert not (tmp_path / "codes.json").exists()


def test_content_hash_catches_finite_corruption_and_old_files_still_load(tmp_path):
    import torch

    from sdvae_addon.model import checkpoint
    from sdvae_addon.model.net import SDVAE, ModelConfig

    torch.manual_seed(0)
    net = SDVAE(ModelConfig(size=32, latent=8))
    good = checkpoint.save(tmp_path / "good.safetensors", net)
    start = _header_end(good)
    # 0x3C00 is 1.0 in float16 and a small finite float32 pattern: finite, so only the hash can tell.
    bad = _smash(good, tmp_path / "flipped.safetensors", start + 4096, n=64, value=0x3C)
    with pytest.raises(CheckpointError, match=r"flipped\.safetensors.*content hash"):
        checkpoint.load(bad)
    checkpoint.load(good)  # intact: loads
    # The shipped checkpoint predates the hash: it loads unchanged (its bytes are not rewritten).
    before = DEFAULT.read_bytes()
    checkpoint.load(DEFAULT)
    assert DEFAULT.read_bytes() == before


# --- 4. export never silently replaces a checkpoint ------------------------------------------------------------------


def test_export_refuses_to_replace_without_force(tmp_path, capsys):
    import torch

    from sdvae_addon.model import checkpoint
    from sdvae_addon.model.net import SDVAE, ModelConfig

    torch.manual_seed(0)
    run = checkpoint.save(tmp_path / "run.safetensors", SDVAE(ModelConfig(size=32, latent=8)))
    out = tmp_path / "ckpts"
    out.mkdir()
    existing = out / "default.safetensors"
    shutil.copy(DEFAULT, existing)
    rc, _, err = cli(capsys, "export", "--run", run, "--name", "default", "--out", out)
    refused(rc, err, str(existing), "--force")
    assert existing.read_bytes() == DEFAULT.read_bytes() and sorted(p.name for p in out.iterdir()) == [existing.name]
    rc, stdout, err = cli(capsys, "export", "--run", run, "--name", "default", "--out", out, "--force")
    assert rc == 0, err
    assert str(existing) in stdout and existing.read_bytes() != DEFAULT.read_bytes()
    assert checkpoint.load(existing).config.size == 32


def test_export_default_target_is_the_tracked_checkpoint():
    args = build_parser().parse_args(["export", "--run", "r", "--name", "default"])
    assert args.out is None and args.force is False  # so the README's command is refused, not an overwrite


# --- 5. one age rule ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("age", ["-20", "1000", "nan", "inf"])
def test_generate_and_synth_map_refuse_the_same_ages_with_the_same_message(tmp_path, capsys, age):
    from sdvae_addon.model import check_age

    msgs = []
    for argv in (
        ["generate", "--seed", "0", "--age", age, "--out", tmp_path / "a.exr"],
        ["synth-map", "--age", age, "--out", tmp_path / "b.exr"],
    ):
        rc, _, err = cli(capsys, *argv)
        msgs.append(refused(rc, err, "--age").split("--age: ", 1)[1])
    assert msgs[0] == msgs[1]
    with pytest.raises(ShapeError) as e:
        check_age(float(age))
    assert str(e.value) == msgs[0]
    assert list(tmp_path.iterdir()) == []


def test_api_decode_refuses_ages_outside_the_rule():
    from sdvae_addon.api import DetailModel

    m = DetailModel.load("default")
    with pytest.raises(ShapeError, match="outside 0-120"):
        m.decode(m.sample(1, 0)[0], None, 1000.0)
    assert m.decode(m.sample(1, 0)[0], None, 120.0).shape == (256, 256)  # the limits themselves are fine


# --- paper cuts: output formats, map sizes, train, prior ------------------------------------------------------------


@pytest.mark.parametrize("cmd", [["generate", "--seed", "0"], ["synth-map"]])
@pytest.mark.parametrize("out", ["x.jpg", "DIR"])
def test_out_names_the_argument_and_the_accepted_formats(tmp_path, capsys, cmd, out):
    (tmp_path / "DIR").mkdir()
    rc, _, err = cli(capsys, *cmd, "--out", tmp_path / out)
    refused(rc, err, "--out", ".exr", ".png")
    assert "write_exr" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["DIR"] and not any((tmp_path / "DIR").iterdir())


def test_encode_box_filters_a_larger_map_as_blender_does(tmp_path, capsys):
    import json

    from sdvae_addon.detail.mapio import write_exr

    rng = np.random.default_rng(0)
    m = (rng.standard_normal((256, 256)) * 0.05).astype(np.float32)
    write_exr(tmp_path / "m256.exr", m)
    write_exr(tmp_path / "m512.exr", np.kron(m, np.ones((2, 2), np.float32)))  # box-filters back to m exactly
    codes = []
    for name in ("m256", "m512"):
        rc, _, err = cli(capsys, "encode", tmp_path / f"{name}.exr", "--out", tmp_path / f"{name}.json")
        assert rc == 0, err
        codes.append(np.array(json.loads((tmp_path / f"{name}.json").read_text())["identity"]))
    np.testing.assert_allclose(codes[1], codes[0], atol=1e-6)
    write_exr(tmp_path / "m300.exr", np.zeros((300, 300), np.float32))
    rc, _, err = cli(capsys, "encode", tmp_path / "m300.exr", "--out", tmp_path / "m300.json")
    refused(rc, err, "300x300", "256")


def test_train_checks_the_data_first_and_advises_in_user_terms(tmp_path, capsys, monkeypatch):
    import tqdm

    bars = []
    monkeypatch.setattr(tqdm, "tqdm", lambda *a, **k: bars.append(1) or pytest.fail("progress bar drawn first"))
    rc, _, err = cli(capsys, "train", "--data", tmp_path / "nothing", "--out", tmp_path / "run")
    last = refused(rc, err, "synth --out")
    assert "CorpusWriter" not in last and not bars and not (tmp_path / "run").exists()


def test_prior_offers_the_covariance_its_warning_suggests(caplog):
    from sdvae_addon.model.prior import fit_gmm

    args = build_parser().parse_args(["prior", "--run", "r", "--data", "d", "--covariance", "diag"])
    assert args.covariance == "diag"
    with caplog.at_level(logging.WARNING, logger="sdvae_addon.model.prior"):
        fit_gmm(np.random.default_rng(0).standard_normal((40, 8)), components=8, max_iter=5)
    assert "--covariance diag" in caplog.text


def test_bench_synth_help_states_what_it_runs():
    from sdvae_addon.bench import synth

    n = inspect.signature(synth.run).parameters["identities"].default
    text = build_parser()._subparsers._group_actions[0].choices["bench"].format_help()
    assert f"({n} identities" in " ".join(text.split())


def test_labels_agree_between_readme_panel_and_operators():
    readme = (ROOT / "README.md").read_text()
    generate = (ROOT / "operators" / "generate.py").read_text()
    panel = (ROOT / "panels" / "sidebar.py").read_text()
    prefs = (ROOT / "bridge" / "properties.py").read_text()
    assert 'bl_label = "Import Performance"' in generate
    assert 'text="Import Performance..."' in panel and "**Import Performance**" in readme
    assert "Import Expression Animation" not in generate + panel + readme
    assert 'text="Install from Archive..."' in panel and 'text="Install from Archive..."' in prefs
    assert '"From Archive..."' not in panel and "**Install from Archive…**" in readme


# --- 6. temporary folders are removed, also on failure ---------------------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [
        ["scripts/demo.py", "--zip", "/nonexistent/sdvae.zip", "--out", "{d}/out"],
        ["scripts/bench_frame.py", "--zip", "/nonexistent/sdvae.zip"],
        ["-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_core_imports.py"],
    ],
    ids=["demo", "bench-frame", "pytest-conftest"],
)
def test_scripts_remove_their_temporary_folders(tmp_path, argv):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "BLENDER_USER_RESOURCES"}
    env["TMPDIR"] = str(tmp)
    subprocess.run(
        [sys.executable, *(a.format(d=tmp_path) for a in argv)], cwd=ROOT, env=env, capture_output=True, timeout=300
    )
    left = [p.name for p in tmp.iterdir() if p.name.startswith("sdvae-")]
    assert left == [], left
