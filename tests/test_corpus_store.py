"""Corpus storage: round trip, split, resume after an interruption, the torch Dataset, and the errors."""

from __future__ import annotations

import json
import pickle
import time

import numpy as np
import pytest

from sdvae_addon.corpus.store import Corpus, CorpusWriter, split_identities
from sdvae_addon.errors import InputFileError, ShapeError

SIZE, N_IDS, N_EXPR, E = 16, 7, 4, 5
EXPR_NAMES = ("neutral", "smile", "frown", "squint")
CODE_NAMES = tuple(f"bs{i}" for i in range(E))
META = {"seed": 42, "generator": "test", "size": SIZE}
AGES = (16.0, 68.0, 42.0, 80.0, 30.0, 55.0, 20.5)


def identity_data(i: int) -> dict:
    rng = np.random.default_rng(100 + i)
    return {
        "maps": (rng.normal(0, 0.2, (N_EXPR, SIZE, SIZE)) + 0.05 * i).astype(np.float32),
        "ages": np.full(N_EXPR, AGES[i], np.float32),
        "expressions": np.arange(N_EXPR),
        "codes": rng.uniform(0, 1, (N_EXPR, E)).astype(np.float32),
        "seeds": 1000 + 10 * i + np.arange(N_EXPR),
    }


def writer_args(**kw) -> dict:
    return {
        "size": SIZE,
        "expression_names": EXPR_NAMES,
        "code_names": CODE_NAMES,
        "meta": META,
        "maps_per_shard": 12,
        "test_fraction": 0.3,
        "split_seed": 3,
    } | kw


def write_corpus(path, ids=range(N_IDS), close=True, **kw):
    w = CorpusWriter(path, **writer_args(**kw))
    for i in ids:
        w.write_identity(i, **identity_data(i))
    if close:
        w.close()
    return w


@pytest.fixture
def corpus_dir(tmp_path):
    write_corpus(tmp_path / "c", maps_per_shard=8)  # 2 identities (8 maps) a shard: 8, 8, 8, 4
    return tmp_path / "c"


def test_round_trip_maps_and_index(corpus_dir, monkeypatch):
    loads = []
    real_load = np.load
    monkeypatch.setattr(np, "load", lambda *a, **k: loads.append((str(a[0]), k)) or real_load(*a, **k))
    c = Corpus(corpus_dir)
    assert len(c) == N_IDS * N_EXPR and c.size == SIZE
    assert c.expression_names == EXPR_NAMES and c.code_names == CODE_NAMES and c.meta == META
    assert sorted(p.name for p in (corpus_dir / "shards").iterdir()) == [
        f"shard-{k:05d}.{ext}" for k in range(4) for ext in ("npy", "npz")
    ]
    assert [s["count"] for s in json.loads((corpus_dir / "manifest.json").read_text())["shards"]] == [8, 8, 8, 4]
    originals = np.concatenate([identity_data(i)["maps"] for i in range(N_IDS)])
    for i in range(len(c)):
        m = c.map(i)
        assert m.dtype == np.float32 and m.shape == (SIZE, SIZE)
        np.testing.assert_allclose(m, originals[i], rtol=1e-3, atol=1e-7)
        np.testing.assert_array_equal(m, originals[i].astype(np.float16).astype(np.float32))
    order = np.random.default_rng(0).permutation(len(c))[:11]
    np.testing.assert_array_equal(c.maps(order), np.stack([c.map(int(i)) for i in order]))
    np.testing.assert_array_equal(c.identity, np.repeat(np.arange(N_IDS), N_EXPR))
    np.testing.assert_array_equal(c.expression, np.tile(np.arange(N_EXPR), N_IDS))
    np.testing.assert_array_equal(c.age, np.repeat(np.float32(AGES), N_EXPR))
    np.testing.assert_array_equal(c.code, np.concatenate([identity_data(i)["codes"] for i in range(N_IDS)]))
    np.testing.assert_array_equal(c.seed, np.concatenate([identity_data(i)["seeds"] for i in range(N_IDS)]))
    assert c.code.dtype == np.float32 and c.identity.dtype == np.int64
    shard_loads = [k for p, k in loads if p.endswith(".npy")]
    assert len(shard_loads) == 4 and all(k == {"mmap_mode": "r", "allow_pickle": False} for k in shard_loads)


def test_indices_filters(corpus_dir):
    c = Corpus(corpus_dir)
    np.testing.assert_array_equal(c.indices(identity=3), [12, 13, 14, 15])
    np.testing.assert_array_equal(c.indices(identity=[1, 5], expression=2), [6, 22])
    test_ids = set(c.identity[c.indices(split="test")].tolist())
    assert test_ids == set(c.test_identities.tolist()) and len(test_ids) == 2  # floor(0.3 * 7)
    assert len(c.indices(split="train")) + len(c.indices(split="test")) == len(c)
    assert set(c.split[c.indices(identity=int(c.test_identities[0]))]) == {"test"}
    with pytest.raises(ValueError, match="'val'"):
        c.indices(split="val")


