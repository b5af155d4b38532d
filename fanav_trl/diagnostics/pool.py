"""A fixed random pool of a dataset's D_exp rows: the states and the demonstrations' own actions that the
critic diagnostics and the shield's eps grid are measured on."""

from __future__ import annotations

import os

import numpy as np
import torch

from fanav_trl.keys import ACTION, OBSERVATION

__all__ = ["exp_pool"]


def exp_pool(dataset: str | os.PathLike, pool: int, seed: int | np.random.Generator = 0
             ) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """``(observations [n, D], actions [n, A])`` float32 of ``n = min(pool, |D_exp|)`` D_exp rows of
    ``dataset`` drawn without replacement by ``numpy.random.default_rng(seed)``, in row order (the same
    rows for the same dataset, ``pool`` and ``seed``; a ``Generator`` is used, and advanced, as it is).
    A folder that is no dataset raises :class:`~fanav_trl.learn.data.DatasetError`; one without D_exp rows
    a ``ValueError``."""
    from fanav_trl.learn.data import load_dataset

    exp = load_dataset(dataset).data["exp"]
    n = int(exp.shape[0])
    if n == 0:
        raise ValueError(f"dataset={dataset} holds no D_exp rows")
    idx = torch.from_numpy(np.sort(np.random.default_rng(seed).choice(n, min(int(pool), n), replace=False)))
    return (torch.as_tensor(exp.get(OBSERVATION)[idx]).float().clone(),
            torch.as_tensor(exp.get(ACTION)[idx]).float().clone())
