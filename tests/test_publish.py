"""fanav_trl.publish: the dataset fingerprint and the published-actor record a later sitting reuses."""

from __future__ import annotations

import shutil

import pytest
from conftest import write_micro_dataset

import fanav_trl.publish as publish


def test_dataset_fingerprint_follows_the_rows_not_the_folder(tmp_path):
    a = tmp_path / "a"
    write_micro_dataset(a)
    b = tmp_path / "elsewhere" / "b"
    shutil.copytree(a, b)
    (b / "metadata.json").write_text((b / "metadata.json").read_text().replace("{", "{\"note\": 1, ", 1))
    assert publish.dataset_fingerprint(a) == publish.dataset_fingerprint(b)  # same rows: same fingerprint
    assert len(publish.dataset_fingerprint(a)) == 40
    one = sorted(b.rglob("*.memmap"))[0]
    raw = bytearray(one.read_bytes())
    raw[0] ^= 1
    one.write_bytes(bytes(raw))
    assert publish.dataset_fingerprint(a) != publish.dataset_fingerprint(b)  # one flipped bit in one row
    with pytest.raises(FileNotFoundError, match="not a dataset folder"):
        publish.dataset_fingerprint(tmp_path / "elsewhere" / "nothing")


def test_actors_readme_example_is_relative_to_the_checkout_when_results_is_a_symlink(tmp_path):
    """A checkout whose results folder links elsewhere (a second worktree) still gets a relative example."""
    import torch

    from fanav_trl.learn.models import make_actor, save_actor

    torch.manual_seed(0)
    actor = save_actor(make_actor(40, [0.0, -1.0], [0.5, 1.0], hidden=(8,)), tmp_path / "run" / "actor.pt")
    (tmp_path / "store" / "full").mkdir(parents=True)
    checkout = tmp_path / "checkout"
    (checkout / "results").mkdir(parents=True)
    (checkout / "results" / "full").symlink_to(tmp_path / "store" / "full")
    publish.save_actors(checkout / "results" / "full", {"bc": {0: (actor, 7, None)}}, {"dataset": "x"},
                        name="x", rule="final", robot="turtlebot", root=checkout)
    text = (tmp_path / "store" / "full" / "actors" / "README.md").read_text()
    assert 'load_actor("results/full/actors/bc_seed0.pt")' in text
    assert str(tmp_path) not in text


def test_actors_readme_keeps_the_rows_of_earlier_sittings_with_the_same_fingerprint(tmp_path):
    """Publishing one more seed (compare.py methods=fisor seeds=1) keeps every earlier row of the same
    comparison; a file of another fingerprint, or one whose bytes changed, gets no row."""
    import torch

    from fanav_trl.learn.models import make_actor, save_actor

    def actor(seed):
        torch.manual_seed(seed)
        return save_actor(make_actor(40, [0.0, -1.0], [0.5, 1.0], hidden=(8,)), tmp_path / "runs" / f"a{seed}.pt")

    res, fp, kw = tmp_path / "full", {"dataset": "x"}, dict(name="full", rule="final", robot="turtlebot")
    order = ["bc", "iql_ca", "fisor"]
    publish.save_actors(res, {"iql_ca": {1: (actor(1), 5, None), 0: (actor(0), 7, None)}}, fp, **kw, order=order)
    publish.save_actors(res, {"bc": {0: (actor(2), 3, None)}}, fp, **kw, order=order)
    publish.save_actors(res, {"fisor": {0: (actor(3), 9, None)}}, {"dataset": "other"}, **kw, order=order)
    rows = [r for r in (res / "actors" / "README.md").read_text().splitlines() if r.startswith("| `")]
    assert rows == ["| `fisor_seed0.pt` | fisor | 0 | 9 |"]  # the only run of its fingerprint
    publish.save_actors(res, {"fisor": {1: (actor(4), 11, None)}}, fp, **kw, order=order)
    rows = [r for r in (res / "actors" / "README.md").read_text().splitlines() if r.startswith("| `")]
    assert rows == ["| `bc_seed0.pt` | bc | 0 | 3 |", "| `iql_ca_seed0.pt` | iql_ca | 0 | 7 |",
                    "| `iql_ca_seed1.pt` | iql_ca | 1 | 5 |", "| `fisor_seed1.pt` | fisor | 1 | 11 |"]
    (res / "actors" / "iql_ca_seed1.pt").write_bytes(b"changed")  # no longer the recorded file
    publish.save_actors(res, {"bc": {0: (res / "actors" / "bc_seed0.pt", 3, None)}}, fp, **kw, order=order)
    rows = [r for r in (res / "actors" / "README.md").read_text().splitlines() if r.startswith("| `")]
    assert [r.split("`")[1] for r in rows] == ["bc_seed0.pt", "iql_ca_seed0.pt", "fisor_seed1.pt"]
