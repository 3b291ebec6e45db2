"""A torch Dataset over a stored corpus, streaming maps from its memory-mapped shards (DataLoader-worker safe)."""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from .store import Corpus

AGE_RANGE_YEARS = (16.0, 68.0)  # the corpus's age span; age_norm maps it to [-1, 1]


def normalise_age(age_years, age_range=AGE_RANGE_YEARS):
    """Age in years mapped linearly from age_range to [-1, 1], extrapolating outside it."""
    lo, hi = age_range
    return (np.asarray(age_years, np.float32) - np.float32(lo)) * np.float32(2.0 / (hi - lo)) - np.float32(1.0)


class DetailMapDataset(Dataset):
    """Maps of one split ("train", "test", or None for all) of a corpus, with their conditioning.

    An item is a dict: `map` (1, H, W) float32 mm, `code` (E,) float32 blendshape coefficients, `age` float32
    years, `age_norm` float32 (see `normalise_age`), `identity`, `expression` and `index` (the corpus index) int64.
    Only the index arrays are read here; each process opens its own memory maps on first access, so the dataset
    pickles small and works with DataLoader workers (fork or spawn).
    """

    def __init__(self, path_or_corpus, split: str | None = "train", age_range=AGE_RANGE_YEARS):
        lo, hi = (float(a) for a in age_range)
        if not hi > lo:
            raise ValueError(f"age_range must be (low, high) years with high > low, got {age_range}")
        self.corpus = path_or_corpus if isinstance(path_or_corpus, Corpus) else Corpus(path_or_corpus)
        self.split = split
        self.age_range = (lo, hi)
        self.indices = self.corpus.indices(split=split)  # (N,) int64 corpus indices

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        c, j = self.corpus, int(self.indices[i])
        age = c.age[j]
        return {
            "map": torch.from_numpy(c.map(j)[None]),
            "code": torch.from_numpy(np.array(c.code[j], np.float32)),
            "age": torch.tensor(age, dtype=torch.float32),
            "age_norm": torch.tensor(normalise_age(age, self.age_range), dtype=torch.float32),
            "identity": torch.tensor(int(c.identity[j]), dtype=torch.int64),
            "expression": torch.tensor(int(c.expression[j]), dtype=torch.int64),
            "index": torch.tensor(j, dtype=torch.int64),
        }
