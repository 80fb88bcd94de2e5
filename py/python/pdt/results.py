"""What pdt's calls return, as typed dataclasses: the CLI's ``--json`` objects with attribute
access (``summary.score.d4rl_normalized_mean``), ``to_dict()`` for the JSON itself (what
``pdt ... --json`` prints, byte for byte once dumped), and ``summary["key"]`` for the JSON's
keys. A key a newer pdt adds and this version does not know lands in ``extra``.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import (Any, ClassVar, Dict, List, Optional, Tuple, Type, TypeVar, Union, get_args,
                    get_origin, get_type_hints)

__all__ = [
    "BuildReport",
    "ConvertSummary",
    "Episode",
    "EvalSummary",
    "ExperimentRun",
    "ExperimentSummary",
    "RegistryEntry",
    "ReportFiles",
    "RlSummary",
    "RunSummary",
    "Score",
    "Stats",
    "TrainSummary",
    "UpdateMetrics",
]

R = TypeVar("R", bound="Result")


def _decode(tp: Any, v: Any) -> Any:
    if v is None:
        return None
    origin, args = get_origin(tp), get_args(tp)
    if origin is Union:
        inner = [a for a in args if a is not type(None)]
        return _decode(inner[0], v) if len(inner) == 1 else v
    if origin in (list, List):
        return [_decode(args[0], x) for x in v]
    if origin in (tuple, Tuple):
        return tuple(_decode(a, x) for a, x in zip(args, v))
    if origin in (dict, Dict):
        return {k: _decode(args[1], x) for k, x in v.items()}
    if isinstance(tp, type) and issubclass(tp, Result):
        return tp.from_dict(v)
    if tp is float and isinstance(v, int):
        return float(v)
    return v


class Result:
    """The base of every result: built from the JSON by :meth:`from_dict`."""

    #: JSON keys that are no Python names (``return``), by field name.
    _keys: ClassVar[Dict[str, str]] = {}
    _raw: Dict[str, Any]
    extra: Dict[str, Any]

    @classmethod
    def from_dict(cls: Type[R], d: Dict[str, Any]) -> R:
        """The result of a JSON object (a ``TypeError`` naming a missing key)."""
        hints = get_type_hints(cls)
        kwargs: Dict[str, Any] = {}
        known = set()
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            key = cls._keys.get(f.name, f.name)
            known.add(key)
            if key in d:
                kwargs[f.name] = _decode(hints[f.name], d[key])
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise TypeError(f"{cls.__name__}: the JSON has no {key!r}")
        obj = cls(**kwargs)
        object.__setattr__(obj, "_raw", d)
        object.__setattr__(obj, "extra", {k: v for k, v in d.items() if k not in known})
        return obj

    def to_dict(self) -> Dict[str, Any]:
        """The JSON object, as the CLI's ``--json`` prints it."""
        return copy.deepcopy(self._raw)

    def __getitem__(self, key: str) -> Any:
        return self._raw[key]

    def __contains__(self, key: object) -> bool:
        return key in self._raw

    def get(self, key: str, default: Any = None) -> Any:
        return self._raw.get(key, default)


# ---------------------------------------------------------------------------------------------
# Evaluation


@dataclass(frozen=True)
class Episode(Result):
    """One evaluation episode."""

    _keys: ClassVar[Dict[str, str]] = {"return_": "return"}
    return_: float
    length: int
    #: Why it stopped early (MuJoCo instability, a non-finite action), if it did.
    failure: Optional[str] = None
    #: Kitchen: the tasks done, in the order they were done.
    tasks: Optional[List[str]] = None


@dataclass(frozen=True)
class EvalSummary(Result):
    """``pdt eval --json`` (:func:`pdt.evaluate`), and each scored epoch of a training run."""

    env: str
    mode: str
    episodes: List[Episode]
    return_mean: float
    return_std: float
    length_mean: float
    d4rl_normalized_mean: float
    #: Return over the dataset's best return; None for reward-free checkpoints.
    dataset_normalized_mean: Optional[float]
    #: DT mode's target return, as used; None in PDT mode.
    target_return: Optional[float]
    failures: int
    env_steps: int
    env_steps_per_s: float
    #: Kitchen: per task, the share of episodes that did it.
    task_rates: Optional[Dict[str, float]] = None
    #: :func:`pdt.evaluate`'s: the checkpoint, the first episode's seed, the recording.
    checkpoint: Optional[str] = None
    seed: Optional[int] = None
    record: Optional[str] = None
    #: A training run's epochs: which one.
    epoch: Optional[int] = None


@dataclass(frozen=True)
class Score(Result):
    """The paper's score: the means of the last five epochs' evaluations."""

    epochs_averaged: int
    return_mean: float
    d4rl_normalized_mean: float
    dataset_normalized_mean: Optional[float]


# ---------------------------------------------------------------------------------------------
# Training


@dataclass(frozen=True)
class RunSummary(Result):
    """What every training run reports; :class:`TrainSummary` and :class:`RlSummary` add
    their own."""

    kind: str
    checkpoint: str
    run_dir: str
    steps: int
    resumed_from: int
    steps_per_s: float
    n_params: int
    weights_sha256: str
    wall_time: float


