"""``RatioReplayBuffer``: fixed-share mixing of a success (exp) and a collision (col) replay buffer.

Every :meth:`RatioReplayBuffer.sample` returns one TensorDict of exactly ``batch_size`` rows: ``k``
rows from the col buffer and ``batch_size - k`` from the exp buffer (exp rows first), where ``k`` is
``rho * batch_size`` rounded -- stochastically by default (``floor + Bernoulli(frac)``, so
rho = 0.015, B = 256 gives 3 or 4 with mean 3.84) or to the nearest integer (4). Each row's
``is_exp`` entry is (re)written from its source, never trusted from storage.

Why not :class:`torchrl.data.ReplayBufferEnsemble`: it splits a batch equally or gives whole chunks
to randomly drawn owners, so with p = [0.985, 0.015] about 41% of its batches hold no collision row.

Each sub-buffer is sampled through its own sampler with its own batch size (``buffer.sample()``);
the rows it returns go into a small per-source pool from which the exact counts are taken. That
makes any sampler work -- with replacement, :class:`~torchrl.data.SamplerWithoutReplacement` (each
row once per epoch, also when an epoch's last draw is short), prefetching buffers (which always
return their own batch size) -- and keeps storages on any device (the result moves to ``device``).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from fanav_trl.learn.buffers import RatioReplayBuffer, make_buffer
    >>> def rows(n):
    ...     return TensorDict({"observation": torch.randn(n, 4), "action": torch.rand(n, 2),
    ...                        "is_exp": torch.zeros(n, 1, dtype=torch.bool)}, [n])
    >>> rb = RatioReplayBuffer(make_buffer(rows(100)), make_buffer(rows(10)), ratio=0.015,
    ...                        batch_size=256, seed=0)
    >>> batch = rb.sample()
    >>> batch.batch_size, int((~batch["is_exp"]).sum()) in (3, 4)
    (torch.Size([256]), True)
"""

from __future__ import annotations

import math
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import Sampler

from fanav_trl.keys import IS_EXP

__all__ = ["RatioReplayBuffer", "make_buffer"]

_STATE_VERSION = 1
# entries a TensorDictReplayBuffer adds to a sample; not data, not compared, not returned
_SAMPLER_KEYS = {"index", "priority_weight", "_weight"}


def make_buffer(
    data: TensorDictBase,
    *,
    sampler: Sampler | None = None,
    batch_size: int | None = None,
    device: str | torch.device | None = None,
    prefetch: int | None = None,
) -> TensorDictReplayBuffer:
    """An in-memory ``TensorDictReplayBuffer`` (``LazyTensorStorage``) holding the rows of ``data``."""
    if not isinstance(data, TensorDictBase) or data.batch_dims != 1:
        raise ValueError(
            "make_buffer needs a TensorDict with one batch dimension (rows); reshape(-1) it first"
        )
    n = data.shape[0]
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(max(n, 1), device="cpu" if device is None else device),
        sampler=sampler,
        batch_size=batch_size,
        prefetch=prefetch,
    )
    if n:
        rb.extend(data)
    return rb


def _data_keys(buffer) -> set | None:
    """Leaf keys of one stored row (None for an empty buffer)."""
    if buffer is None or len(buffer) == 0:
        return None
    row = buffer[0:1]
    return {k for k in row.keys(True, True) if k not in _SAMPLER_KEYS and k != IS_EXP}


def _storage_device(buffer) -> torch.device:
    dev = getattr(buffer.storage, "device", None)
    if dev in (None, "auto"):
        return torch.device("cpu")
    return torch.device(dev)


class _Source:
    """One sub-buffer plus the pool of rows it returned and that were not used yet."""

    def __init__(self, name: str, buffer, chunk: int):
        self.name = name
        self.buffer = buffer
        own = getattr(buffer, "_batch_size", None) if buffer is not None else None
        # a buffer with its own batch size (needed for prefetch / drop_last) is always asked for it
        self.chunk = None if own is not None else max(int(chunk), 1)
        self.pool: TensorDictBase | None = None

    def take(self, k: int, keys: list) -> TensorDictBase:
        pieces, have = [], 0
        if self.pool is not None and self.pool.shape[0]:
            pieces.append(self.pool)
            have = self.pool.shape[0]
        while have < k:
            got = self.buffer.sample() if self.chunk is None else self.buffer.sample(batch_size=self.chunk)
            got = got.select(*keys)
            if got.shape[0] == 0:
                raise RuntimeError(f"the {self.name} buffer returned an empty sample; check its sampler")
            pieces.append(got)
            have += got.shape[0]
        allrows = pieces[0] if len(pieces) == 1 else torch.cat(pieces, 0)
        out, self.pool = allrows[:k], allrows[k:]
        return out

    def state_dict(self) -> dict:
        rng = getattr(self.buffer, "_rng", None)
        return {
            "rng": None if rng is None else rng.get_state(),
            "sampler": self.buffer.sampler.state_dict(),
            "pool": None if self.pool is None else self.pool.to_dict(),
            "pool_rows": 0 if self.pool is None else int(self.pool.shape[0]),
        }

    def load_state_dict(self, sd: dict) -> None:
        rng = getattr(self.buffer, "_rng", None)
        if sd["rng"] is not None:
            if rng is None:
                raise ValueError(
                    f"state_dict holds an RNG state for the {self.name} buffer but it has no generator; "
                    "build the RatioReplayBuffer with the same seed"
                )
            rng.set_state(sd["rng"])
        self.buffer.sampler.load_state_dict(sd["sampler"])
        if sd["pool"] is None:
            self.pool = None
        else:
            self.pool = TensorDict(sd["pool"], batch_size=[int(sd["pool_rows"])]).to(
                _storage_device(self.buffer)
            )