def test_split_identities():
    train, test = split_identities(range(605), 0.1, seed=0)
    assert (len(train), len(test)) == (545, 60)
    assert not set(train) & set(test) and sorted(set(train) | set(test)) == list(range(605))
    again = split_identities(np.arange(604, -1, -1).repeat(3), 0.1, seed=0)  # order and repeats ignored
    np.testing.assert_array_equal(again.test, test)
    assert not np.array_equal(split_identities(range(605), 0.1, seed=1).test, test)
    assert len(split_identities(range(7), 0.1).test) == 1  # at least one test identity
    assert len(split_identities(range(7), 0.0).test) == 0
    with pytest.raises(ValueError, match="test_fraction"):
        split_identities(range(7), 1.0)


def test_manifest_split_matches_function(corpus_dir):
    c = Corpus(corpus_dir)
    expected = split_identities(range(N_IDS), 0.3, seed=3)
    np.testing.assert_array_equal(c.test_identities, expected.test)
    np.testing.assert_array_equal(c.train_identities, expected.train)


def test_dataset_items(corpus_dir):
    torch = pytest.importorskip("torch")
    from sdvae_addon.corpus.dataset import DetailMapDataset

    c = Corpus(corpus_dir)
    ds = DetailMapDataset(corpus_dir, split="train")
    assert len(ds) == len(c.indices(split="train")) == (N_IDS - 2) * N_EXPR
    assert ds.corpus._mmaps == {}  # nothing memory-mapped before the first item
    for i in range(len(ds)):
        item = ds[i]
        j = int(item["index"])
        assert item["map"].shape == (1, SIZE, SIZE) and item["map"].dtype == torch.float32
        np.testing.assert_array_equal(item["map"][0].numpy(), c.map(j))
        assert item["code"].shape == (E,) and item["code"].dtype == torch.float32
        np.testing.assert_array_equal(item["code"].numpy(), c.code[j])
        age = float(c.age[j])
        assert item["age"].dtype == torch.float32 and float(item["age"]) == age
        assert float(item["age_norm"]) == pytest.approx((age - 16) / 52 * 2 - 1, abs=1e-6)
        assert item["identity"].dtype == torch.int64 and int(item["identity"]) == c.identity[j]
        assert int(item["expression"]) == c.expression[j]
    full = DetailMapDataset(c, split=None)
    by_age = {float(full[i]["age"]): float(full[i]["age_norm"]) for i in range(len(full))}
    assert by_age[16.0] == pytest.approx(-1) and by_age[68.0] == pytest.approx(1)
    assert by_age[42.0] == pytest.approx(0) and by_age[80.0] == pytest.approx(64 / 26 - 1)  # extrapolated
    restored = pickle.loads(pickle.dumps(ds))  # what a spawned worker receives: no memory maps inside
    assert restored.corpus._mmaps == {}
    np.testing.assert_array_equal(restored[3]["map"].numpy(), ds[3]["map"].numpy())


def test_dataloader_two_workers_yields_each_train_map_once(corpus_dir):
    torch = pytest.importorskip("torch")
    from sdvae_addon.corpus.dataset import DetailMapDataset

    ds = DetailMapDataset(corpus_dir, split="train")
    seen, maps = [], {}
    for batch in torch.utils.data.DataLoader(ds, batch_size=3, num_workers=2, shuffle=True):
        assert batch["map"].shape[1:] == (1, SIZE, SIZE) and batch["code"].shape[1:] == (E,)
        seen += batch["index"].tolist()
        maps.update(zip(batch["index"].tolist(), batch["map"][:, 0].numpy(), strict=True))
    assert sorted(seen) == ds.corpus.indices(split="train").tolist()
    for j, m in maps.items():
        np.testing.assert_array_equal(m, ds.corpus.map(j))


def test_resume_after_interruption_matches_uninterrupted_run(tmp_path, monkeypatch):
    write_corpus(tmp_path / "a")  # 12 maps a shard: identities 0-2, 3-5, 6
    now = time.time()
    monkeypatch.setattr(time, "time", lambda: now + 86400)  # a day later: file times must not reach the bytes
    b = tmp_path / "b"
    write_corpus(b, ids=range(3), close=False)  # interrupted after the first shard
    assert json.loads((b / "manifest.json").read_text())["complete"] is False
    with pytest.raises(InputFileError, match="not complete"):
        Corpus(b)
    (b / "shards" / ".shard-00001.npy.x1y2.npy").write_bytes(b"partial")  # a write cut short
    (b / "shards" / "shard-00001.npy").write_bytes((b / "shards" / "shard-00000.npy").read_bytes())  # no index yet
    w, stored = CorpusWriter.open(b, **writer_args())
    assert stored == {0, 1, 2}
    assert not (b / "shards" / ".shard-00001.npy.x1y2.npy").exists()
    assert not (b / "shards" / "shard-00001.npy").exists()
    for i in range(N_IDS):
        if i not in stored:
            w.write_identity(i, **identity_data(i))
    w.close()
    files = sorted(p.name for p in (tmp_path / "a" / "shards").iterdir())
    assert files == sorted(p.name for p in (b / "shards").iterdir()) and len(files) == 6
    for name in files:
        assert (tmp_path / "a" / "shards" / name).read_bytes() == (b / "shards" / name).read_bytes(), name
    assert (tmp_path / "a" / "manifest.json").read_text() == (b / "manifest.json").read_text()
    # Reopening a finished corpus reports every identity and leaves it as it was.
    w, stored = CorpusWriter.open(b, **writer_args())
    assert stored == set(range(N_IDS))
    w.close()
    assert (tmp_path / "a" / "manifest.json").read_text() == (b / "manifest.json").read_text()
    np.testing.assert_array_equal(Corpus(b).maps(range(N_IDS * N_EXPR)), Corpus(tmp_path / "a").maps(range(28)))


