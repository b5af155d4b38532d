"""A comparison's published policies: ``results/<name>/actors/``, and reusing them instead of training again.

``actors/<method>_seed<s>.pt`` is the selected actor of each run (weights only, the format of
:func:`fanav_trl.learn.models.save_actor`; rewritten only when its weights change), ``actors/README.md``
says which step each is and how to load it, and ``actors/selection.json`` records, per file, the
method, seed, step, validation rates, the file's SHA-1 and the **fingerprint** of what produced it:
the dataset's content (:func:`dataset_fingerprint`), every training setting that changes the run
(the run folder's hash inputs plus ``steps``), the robot and the selection rule.

:func:`published_runs` returns the entries whose fingerprint equals the current one and whose file is
unchanged, so a comparison can be run method by method over several sittings, in any clone: a rerun
with more methods trains and selects only the runs that are not published yet, and evaluates the
published ones from their committed files (the datasets and intermediate checkpoints stay out
of git).  An entry of another fingerprint is never reused and never deleted; the next write replaces
it.

Examples:
    >>> import json, tempfile
    >>> from pathlib import Path
    >>> from fanav_trl.learn.models import make_actor, save_actor
    >>> from fanav_trl.publish import published_runs, save_actors
    >>> tmp = Path(tempfile.mkdtemp())
    >>> run = save_actor(make_actor(40, [0.0, -1.0], [0.3, 1.0], hidden=(8, 8)), tmp / "actor_00000010.pt",
    ...                  metadata={"step": 10})
    >>> fp = {"dataset": "abc", "train": {"steps": 10}}
    >>> chosen = {"iql_ca": {0: (run, 10, {"Overall": {"SR": [90.0], "CR": [5.0]}})}}
    >>> files = save_actors(tmp / "res", chosen, fp, name="demo", rule="final actors", robot="turtlebot")
    >>> files
    {'iql_ca_seed0.pt': ('iql_ca', 0, 10)}
    >>> {k: (p.name, st) for k, (p, st, _) in published_runs(tmp / "res", fp).items()}
    {('iql_ca', 0): ('iql_ca_seed0.pt', 10)}
    >>> published_runs(tmp / "res", {**fp, "dataset": "other"})  # another dataset: nothing reusable
    {}
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path

from fanav_trl.files import atomic_write

__all__ = ["ACTORS_README", "dataset_fingerprint", "digest", "file_sha1", "published_runs", "save_actors"]

SELECTION = "selection.json"

ACTORS_README = """# Selected actors of `{name}` ({rule})

Weights only: `torch.load(path, weights_only=True)` gives `format`, `config` (obs_dim, action bounds,
hidden sizes; metadata: method, seed, step) and `state_dict`.  Robot `{robot}`.  `selection.json`:
each file's step, validation rates, SHA-1 and the fingerprint (dataset content, training settings,
selection rule) that a rerun checks before reusing it.

| file | method | seed | step |
|---|---|---|---|
{rows}

```python
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from fanav_trl.learn.models import load_actor
from fanav_trl.sim.env import NavEnv

actor = load_actor("{example}").eval()  # weights_only inside: no code is unpickled
env = NavEnv("SEnv1", robot="{robot}", num_envs=4, seed=0)  # one batched step of 4 robots
with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
    td = env.step(actor(env.reset()))
print(td["action"], td["next", "reward"].squeeze(-1))
```

The paper's evaluation: `python recipes/evaluate.py {example}` (3 trials x 50 tasks per room), or
`fanav_trl.Evaluator(scenarios=["SEnv1", "SEnv2", "SEnv3"], trials=3, tasks=50)(actor).rates`.
"""


def file_sha1(path: str | Path) -> str:
    """SHA-1 of a file's bytes."""
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def dataset_fingerprint(path: str | Path) -> str:
    """SHA-1 of a dataset folder's stored rows: every ``*.memmap`` file's relative path and bytes, in
    order (not ``metadata.json``, which holds creation times and absolute paths).  A collection is a
    function of its seeds and of the numeric kernels (:mod:`fanav_trl.collect`, :mod:`fanav_trl.kernels`),
    so ``recipes/collect.py``, which pins the kernels at AVX2, gives the same fingerprint on any x86-64
    CPU (an AVX-512 and an AVX2 machine gave the same one: results/datasets/SEnv1_200k_rl/README.md)."""
    root = Path(path)
    files = sorted(root.rglob("*.memmap"))
    if not files:
        raise FileNotFoundError(f"{root}: no stored rows (*.memmap); not a dataset folder of recipes/collect.py")
    h = hashlib.sha1()
    for f in files:
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + file_sha1(f).encode())
    return h.hexdigest()


