"""The edit head (`model/edit_head.py`): closed-form fit, preset weights, files, and its place in residual edits."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from sdvae_addon.errors import CheckpointError
from sdvae_addon.model import edit_head as eh

SIZE = 32
E = 6  # expression code length of the toy problems


def _presets(p: int = 3) -> np.ndarray:
    """(P + 1, E) codes: neutral (zeros) first, then one-hot presets with a second, weaker blendshape."""
    table = np.zeros((p + 1, E), np.float32)
    for k in range(p):
        table[k + 1, k] = 1.0
        table[k + 1, (k + 1) % E] = 0.3
    return table


def _toy_identities(n: int, gains: np.ndarray, seed: int = 0, noise: float = 0.0):
    """(source, targets, age): white texture x; preset p's target = x · (1 + gain_p); the neutral target x. With
    `noise`, the source is a "capture": x plus white noise of that σ (the targets stay clean)."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        x = rng.normal(0, 0.05, (SIZE, SIZE)).astype(np.float32)
        targets = np.stack([x] + [x * (1 + g) for g in gains])
        source = x + rng.normal(0, noise, x.shape).astype(np.float32) if noise else x
        yield source, targets, float(rng.uniform(20, 60))


def test_preset_weights_read_codes_as_presets():
    table = _presets()[1:]
    w = eh.preset_weights(np.stack([table[1], 0.5 * table[2], table[0] + table[2], np.zeros(E)]), table)
    np.testing.assert_allclose(w, [[0, 1, 0], [0, 0, 0.5], [1, 0, 1], [0, 0, 0]], atol=1e-4)
    assert (eh.preset_weights(-table, table) == 0).all()  # never negative


