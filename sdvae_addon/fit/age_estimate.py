"""The person's age from a detail map's statistics: how much fine relief each region of the face has, per band.

The detail fit's own age (z, expression and age by LBFGS) is unreliable with a weak detail model: on the synthetic
scans of `eval-fit scan` it ran to the trained range's young end (16 years) for people of 21 to 64. Skin detail
deepens with age in every band and region, and that much a linear model can read: per region of a 4 × 4 grid of the
map and per band (differences of masked Gaussian blurs, σ 0.5–1, 1–2 and 2–4 texels), the log of the mean squared
band-passed detail over the texels that were measured; ridge regression on standardised features, fitted on the
corpus' TRAIN maps (captures, every expression) and scored on its TEST identities. Regions with too few measured
texels take the mean of the measured regions of their band, so holes and half scans get an unshrunk estimate.

Numpy and scipy only; the estimator is a small JSON file (`default.age.json` beside the checkpoint).
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np

from ..errors import CheckpointError, ShapeError
from ..paths import atomic_write_text

FORMAT = "sdvae-age-estimator"
GRID = 4  # regions per side
BANDS = ((0.5, 1.0), (1.0, 2.0), (2.0, 4.0))  # (σ fine, σ coarse) texels of each difference of Gaussians
MIN_COVERAGE = 0.2  # a region counts when this share of it was measured
RIDGE = 1e-2
# A map whose standardised features are this far from the corpus' (RMS over the features) is unlike anything the
# estimator learnt from: measured (the estimator fitted on captures and expected maps), the corpus' TEST captures
# reach 2.03, the Subdivision-2 synthetic scans of `eval-fit scan` and of seeds 5 and 6 read 0.4-1.3, the tests'
# coarse Subdivision-1 scan 2.7 (40 years for 22), and the real LeePerrySmith scan (a coarse, noisy mesh: detail RMS
# 0.46 mm against the corpus' 0.05-0.09) 5.4 ("80 years"; 6.4 with the first estimator).
UNLIKE_RMS_Z = 2.4


def _blur(x: np.ndarray, w: np.ndarray, sigma: float) -> np.ndarray:
    from scipy import ndimage

    return ndimage.gaussian_filter(x * w, sigma) / np.maximum(ndimage.gaussian_filter(w, sigma), 1e-6)


def features(map_mm: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(GRID² · len(BANDS),) float64: log mean band energy per region (NaN where a region was not measured)."""
    x = np.asarray(map_mm, np.float64)
    m = np.asarray(mask, bool)
    if x.ndim != 2 or x.shape != m.shape or x.shape[0] % GRID or x.shape[1] % GRID:
        raise ShapeError(f"a map and its mask of one (H, W) shape divisible by {GRID} are needed, got {x.shape}")
    w = m.astype(np.float64)
    h, wd = x.shape[0] // GRID, x.shape[1] // GRID
    cover = w.reshape(GRID, h, GRID, wd).mean((1, 3))
    count = np.maximum(w.reshape(GRID, h, GRID, wd).sum((1, 3)), 1)
    out = []
    for fine, coarse in BANDS:
        band = (_blur(x, w, fine) - _blur(x, w, coarse)) * w
        energy = (band**2).reshape(GRID, h, GRID, wd).sum((1, 3)) / count
        out.append(np.where(cover >= MIN_COVERAGE, np.log(energy + 1e-12), np.nan))
    return np.stack(out).ravel()


class AgeEstimator:
    """Ridge regression of age on standardised `features`; NaN features (unmeasured regions) count as average."""

    def __init__(self, mean, std, weights, bias: float, meta: dict | None = None):
        self.mean, self.std = np.asarray(mean, np.float64), np.asarray(std, np.float64)
        self.weights, self.bias = np.asarray(weights, np.float64), float(bias)
        self.meta = dict(meta or {})

    @classmethod
    def fit(cls, feature_rows: np.ndarray, ages: np.ndarray, ridge: float = RIDGE, meta: dict | None = None):
        f = np.asarray(feature_rows, np.float64)
        y = np.asarray(ages, np.float64)
        if f.ndim != 2 or len(f) != len(y) or len(y) < 2:
            raise ShapeError(f"need (N, F) features and N ages, N >= 2; got {f.shape} and {y.shape}")
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # regions no map measured: NaN, unused
            mean, std = np.nanmean(f, 0), np.nanstd(f, 0) + 1e-9
        est = cls(mean, std, np.zeros(f.shape[1]), float(y.mean()), meta)
        z = est._standardise(f)
        a = z.T @ z + ridge * len(z) * np.eye(z.shape[1])
        est.weights = np.linalg.solve(a, z.T @ (y - y.mean()))
        return est

    def _standardise(self, feature_rows: np.ndarray) -> np.ndarray:
        """(N, F) standardised features; an unmeasured region takes the mean of the measured regions of its band
        (the regions' energies rise with age together, so a half scan reads like a whole one); features no
        training map had (regions outside the face) are 0."""
        with np.errstate(invalid="ignore"):
            z = (np.atleast_2d(np.asarray(feature_rows, np.float64)) - self.mean) / self.std
        z = z.reshape(len(z), len(BANDS), -1)
        used = np.isfinite(self.mean).reshape(len(BANDS), -1)
        for b in range(len(BANDS)):
            zb = z[:, b]
            measured = np.isfinite(zb) & used[b]
            fill = np.where(measured.any(1), np.where(measured, zb, 0).sum(1) / np.maximum(measured.sum(1), 1), 0.0)
            z[:, b] = np.where(measured, zb, np.where(used[b], fill[:, None], 0.0))
        return z.reshape(len(z), -1)

    def predict_features(self, feature_rows: np.ndarray) -> np.ndarray:
        return self._standardise(feature_rows) @ self.weights + self.bias

    def __call__(self, map_mm: np.ndarray, mask: np.ndarray, limits=(16.0, 80.0)) -> float:
        """The estimated age in years of the person whose (H, W) map was measured where `mask` holds."""
        return self.estimate(map_mm, mask, limits)[0]

    def estimate(self, map_mm: np.ndarray, mask: np.ndarray, limits=(16.0, 80.0)) -> tuple[float, float]:
        """(age in years, how unlike the corpus' maps this one is: the RMS of its standardised features; above
        UNLIKE_RMS_Z the age says nothing)."""
        if not np.asarray(mask, bool).any():
            raise ShapeError("no measured texel: an age cannot be estimated from an empty map")
        z = self._standardise(features(map_mm, mask))
        age = float(np.clip((z @ self.weights + self.bias)[0], *limits))
        return age, float(np.sqrt(np.mean(z**2)))

    def save(self, path: str | os.PathLike) -> Path:
        data = {"format": FORMAT, "grid": GRID, "bands": BANDS, "min_coverage": MIN_COVERAGE,
                "mean": _json_list(self.mean), "std": _json_list(self.std), "weights": _json_list(self.weights),
                "bias": self.bias, "meta": self.meta}  # fmt: skip
        path = Path(path)
        atomic_write_text(path, json.dumps(data, indent=1) + "\n")
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> AgeEstimator:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, ValueError) as e:
            raise CheckpointError(f"{path} is not a readable age estimator ({e})") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise CheckpointError(f"{path} is not an SDVAE age estimator")
        if data.get("grid") != GRID or [tuple(b) for b in data.get("bands", ())] != list(BANDS):
            raise CheckpointError(f"{path} was fitted for other features: fit it again (`age-estimator`)")
        n = GRID * GRID * len(BANDS)
        if not all(len(data.get(k, ())) == n for k in ("mean", "std", "weights")):
            raise CheckpointError(f"{path}: its arrays do not hold {n} features each; the file is damaged")
        keys = ("mean", "std", "weights")
        arrays = [np.array([np.nan if v is None else v for v in data[k]], np.float64) for k in keys]
        return cls(*arrays, data["bias"], data.get("meta"))


