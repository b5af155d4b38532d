"""Exports of a dataset folder (D_exp, D_col, timeouts) for other offline-RL tools.

At the top level, not in ``learn/``, because it composes both wings: the dataset of
:mod:`fanav_trl.learn.data` and, from ``sim/``, the gymnasium ids and the robot profile (for the
spaces) -- imported inside the functions, never PyBullet.

* :func:`export_minari` writes a `Minari <https://minari.farama.org>`_ dataset (HDF5): one Minari
  episode per stored episode, in global episode-id order, D_exp, D_col and timeouts together::

      observations   [T+1, D]  the episode's observations, then its last next-observation
      actions        [T, 2]    (v_cmd, w_cmd)
      rewards        [T]       ("next", "reward")
      terminations   [T]       ("next", "terminated")
      truncations    [T]       ("next", "truncated")
      infos          [T+1]     collision, success (at the observation's time; False at the first
                               observation), is_exp, episode_id (the fanav episode id), step (0..T),
                               regime

  The env spec is the gymnasium id ``fanav/SEnv1-v0`` (``SEnv2``/``SEnv3`` when the dataset's config
  names that scenario) with the dataset's robot, so ``minari.load_dataset(id).recover_environment()``
  builds the env wherever ``fanav_trl`` is importable.  Writing never builds the env (the spaces
  come from the robot profile), so exporting never imports PyBullet.
  TorchRL reads the result with ``MinariExperienceReplay(id, batch_size, root=..., download=False,
  load_from_local_minari=True)`` (Minari's folder from ``MINARI_DATASETS_PATH``); each of its rows is
  the same transition as the row of :func:`~fanav_trl.learn.data.load_dataset` with the same
  ``("info", "episode_id")`` and ``("info", "step")``.  TorchRL 0.15.0's first conversion of a Minari
  folder loses the data (``_download_and_preproc`` fills a TensorDict in RAM, then saves it with
  ``memmap_like``, which allocates *empty* memmaps: every row reads back as zeros);
  :func:`minari_replay_buffer` runs that conversion with a copying ``memmap_like``, after which plain
  ``MinariExperienceReplay(id, batch_size, root=root, download=False)`` reads the right rows.
* :func:`export_flat` writes one ``.npz`` in the flat layout of DSRL / OSRL (safe offline RL):
  ``observations``, ``next_observations``, ``actions``, ``rewards``, ``costs`` (= the collision
  flag at t+1), ``terminals``, ``timeouts``, plus ``episode_ids``, ``steps`` and ``is_exp``.

Only :func:`export_minari` and :func:`minari_replay_buffer` need the ``minari`` extra
(``pip install -e .[minari]``); Minari is imported inside them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.metadata
import os
import shutil
import threading
from pathlib import Path
from typing import Any

import numpy as np
import torch
from packaging.version import Version

from fanav_trl.keys import (
    ACTION,
    EPISODE,
    IS_EXP,
    NEXT_COLLISION,
    NEXT_OBSERVATION,
    NEXT_REWARD,
    NEXT_SUCCESS,
    NEXT_TERMINATED,
    NEXT_TRUNCATED,
    OBSERVATION,
    REGIME,
    STEP,
)
from fanav_trl.learn.data import OUTCOMES, DatasetError, episode_slices, load_dataset

__all__ = ["ExportError", "export_minari", "export_flat", "minari_replay_buffer", "CODE_PERMALINK", "INFO_KEYS"]

CODE_PERMALINK = "https://github.com/<owner>/fanav_trl/tree/<commit>"  # placeholder: fill in the published commit
DEFAULT_ENV_ID = "fanav/SEnv1-v0"
INFO_KEYS = ("collision", "success", "is_exp", "episode_id", "step", "regime")
_REQUIRED = (OBSERVATION, ACTION, NEXT_OBSERVATION, NEXT_REWARD, NEXT_TERMINATED, NEXT_TRUNCATED,
             NEXT_SUCCESS, NEXT_COLLISION, IS_EXP, EPISODE, STEP)
_REQUIREMENT_PACKAGES = ("fanav_trl", "gymnasium", "pybullet", "torch", "torchrl", "tensordict", "numpy", "minari")


class ExportError(DatasetError):
    """An export cannot be done; the message (one line) names the problem and the fix."""


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy()


def _episodes(dataset_dir) -> tuple[dict, list[tuple[str, Any]]]:
    """(metadata, [(outcome, [L] TensorDict of one episode, rows by step)]) in episode-id order."""
    ds = load_dataset(dataset_dir)  # DatasetError (one line) for a missing folder or another schema
    layout = ds.metadata["layout"] or {}
    names = [".".join(k) if isinstance(k, tuple) else k for k in _REQUIRED]
    missing = [k for k in names if k not in layout]
    if layout and missing:
        raise ExportError(f"{dataset_dir}: dataset rows lack keys {missing}; recollect it with recipes/collect.py")
    eps = []
    for o in OUTCOMES:
        td = ds.data[o]
        for sl in episode_slices(td):
            e = td[sl].to_tensordict()
            order = torch.argsort(e.get(STEP).reshape(-1))
            eps.append((o, e[order]))
    if not eps:
        raise ExportError(f"{dataset_dir} holds no committed episodes; nothing to export")
    eps.sort(key=lambda p: int(p[1].get(EPISODE)[0]))
    return ds.metadata, eps


def _check_chain(o: str, e) -> None:
    """Minari keeps one observation sequence per episode: next_observation[t] must be observation[t+1]."""
    obs, nxt = e.get(OBSERVATION), e.get(NEXT_OBSERVATION)
    if obs.shape[0] > 1 and not torch.equal(obs[1:], nxt[:-1]):
        t = int(torch.nonzero((obs[1:] != nxt[:-1]).flatten(1).any(1))[0])
        raise ExportError(
            f"episode {int(e.get(EPISODE)[0])} ({o}): next observation at step {t} differs from the observation at "
            f"step {t + 1}; Minari stores one observation sequence per episode, so this dataset cannot be exported"
        )


def _requirements() -> list[str]:
    out = []
    for p in _REQUIREMENT_PACKAGES:
        try:
            # public version: "torch==2.13.0", not "2.13.0+cpu", so a CUDA build satisfies it too
            out.append(f"{p}=={Version(importlib.metadata.version(p)).public}")
        except importlib.metadata.PackageNotFoundError:
            continue
    return out


def _spaces(config: dict, obs_dim: int):
    """Observation and action Box spaces as :class:`fanav_trl.sim.gym.NavGymEnv` builds them (from the
    robot profile, without building the env); unbounded boxes if the profile cannot be read."""
    import gymnasium

    try:
        from fanav_trl.sim.scenario import load_robot

        rob = load_robot(config.get("robot", "turtlebot"))
        b = obs_dim - 4
        lo = np.concatenate([np.zeros(b), [0.0, -1.0, rob.v_min / rob.v_max, -1.0]]).astype(np.float32)
        obs = gymnasium.spaces.Box(lo, np.ones(obs_dim, dtype=np.float32), dtype=np.float32)
        act = gymnasium.spaces.Box(np.array([rob.v_min, -rob.w_max], dtype=np.float32),
                                   np.array([rob.v_max, rob.w_max], dtype=np.float32), dtype=np.float32)
    except Exception:  # a robot file that is gone: keep the export usable, spaces unbounded
        obs = gymnasium.spaces.Box(-np.inf, np.inf, (obs_dim,), dtype=np.float32)
        act = gymnasium.spaces.Box(-np.inf, np.inf, (2,), dtype=np.float32)
    return obs, act


def _env_spec(config: dict, env_id: str | None):
    import gymnasium

    from fanav_trl.sim.gym import ENV_IDS, register_envs

    register_envs()
    if env_id is None:
        by_room = {room: eid for eid, room in ENV_IDS.items()}
        env_id = by_room.get(config.get("scenario"), DEFAULT_ENV_ID)
    try:
        spec = gymnasium.spec(env_id)
    except gymnasium.error.Error as e:
        raise ExportError(
            f"gymnasium env id {env_id!r} is not registered ({e}); use one of {sorted(ENV_IDS)}"
        ) from None
    kwargs = dict(spec.kwargs)
    if "robot" in config:
        kwargs["robot"] = config["robot"]
    return dataclasses.replace(spec, kwargs=kwargs)


@contextlib.contextmanager
def _datasets_path(root):
    if root is None:
        yield
        return
    prev = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if prev is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = prev


def _buffer(mid: int, o: str, e):
    from minari.data_collector.episode_buffer import EpisodeBuffer

    L = e.shape[0]
    obs = np.concatenate([_np(e.get(OBSERVATION)), _np(e.get(NEXT_OBSERVATION)[-1:])], 0).astype(np.float32)
    f = np.zeros(1, dtype=bool)
    infos = {
        "collision": np.concatenate([f, _np(e.get(NEXT_COLLISION)).reshape(L).astype(bool)]),
        "success": np.concatenate([f, _np(e.get(NEXT_SUCCESS)).reshape(L).astype(bool)]),
        "is_exp": np.full(L + 1, o == "exp", dtype=bool),
        "episode_id": np.full(L + 1, int(e.get(EPISODE)[0]), dtype=np.int64),
        "step": np.arange(L + 1, dtype=np.int64),
        "regime": np.full(L + 1, int(e.get(REGIME)[0]) if REGIME in e.keys() else 0, dtype=np.int64),
    }
    return EpisodeBuffer(
        id=mid,
        observations=obs,
        actions=_np(e.get(ACTION)).astype(np.float32),
        rewards=_np(e.get(NEXT_REWARD)).reshape(L).astype(np.float32),
        terminations=_np(e.get(NEXT_TERMINATED)).reshape(L).astype(bool),
        truncations=_np(e.get(NEXT_TRUNCATED)).reshape(L).astype(bool),
        infos=infos,
    )


def export_minari(dataset_dir: str | os.PathLike, dataset_id: str, *, root: str | os.PathLike | None = None,
                  overwrite: bool = False, author: str = "fanav_trl", author_email: str | None = None,
                  code_permalink: str = CODE_PERMALINK, env_id: str | None = None,
                  description: str | None = None):
    """Write the dataset folder ``dataset_dir`` as the Minari dataset ``dataset_id``.

    Args:
        dataset_dir: a folder written by :class:`~fanav_trl.learn.data.DatasetWriter`.
        dataset_id: Minari id, ``(namespace/)name-v<version>`` (e.g. ``"fanav/SEnv1-own-v0"``).
        root: Minari's datasets folder (default: ``MINARI_DATASETS_PATH``, else ``~/.minari/datasets``).
        overwrite: replace a Minari dataset of that id (refused otherwise).
        author, author_email, code_permalink, description: Minari metadata (the permalink
            defaults to a placeholder to replace with the published commit).
        env_id: gymnasium id for the env spec (default from the dataset's scenario, else
            ``fanav/SEnv1-v0``).

    Returns the ``minari.MinariDataset``.  Errors (:class:`ExportError`,
    :class:`~fanav_trl.learn.data.DatasetError`) are one line.
    """
    try:
        import minari  # noqa: F401
        from minari.dataset.minari_dataset import MinariDataset, parse_dataset_id
        from minari.dataset.minari_storage import MinariStorage
        from minari.namespace import create_namespace, list_local_namespaces
        from minari.storage.datasets_root_dir import get_dataset_path
    except ImportError as e:
        raise ExportError(f"export_minari needs minari with HDF5 ({e}); pip install -e .[minari]") from None
    try:
        namespace = parse_dataset_id(dataset_id)[0]
    except ValueError:
        raise ExportError(
            f"malformed Minari id {dataset_id!r}; use (namespace/)name-v<version>, e.g. 'fanav/SEnv1-own-v0'"
        ) from None
    meta, eps = _episodes(dataset_dir)
    for o, e in eps:
        _check_chain(o, e)
    config = meta.get("config", {})
    obs_dim = int(eps[0][1].get(OBSERVATION).shape[-1])
    obs_space, act_space = _spaces(config, obs_dim)
    spec = _env_spec(config, env_id)
    with _datasets_path(root):
        path = Path(get_dataset_path(dataset_id))
        if path.exists():
            if not overwrite:
                raise ExportError(
                    f"Minari dataset {dataset_id!r} exists already at {path}; pass overwrite=True or another id"
                )
            if not (path / "data" / "metadata.json").is_file():
                raise ExportError(
                    f"{path} exists and is not a Minari dataset; refusing to delete it, remove it by hand"
                )
            shutil.rmtree(path)
        if namespace is not None and namespace not in list_local_namespaces():
            create_namespace(namespace)
        (path / "data").mkdir(parents=True)
        try:
            storage = MinariStorage.new(path / "data", observation_space=obs_space, action_space=act_space,
                                        env_spec=spec, data_format="hdf5", jpeg_encoding=False)
            counts = {o: sum(1 for oo, _ in eps if oo == o) for o in OUTCOMES}
            storage.update_metadata({
                "dataset_id": dataset_id,
                "author": {author},
                **({"author_email": {author_email}} if author_email else {}),
                "code_permalink": code_permalink,
                "algorithm_name": str(config.get("kind", "fanav_trl")),
                "description": description or (
                    f"fanav_trl outcome-split demonstrations from {Path(dataset_dir).name}: "
                    f"{counts['exp']} D_exp, {counts['col']} D_col, {counts['timeout']} timeout episodes "
                    f"({meta['counts']['exp']} / {meta['counts']['col']} / {meta['counts']['timeout']} rows); "
                    "infos: collision, success, is_exp, episode_id, step, regime"
                ),
                "minari_version": importlib.metadata.version("minari"),
                "requirements": _requirements(),
            })
            storage.update_episodes([_buffer(i, o, e) for i, (o, e) in enumerate(eps)])
        except BaseException:
            shutil.rmtree(path, ignore_errors=True)
            raise
        return MinariDataset(storage)


_MEMMAP_LIKE_LOCK = threading.Lock()


def minari_replay_buffer(dataset_id: str, batch_size: int, *, root: str | os.PathLike,
                         minari_root: str | os.PathLike | None = None, **kwargs):
    """TorchRL's ``MinariExperienceReplay`` over a *local* Minari dataset (e.g. one written by
    :func:`export_minari`), converting it into TorchRL's memmap cache ``<root>/<dataset_id>`` on first use.

    ``minari_root`` is Minari's datasets folder (default ``MINARI_DATASETS_PATH``, else
    ``~/.minari/datasets``).  TorchRL 0.15.0 saves its conversion with ``TensorDict.memmap_like``
    (empty memmaps), so every row would read back as zeros; during the conversion this function makes
    ``memmap_like`` copy the data (``memmap``), which is also correct for a TorchRL that fills the memmap
    afterwards.  A cache that exists already is opened as is (``download=False``).  Other keyword
    arguments go to ``MinariExperienceReplay``."""
    from tensordict import TensorDict
    from torchrl.data.datasets.minari_data import MinariExperienceReplay

    if (Path(root) / dataset_id).exists():
        return MinariExperienceReplay(dataset_id, batch_size, root=root, download=False, **kwargs)

    def copying_memmap_like(self, prefix=None, copy_existing=False, *, existsok=True, num_threads=0,
                            return_early=False, share_non_tensor=False, robust_key=True, archive=None):
        return self.memmap(prefix, copy_existing=copy_existing, existsok=existsok, num_threads=num_threads,
                           return_early=return_early, share_non_tensor=share_non_tensor, robust_key=robust_key)

    with _MEMMAP_LIKE_LOCK, _datasets_path(minari_root):
        if not (Path(os.environ.get("MINARI_DATASETS_PATH", Path.home() / ".minari" / "datasets")) / dataset_id
                / "data" / "main_data.hdf5").is_file():
            raise ExportError(f"no local Minari dataset {dataset_id!r} (minari_root={minari_root}); run export_minari")
        orig = TensorDict.memmap_like
        TensorDict.memmap_like = copying_memmap_like
        try:
            return MinariExperienceReplay(dataset_id, batch_size, root=root, download=False,
                                          load_from_local_minari=True, **kwargs)
        finally:
            TensorDict.memmap_like = orig


def export_flat(dataset_dir: str | os.PathLike, path: str | os.PathLike) -> Path:
    """Write D_exp, D_col and timeouts as one flat ``.npz`` (DSRL / OSRL layout), rows in episode-id
    order: ``observations``, ``next_observations``, ``actions``, ``rewards``, ``costs`` (collision at
    t+1, float32 0/1), ``terminals``, ``timeouts`` (truncated), ``episode_ids``, ``steps``, ``is_exp``.
    Returns the file's path (``.npz`` is appended if missing); written atomically."""
    from fanav_trl.files import atomic_write

    _, eps = _episodes(dataset_dir)
    cat = {k: [] for k in ("observations", "next_observations", "actions", "rewards", "costs", "terminals",
                           "timeouts", "episode_ids", "steps", "is_exp")}
    for _, e in eps:
        L = e.shape[0]
        cat["observations"].append(_np(e.get(OBSERVATION)).astype(np.float32))
        cat["next_observations"].append(_np(e.get(NEXT_OBSERVATION)).astype(np.float32))
        cat["actions"].append(_np(e.get(ACTION)).astype(np.float32))
        cat["rewards"].append(_np(e.get(NEXT_REWARD)).reshape(L).astype(np.float32))
        cat["costs"].append(_np(e.get(NEXT_COLLISION)).reshape(L).astype(np.float32))
        cat["terminals"].append(_np(e.get(NEXT_TERMINATED)).reshape(L).astype(bool))
        cat["timeouts"].append(_np(e.get(NEXT_TRUNCATED)).reshape(L).astype(bool))
        cat["episode_ids"].append(_np(e.get(EPISODE)).reshape(L).astype(np.int64))
        cat["steps"].append(_np(e.get(STEP)).reshape(L).astype(np.int64))
        cat["is_exp"].append(_np(e.get(IS_EXP)).reshape(L).astype(bool))
    arrays = {k: np.concatenate(v, 0) for k, v in cat.items()}
    out = Path(path)
    if out.suffix != ".npz":
        out = out.with_name(out.name + ".npz")

    def _write(tmp):
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    atomic_write(out, _write)
    return out

