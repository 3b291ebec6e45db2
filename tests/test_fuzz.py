"""A seeded, bounded fuzz harness over the files users feed in: EXR and 16-bit PNG maps (through the CLI's `encode`),
checkpoints (header and tensor bytes), Live Link CSV / plain CSV / JSON performances, and the ICT-FaceKit archive.

Each case corrupts a valid file (a truncation, bit flips, a random overwrite, or a value of the wrong type) and runs
the reader. The contract, asserted for every case:
- no traceback: the reader either returns or raises one of the project's `SdvaeError` subclasses (the CLI: exit 2
  with one `error:` line);
- no silent success: a success is accepted only if it is *identical* to the uncorrupted file's result (the bytes
  hit carry no content), or the format holds the hit bytes as raw values with no integrity check and the result
  keeps the reader's contract and changes only what the hit bytes encode (texels of an uncompressed EXR, numbers of
  a text file, the scale of a PNG's JSON sidecar, legacy checkpoints without a content hash: see each family);
- after a failure the output folder is exactly as before (names and bytes).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from sdvae_addon.errors import SdvaeError

SEED = 21
CASES: dict[str, int] = {}  # family -> cases run (printed at the end)


# --- mutations ---------------------------------------------------------------------------------------------------


def mutate(data: bytes, rng: np.random.Generator, lo: int = 0, hi: int | None = None) -> tuple[str, bytes, set[int]]:
    """(kind, corrupted bytes, positions of the original bytes hit) for one random corruption within [lo, hi)."""
    hi = len(data) if hi is None else min(hi, len(data))
    kind = ("truncate", "flip", "overwrite")[int(rng.integers(3))]
    if kind == "truncate":
        k = int(rng.integers(lo, hi))
        return kind, data[:k], set(range(k, len(data)))
    out = bytearray(data)
    if kind == "flip":
        hit = {int(p) for p in rng.integers(lo, hi, size=int(rng.integers(1, 9)))}
        for p in hit:
            out[p] ^= 1 << int(rng.integers(8))
    else:
        start = int(rng.integers(lo, hi))
        n = min(int(rng.integers(1, 65)), len(data) - start)
        out[start : start + n] = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        hit = set(range(start, start + n))
    hit = {p for p in hit if out[p] != data[p]}
    return kind, bytes(out), hit


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


class Ledger:
    """Collects contract violations with enough context to reproduce them."""

    def __init__(self, family: str):
        self.family, self.problems, self.n = family, [], 0
        self.outcomes = {"typed error": 0, "identical": 0, "changed, allowed": 0}

    def saw(self, outcome: str):
        self.outcomes[outcome] += 1

    def case(self):
        self.n += 1

    def bad(self, what: str):
        self.problems.append(f"{self.family} case {self.n}: {what}")

    def check(self):
        CASES[self.family] = self.n
        print(f"{self.family}: {self.n} cases, {self.outcomes}")
        assert not self.problems, "\n".join(self.problems[:20])


# --- maps through the CLI (`encode`: read, box-filter, encode, write CODES.json) ----------------------------------


class _Encoder:
    """Stands in for the loaded model in `encode` (the readers and the CLI are under test, not the network): the
    code is a few statistics of the map it is given, so a changed map gives changed codes."""

    size, latent, source = 256, 4, "stub"

    def encode(self, map_mm):
        if map_mm.shape != (self.size, self.size):
            raise AssertionError(f"encode got {map_mm.shape}")
        m = map_mm.astype(np.float64)
        return np.array([m.mean(), m.std(), m.min(), m.max()], np.float32)


@pytest.fixture(scope="module")
def cached_model():
    return _Encoder()


def _encode(capsys, monkeypatch, model, path: Path, out: Path) -> tuple[int, str]:
    from sdvae_addon.api import DetailModel
    from sdvae_addon.cli import main

    monkeypatch.setattr(DetailModel, "load", classmethod(lambda cls, *a, **k: model))
    try:
        rc = main(["encode", str(path), "--out", str(out / "codes.json")])
    except SystemExit as e:
        rc = e.code
    return rc, capsys.readouterr().err


def _texel_bytes(data: bytes, m: np.ndarray) -> np.ndarray | None:
    """(H, W) file offset of each texel's float32 bytes in an uncompressed file (rows are found by their bytes;
    files store the top row first), or None when the rows are not stored raw."""
    starts = []
    for k in range(m.shape[0]):
        p = data.find(np.ascontiguousarray(m[m.shape[0] - 1 - k]).tobytes())
        if p < 0:
            return None
        starts.append(p)
    rows = np.array(starts)[::-1]  # memory row r is file row H - 1 - r
    return rows[:, None] + 4 * np.arange(m.shape[1])[None, :]


def _map_family(tmp_path, capsys, monkeypatch, model, family, write, n_cases, raw: bool):
    """`raw`: the pixels are stored as raw float32 (a hit texel may change, and only it); else any change fails."""
    from sdvae_addon.detail import mapio

    rng = np.random.default_rng([SEED, len(family)])
    # A smooth map, as decoded maps are: compressible, so ZIP really compresses it (OpenEXR stores incompressible
    # chunks raw, and then a flipped bit is a changed texel, as in the uncompressed family).
    v, u = np.mgrid[0:256, 0:256] / 256.0
    m = (0.1 * np.sin(12 * u) * np.cos(9 * v) + 0.02 * u).astype(np.float16).astype(np.float32)
    src = tmp_path / family / f"map{write.suffix}"
    src.parent.mkdir()
    write.fn(src, m)
    original = mapio.read_map(src)
    data = src.read_bytes()
    where = _texel_bytes(data, original) if raw else None
    assert (where is not None) == raw
    out = tmp_path / family / "out"
    out.mkdir()
    ledger = Ledger(family)
    for _ in range(n_cases):
        ledger.case()
        kind, bad, hit = mutate(data, rng)
        src.write_bytes(bad)
        before = snapshot(out)
        rc, err = _encode(capsys, monkeypatch, model, src, out)
        if rc == 2:
            ledger.saw("typed error")
            if snapshot(out) != before:
                ledger.bad(f"{kind}: failed but changed the output folder")
            if not err.startswith("error: ") or len(err.strip().splitlines()) != 1:
                ledger.bad(f"{kind}: not one error line: {err!r}")
            continue
        if rc != 0:
            ledger.bad(f"{kind}: exit {rc}: {err[-300:]!r}")
            continue
        got = mapio.read_map(src)
        codes = np.array(json.loads((out / "codes.json").read_text())["identity"])
        (out / "codes.json").unlink()
        same = got.shape == original.shape and np.array_equal(got, original)
        if not np.isfinite(codes).all():
            ledger.bad(f"{kind}: exit 0 with non-finite codes")
        if same:
            ledger.saw("identical")
            continue
        ledger.saw("changed, allowed")  # unless flagged below
        # Not identical: allowed only for the texels whose own raw bytes were hit (a flipped bit in a float pixel).
        if where is None or kind == "truncate" or got.shape != original.shape:
            ledger.bad(f"{kind} at {sorted(hit)[:4]}: exit 0 with a different map (silent success)")
            continue
        hit_arr = np.array(sorted(hit))
        for r, c in zip(*np.nonzero(got != original), strict=True):
            if not ((hit_arr >= where[r, c]) & (hit_arr < where[r, c] + 4)).any():
                ledger.bad(f"{kind} at {sorted(hit)[:4]}: texel ({r}, {c}) changed though its bytes were not hit")
                break
    src.write_bytes(data)
    ledger.check()


class _Writer:
    def __init__(self, suffix, fn):
        self.suffix, self.fn = suffix, fn


def _write_raw_exr(path, m):
    import OpenEXR

    header = {"compression": OpenEXR.NO_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"Y": np.ascontiguousarray(m[::-1])}).write(str(path))


def test_fuzz_maps(tmp_path, capsys, monkeypatch, cached_model):
    from sdvae_addon.detail import mapio

    t = time.perf_counter()
    _map_family(tmp_path, capsys, monkeypatch, cached_model, "exr-zip", _Writer(".exr", mapio.write_exr), 60, False)
    _map_family(tmp_path, capsys, monkeypatch, cached_model, "exr-raw", _Writer(".exr", _write_raw_exr), 60, True)
    _map_family(tmp_path, capsys, monkeypatch, cached_model, "png16", _Writer(".png", mapio.write_png16), 60, False)
    print(f"maps: {sum(CASES[k] for k in ('exr-zip', 'exr-raw', 'png16'))} cases in {time.perf_counter() - t:.1f} s")


def test_fuzz_png_sidecar_and_wrong_types(tmp_path, capsys, monkeypatch, cached_model):
    """The sidecar's scale is a raw number: a changed scale is allowed iff the map is the original times the
    ratio of the scales it now says; anything else fails. Files of the wrong type fail."""
    from sdvae_addon.detail import mapio

    rng = np.random.default_rng([SEED, 2])
    m = (np.random.default_rng(1).standard_normal((256, 256)) * 0.1).astype(np.float32)
    folder = tmp_path / "in"
    folder.mkdir()
    png = folder / "map.png"
    mapio.write_png16(png, m)
    side = mapio.sidecar_path(png)
    original, text = mapio.read_map(png), side.read_bytes()
    out = tmp_path / "out"
    out.mkdir()
    ledger = Ledger("png16-sidecar")
    for _ in range(40):
        ledger.case()
        kind, bad, _ = mutate(text, rng)
        side.write_bytes(bad)
        rc, err = _encode(capsys, monkeypatch, cached_model, png, out)
        if rc == 2:
            if any(out.iterdir()):
                ledger.bad(f"{kind}: failed but wrote into the output folder")
            continue
        if rc != 0:
            ledger.bad(f"{kind}: exit {rc}: {err[-300:]!r}")
            continue
        (out / "codes.json").unlink()
        scale = json.loads(bad)["scale_mm"]
        got = mapio.read_map(png)
        if not np.allclose(got, original * (scale / mapio.FACESCAPE_SCALE_MM), rtol=1e-5, atol=1e-7):
            ledger.bad(f"{kind}: exit 0, the map does not follow the sidecar's scale {scale!r}")
    side.write_bytes(text)
    exr = folder / "x.exr"
    mapio.write_exr(exr, m)
    wrong = {
        "png-named-exr.exr": png.read_bytes(),
        "exr-named-png.png": exr.read_bytes(),
        "empty.exr": b"",
        "empty.png": b"",
        "text.exr": b"hello, not an image\n",
        "json.png": b'{"scale_mm": 0.914}',
    }
    for name, data in wrong.items():
        ledger.case()
        (folder / name).write_bytes(data)
        rc, err = _encode(capsys, monkeypatch, cached_model, folder / name, out)
        if rc != 2 or any(out.iterdir()):
            ledger.bad(f"{name}: exit {rc}, expected 2 and nothing written ({err[-200:]!r})")
    ledger.case()
    (folder / "adir.exr").mkdir()
    rc, err = _encode(capsys, monkeypatch, cached_model, folder / "adir.exr", out)
    if rc != 2 or "is a folder" not in err:
        ledger.bad(f"a folder: exit {rc} ({err!r})")
    ledger.check()


# --- checkpoints ------------------------------------------------------------------------------------------------


def test_fuzz_checkpoints(tmp_path):
    """Hashed checkpoints (written by this version): any corruption fails or changes nothing. Legacy ones (the
    shipped default, no hash): NaN/inf bytes in the tensors fail."""
    import torch

    from sdvae_addon import runtime
    from sdvae_addon.errors import CheckpointError
    from sdvae_addon.model import checkpoint
    from sdvae_addon.model.net import SDVAE, ModelConfig

    t = time.perf_counter()
    rng = np.random.default_rng([SEED, 3])
    torch.manual_seed(0)
    folder = tmp_path / "ckpt"
    folder.mkdir()
    good = checkpoint.save(folder / "c.safetensors", SDVAE(ModelConfig(size=32, latent=8)), meta={"note": "x"})
    data = good.read_bytes()
    ref = checkpoint.load(good)
    header_end = 8 + int.from_bytes(data[:8], "little")
    ledger = Ledger("checkpoint")
    for i in range(80):
        ledger.case()
        # half the cases in the header (JSON: names, dtypes, shapes, offsets, metadata), half in the tensors
        lo, hi = (0, header_end) if i % 2 == 0 else (header_end, len(data))
        kind, bad, hit = mutate(data, rng, lo, hi)
        good.write_bytes(bad)
        for reader in (runtime.read_info, checkpoint.load):
            try:
                got = reader(good)
            except CheckpointError as e:
                ledger.saw("typed error")
                if "c.safetensors" not in str(e):
                    ledger.bad(f"{kind}: the error does not name the file: {e}")
                continue
            except SdvaeError as e:
                ledger.bad(f"{kind}: {type(e).__name__} instead of CheckpointError: {e}")
                continue
            except Exception as e:  # noqa: BLE001 - the harness reports every escape
                ledger.bad(f"{kind} at {sorted(hit)[:3]}: {reader.__name__} raised {type(e).__name__}: {e}")
                continue
            if reader is checkpoint.load:
                same = got.config == ref.config and got.meta == ref.meta
                sd, rd = got.model.state_dict(), ref.model.state_dict()
                same = same and all(torch.equal(sd[k], rd[k]) for k in rd)
            else:
                same = got.config == ref.config.to_dict() and got.meta == ref.meta
            ledger.saw("identical")
            if not same:
                ledger.bad(f"{kind} at {sorted(hit)[:3]}: {reader.__name__} loaded a changed checkpoint")
        if sorted(p.name for p in folder.iterdir()) != ["c.safetensors"]:
            ledger.bad(f"{kind}: the folder changed")
    good.write_bytes(data)
    # Legacy: the shipped default (no content hash). NaN/inf (0xFF bytes) anywhere in its tensors must fail.
    default = runtime.read_info("default").path
    legacy = default.read_bytes()
    start = 8 + int.from_bytes(legacy[:8], "little")
    for _ in range(8):
        ledger.case()
        p = int(rng.integers(start, len(legacy) - 64)) & ~3  # whole float32/float16 elements
        bad = bytearray(legacy)
        bad[p : p + 8] = b"\xff" * 8
        (folder / "legacy.safetensors").write_bytes(bytes(bad))
        try:
            runtime.read_info(folder / "legacy.safetensors")
            ledger.bad(f"legacy NaN bytes at {p}: read without an error")
        except CheckpointError:
            pass
    (folder / "legacy.safetensors").unlink()
    for name, payload in {"empty": b"", "text": b"not a checkpoint", "exr": b"v/1\x01" + bytes(100)}.items():
        ledger.case()
        (folder / f"{name}.safetensors").write_bytes(payload)
        for reader in (runtime.read_info, checkpoint.load):
            try:
                reader(folder / f"{name}.safetensors")
                ledger.bad(f"{name}: loaded")
            except CheckpointError:
                pass
            except Exception as e:  # noqa: BLE001
                ledger.bad(f"{name}: {type(e).__name__}: {e}")
    ledger.check()
    print(f"checkpoints: {CASES['checkpoint']} cases in {time.perf_counter() - t:.1f} s")


# --- performances -------------------------------------------------------------------------------------------------


def _performance_files(folder: Path, names) -> dict[str, bytes]:
    from sdvae_addon.animation.performance import LIVE_LINK_HEADER

    rng = np.random.default_rng(5)
    cols = LIVE_LINK_HEADER.split(",")
    lines = [LIVE_LINK_HEADER]
    for i in range(30):
        vals = [f"{v:.4f}" for v in rng.uniform(0, 1, len(cols) - 2)]
        lines.append(",".join([f"10:00:{i // 30:02d}:{i % 30:02d}.{i % 7:03d}", "61", *vals]))
    plain = ["frame,jawOpen,EyeBlinkLeft,mouthSmile_L"] + [
        f"{f},{0.1 * (f % 9):.2f},0.5,{0.05 * f:.2f}" for f in range(1, 21)
    ]
    table = {
        "fps": 24,
        "names": ["jawOpen", "eyeBlink_L"],
        "frames": [1, 2, 3],
        "values": [[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]],
    }
    records = {"fps": 30, "frames": [{"frame": f, "jawOpen": 0.1 * f, "BrowInnerUp": 0.2} for f in range(1, 6)]}
    return {
        "live.csv": ("\n".join(lines) + "\n").encode(),
        "plain.csv": ("\n".join(plain) + "\n").encode(),
        "table.json": json.dumps(table).encode(),
        "records.json": json.dumps(records).encode(),
    }


def _valid_performance(perf, names) -> str:
    """'' when `perf` keeps the Performance contract, else what it breaks."""
    v, t = perf.values, perf.times_s
    if v.shape != (len(t), len(perf.names)) or not set(perf.names) <= set(names):
        return f"shapes {v.shape} / {t.shape} / names {perf.names[:3]}"
    if not (np.isfinite(v).all() and np.isfinite(t).all() and len(t) and t[0] == 0 and (np.diff(t) >= 0).all()):
        return "non-finite values or unordered times"
    if not (np.isfinite(perf.fps) and perf.fps > 0):
        return f"fps {perf.fps}"
    return ""


def _json_wrong_types(obj, rng):
    """Replace one random value in a JSON document by a value of another type."""
    wrong = [None, "x", True, [], {}, -1, 0, 1e308, "NaN", [None], {"frame": "1"}]
    doc = json.loads(json.dumps(obj))
    paths = []

    def walk(node, path):
        paths.append(path)
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        for k, child in items:
            walk(child, (*path, k))

    walk(doc, ())
    path = paths[1 + int(rng.integers(len(paths) - 1))]
    node = doc
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = wrong[int(rng.integers(len(wrong)))]
    return json.dumps(doc, allow_nan=True).encode()


def test_fuzz_performances(tmp_path, ict_model):
    """A success keeps the Performance contract and never drops a column silently: a column the corruption made
    unrecognisable is listed in `ignored` (the operator reports it). Changed numbers are raw text values."""
    from sdvae_addon.animation.performance import read_performance

    t = time.perf_counter()
    names = ict_model.expression_names
    rng = np.random.default_rng([SEED, 4])
    folder = tmp_path / "perf"
    folder.mkdir()
    files = _performance_files(folder, names)
    ledger = Ledger("performance")
    for fname, data in files.items():
        path = folder / fname
        path.write_bytes(data)
        ref = read_performance(path, names)
        for i in range(45):
            ledger.case()
            if fname.endswith(".json") and i % 3 == 0:
                kind, bad = "wrong type", _json_wrong_types(json.loads(data), rng)
            else:
                kind, bad, _ = mutate(data, rng)
            path.write_bytes(bad)
            before = snapshot(folder)
            try:
                perf = read_performance(path, names)
            except SdvaeError:
                ledger.saw("typed error")
                if snapshot(folder) != before:
                    ledger.bad(f"{fname} {kind}: failed but changed the folder")
                continue
            except Exception as e:  # noqa: BLE001
                ledger.bad(f"{fname} {kind}: {type(e).__name__}: {e} for {bad[:120]!r}")
                continue
            same = perf.names == ref.names and np.array_equal(perf.values, ref.values)
            ledger.saw("identical" if same and np.array_equal(perf.times_s, ref.times_s) else "changed, allowed")
            broken = _valid_performance(perf, names)
            if broken:
                ledger.bad(f"{fname} {kind}: success breaks the contract: {broken}")
            lost = set(ref.names) - set(perf.names)
            if lost and len(perf.ignored) <= len(ref.ignored):
                ledger.bad(f"{fname} {kind}: {sorted(lost)[:3]} dropped without being reported as ignored")
        path.write_bytes(data)
    for name, payload in {
        "empty.csv": b"",
        "bin.csv": bytes(range(256)),
        "list.json": b"[1, 2]",
        "x.json": b"{",
    }.items():
        ledger.case()
        (folder / name).write_bytes(payload)
        try:
            read_performance(folder / name, names)
            ledger.bad(f"{name}: read without an error")
        except SdvaeError:
            pass
        except Exception as e:  # noqa: BLE001
            ledger.bad(f"{name}: {type(e).__name__}: {e}")
    ledger.check()
    print(f"performances: {CASES['performance']} cases in {time.perf_counter() - t:.1f} s")


# --- the ICT-FaceKit archive ------------------------------------------------------------------------------------


def test_fuzz_ict_archive(tmp_path, monkeypatch):
    """Every corrupted archive fails (every file is checked against pinned SHA-256 sums) and leaves the cache as it
    was. Corruptions stay in the first 512 kB so that each case decompresses little (the harness stays fast)."""
    from sdvae_addon.facemodel.fetch import fetch_ict_facekit

    archive = Path(os.environ.get("SDVAE_ICT_FACEKIT", ""))
    if not archive.name.endswith(".tar.xz") or not archive.is_file():
        pytest.skip("ICT-FaceKit archive not available (SDVAE_ICT_FACEKIT)")
    t = time.perf_counter()
    cache = tmp_path / "cache"
    cache.mkdir()
    monkeypatch.setenv("SDVAE_CACHE_DIR", str(cache))
    rng = np.random.default_rng([SEED, 5])
    with open(archive, "rb") as f:
        head = f.read(512 * 1024)
    ledger = Ledger("ict-archive")
    folder = tmp_path / "in"
    folder.mkdir()
    cases = []
    for _ in range(8):  # a damaged head (so also truncated): read to the first error
        kind, bad, _ = mutate(head, rng)
        cases.append((f"{kind} + truncate", "FaceXModel.tar.xz", bad))
    whole = archive.read_bytes()
    for _ in range(2):  # whole archives with a few bits flipped early on
        bad = bytearray(whole)
        for p in rng.integers(4096, len(head), size=3):
            bad[int(p)] ^= 1 << int(rng.integers(8))
        cases.append(("flip", "FaceXModel.tar.xz", bytes(bad)))
    import io
    import tarfile
    import zipfile

    fake = io.BytesIO()
    with tarfile.open(fileobj=fake, mode="w:gz") as tf:
        info = tarfile.TarInfo("FaceXModel/generic_neutral_mesh.obj")
        body = b"v 0 0 0\n"
        info.size = len(body)
        tf.addfile(info, io.BytesIO(body))
    z = io.BytesIO()
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr("../evil.txt", "x")
    cases += [
        ("wrong type", "empty.tar.xz", b""),
        ("wrong type", "png.tar.xz", b"\x89PNG\r\n\x1a\n" + bytes(64)),
        ("wrong type", "fake.tar.gz", fake.getvalue()),
        ("wrong type", "evil.zip", z.getvalue()),
        ("wrong type", "gz-head.tar.gz", fake.getvalue()[:40]),
    ]
    for kind, name, payload in cases:
        ledger.case()
        path = folder / name
        path.write_bytes(payload)
        before = snapshot(cache)
        try:
            fetch_ict_facekit(from_file=path)
            ledger.bad(f"{kind} {name}: installed without an error")
        except SdvaeError:
            pass
        except Exception as e:  # noqa: BLE001
            ledger.bad(f"{kind} {name}: {type(e).__name__}: {e}")
        if snapshot(cache) != before or any(p.name != "ict-facekit" for p in cache.iterdir()):
            ledger.bad(f"{kind} {name}: the cache changed: {os.listdir(cache)}")
        path.unlink()
    shutil.rmtree(folder)
    ledger.check()
    print(f"ict archive: {CASES['ict-archive']} cases in {time.perf_counter() - t:.1f} s")