def _json_list(a: np.ndarray) -> list:
    """Plain JSON: null for the features no training map measured (NaN)."""
    return [float(v) if np.isfinite(v) else None for v in a]


def path_beside(checkpoint_path) -> Path:
    """`NAME.age.json` beside `NAME.safetensors`."""
    p = Path(checkpoint_path)
    return p.with_name(f"{p.stem}.age.json")


def load_beside(checkpoint_path) -> AgeEstimator | None:
    p = path_beside(checkpoint_path)
    return AgeEstimator.load(p) if p.is_file() else None


def fit_on_corpus(corpus, every: int = 3, progress=None, expected: bool = True) -> AgeEstimator:
    """Fitted on every `every`-th TRAIN map of a stored corpus (captures at every expression; the face mask as the
    measured region) and, for a synthetic corpus with `expected`, the generator's expected map of each (no capture
    noise: a scan's detail is the skin's without a capture's re-recorded texture, and read by an estimator of
    captures alone it looked 4.8 years younger); `meta` holds its mean absolute error on every `every`-th TEST map
    (and their expected maps), and the error of always guessing the training mean."""
    meta = corpus.meta or {}
    gen = None
    if expected and "seed" in meta and str(meta.get("generator", "")).startswith("sdvae synthetic"):
        from ..corpus.generator import DetailGenerator
        from ..facemodel.ict import load_ict

        gen, seed = DetailGenerator(load_ict(), corpus.size), int(meta["seed"])

    def rows_of(split):
        rows = corpus.indices(split)[::every]
        f, fx, person = [], [], None
        for i, r in enumerate(rows):
            f.append(features(corpus.map(int(r)), mask))
            if gen is not None:
                ident = int(corpus.identity[r])
                if person is None or person.index != ident:
                    person = gen.identity(seed, ident)
                fx.append(features(gen.render(person, corpus.code[r].astype(np.float32), float(corpus.age[r])), mask))
            if progress is not None:
                progress(i + 1, len(rows))
        return np.stack(f), (np.stack(fx) if fx else None), corpus.age[rows].astype(np.float64)

    mask = _face_mask(corpus)
    f_train, fx_train, y_train = rows_of("train")
    f_test, fx_test, y_test = rows_of("test")
    if fx_train is None:
        est = AgeEstimator.fit(f_train, y_train)
    else:
        est = AgeEstimator.fit(np.concatenate([f_train, fx_train]), np.concatenate([y_train, y_train]))
    pred = np.clip(est.predict_features(f_test), 16.0, 80.0)
    est.meta = {
        "corpus": str(meta.get("generator", "")), "train_maps": len(y_train), "test_maps": len(y_test),
        "expected_maps": fx_train is not None,
        "test_mae_years": float(np.abs(pred - y_test).mean()),
        "test_bias_years": float((pred - y_test).mean()),
        "test_mae_mean_guess_years": float(np.abs(y_train.mean() - y_test).mean()),
        "test_correlation": float(np.corrcoef(pred, y_test)[0, 1]),
    }  # fmt: skip
    if fx_test is not None:
        pred = np.clip(est.predict_features(fx_test), 16.0, 80.0)
        est.meta["test_expected_mae_years"] = float(np.abs(pred - y_test).mean())
        est.meta["test_expected_bias_years"] = float((pred - y_test).mean())
    return est


def _face_mask(corpus) -> np.ndarray:
    from ..corpus.anatomy import uv_anatomy
    from ..facemodel.ict import load_ict

    return uv_anatomy(load_ict(), corpus.size).face_mask > 0.5