def test_buffered_identities_are_lost_on_interruption(tmp_path):
    write_corpus(tmp_path / "c", ids=range(4), close=False)  # identity 3 buffered, never written
    _, stored = CorpusWriter.open(tmp_path / "c", **writer_args())
    assert stored == {0, 1, 2}


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"size": 32}, r"size 16 != 32"),
        ({"meta": META | {"seed": 7}}, r"meta\['seed'\] 42 != 7"),
        ({"expression_names": EXPR_NAMES[::-1]}, "expression_names"),
        ({"maps_per_shard": 5}, "maps_per_shard"),
    ],
)
def test_resume_with_other_settings_is_refused(tmp_path, change, match):
    write_corpus(tmp_path / "c", ids=range(3), close=False)
    with pytest.raises(InputFileError, match=match) as e:
        CorpusWriter.open(tmp_path / "c", **writer_args(**change))
    assert "new folder" in str(e.value)


def test_new_writer_refuses_existing_corpus(corpus_dir):
    with pytest.raises(InputFileError, match="already holds a corpus.*CorpusWriter.open"):
        CorpusWriter(corpus_dir, **writer_args())


def test_write_errors(tmp_path):
    w = CorpusWriter(tmp_path / "c", **writer_args())
    bad = identity_data(2)
    bad["maps"][1, 3, 4] = np.nan
    with pytest.raises(ShapeError, match="identity 2: maps hold 1 NaN"):
        w.write_identity(2, **bad)
    with pytest.raises(ShapeError, match=r"identity 2: maps have shape \(4, 8, 8\), expected \(K, 16, 16\)"):
        w.write_identity(2, **(identity_data(2) | {"maps": np.zeros((4, 8, 8), np.float32)}))
    with pytest.raises(ShapeError, match="identity 2: .*E = 5"):
        w.write_identity(2, **(identity_data(2) | {"codes": np.zeros((4, 3), np.float32)}))
    with pytest.raises(ShapeError, match="float16"):
        w.write_identity(2, **(identity_data(2) | {"maps": np.full((4, SIZE, SIZE), 1e5, np.float32)}))
    with pytest.raises(ShapeError, match=r"expression indices \[0, 1, 2, 9\]"):
        w.write_identity(2, **(identity_data(2) | {"expressions": [0, 1, 2, 9]}))
    w.write_identity(2, **identity_data(2))
    with pytest.raises(ValueError, match="identity 2 is already"):
        w.write_identity(2, **identity_data(2))


def test_missing_shard_file(corpus_dir):
    (corpus_dir / "shards" / "shard-00001.npy").unlink()
    with pytest.raises(InputFileError, match=r"shard-00001\.npy is missing: regenerate"):
        Corpus(corpus_dir)


def test_truncated_shard(corpus_dir):
    p = corpus_dir / "shards" / "shard-00002.npy"
    p.write_bytes(p.read_bytes()[:-10])
    with pytest.raises(InputFileError, match=r"shard-00002\.npy is truncated"):
        Corpus(corpus_dir)


def test_truncated_index(corpus_dir):
    p = corpus_dir / "shards" / "shard-00000.npz"
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(InputFileError, match=r"shard-00000\.npz cannot be read"):
        Corpus(corpus_dir)


def test_shard_count_differs_from_manifest(corpus_dir):
    m = json.loads((corpus_dir / "manifest.json").read_text())
    m["shards"][1]["count"] = 9
    (corpus_dir / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(InputFileError, match="shard-00001.npy holds 8 maps, the manifest says 9"):
        Corpus(corpus_dir)


def test_corrupt_and_missing_manifest(corpus_dir, tmp_path):
    (corpus_dir / "manifest.json").write_text('{"format": "sdvae-detail-corpus", ')
    with pytest.raises(InputFileError, match="manifest.json is not valid JSON"):
        Corpus(corpus_dir)
    with pytest.raises(InputFileError, match="not valid JSON"):
        CorpusWriter.open(corpus_dir, **writer_args())
    with pytest.raises(InputFileError, match="no corpus manifest at"):
        Corpus(tmp_path / "nowhere")