def test_fit_recovers_a_known_local_gain_and_is_zero_at_the_source_state():
    table = _presets()
    yy, xx = np.mgrid[:SIZE, :SIZE] / SIZE
    gains = np.stack([0.8 * xx, 0.5 * yy, np.full((SIZE, SIZE), -0.3)]).astype(np.float32)  # smooth in space
    names, codes = ["n", "a", "b", "c"], tuple("abcdef")
    head = eh.fit_edit_head(_toy_identities(300, gains), table, names, codes)
    assert head.weights.shape == (4, SIZE // eh.BLOCK, SIZE // eh.BLOCK, 20) and head.preset_names == tuple(names)
    source, targets, age = next(_toy_identities(1, gains, seed=99))
    for p in range(3):
        got = head.change(source, table[0], table[p + 1], age)
        want = targets[p + 1] - source
        # measured: 2-5 % of the change's RMS (the gains vary inside a block; bilinear weights between centres)
        assert np.sqrt(((got - want)[2:-2, 2:-2] ** 2).mean()) < 0.1 * np.sqrt((want**2).mean())
    np.testing.assert_array_equal(head.change(source, table[2], table[2], age), 0.0)
    # a half-strength expression, and a move between two presets, are the linear blends
    full = head.change(source, table[0], table[1], age)
    np.testing.assert_allclose(head.change(source, table[0], 0.5 * table[1], age), 0.5 * full, atol=1e-5)
    between = head.change(source, table[1], table[3], age)
    np.testing.assert_allclose(between, head.change(source, table[0], table[3], age) - full, atol=1e-5)


def test_edits_from_an_expression_go_back_through_its_neutral(tmp_path):
    """A source that already shows preset p: the return part takes it back to its neutral first (clean sources with
    their ages teach it), so p → q reaches x·(1 + g_q) and p → neutral x; read off the source itself, p's furrows
    would be deepened again (x·(1 + g_p)(1 + g_q − g_p))."""
    import dataclasses

    table = _presets()
    gains = np.stack([np.full((SIZE, SIZE), g, np.float32) for g in (0.8, 0.5, -0.3)])

    def clean(n, seed):  # (source, targets, age, maps at other ages, those ages): age changes nothing here
        for source, targets, age in _toy_identities(n, gains, seed):
            yield source, targets, age, source[None], np.array([age + 10.0], np.float32)

    head = eh.fit_edit_head(clean(300, 0), table, ["n", "a", "b", "c"], tuple("abcdef"))
    assert head.return_weights is not None and head.meta["return_identities"] == 300
    _, targets, age, _, _ = next(clean(1, 99))
    old = dataclasses.replace(head, return_weights=None)
    rms = lambda a: float(np.sqrt((a[2:-2, 2:-2] ** 2).mean()))  # noqa: E731
    for p, q in ((1, 2), (1, 0), (3, 1), (2, 3)):
        want = targets[q] - targets[p]
        got = head.change(targets[p], table[p], table[q], age)
        naive = old.change(targets[p], table[p], table[q], age)
        # measured: 2-4 % of the change's RMS with the return part, 32-75 % without it
        assert rms(got - want) < 0.05 * rms(want) < rms(naive - want), (p, q)
    np.testing.assert_array_equal(head.change(targets[2], table[2], table[2], age), 0.0)  # still the map itself
    back = eh.EditHead.load(head.save(tmp_path / "r.edit.safetensors"))
    np.testing.assert_allclose(back.return_weights, head.return_weights, atol=2e-3)
    # a neutral source needs no return: the edit is the one the head made before
    from_neutral = head.change(targets[0], table[0], table[1], age)
    np.testing.assert_allclose(from_neutral, old.change(targets[0], table[0], table[1], age))


def test_capture_noise_is_learnt_apart_from_the_structure():
    """Learnt from clean sources and noisy captures alike, the structure moves both the same way; `denoise` takes a
    capture's noise out (here it is white, so the 3 × 3 neighbourhood can only shrink it: Wiener-like)."""
    table = _presets()
    gains = np.full((3, SIZE, SIZE), 0.5, np.float32)
    both = (
        item
        for k in range(300)
        for item in (next(_toy_identities(1, gains, k)), next(_toy_identities(1, gains, k, 0.05)))
    )
    head = eh.fit_edit_head(both, table, ["n", "a", "b", "c"], tuple("abcdef"))
    clean, targets, age = next(_toy_identities(1, gains, seed=7))
    noisy, _, _ = next(_toy_identities(1, gains, seed=7, noise=0.05))
    want = targets[1] - clean  # 0.5 x
    got_clean = head.change(clean, table[0], table[1], age)
    # the head cannot tell a clean map from a capture here, so its structure is a compromise between the two
    # (measured: the clean map's change captured 0.65, its error 0.35 of the change's RMS)
    captured = float((got_clean * want).sum() / (want**2).sum())
    assert 0.6 < captured < 1.0 and np.sqrt(((got_clean - want) ** 2).mean()) < 0.45 * np.sqrt((want**2).mean())
    # the source state stays the map itself unless asked to denoise
    np.testing.assert_array_equal(head.change(noisy, table[0], table[0], age), 0.0)
    rms = lambda a: float(np.sqrt((a**2).mean()))  # noqa: E731
    denoised = noisy + head.change(noisy, table[0], table[0], age, denoise=True)
    # measured: the error to the clean map falls from 0.050 to 0.036 (a Wiener shrink of white noise at SNR 1)
    assert rms(denoised - clean) < 0.8 * rms(noisy - clean)


def test_files_round_trip_and_bad_files_say_so(tmp_path):
    table = _presets()
    gains = np.zeros((3, SIZE, SIZE), np.float32)
    head = eh.fit_edit_head(_toy_identities(5, gains), table, ["n", "a", "b", "c"], tuple("abcdef"), meta={"x": 1})
    path = head.save(tmp_path / "m.edit.safetensors")
    back = eh.EditHead.load(path)
    # Stored as int8 rows (one per preset and block) with power-of-two scales: within 1/127 of each row's peak.
    peak = np.abs(head.weights).max(-1, keepdims=True)
    assert np.all(np.abs(back.weights - head.weights) <= peak / 127 + 1e-12)
    from safetensors import safe_open

    with safe_open(str(path), "numpy") as f:
        assert (
            f.get_tensor("weights").dtype == np.int8 and f.get_tensor(eh.SCALE_PREFIX + "weights").dtype == np.float16
        )
        metadata = f.metadata()
    from safetensors.numpy import save_file  # a head written before int8 (format 1, float16 weights) still loads

    v1 = {"weights": head.weights.astype(np.float16), "presets": head.presets.astype(np.float32)}
    save_file(v1, str(tmp_path / "v1.edit.safetensors"), metadata={**metadata, "format_version": "1"})
    np.testing.assert_array_equal(eh.EditHead.load(tmp_path / "v1.edit.safetensors").weights, v1["weights"])
    assert back.return_weights is None  # no clean sources with ages: a head without a return part, as before
    assert back.code_names == head.code_names and back.meta["x"] == 1 and back.meta["identities"] == 5
    (tmp_path / "bad.edit.safetensors").write_bytes(b"not a head")
    with pytest.raises(CheckpointError, match="not a readable edit head"):
        eh.EditHead.load(tmp_path / "bad.edit.safetensors")
    assert eh.head_path(tmp_path / "m.safetensors") == path
    assert eh.load_beside(tmp_path / "m.safetensors", code_names=tuple("abcdef"), size=SIZE) is not None
    assert eh.load_beside(tmp_path / "m.safetensors", code_names=tuple("uvwxyz")) is None  # other codes: ignored
    assert eh.load_beside(tmp_path / "none.safetensors") is None


def test_residual_edits_add_the_head_beside_a_checkpoint(tmp_path):
    """The runtime and the API add the head's change in residual mode, none at the source state or with local=False."""
    from sdvae_addon.api import DetailModel
    from sdvae_addon.model.checkpoint import resolve
    from sdvae_addon.runtime import DetailRuntime, read_info

    ckpt = tmp_path / "m.safetensors"
    shutil.copy(resolve("default"), ckpt)
    info = read_info(ckpt)
    e = len(info.expression_names)
    rng = np.random.default_rng(0)
    table = np.zeros((3, e), np.float32)
    table[1, :4] = 1.0
    table[2, 10:12] = 0.7
    maps = [rng.normal(0, 0.05, (3, info.size, info.size)).astype(np.float32) for _ in range(3)]
    ids = ((m[0], m, 40.0) for m in maps)
    head = eh.fit_edit_head(ids, table, ["neutral", "one", "two"], info.expression_names)
    head = eh.EditHead.load(head.save(eh.head_path(ckpt)))  # as stored (int8 weights)
    rt = DetailRuntime(read_info(ckpt), backend="torch")
    assert rt.edit_head is not None
    x = rng.normal(0, 0.05, (info.size, info.size)).astype(np.float32)
    z = rt.encode(x)
    same = rt.edit(x, z, table[0], 40.0, table[0], 40.0)
    np.testing.assert_array_equal(same, x)
    plain = rt.edit(x, z, table[0], 40.0, table[1], 40.0, local=False)
    with_head = rt.edit(x, z, table[0], 40.0, table[1], 40.0)
    np.testing.assert_allclose(with_head - plain, head.change(x, table[0], table[1], 40.0), atol=1e-5)
    assert np.abs(with_head - plain).max() > 1e-4
    model = DetailModel.load(ckpt)
    assert model.edit_head is not None
    api = model.edit(
        x, z, source_expression=table[0], target_expression=table[1], source_age_years=40.0, target_age_years=40.0
    )
    np.testing.assert_allclose(
        api - model.edit(x, z, table[0], 40.0, table[1], 40.0, local=False), with_head - plain, atol=1e-4
    )
    # A sampled identity is generated: decoded at the reference state, moved by the edit with the head.
    from sdvae_addon.model import REFERENCE_AGE

    ref = rt.decode(z, table[0], REFERENCE_AGE)
    np.testing.assert_array_equal(rt.generate(z, table[0], REFERENCE_AGE), ref)  # the reference state itself
    gen = rt.generate(z, table[2], 60.0)
    want = rt.decode(z, table[2], 60.0) + head.change(ref, table[0], table[2], REFERENCE_AGE, False, 60.0)
    np.testing.assert_allclose(gen, want, atol=1e-6)
    assert np.abs(gen - rt.decode(z, table[2], 60.0)).max() > 1e-4  # not the direct decoding
    np.testing.assert_allclose(model.generate(z, table[2], 60.0), gen, atol=1e-4)
    both = model.generate(np.stack([z, z]), table[2], 60.0)  # batched
    assert both.shape == (2, info.size, info.size) and np.abs(both[1] - gen).max() < 1e-4
    # The fits' differentiable copy (`torch_generator`) makes the same map, and its age gradient is the head's.
    import torch

    from sdvae_addon.model import normalise_age

    fn = eh.torch_generator(model.net, model.edit_head, table[2])
    a = torch.tensor([float(normalise_age(np.float32(60.0)))], requires_grad=True)
    out = fn(torch.from_numpy(z[None]), torch.from_numpy(table[2][None]), a)
    np.testing.assert_allclose(out[0, 0].detach().numpy(), model.generate(z, table[2], 60.0), atol=1e-5)
    out.sum().backward()
    assert a.grad is not None and np.isfinite(float(a.grad))
    assert eh.torch_generator(model.net, None, table[2]) == model.net.decode  # no head: the decoding itself


def test_age_part_learns_a_person_deepening_with_age():
    """Maps whose texture deepens by 60 % per unit of normalised age (and the same person at other ages): the age
    part moves a map to another age by that much, zero at its own age, and loads back from its file."""
    from sdvae_addon.model import normalise_age

    table = _presets()
    rng = np.random.default_rng(3)

    def person():
        x = rng.normal(0, 0.05, (SIZE, SIZE)).astype(np.float32)
        age = float(rng.uniform(25, 55))
        t_ages = np.array([age - 20, age - 10, age + 10, age + 20], np.float32)
        d = normalise_age(t_ages) - normalise_age(age)
        return x, np.stack([x] * 4), age, np.stack([x * (1 + 0.6 * k) for k in d]), t_ages

    head = eh.fit_edit_head((person() for _ in range(200)), table, ["n", "a", "b", "c"], tuple("abcdef"))
    assert head.age_weights is not None and head.meta["age_identities"] == 200
    x, _, age, at_ages, t_ages = person()
    for target, t_age in zip(at_ages, t_ages, strict=True):
        got = x + head.change(x, table[0], table[0], age, target_age_years=t_age)
        # measured: 1-3 % of the change's RMS
        assert np.sqrt(((got - target) ** 2).mean()) < 0.1 * np.sqrt(((target - x) ** 2).mean())
    np.testing.assert_array_equal(head.change(x, table[0], table[0], age, target_age_years=age), 0.0)
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        back = eh.EditHead.load(head.save(Path(d) / "a.edit.safetensors"))
    np.testing.assert_allclose(back.age_weights, head.age_weights, rtol=2e-3, atol=2e-3)