@dataclass(frozen=True)
class TrainSummary(RunSummary):
    """A transformer run's summary: :func:`pdt.pretrain`, :func:`pdt.finetune`,
    :func:`pdt.train_dt` and :func:`pdt.train_bc` (``pdt pretrain --json`` ...)."""

    loss_action: float
    loss_rtg: Optional[float]
    loss_action_early: Optional[float]
    loss_action_late: Optional[float]
    action_loss_grew: bool = False
    action_loss_warning: Optional[str] = None
    #: One evaluation per epoch (the paper's protocol); empty without ``eval_episodes``.
    epochs: List[EvalSummary] = field(default_factory=list)
    score: Optional[Score] = None


@dataclass(frozen=True)
class UpdateMetrics(Result):
    """A TD baseline's update."""

    step: int
    td_loss: float
    cql_gap: float
    q_data: float
    actor_loss: float
    alpha: float
    alpha_prime: Optional[float] = None
    #: CQL+BC: the pool's behaviour-cloning NLL.
    bc_nll: Optional[float] = None


@dataclass(frozen=True)
class RlSummary(RunSummary):
    """A TD baseline's summary: :func:`pdt.train_cql`, :func:`pdt.train_cql_bc`."""

    #: The last update's metrics (None when no update ran in this call).
    last: Optional[UpdateMetrics]
    labelled_transitions: int
    #: CQL+BC: the pool's (s, a) pairs.
    pool_pairs: Optional[int]
    epochs: List[EvalSummary] = field(default_factory=list)
    score: Optional[Score] = None


# ---------------------------------------------------------------------------------------------
# Data


@dataclass(frozen=True)
class Stats(Result):
    min: float
    max: float
    mean: Optional[float] = None


@dataclass(frozen=True)
class ConvertSummary(Result):
    """:func:`pdt.convert` (``pdt convert --json``)."""

    _keys: ClassVar[Dict[str, str]] = {"return_": "return"}
    input: str
    output: str
    env: str
    obs_dim: int
    act_dim: int
    n_trajectories: int
    n_transitions: int
    seconds: float
    content_sha256: str
    return_: Optional[Stats] = None
    d4rl_normalized_return: Optional[Stats] = None
    #: D4RL's random and expert returns of the env.
    reference: Optional[Stats] = None
    truncated_trajectories: int = 0
    max_trajectory_length: Optional[int] = None
    has_next_observations: bool = False
    shards: Optional[int] = None
    shard_bytes: Optional[int] = None
    output_bytes: Optional[int] = None
    source_bytes: Optional[int] = None
    source_file: Optional[str] = None
    source_sha256: Optional[str] = None
    #: Bytes in memory, by array.
    memory: Dict[str, int] = field(default_factory=dict)
    infos: List[Dict[str, Any]] = field(default_factory=list)
    metadata_keys: List[str] = field(default_factory=list)
    ignored_keys: List[str] = field(default_factory=list)


@dataclass(frozen=True)
class BuildReport(Result):
    """A registry build (:func:`pdt.datasets.build`, ``pdt datasets build --json``)."""

    name: str
    #: The converted dataset (what ``data=`` takes).
    path: str
    hdf5: str
    sha256: str
    #: Whether it is the registry's (None when resized or the registry has none).
    sha256_matches: Optional[bool]
    resized: bool
    bytes: int
    seconds: float
    #: The collection's summary (``pdt collect --json``).
    collect: Dict[str, Any]
    policy_eval: Optional[Dict[str, Any]] = None


@dataclass(frozen=True)
class RegistryEntry(Result):
    """A registry dataset (:func:`pdt.datasets.list`): its recipe, where it goes, whether
    built."""

    name: str
    env: str
    path: str
    built: Optional[BuildReport] = None
    quality: Optional[str] = None
    behaviour: Optional[str] = None
    seed: Optional[int] = None
    #: None: the whole replay of its SAC run.
    transitions: Optional[int] = None
    sha256: Optional[str] = None
    #: What a build took on the machine the registry was measured on.
    build_seconds: Optional[float] = None


# ---------------------------------------------------------------------------------------------
# Experiments


@dataclass(frozen=True)
class ExperimentRun(Result):
    root: str
    total: int
    already_done: int
    done: int
    #: (job id, error) of each failed job.
    failed: List[Tuple[str, str]]
    blocked: List[str]
    stopped: bool
    seconds: float = 0.0


@dataclass(frozen=True)
class ReportFiles(Result):
    """What ``pdt report`` wrote."""

    table_md: str
    table_csv: str
    fig2_png: str
    fig2_svg: str
    bars_png: str
    bars_svg: str
    curves: int
    plateau_md: str
    still_rising: List[str]
    paired_md: str
    paired: List[Dict[str, Any]]
    jobs_scored: int
    jobs_with_a_score: int


@dataclass(frozen=True)
class ExperimentSummary(Result):
    """:func:`pdt.experiment.run` (``pdt experiment --json``)."""

    #: None when there was nothing to run (``pdt experiment --report-only``).
    run: Optional[ExperimentRun]
    report: ReportFiles
    message: str
