"""Outcome-split demonstration datasets on disk: D_exp, D_col and timeouts.

Three pieces, usable on any TensorDict stream that follows the key contract of
:mod:`fanav_trl.keys` (this module never imports the simulator):

* :class:`EpisodeSplitter` consumes collector batches and returns *finished* episodes, each
  classified by how it ended: ``"exp"`` (``("next", "success")`` at the last step),
  ``"col"`` (``("next", "collision")``) or ``"timeout"`` (``("next", "truncated")``).  It keeps the
  running part of every unfinished episode between batches, so an episode that spans several
  collector batches comes out whole.
* :class:`DatasetWriter` appends whole episodes to a dataset folder::

      <path>/metadata.json     schema, config, committed row counts, stats, library versions
      <path>/exp/              tensordict memmap, ``capacity["exp"]`` rows (D_exp)
      <path>/col/              tensordict memmap (D_col)
      <path>/timeout/          tensordict memmap (timeouts: stored, counted, unused by default)

  Crash safety: :meth:`DatasetWriter.add` writes an episode's rows *after* the committed rows;
  :meth:`DatasetWriter.commit` flushes the memmaps (fsync) and then atomically replaces
  ``metadata.json`` (write a temporary file, fsync, ``os.replace``).  Rows beyond the committed
  counts are invisible to readers and are overwritten on the next run, so a process killed at any
  moment (``kill -9`` included) leaves a folder holding exactly the last committed episodes.
* :func:`load_dataset` opens a folder and returns :class:`Datasets` with ``.exp``, ``.col`` and
  ``.timeout`` ``TensorDictReplayBuffer`` s holding exactly the committed rows, and ``.metadata``.

Row layout: one row per transition, every key, dtype and meaning as :mod:`fanav_trl.keys` lists them
(scalars with a trailing ``[1]`` feature dim).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from fanav_trl.files import atomic_write
from fanav_trl.keys import (
    ACTION,
    COLLISION,
    DONE,
    EPISODE,
    GOAL,
    IS_EXP,
    NEXT,
    NEXT_COLLISION,
    NEXT_DONE,
    NEXT_OBSERVATION,
    NEXT_POSE,
    NEXT_REWARD,
    NEXT_SUCCESS,
    NEXT_TERMINATED,
    NEXT_TRUNCATED,
    OBSERVATION,
    POSE,
    REGIME,
    SCAN,
    STEP,
    SUCCESS,
    TERMINATED,
    TRUNCATED,
)

__all__ = [
    "SCHEMA",
    "SCHEMA_VERSION",
    "OUTCOMES",
    "DatasetError",
    "Episode",
    "EpisodeSplitter",
    "DatasetWriter",
    "Datasets",
    "load_dataset",
    "episode_slices",
    "check_dataset",
    "library_versions",
    "row_layout",
    "row_bytes",
]

SCHEMA = "fanav_trl.dataset"
SCHEMA_VERSION = 1
OUTCOMES = ("exp", "col", "timeout")

# keys every collector batch must carry (tensordict nested keys)
REQUIRED_KEYS = (
    OBSERVATION,
    ACTION,
    NEXT_OBSERVATION,
    NEXT_REWARD,
    NEXT_TERMINATED,
    NEXT_TRUNCATED,
    NEXT_DONE,
    NEXT_SUCCESS,
    NEXT_COLLISION,
)
# copied when present
OPTIONAL_KEYS = (POSE, NEXT_POSE, GOAL)
TRAJ_IDS = ("collector", "traj_ids")
MASK = ("collector", "mask")


class DatasetError(ValueError):
    """A dataset folder or a batch is unusable; the message names the problem and the fix."""


def _kstr(key) -> str:
    return key if isinstance(key, str) else ".".join(key)


def library_versions() -> dict[str, str]:
    """Versions of the libraries that wrote a dataset (stored in ``metadata.json``)."""
    import numpy
    import tensordict
    import torchrl

    try:
        import fanav_trl

        fv = fanav_trl.__version__
    except Exception:  # pragma: no cover - package always importable here
        fv = "unknown"
    return {
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "numpy": numpy.__version__,
        "fanav_trl": fv,
    }


# ------------------------------------------------------------------------------------------------
# Episode splitting
# ------------------------------------------------------------------------------------------------
@dataclass
class Episode:
    """One finished episode: ``data`` is a ``[L]`` TensorDict in the row layout (no ``episode`` id
    yet; :class:`DatasetWriter` assigns it), ``outcome`` one of :data:`OUTCOMES`."""

    outcome: str
    data: TensorDictBase
    regime: int
    source: int  # collector traj id (or stream index) the episode came from
    first_batch: int = 0  # index (0-based, per splitter) of the batch holding the episode's first row

    def __len__(self) -> int:
        return int(self.data.shape[0])


class EpisodeSplitter:
    """Turn collector batches into whole, outcome-classified episodes.

    Accepts what :class:`torchrl.collectors.Collector` and ``MultiSyncCollector`` yield: a batch
    of shape ``[..., T]`` (time last: ``[N, T]`` for a batched env, ``[W, N, T]`` stacked over
    workers, or ``[T]`` for a single env), or any reshaping of it (``[N*T]``) as long as
    ``("collector", "traj_ids")`` is present.  With trajectory ids (the collector's default) rows
    are grouped by id, which the collectors keep unique across batches and workers, and frames
    with id ``-1`` (preempted) are skipped.  Without ids, every leading index of a ``[..., T]``
    batch is one env stream, and the layout must stay the same from batch to batch.

    Args:
        keep_scan: also store ``"scan"`` (1080 floats per row).
        regime_key: key (shape ``[1]``, integer) the collection policy writes to say which
            regime produces the episode; the value at the episode's *last* step is stored for
            all its rows (near-miss injection switches regime mid-episode and keeps it).
            Missing key -> regime 0.
        extra_keys: further per-step keys to copy (e.g. ``"injected"``).
    """

    def __init__(self, *, keep_scan: bool = False, regime_key: str = REGIME,
                 extra_keys: Sequence[str | tuple[str, ...]] = ()):
        self.keep_scan = bool(keep_scan)
        self.regime_key = regime_key
        self.extra_keys = tuple(extra_keys)
        self._running: dict[Any, list[TensorDictBase]] = {}
        self._first: dict[Any, int] = {}
        self.batches = 0  # batches consumed so far
        self.finished = {o: 0 for o in OUTCOMES}

    # -- public --------------------------------------------------------------------------------
    @property
    def running_episodes(self) -> int:
        """Episodes started but not finished yet (their rows are held in memory)."""
        return len(self._running)

    @property
    def running_rows(self) -> int:
        return sum(sum(p.shape[0] for p in parts) for parts in self._running.values())

    def running_started_before(self, batch_index: int) -> int:
        """Unfinished episodes whose first row came in a batch with index < ``batch_index``."""
        return sum(1 for k in self._running if self._first[k] < batch_index)

    def clear(self) -> None:
        """Forget all unfinished episodes (e.g. when the collector is restarted)."""
        self._running.clear()
        self._first.clear()

    def add(self, batch: TensorDictBase) -> list[Episode]:
        """Consume one collector batch; return the episodes that finished in it, in the order
        they finished (by time step, then by flat env index) so that the result is
        deterministic for a deterministic collector."""
        if not isinstance(batch, TensorDictBase):
            raise DatasetError(f"EpisodeSplitter.add expects a TensorDict, got {type(batch).__name__}")
        keys = set(batch.keys(include_nested=True, leaves_only=True))
        missing = [_kstr(k) for k in REQUIRED_KEYS if k not in keys]
        if missing:
            raise DatasetError(
                f"collector batch lacks keys {missing}; the env must output them (see fanav_trl.keys)"
            )
        if self.keep_scan and SCAN not in keys:
            raise DatasetError("keep_scan=True but the batch has no 'scan' key; drop keep_scan or add it")
        if batch.ndim == 0:
            raise DatasetError("collector batch has no batch dimension; expected [..., T] or [N*T]")
        rows = self._select(batch, keys)
        self.batches += 1
        has_ids = TRAJ_IDS in keys
        if has_ids:
            ids = batch.get(TRAJ_IDS)
            flat = rows.reshape(-1)
            ids = ids.reshape(-1)
            # time index of each flat row (for the finishing order): position along the last dim
            T = batch.shape[-1]
            tpos = torch.arange(flat.shape[0]) % T
            spos = torch.arange(flat.shape[0]) // T
            valid = ids != -1
            if MASK in keys:
                valid &= batch.get(MASK).reshape(-1).bool()
            return self._add_grouped(flat, ids, valid, tpos, spos)
        if batch.ndim < 2:
            raise DatasetError(
                "a 1-D batch needs ('collector', 'traj_ids') to group rows by episode; keep the "
                "collector's track_traj_ids=True or pass the [N, T] batch unflattened"
            )
        streams = rows.reshape(-1, batch.shape[-1])
        return self._add_streams(streams)

    # -- internals -----------------------------------------------------------------------------
    def _select(self, batch: TensorDictBase, keys: set) -> TensorDictBase:
        want = list(REQUIRED_KEYS) + [k for k in OPTIONAL_KEYS if k in keys] + list(self.extra_keys)
        if self.keep_scan:
            want.append(SCAN)
        missing = [_kstr(k) for k in self.extra_keys if k not in keys]
        if missing:
            raise DatasetError(f"extra_keys {missing} are not in the collector batch; remove them")
        out = batch.select(*want)
        if self.regime_key in keys:
            out.set(REGIME, batch.get(self.regime_key).to(torch.int64).reshape(*batch.shape, 1))
        else:
            out.set(REGIME, torch.zeros(*batch.shape, 1, dtype=torch.int64))
        return out.to_tensordict() if not isinstance(out, TensorDict) else out

    def _finish(self, key, piece: TensorDictBase, out: list, order: list, t: int, s: int) -> None:
        parts = self._running.pop(key, [])
        first = self._first.pop(key, self.batches - 1)
        parts.append(piece)
        data = torch.cat(parts, 0) if len(parts) > 1 else parts[0].clone()
        ep = self._classify(data, key)
        ep.first_batch = first
        out.append(ep)
        order.append((t, s))

    def _keep(self, key, piece: TensorDictBase) -> None:
        if key not in self._running:
            self._running[key] = []
            self._first[key] = self.batches - 1
        self._running[key].append(piece)

    def _classify(self, data: TensorDictBase, source) -> Episode:
        L = data.shape[0]
        nxt = data.get(NEXT)
        done = nxt.get(DONE).reshape(L)
        if done[:-1].any():
            raise DatasetError(
                f"episode from source {source} has done=True before its last step; the collector "
                "batch mixes episodes under one trajectory id (use the collector's traj_ids)"
            )
        succ = bool(nxt.get(SUCCESS)[-1].any())
        coll = bool(nxt.get(COLLISION)[-1].any())
        term = bool(nxt.get(TERMINATED)[-1].any())
        trunc = bool(nxt.get(TRUNCATED)[-1].any())
        if coll:
            outcome = "col"  # a crash counts as a crash even on the goal
        elif succ:
            outcome = "exp"
        elif trunc:
            outcome = "timeout"
        else:
            raise DatasetError(
                f"episode from source {source} ended (done) without success, collision or "
                f"truncation (terminated={term}); the env's done flags are inconsistent"
            )
        if outcome != "timeout" and not term:
            raise DatasetError(
                f"episode from source {source} ended in {outcome} but ('next','terminated') is False; "
                "success and collision must set terminated"
            )
        data.set(STEP, torch.arange(L, dtype=torch.int64).unsqueeze(-1))
        regime = int(data.get(REGIME)[-1].item())
        data.set(REGIME, torch.full((L, 1), regime, dtype=torch.int64))
        data.set(IS_EXP, torch.full((L, 1), outcome == "exp", dtype=torch.bool))
        self.finished[outcome] += 1
        return Episode(outcome=outcome, data=data, regime=regime, source=int(source) if not
                       isinstance(source, tuple) else int(source[1]))

    def _add_grouped(self, flat, ids, valid, tpos, spos) -> list[Episode]:
        out: list[Episode] = []
        order: list[tuple[int, int]] = []
        idx = torch.nonzero(valid).squeeze(-1)
        if idx.numel() == 0:
            return out
        vids = ids[idx]
        perm = torch.sort(vids, stable=True).indices  # groups contiguous, time order kept
        idx = idx[perm]
        uniq, counts = torch.unique_consecutive(vids[perm], return_counts=True)
        done = flat.get(NEXT_DONE).reshape(-1)
        start = 0
        for tid, c in zip(uniq.tolist(), counts.tolist()):
            rows_idx = idx[start:start + c]
            start += c
            d = done[rows_idx]
            piece = flat[rows_idx]
            if d.any():
                last = int(torch.nonzero(d)[0, 0])
                if last != c - 1:
                    raise DatasetError(
                        f"trajectory id {tid} continues after done=True; the collector reuses "
                        "ids across episodes (this is a collector bug or a hand-built batch)"
                    )
                j = rows_idx[-1]
                self._finish(tid, piece, out, order, int(tpos[j]), int(spos[j]))
            else:
                self._keep(tid, piece)
        return self._ordered(out, order)

    def _add_streams(self, streams: TensorDictBase) -> list[Episode]:
        out: list[Episode] = []
        order: list[tuple[int, int]] = []
        done = streams.get(NEXT_DONE).reshape(streams.shape)
        for s in range(streams.shape[0]):
            ends = torch.nonzero(done[s]).squeeze(-1).tolist()
            begin = 0
            for e in ends:
                self._finish(("stream", s), streams[s, begin:e + 1], out, order, e, s)
                begin = e + 1
            if begin < streams.shape[1]:
                self._keep(("stream", s), streams[s, begin:])
        return self._ordered(out, order)

    @staticmethod
    def _ordered(out, order):
        perm = sorted(range(len(out)), key=lambda i: order[i])
        return [out[i] for i in perm]


# ------------------------------------------------------------------------------------------------
# Writing
# ------------------------------------------------------------------------------------------------
def _jsonable(obj):
    """Normalise a config to what JSON gives back (tuples -> lists, paths -> str)."""
    return json.loads(json.dumps(obj, default=str, sort_keys=True))


def _diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        if k not in a or k not in b:
            out.append(f"{prefix}{k}")
        elif isinstance(a[k], dict) and isinstance(b[k], dict):
            out.extend(_diff(a[k], b[k], f"{prefix}{k}."))
        elif a[k] != b[k]:
            out.append(f"{prefix}{k} ({a[k]!r} != {b[k]!r})")
    return out


def _write_json(path: Path, obj: dict, durable: bool = True) -> None:
    text = json.dumps(obj, indent=1, sort_keys=True)
    atomic_write(path, lambda tmp: Path(tmp).write_text(text), durable=durable)


def row_layout(td: TensorDictBase) -> dict[str, dict]:
    """Per key of ``td`` (nested keys joined as in metadata.json), the row shape and dtype."""
    out = {}
    for k in td.keys(include_nested=True, leaves_only=True):
        v = td.get(k)
        out[_kstr(k)] = {"shape": list(v.shape[1:]), "dtype": str(v.dtype).replace("torch.", "")}
    return out


def row_bytes(layout: dict[str, dict]) -> int:
    """Bytes one row of :func:`row_layout` ``layout`` takes in the memmaps."""
    total = 0
    for spec in layout.values():
        n = 1
        for s in spec["shape"]:
            n *= s
        total += n * torch.empty((), dtype=getattr(torch, spec["dtype"])).element_size()
    return total


class DatasetWriter:
    """Append whole episodes to a dataset folder, crash-safely.

    Args:
        path: dataset folder (created if missing).
        config: plain-data description of how the data is produced (scenario, robot profile,
            policy, injection settings, seeds, targets...).  Reopening a folder with a different
            config is refused, so two collections are never mixed.
        capacity: rows reserved per store, e.g. ``{"exp": 180_200, "col": 20_200,
            "timeout": 20_000}``.  An ``exp``/``col`` episode that does not fit raises; timeout
            episodes that do not fit are counted (``dropped``) and not stored.
        durable: fsync data and metadata at each commit (protects against power loss; a killed
            process loses nothing committed even without it).

    The folder is locked (``fcntl.flock``) while a writer holds it.
    """

    def __init__(self, path: str | os.PathLike, config: dict, *, capacity: dict[str, int],
                 durable: bool = True):
        self.path = Path(path)
        self.config = _jsonable(config)
        bad = [k for k in capacity if k not in OUTCOMES]
        if bad or any(int(capacity.get(o, 0)) < 0 for o in OUTCOMES):
            raise DatasetError(f"capacity must map {list(OUTCOMES)} to row counts >= 0, got {capacity}")
        self.capacity = {o: int(capacity.get(o, 0)) for o in OUTCOMES}
        self.durable = durable
        if self.path.exists() and not self.path.is_dir():
            raise DatasetError(f"dataset path {self.path} exists and is not a folder; pick another path")
        meta_path = self.path / "metadata.json"
        if self.path.is_dir() and not meta_path.exists() and any(
            p.name != ".lock" for p in self.path.iterdir()
        ):
            raise DatasetError(
                f"{self.path} is a non-empty folder without metadata.json, not a dataset; "
                "pick an empty or new folder"
            )
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock_fd = self._lock()
        if meta_path.exists():
            try:
                meta = _read_metadata(self.path)
            except DatasetError:
                self._unlock()
                raise
            d = _diff(meta["config"], self.config)
            if d:
                self._unlock()
                raise DatasetError(
                    f"{self.path} holds a dataset with another config (differs in: {', '.join(d)}); "
                    "use a new folder or rerun with the original settings"
                )
            if meta["capacity"] != self.capacity:
                self._unlock()
                raise DatasetError(
                    f"{self.path} was created with capacity {meta['capacity']}, now {self.capacity}; "
                    "use the original capacity or a new folder"
                )
            self.meta = meta
        else:
            now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
            self.meta = {
                "schema": SCHEMA,
                "schema_version": SCHEMA_VERSION,
                "config": self.config,
                "capacity": self.capacity,
                "layout": None,
                "counts": {o: 0 for o in OUTCOMES},
                "episodes": {o: 0 for o in OUTCOMES},
                "dropped": {o: 0 for o in OUTCOMES},
                "next_episode": 0,
                "commits": 0,
                "stats": {},
                "state": {},
                "complete": False,
                "versions": library_versions(),
                "created": now,
                "updated": now,
            }
            _write_json(meta_path, self.meta, durable)
        self._stores: dict[str, TensorDictBase] | None = None
        if self.meta["layout"] is not None:
            self._stores = {o: TensorDict.load_memmap(self.path / o) for o in OUTCOMES}
        # staged (written, not committed) rows and episodes
        self._staged = {o: 0 for o in OUTCOMES}
        self._staged_eps = {o: 0 for o in OUTCOMES}
        self._staged_drop = {o: 0 for o in OUTCOMES}
        self._staged_next = 0

    # -- state ---------------------------------------------------------------------------------
    @property
    def counts(self) -> dict[str, int]:
        """Committed rows per outcome."""
        return dict(self.meta["counts"])

    @property
    def episodes(self) -> dict[str, int]:
        return dict(self.meta["episodes"])

    @property
    def pending(self) -> dict[str, int]:
        """Committed + staged rows per outcome (what :meth:`commit` would make visible)."""
        return {o: self.meta["counts"][o] + self._staged[o] for o in OUTCOMES}

    @property
    def state(self) -> dict:
        """The recipe's resume state, as last committed."""
        return dict(self.meta["state"])

    @property
    def stats(self) -> dict:
        return dict(self.meta["stats"])

    @property
    def complete(self) -> bool:
        return bool(self.meta["complete"])

    # -- allocation ----------------------------------------------------------------------------
    def prepare(self, example: TensorDictBase) -> None:
        """Allocate the three memmaps from an example row layout (a ``[L]`` TensorDict in the row
        layout, e.g. ``Episode.data`` plus ``episode``), after checking free disk space."""
        if self._stores is not None:
            lay = row_layout(self._row_template(example))
            if lay != self.meta["layout"]:
                raise DatasetError(
                    f"rows do not match the layout stored in {self.path}/metadata.json "
                    f"(differ in {_diff(self.meta['layout'], lay)}); use a new folder"
                )
            return
        tmpl = self._row_template(example)
        lay = row_layout(tmpl)
        rows = sum(self.capacity.values())
        need = rows * row_bytes(lay)
        free = shutil.disk_usage(self.path).free
        if need > free:
            raise DatasetError(
                f"not enough disk space for the dataset memmaps in {self.path}: need {need} bytes "
                f"({rows} rows x {row_bytes(lay)} B), {free} bytes free; free space, pick another "
                "folder or lower the target"
            )
        for o in OUTCOMES:
            final = self.path / o
            tmp = self.path / f"{o}.alloc"
            for p in (final, tmp):  # leftovers of an allocation killed before it was recorded
                if p.exists():
                    shutil.rmtree(p)
            tmpl[0].expand(max(self.capacity[o], 1)).memmap_like(prefix=tmp)
            os.replace(tmp, final)
        self.meta["layout"] = lay
        _write_json(self.path / "metadata.json", self.meta, self.durable)
        self._stores = {o: TensorDict.load_memmap(self.path / o) for o in OUTCOMES}

    @staticmethod
    def _row_template(example: TensorDictBase) -> TensorDictBase:
        ex = example[:1].clone() if example.ndim else example.unsqueeze(0).clone()
        ex.set(EPISODE, torch.zeros(1, 1, dtype=torch.int64))
        if STEP not in ex.keys():
            ex.set(STEP, torch.zeros(1, 1, dtype=torch.int64))
        if IS_EXP not in ex.keys():
            ex.set(IS_EXP, torch.zeros(1, 1, dtype=torch.bool))
        if REGIME not in ex.keys():
            ex.set(REGIME, torch.zeros(1, 1, dtype=torch.int64))
        return ex.zero_()  # one row, [1]

    # -- writing -------------------------------------------------------------------------------
    def add(self, episode: Episode) -> bool:
        """Stage one whole episode (written to disk, invisible until :meth:`commit`).

        Returns False when a timeout episode does not fit (counted as dropped)."""
        if episode.outcome not in OUTCOMES:
            raise DatasetError(f"unknown outcome {episode.outcome!r}; expected one of {OUTCOMES}")
        if self._stores is None:
            self.prepare(episode.data)
        o, L = episode.outcome, len(episode)
        at = self.meta["counts"][o] + self._staged[o]
        if at + L > self.capacity[o]:
            if o == "timeout":
                self._staged_drop[o] += 1
                return False
            raise DatasetError(
                f"{o} store of {self.path} is full ({at}/{self.capacity[o]} rows, episode of {L}); "
                "raise capacity or stop adding episodes of this outcome"
            )
        rows = episode.data.clone()
        eid = self.meta["next_episode"] + self._staged_next
        rows.set(EPISODE, torch.full((L, 1), eid, dtype=torch.int64))
        rows.set(IS_EXP, torch.full((L, 1), o == "exp", dtype=torch.bool))
        if STEP not in rows.keys():
            rows.set(STEP, torch.arange(L, dtype=torch.int64).unsqueeze(-1))
        store = self._stores[o]
        try:
            store[at:at + L] = rows.select(*store.keys(include_nested=True, leaves_only=True))
        except KeyError as e:
            raise DatasetError(f"episode rows lack key {e} of the stored layout; use a new folder") from e
        extra = set(rows.keys(True, True)) - set(store.keys(True, True))
        if extra:
            raise DatasetError(
                f"episode rows carry keys {sorted(map(_kstr, extra))} not in the stored layout; "
                "use a new folder"
            )
        self._staged[o] += L
        self._staged_eps[o] += 1
        self._staged_next += 1
        return True

    def commit(self, *, state: dict | None = None, stats: dict | None = None,
               complete: bool | None = None) -> None:
        """Make staged episodes visible: flush the memmaps, then atomically rewrite metadata.json
        with the new counts (and the recipe's ``state`` / ``stats`` if given)."""
        if self.durable and self._stores is not None and any(self._staged.values()):
            for o in OUTCOMES:
                if self._staged[o]:
                    for f in (self.path / o).rglob("*.memmap"):
                        fd = os.open(f, os.O_RDONLY)
                        try:
                            os.fsync(fd)
                        finally:
                            os.close(fd)
        for o in OUTCOMES:
            self.meta["counts"][o] += self._staged[o]
            self.meta["episodes"][o] += self._staged_eps[o]
            self.meta["dropped"][o] += self._staged_drop[o]
        self.meta["next_episode"] += self._staged_next
        self.meta["commits"] += 1
        if state is not None:
            self.meta["state"] = _jsonable(state)
        if stats is not None:
            self.meta["stats"] = _jsonable(stats)
        if complete is not None:
            self.meta["complete"] = bool(complete)
        self.meta["updated"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        self.meta["versions"] = library_versions()
        _write_json(self.path / "metadata.json", self.meta, self.durable)
        self._staged = {o: 0 for o in OUTCOMES}
        self._staged_eps = {o: 0 for o in OUTCOMES}
        self._staged_drop = {o: 0 for o in OUTCOMES}
        self._staged_next = 0

    def discard(self) -> None:
        """Forget staged episodes (their rows are overwritten later)."""
        self._staged = {o: 0 for o in OUTCOMES}
        self._staged_eps = {o: 0 for o in OUTCOMES}
        self._staged_drop = {o: 0 for o in OUTCOMES}
        self._staged_next = 0

    def close(self) -> None:
        """Release the folder lock (staged, uncommitted episodes are dropped)."""
        self.discard()
        self._stores = None
        self._unlock()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- locking -------------------------------------------------------------------------------
    def _lock(self):
        import fcntl

        fd = os.open(self.path / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            raise DatasetError(
                f"{self.path} is being written by another process; wait for it or use another folder"
            ) from e
        return fd

    def _unlock(self):
        fd, self._lock_fd = getattr(self, "_lock_fd", None), None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)


# ------------------------------------------------------------------------------------------------
# Reading
# ------------------------------------------------------------------------------------------------
def _read_metadata(path: Path) -> dict:
    mp = path / "metadata.json"
    if not path.is_dir():
        raise DatasetError(f"dataset folder {path} does not exist; run recipes/collect.py first")
    if not mp.is_file():
        raise DatasetError(f"{path} is not a fanav_trl dataset folder (no metadata.json); check the path")
    try:
        meta = json.loads(mp.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{mp} is not valid JSON ({e}); the folder is damaged, recollect it") from e
    if not isinstance(meta, dict) or meta.get("schema") != SCHEMA:
        got = meta.get("schema") if isinstance(meta, dict) else None
        raise DatasetError(
            f"{mp} is not a fanav_trl dataset (schema {got!r}, expected {SCHEMA!r}); check the path"
        )
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise DatasetError(
            f"{path} has dataset schema version {meta.get('schema_version')!r}, this fanav_trl reads "
            f"version {SCHEMA_VERSION}; recollect it with recipes/collect.py or use a matching fanav_trl"
        )
    for k in ("config", "capacity", "counts", "layout"):
        if k not in meta:
            raise DatasetError(f"{mp} lacks field {k!r}; the folder is damaged, recollect it")
    return meta


@dataclass
class Datasets:
    """What :func:`load_dataset` returns: one ``TensorDictReplayBuffer`` per outcome holding
    exactly the committed rows, and the folder's metadata."""

    exp: Any
    col: Any
    timeout: Any
    metadata: dict
    path: Path
    data: dict[str, TensorDictBase] = field(repr=False, default_factory=dict)

    @property
    def counts(self) -> dict[str, int]:
        return dict(self.metadata["counts"])

    def __getitem__(self, outcome: str):
        return getattr(self, outcome)


def load_dataset(path: str | os.PathLike, *, in_memory: bool = False, batch_size: int | None = None,
                 sampler=None) -> Datasets:
    """Open a dataset folder written by :class:`DatasetWriter`.

    Args:
        path: the folder.
        in_memory: copy the rows into RAM (``LazyTensorStorage``) instead of reading the memmaps
            in place (``TensorStorage`` over the tensordict memmap, zero-copy).
        batch_size, sampler: passed to each ``TensorDictReplayBuffer`` (a fresh sampler instance
            per buffer is made with ``copy.deepcopy`` when one is given).

    ``Datasets.data[o]`` is the ``[count]`` TensorDict behind buffer ``o``.
    """
    import copy

    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer, TensorStorage

    path = Path(path)
    meta = _read_metadata(path)
    bufs, data = {}, {}
    for o in OUTCOMES:
        n = int(meta["counts"][o])
        if meta["layout"] is None:
            if n:
                raise DatasetError(f"{path}: metadata counts {n} {o} rows but no layout; recollect it")
            td = None
        else:
            if not (path / o).is_dir():
                raise DatasetError(f"{path} lacks the {o}/ store named in metadata.json; recollect it")
            full = TensorDict.load_memmap(path / o)
            if n > full.shape[0]:
                raise DatasetError(f"{path}/{o} holds {full.shape[0]} rows, metadata counts {n}; damaged")
            td = full[:n]
        kw = {}
        if batch_size is not None:
            kw["batch_size"] = batch_size
        if sampler is not None:
            kw["sampler"] = copy.deepcopy(sampler)
        if td is None or n == 0:
            storage = LazyTensorStorage(1)
            td_out = td if td is not None else TensorDict({}, [0])
        elif in_memory:
            storage = LazyTensorStorage(n)
            td_out = td.to_tensordict()
        else:
            storage = TensorStorage(td)
            td_out = td
        rb = TensorDictReplayBuffer(storage=storage, **kw)
        if in_memory and n:
            rb.extend(td_out)
        bufs[o], data[o] = rb, td_out
    return Datasets(exp=bufs["exp"], col=bufs["col"], timeout=bufs["timeout"], metadata=meta,
                    path=path, data=data)


def episode_slices(td: TensorDictBase) -> list[slice]:
    """Row slices of the episodes stored in ``td`` (rows of an episode are contiguous)."""
    if td.shape[0] == 0:
        return []
    ep = td.get(EPISODE).reshape(-1)
    change = torch.nonzero(ep[1:] != ep[:-1]).squeeze(-1) + 1
    bounds = [0] + change.tolist() + [ep.shape[0]]
    return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]


def check_dataset(ds: Datasets | str | os.PathLike) -> dict[str, Any]:
    """Verify a dataset's integrity; raise :class:`DatasetError` naming the first violation.

    Checks, per store: every episode's steps are ``0..L-1``, ``done`` only at its last step,
    ``is_exp`` is True exactly in D_exp, D_exp episodes end in success (terminated), D_col ones in
    collision (terminated), timeouts truncated and not terminated, and no episode id appears in two
    stores or twice.  Returns a summary (episodes and rows per store, episode lengths)."""
    if not isinstance(ds, Datasets):
        ds = load_dataset(ds)
    seen: set[int] = set()
    summary: dict[str, Any] = {}
    for o in OUTCOMES:
        td = ds.data[o]
        lens = []
        for sl in episode_slices(td) if td.shape[0] else []:
            e = td[sl]
            L = e.shape[0]
            eid = int(e.get(EPISODE)[0])
            if eid in seen:
                raise DatasetError(f"episode {eid} appears twice ({o}); the dataset is corrupt")
            seen.add(eid)
            if not torch.equal(e.get(STEP).reshape(-1), torch.arange(L)):
                raise DatasetError(f"episode {eid} in {o}: steps are not 0..{L - 1}")
            nxt = e.get(NEXT)
            done = nxt.get(DONE).reshape(-1)
            if done[:-1].any() or not done[-1]:
                raise DatasetError(f"episode {eid} in {o}: done is not set exactly at the last step")
            isexp = e.get(IS_EXP).reshape(-1)
            if bool((isexp != (o == "exp")).any()):
                raise DatasetError(f"episode {eid} in {o}: is_exp is not {o == 'exp'} on every row")
            term = nxt.get(TERMINATED).reshape(-1)
            trunc = nxt.get(TRUNCATED).reshape(-1)
            last_s, last_c = bool(nxt.get(SUCCESS)[-1].any()), bool(nxt.get(COLLISION)[-1].any())
            if term[:-1].any():
                raise DatasetError(f"episode {eid} in {o}: terminated before the last step")
            if o == "exp" and not (last_s and not last_c and term[-1]):
                raise DatasetError(f"episode {eid} in exp does not end in a terminated success")
            if o == "col" and not (last_c and term[-1]):
                raise DatasetError(f"episode {eid} in col does not end in a terminated collision")
            if o == "timeout" and not (trunc[-1] and not term[-1]):
                raise DatasetError(f"episode {eid} in timeout does not end truncated-only")
            lens.append(L)
        summary[o] = {"episodes": len(lens), "rows": int(sum(lens)), "lengths": lens}
        if summary[o]["rows"] != ds.counts[o]:
            raise DatasetError(f"{o}: {summary[o]['rows']} rows in episodes, metadata counts {ds.counts[o]}")
    return summary

