"""Cached arrays in their fast form: one .npy file per array in a folder, memory-mapped when read.

A compressed or zipped .npz is read whole and converted on every start (the shape prior: 0.15 s of
each `facefit fit`); a folder of plain .npy files of the dtype the code computes with is mapped in
0.01 s, and the pages are read as the fit touches them (from the page cache after the first run).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def save_arrays(folder: str | os.PathLike, arrays: dict[str, np.ndarray]) -> Path:
    """Write arrays {name: array} as folder/name.npy, atomically (the folder appears whole or not at all)."""
    from .pipeline.cache import atomic_dir

    folder = Path(folder)
    with atomic_dir(folder) as tmp:
        for name, a in arrays.items():
            np.save(tmp / f"{name}.npy", np.ascontiguousarray(a), allow_pickle=False)
    return folder


def load_arrays(folder: str | os.PathLike, names: tuple[str, ...], mmap: bool = True) -> dict[str, np.ndarray]:
    """{name: array} of folder/name.npy for names, memory-mapped read-only when mmap (raises
    FileNotFoundError when one is missing, ValueError when one is not a .npy file)."""
    folder = Path(folder)
    return {n: np.load(folder / f"{n}.npy", mmap_mode="r" if mmap else None, allow_pickle=False) for n in names}


def cached_arrays(folder: str | os.PathLike, names: tuple[str, ...], compute) -> dict[str, np.ndarray]:
    """{name: array} read from folder (load_arrays, in memory), else compute() ({name: array}) saved
    there (save_arrays) and returned: a result worth keeping across processes, keyed by its folder's name."""
    try:
        return load_arrays(folder, names, mmap=False)
    except (FileNotFoundError, ValueError):
        pass
    arrays = compute()
    save_arrays(folder, arrays)
    return arrays
