"""The dataset registry by name: the paper's datasets, regenerated in MuJoCo by pdt (never
D4RL's files, so never D4RL's names: ``pdt/hopper-medium-v0``, ``pdt/kitchen-partial-v0``)::

    import pdt

    print([d.name for d in pdt.datasets.list()])
    pdt.datasets.build("pdt/hopper-medium-replay-v0", transitions=20_000)   # a small one
    pdt.pretrain("pdt/hopper-medium-replay-v0", "pre.mpk", steps=2000)     # names work as paths
    print(pdt.datasets.path("pdt/hopper-medium-replay-v0"))

Datasets are built into ``dir``, by default ``$PDT_DATASETS_DIR`` or ``~/.cache/pdt/datasets``
(where ``data="pdt/..."`` looks), as ``pdt datasets build`` builds them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

from . import _pdt
from .results import BuildReport, RegistryEntry

__all__ = ["list", "build", "path", "resolve", "NAMESPACE"]

#: Every registry name starts with it.
NAMESPACE = "pdt/"

_Dir = Optional[Union[str, "os.PathLike[str]"]]


def _dir(dir: _Dir) -> Optional[str]:
    return None if dir is None else os.fspath(dir)


def list(dir: _Dir = None) -> List[RegistryEntry]:  # noqa: A001 (the registry's verb)
    """Every registry dataset: ``name``, ``env``, the recipe (behaviour, quality, seed,
    ``transitions``), ``sha256`` and ``build_seconds`` as measured here, ``path`` (under ``dir``)
    and ``built`` (its build report, or None when not built). ``pdt datasets list --json``."""
    rows: List[Dict[str, Any]] = json.loads(_pdt.datasets_list(_dir(dir)))
    return [RegistryEntry.from_dict(r) for r in rows]


def build(name: str, transitions: Optional[int] = None, *, dir: _Dir = None,
          force: bool = False, threads: int = 0) -> BuildReport:
    """Builds registry dataset ``name``: collects it in MuJoCo with its behaviour policy, then
    converts it (the registry's size, or ``transitions``: a resized build says so in its
    report). An interrupted build resumes; a built one is returned as it is unless ``force``.
    Returns its :class:`pdt.results.BuildReport` (``path``, ``sha256``, ``sha256_matches``,
    ``collect``, ...)."""
    return BuildReport.from_dict(json.loads(
        _pdt.datasets_build(name, transitions, _dir(dir), force, threads)))


def path(name: str, dir: _Dir = None) -> Path:
    """Where registry dataset ``name`` is built; a ``ValueError`` with the CLI's one line
    (how to build it, and what that costs here) when it is not."""
    return Path(_pdt.datasets_path(name, _dir(dir)))


def resolve(p: str) -> str:
    """What every ``data=`` / ``pool=`` reads, by the CLI's rule: ``p`` itself when it is a path
    that exists or no registry name; else the built registry dataset's directory; else the
    CLI's one-line ``ValueError`` (not built yet: how to build it; D4RL's name: pdt's name for
    its regeneration)."""
    return os.fspath(_pdt.datasets_resolve(p))