class RatioReplayBuffer:
    """Mix an exp and a col replay buffer at a fixed collision share per batch (see module doc).

    Args:
        exp_buffer: replay buffer of successful-episode transitions (D_exp).
        col_buffer: replay buffer of collision-episode transitions (D_col); may be ``None`` when
            ``ratio == 0``.
        ratio: collision share rho in [0, 1], or ``"natural"`` for ``len(col) / (len(exp) + len(col))``
            (the union at its natural proportion, as IQL-DM samples it), re-read at every sample.
        batch_size: rows per sample, >= 1.
        rounding: ``"stochastic"`` (unbiased: floor + Bernoulli(frac)) or ``"nearest"``.
        seed: if given, seeds this buffer's rounding generator and gives each sub-buffer its own
            generator (``seed + 1`` for exp, ``seed + 2`` for col; set with ``set_rng``) so that the whole
            sample stream is reproducible and :meth:`state_dict` captures it. If ``None``, the
            sub-buffers keep whatever generator they have (the global torch RNG by default).
        device: device of the returned batch (defaults to the exp storage's device).
        is_exp_key: key of the per-row source tag (bool [1]).

    Exact resume from :meth:`state_dict` needs sub-buffers without prefetch (prefetched batches
    that were drawn but not yet returned are not part of the state).
    """

    def __init__(
        self,
        exp_buffer,
        col_buffer,
        ratio: float | Literal["natural"] = 0.015,
        batch_size: int = 256,
        rounding: Literal["stochastic", "nearest"] = "stochastic",
        *,
        seed: int | None = None,
        device: str | torch.device | None = None,
        is_exp_key: str = IS_EXP,
    ):
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an int >= 1 (got {batch_size!r}); e.g. batch_size=256")
        if rounding not in ("stochastic", "nearest"):
            raise ValueError(f"rounding must be 'stochastic' or 'nearest' (got {rounding!r})")
        if ratio != "natural":
            if (
                isinstance(ratio, bool)
                or not isinstance(ratio, (int, float))
                or not (0.0 <= float(ratio) <= 1.0)
            ):
                raise ValueError(
                    f"ratio (collision share rho) must be in [0, 1] or 'natural' (got {ratio!r}); "
                    "e.g. ratio=0.015"
                )
            ratio = float(ratio)
        n_exp = 0 if exp_buffer is None else len(exp_buffer)
        n_col = 0 if col_buffer is None else len(col_buffer)
        if ratio == "natural":
            if n_exp + n_col == 0:
                raise ValueError(
                    "ratio='natural' needs at least one non-empty buffer; both exp and col are empty"
                )
        else:
            if ratio > 0 and n_col == 0:
                raise ValueError(
                    f"ratio={ratio} > 0 but the col buffer is empty; give it collision rows or use ratio=0"
                )
            if ratio < 1 and n_exp == 0:
                raise ValueError(
                    f"ratio={ratio} < 1 but the exp buffer is empty; give it success rows or use ratio=1"
                )
        exp_keys, col_keys = _data_keys(exp_buffer), _data_keys(col_buffer)
        if exp_keys is not None and col_keys is not None and exp_keys != col_keys:
            only_exp = sorted(map(str, exp_keys - col_keys))
            only_col = sorted(map(str, col_keys - exp_keys))
            raise ValueError(
                f"exp and col buffers hold different keys (only in exp: {only_exp}; "
                f"only in col: {only_col}); "
                "store the same entries in both"
            )
        keys = exp_keys if exp_keys is not None else col_keys
        self._keys = sorted(keys, key=str)
        self.ratio = ratio
        self.batch_size = batch_size
        self.rounding = rounding
        self.is_exp_key = is_exp_key
        self.seed = seed
        ref = exp_buffer if n_exp else col_buffer
        self.device = torch.device(device) if device is not None else _storage_device(ref)
        self._gen = torch.Generator()
        if seed is not None:
            self._gen.manual_seed(int(seed))
            for off, buf in ((1, exp_buffer), (2, col_buffer)):
                if buf is not None:
                    buf.set_rng(torch.Generator(device=_storage_device(buf)).manual_seed(int(seed) + off))
        else:
            self._gen.manual_seed(int(torch.randint(0, 2**62, (1,)).item()))
        self._exp_buffer, self._col_buffer = exp_buffer, col_buffer
        rho0 = self._rho()
        self._exp = _Source("exp", exp_buffer, batch_size - math.floor(rho0 * batch_size))
        self._col = _Source("col", col_buffer, math.ceil(rho0 * batch_size))
        self.last_col_count = 0

    # ------------------------------------------------------------------ sampling
    def _rho(self) -> float:
        if self.ratio != "natural":
            return self.ratio
        n_exp = 0 if self.exp_buffer is None else len(self.exp_buffer)
        n_col = 0 if self.col_buffer is None else len(self.col_buffer)
        return n_col / (n_exp + n_col)

    @property
    def exp_buffer(self):
        return self._exp_buffer

    @property
    def col_buffer(self):
        return self._col_buffer

    def col_count(self, batch_size: int | None = None) -> int:
        """Draw the number of col rows for one batch (advances the rounding generator)."""
        b = self.batch_size if batch_size is None else batch_size
        x = self._rho() * b
        if self.rounding == "nearest":
            k = math.floor(x + 0.5)
        else:
            lo = math.floor(x)
            frac = x - lo
            u = torch.rand((), generator=self._gen).item()
            k = lo + (1 if u < frac else 0)
        return int(min(max(k, 0), b))

    def sample(self, batch_size: int | None = None) -> TensorDictBase:
        """One batch of ``batch_size`` rows: exp rows first, then col rows, ``is_exp`` set per source."""
        b = self.batch_size if batch_size is None else batch_size
        if isinstance(b, bool) or not isinstance(b, int) or b < 1:
            raise ValueError(f"batch_size must be an int >= 1 (got {b!r})")
        k = self.col_count(b)
        parts, tags = [], []
        if b - k:
            parts.append(self._exp.take(b - k, self._keys).to(self.device))
            tags.append(torch.ones(b - k, 1, dtype=torch.bool, device=self.device))
        if k:
            parts.append(self._col.take(k, self._keys).to(self.device))
            tags.append(torch.zeros(k, 1, dtype=torch.bool, device=self.device))
        out = parts[0] if len(parts) == 1 else torch.cat(parts, 0)
        out.set(self.is_exp_key, tags[0] if len(tags) == 1 else torch.cat(tags, 0))
        self.last_col_count = k
        return out

    def __len__(self) -> int:
        return sum(len(s.buffer) for s in (self._exp, self._col) if s.buffer is not None)

    def __repr__(self) -> str:
        n_exp = 0 if self.exp_buffer is None else len(self.exp_buffer)
        n_col = 0 if self.col_buffer is None else len(self.col_buffer)
        return (
            f"RatioReplayBuffer(exp={n_exp} rows, col={n_col} rows, ratio={self.ratio!r}, "
            f"batch_size={self.batch_size}, rounding={self.rounding!r}, device={self.device})"
        )

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        """Rounding-generator, sub-buffer generator, sampler and pool state (tensors and plain data only,
        so ``torch.load(weights_only=True)`` reads it back). Storage contents are not included."""
        return {
            "version": _STATE_VERSION,
            "ratio": self.ratio,
            "batch_size": self.batch_size,
            "rounding": self.rounding,
            "generator": self._gen.get_state(),
            "exp": self._exp.state_dict() if self.exp_buffer is not None else None,
            "col": self._col.state_dict() if self.col_buffer is not None else None,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict.get("version") != _STATE_VERSION:
            raise ValueError(f"unsupported RatioReplayBuffer state version {state_dict.get('version')!r}")
        for name in ("ratio", "batch_size", "rounding"):
            if state_dict[name] != getattr(self, name):
                raise ValueError(
                    f"RatioReplayBuffer state has {name}={state_dict[name]!r} but this buffer has "
                    f"{getattr(self, name)!r}; build it with the same settings"
                )
        self._gen.set_state(state_dict["generator"])
        for src in (self._exp, self._col):
            sd = state_dict[src.name]
            if (sd is None) != (src.buffer is None):
                raise ValueError(
                    f"RatioReplayBuffer state and this buffer disagree on whether a {src.name} buffer exists"
                )
            if sd is not None:
                src.load_state_dict(sd)
