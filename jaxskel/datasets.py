"""Where the data live: ``JAXSKEL_DATA`` (a folder holding ``cmu/`` and ``silhouettes/``).

Data are never copied into the repository; by default the folder ``../shared/data`` beside a
checkout is used.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal, overload

from jaxskel.errors import InputError

ENV_VAR = "JAXSKEL_DATA"


@overload
def data_root(required: Literal[True] = ...) -> Path: ...
@overload
def data_root(required: bool) -> Path | None: ...


def data_root(required: bool = True) -> Path | None:
    """The data folder: ``$JAXSKEL_DATA``, else ``../shared/data`` from the working directory or the checkout."""
    env = os.environ.get(ENV_VAR)
    candidates = (
        [Path(env)]
        if env
        else [
            Path.cwd().parent / "shared" / "data",
            Path(__file__).resolve().parents[2] / "shared" / "data",
        ]
    )
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    if required:
        raise InputError(
            f"data folder: expected a folder with cmu/ and silhouettes/ (set {ENV_VAR}), "
            f"looked in {[str(c) for c in candidates]}"
        )
    return None


@overload
def cmu_dir(required: Literal[True] = ...) -> Path: ...
@overload
def cmu_dir(required: bool) -> Path | None: ...


def cmu_dir(required: bool = True) -> Path | None:
    root = data_root(required)
    return None if root is None else root / "cmu"


@overload
def silhouettes_dir(required: Literal[True] = ...) -> Path: ...
@overload
def silhouettes_dir(required: bool) -> Path | None: ...


def silhouettes_dir(required: bool = True) -> Path | None:
    root = data_root(required)
    return None if root is None else root / "silhouettes"


# The nine sequences of the paper's Table 1 present in the shared data (06_04 is not available).
TABLE1_SEQUENCES = ("01_01", "02_01", "02_05", "03_01", "05_02", "13_17", "13_18", "13_29", "16_11")
