"""The Faces trace banks and the data they are made of, built once per process.

:func:`build_face_data` gives the embeddings and the robot's model, :func:`build_face_banks` the
trace bank of each split (the scenario's data source, :func:`faces_bank`, calls it).

Building the banks and fitting the SVMs are most of the cost of making a Faces env, and every env
of a run (test, validation and training envs of every cell in the same process) asks for the same
data, so data, models and banks are cached on their arguments. An embeddings file is keyed by
its resolved path, size and modification time, so an edited file is reloaded and an unchanged one
is not.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from pathlib import Path

from offbench.envs.faces.config import DEFAULT_SPLIT_SIZES, FaceDataConfig, FacesConfig, cloud_model_name
from offbench.envs.faces.embeddings import FaceEmbeddings, generate_face_embeddings, load_face_embeddings
from offbench.envs.faces.models import CloudSVM, RobotModel
from offbench.envs.faces.streams import check_trace_args, generate_face_traces
from offbench.envs.traces import SPLITS, TraceBank

__all__ = ["build_face_data", "build_face_banks", "faces_bank"]


def _file_key(path: str | Path | None) -> tuple[str, int, int] | None:
    # Path, modification time and size: an edited file is reloaded, an unchanged one is cached.
    if path is None:
        return None
    resolved = Path(path).resolve()
    if not resolved.exists():
        raise ValueError(f"face embeddings file not found: {path}")
    stat = resolved.stat()
    return (str(resolved), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=8)
def _cached_face_data(
    cfg: FaceDataConfig, file_key: tuple[str, int, int] | None
) -> tuple[FaceEmbeddings, RobotModel]:
    data = generate_face_embeddings(cfg) if file_key is None else load_face_embeddings(file_key[0])
    return data, RobotModel.from_config(data, cfg)


@functools.lru_cache(maxsize=8)
def _cached_cloud_svm(cfg: FaceDataConfig, file_key: tuple[str, int, int] | None) -> CloudSVM:
    data, _ = _cached_face_data(cfg, file_key)
    return CloudSVM(data, c=cfg.svm_c, seed=cfg.seed)


def build_face_data(
    cfg: FaceDataConfig | None = None, *, embeddings_path: str | Path | None = None
) -> tuple[FaceEmbeddings, RobotModel]:
    """The face embeddings (generated from ``cfg``, or loaded) and the robot model fitted on them.

    Cached in-process; the returned objects are shared, so do not modify them.

    Args:
        cfg: data and robot parameters (with a file, only the robot's parameters and seed apply).
        embeddings_path: a user's embeddings file (see :func:`load_face_embeddings`).
    """
    return _cached_face_data(cfg or FaceDataConfig(), _file_key(embeddings_path))


@functools.lru_cache(maxsize=4)
def _cached_banks(
    cfg: FaceDataConfig,
    splits: tuple[tuple[str, int], ...],
    horizon: int,
    seed: int,
    file_key: tuple[str, int, int] | None,
    cloud: str,
    segment_mean: float,
    p_seen: float,
    refresh_every: int,
) -> tuple[tuple[str, TraceBank], ...]:
    data, robot = _cached_face_data(cfg, file_key)
    cloud_model = _cached_cloud_svm(cfg, file_key) if cloud == "svm-all" else None
    return tuple(
        (
            name,
            generate_face_traces(
                data, robot, split=name, num_traces=count, horizon=horizon, seed=seed,
                segment_mean=segment_mean, p_seen=p_seen, refresh_every=refresh_every,
                cloud=cloud, cloud_model=cloud_model,
            ),
        )
        for name, count in splits
    )


def build_face_banks(
    cfg: FaceDataConfig | None = None,
    *,
    splits: Mapping[str, int] | None = None,
    horizon: int = FacesConfig.horizon,
    seed: int = 0,
    embeddings_path: str | Path | None = None,
    cloud: str = FacesConfig.cloud,
    segment_mean: float = FacesConfig.segment_mean,
    p_seen: float = FacesConfig.p_seen,
    refresh_every: int = FacesConfig.refresh_every,
) -> dict[str, TraceBank]:
    """Generate (or load) the embeddings, fit the robot and build one trace bank per split.

    Cached in-process on the arguments (and the embeddings file's path, size and modification
    time), so constructing many envs is cheap. The banks are shared between callers: do not modify
    their tensors in place.

    Args:
        cfg: data and robot parameters (default :class:`FaceDataConfig`).
        splits: traces per split, from ``"train"``, ``"val"``, ``"test"`` (default 2000 / 100 / 100).
        horizon: steps per trace.
        seed: seeds the traces (``cfg.seed`` seeds the data and the robot).
        embeddings_path: a user's embeddings file instead of the synthetic data.
        cloud: ``"ground-truth"`` (``"oracle"`` is its old spelling) or ``"svm-all"`` (see
            :func:`generate_face_traces`).
        segment_mean, p_seen, refresh_every: see :func:`sample_face_streams`.

    Returns:
        ``{split: bank}`` in the order of ``splits``.
    """
    cfg = cfg or FaceDataConfig()
    splits = DEFAULT_SPLIT_SIZES if splits is None else splits
    if not splits:
        raise ValueError("splits must name at least one split")
    items = []
    for name, count in splits.items():
        if name not in SPLITS:
            raise ValueError(f"splits keys must be among {SPLITS}, got {name!r}")
        items.append((name, count))
        check_trace_args(name, count, horizon, seed, segment_mean, p_seen, refresh_every)
    # One spelling, so that an old one shares the cached banks of the new.
    cloud = cloud_model_name(cloud)
    banks = _cached_banks(
        cfg, tuple(items), int(horizon), int(seed), _file_key(embeddings_path), cloud,
        float(segment_mean), float(p_seen), int(refresh_every),
    )
    return dict(banks)


def faces_bank(config: FacesConfig, split: str) -> TraceBank:
    """The Faces scenario's data source: the bank of ``split`` that ``config`` describes.

    Args:
        config: the scenario's options (stream, cloud, data seed, embeddings file, bank size).
        split: ``"train"``, ``"val"`` or ``"test"``.

    Returns:
        The (cached, shared) bank of ``config.num_traces`` traces, by default
        :data:`~offbench.envs.faces.config.DEFAULT_SPLIT_SIZES` of ``split``.
    """
    size = config.num_traces if config.num_traces is not None else DEFAULT_SPLIT_SIZES[split]
    banks = build_face_banks(
        FaceDataConfig(seed=config.data_seed),
        splits={split: int(size)},
        horizon=config.horizon,
        seed=config.data_seed,
        segment_mean=config.segment_mean,
        p_seen=config.p_seen,
        refresh_every=config.refresh_every,
        cloud=config.cloud,
        embeddings_path=config.embeddings,
    )
    return banks[split]
