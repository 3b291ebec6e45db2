"""Helpers shared by the command-line modules."""

from __future__ import annotations


def progress_bar(desc: str, unit: str):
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