def digest(fingerprint: Mapping) -> str:
    """A short hash of a fingerprint (what ``selection.json`` records)."""
    return hashlib.sha1(json.dumps(fingerprint, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _read(folder: Path) -> dict:
    path = folder / "actors" / SELECTION
    return json.loads(path.read_text()) if path.is_file() else {}


def published_runs(folder: str | Path, fingerprint: Mapping) -> dict:
    """``{(method, seed): (actor file, step, validation rates)}`` of ``folder/actors/`` whose recorded
    fingerprint equals ``fingerprint`` and whose file still has the recorded SHA-1."""
    folder = Path(folder)
    want, out = digest(fingerprint), {}
    for name, e in _read(folder).items():
        path = folder / "actors" / name
        if e.get("fingerprint") == want and path.is_file() and file_sha1(path) == e.get("sha1"):
            out[(e["method"], int(e["seed"]))] = (path, int(e["step"]), e.get("validation"))
    return out


def save_actors(folder: str | Path, chosen: Mapping, fingerprint: Mapping, *, name: str, rule: str,
                robot: str, display=str, root: str | Path | None = None, order=()) -> dict:
    """Publish ``chosen`` (``{method: {seed: (actor file, step or None, validation rates or None)}}``):
    ``actors/<method>_seed<s>.pt`` (copied only when the weights changed; other ``*.pt`` there are kept,
    never deleted), their ``selection.json`` entries and ``actors/README.md`` (``display`` names a method;
    the README's example path is relative to ``root``).  The README's rows are every run published with
    this fingerprint whose file is unchanged (what :func:`published_runs` would reuse): the chosen runs and
    those of earlier sittings, so publishing one more seed keeps the others' rows; methods in the order of
    ``order`` (then in the order first seen), seeds ascending.  Returns ``{file: (method, seed, step)}``
    of the chosen runs."""
    import torch

    from fanav_trl.learn.runfolder import copy_actor

    folder = Path(folder)
    out = folder / "actors"
    out.mkdir(parents=True, exist_ok=True)
    files = {f"{m}_seed{s}.pt": (m, s, st, p, v) for m, per in chosen.items() for s, (p, st, v) in per.items()}
    record, tag = _read(folder), digest(fingerprint)
    for fname, (m, s, st, p, v) in files.items():
        if Path(p).resolve() != (out / fname).resolve():
            copy_actor(p, out / fname)
        if st is None:  # the final actor: its step from the file
            st = int(torch.load(out / fname, weights_only=True)["config"]["metadata"]["step"])
            files[fname] = (m, s, st, p, v)
        record[fname] = {"method": m, "seed": int(s), "step": int(st), "validation": v,
                         "sha1": file_sha1(out / fname), "fingerprint": tag, "settings": dict(fingerprint)}
    atomic_write(out / SELECTION, lambda tmp: Path(tmp).write_text(json.dumps(record, indent=1, sort_keys=True,
                                                                              default=str) + "\n"), durable=False)
    listed = {n: (e["method"], int(e["seed"]), int(e["step"])) for n, e in record.items()
              if e.get("fingerprint") == tag and (out / n).is_file() and file_sha1(out / n) == e.get("sha1")}
    stale = sorted(q.name for q in out.glob("*.pt") if q.name not in listed)
    if stale:
        print(f"[publish] {out} also holds {', '.join(stale)} (kept; another fingerprint or changed: "
              "not in the README)")
    rank = {m: i for i, m in enumerate(dict.fromkeys([*order, *chosen, *(v[0] for v in listed.values())]))}
    rows = "\n".join(f"| `{n}` | {display(m)} | {s} | {st} |"
                      for n, (m, s, st) in sorted(listed.items(), key=lambda kv: (rank[kv[1][0]], kv[1][1])))
    last_method = list(chosen)[-1]
    example = out / next(n for n, v in files.items() if v[0] == last_method)
    if root is not None:  # lexically first (a results folder that is a symlink), then resolved
        for path, base in ((Path(os.path.abspath(example)), Path(os.path.abspath(root))),
                           (example.resolve(), Path(root).resolve())):
            if path.is_relative_to(base):
                example = path.relative_to(base)
                break
    text = ACTORS_README.format(name=name, rule=rule, robot=robot, rows=rows, example=example)
    atomic_write(out / "README.md", lambda tmp: Path(tmp).write_text(text), durable=False)
    return {n: v[:3] for n, v in files.items()}
