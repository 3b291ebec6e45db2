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
    """Neutral maps of white texture; preset p's map = neutral · (1 + gain_p(texel)) + noise: a known local edit."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        x = rng.normal(0, 0.05, (SIZE, SIZE)).astype(np.float32)
        maps = [x] + [x * (1 + g) + rng.normal(0, noise, x.shape).astype(np.float32) for g in gains]
        yield np.stack(maps), float(rng.uniform(20, 60))


def test_preset_weights_read_codes_as_presets():
    table = _presets()[1:]
    w = eh.preset_weights(np.stack([table[1], 0.5 * table[2], table[0] + table[2], np.zeros(E)]), table)
    np.testing.assert_allclose(w, [[0, 1, 0], [0, 0, 0.5], [1, 0, 1], [0, 0, 0]], atol=1e-4)
    assert (eh.preset_weights(-table, table) == 0).all()  # never negative


def test_fit_recovers_a_known_local_gain_and_is_zero_at_the_source_state():
    table = _presets()
    yy, xx = np.mgrid[:SIZE, :SIZE] / SIZE
    gains = np.stack([0.8 * xx, 0.5 * yy, np.full((SIZE, SIZE), -0.3)]).astype(np.float32)  # smooth in space
    head = eh.fit_edit_head(_toy_identities(300, gains, noise=0.002), table, ["n", "a", "b", "c"], tuple("abcdef"))
    assert head.weights.shape == (3, SIZE // eh.BLOCK, SIZE // eh.BLOCK, 20) and head.preset_names == ("a", "b", "c")
    (x, *_), age = next(_toy_identities(1, gains, seed=99))
    for p in range(3):
        got = head.change(x, table[0], table[p + 1], age)
        want = x * gains[p]
        # measured: 2-5 % of the change's RMS (the gains vary inside a block; bilinear weights between centres)
        assert np.sqrt(((got - want)[2:-2, 2:-2] ** 2).mean()) < 0.1 * np.sqrt((want**2).mean())
    np.testing.assert_array_equal(head.change(x, table[2], table[2], age), 0.0)
    # a half-strength expression, and a move between two presets, are the linear blends
    half = head.change(x, table[0], 0.5 * table[1], age)
    np.testing.assert_allclose(half, 0.5 * head.change(x, table[0], table[1], age), atol=1e-5)
    between = head.change(x, table[1], table[3], age)
    np.testing.assert_allclose(
        between, head.change(x, table[0], table[3], age) - head.change(x, table[0], table[1], age), atol=1e-5
    )


def test_files_round_trip_and_bad_files_say_so(tmp_path):
    table = _presets()
    gains = np.zeros((3, SIZE, SIZE), np.float32)
    head = eh.fit_edit_head(_toy_identities(5, gains), table, ["n", "a", "b", "c"], tuple("abcdef"), meta={"x": 1})
    path = head.save(tmp_path / "m.edit.safetensors")
    back = eh.EditHead.load(path)
    np.testing.assert_allclose(back.weights, head.weights, atol=2e-3)  # stored as float16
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
    ids = ((rng.normal(0, 0.05, (3, info.size, info.size)).astype(np.float32), 40.0) for _ in range(3))
    head = eh.fit_edit_head(ids, table, ["neutral", "one", "two"], info.expression_names)
    head = eh.EditHead.load(head.save(eh.head_path(ckpt)))  # as stored (float16 weights)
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
