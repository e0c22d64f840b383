"""The checkout's study scripts (``experiments/``) as modules, for the tests that check them."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def load_repo_module(folder: str, name: str):
    """``<checkout>/<folder>/<name>.py`` imported as a module (registered in ``sys.modules``)."""
    path = REPO_ROOT / folder / f"{name}.py"
    if not path.is_file():
        raise FileNotFoundError(f"{folder}/{name}.py: not found in the checkout at {REPO_ROOT}")
    spec = importlib.util.spec_from_file_location(f"jaxskel_{folder}_{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module
