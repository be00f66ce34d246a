"""One module per CLI command; each exposes ``register(subparsers)``.

Building the parser imports no numpy, OpenCV, torch or MuJoCo: a command's heavy imports sit
inside its ``run``, so ``tactile-studio stage status`` starts as fast as the driver allows
(tests/test_cli_startup.py checks it). :class:`LazyChoices` gives argparse a list of choices
that only the module knowing them can compute, loaded when the command is parsed.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Sequence


class LazyChoices(Sequence):
    """argparse ``choices`` read from ``module.attribute`` on first use (give the argument a
    ``metavar``: argparse lists the choices for its help only then)."""

    def __init__(self, module: str, attribute: str):
        self._where = (module, attribute)
        self._items: tuple | None = None

    def _load(self) -> tuple:
        if self._items is None:
            module, attribute = self._where
            self._items = tuple(getattr(importlib.import_module(module), attribute))
        return self._items

    def __getitem__(self, index):
        return self._load()[index]

    def __len__(self) -> int:
        return len(self._load())

    def __contains__(self, item) -> bool:
        return item in self._load()

    def __iter__(self) -> Iterator:
        return iter(self._load())
