"""fanav_trl.launch: launcher=ray gives launcher=local's numbers and files; a killed piece is retried once.

One local Ray (2 CPUs, no dashboard) serves the whole module.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sys
from pathlib import Path

import pytest
import ray  # (the test extra installs it: pip install -e '.[test]')
import torch
from conftest import load_script, write_micro_dataset  # noqa: E402

from fanav_trl.evaluate import Evaluator, evaluate_checkpoints, load_policy  # noqa: E402
from fanav_trl.launch import (  # noqa: E402
    LocalLauncher,
    RayLauncher,
    check_ray_address,
    evaluate_all,
    evaluate_room,
    make_launcher,
    merge_rooms,
    stack_groups,
    train_runs,
)
from fanav_trl.learn.models import make_actor, save_actor  # noqa: E402
from fanav_trl.learn.training import TrainConfig  # noqa: E402
from fanav_trl.sim.scenario import load_robot  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
import compare  # noqa: E402  (the module tests/test_compare.py imports: one set of its config classes)

evaluate_recipe = load_script("recipes/evaluate.py", "evaluate_recipe")

ROB = load_robot("turtlebot")
KW = dict(scenarios=["SEnv1", "SEnv2"], trials=1, tasks=2, max_steps=15)


@pytest.fixture(scope="module")
def local_ray():
    # on 2 busy cores a raylet can miss the GCS's health checks (default: 5 misses of 10 s), and the node's death
    # ends this process (Ray's driver) with status 1; the memory monitor is off, so only these tests kill workers
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=100 * 2**20,
             _system_config={"health_check_failure_threshold": 60, "health_check_timeout_ms": 30000,
                             "memory_monitor_refresh_ms": 0})
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """D_exp / D_col in the env's observation layout (36 LiDAR bins + 4), 40 + 10 episodes of 8 steps."""
    ds = tmp_path_factory.mktemp("data") / "ds"
    write_micro_dataset(ds)
    return ds


@pytest.fixture(scope="module")
def actors(tmp_path_factory):
    """Two untrained actors (seeds 1, 2) saved as checkpoints."""
    folder = tmp_path_factory.mktemp("actors")
    out = []
    for seed in (1, 2):
        torch.manual_seed(seed)
        actor = make_actor(40, [0.0, -ROB.w_max], [ROB.v_max, ROB.w_max], hidden=(32, 32))
        out.append(save_actor(actor, folder / f"seed_{seed}" / "actor.pt"))
    return out


def same_result(a, b) -> None:
    assert list(a.episodes) == list(b.episodes)
    assert a.rates == b.rates
    for room in a.episodes:
        for k in a.episodes[room].keys():
            assert torch.equal(a.episodes[room][k], b.episodes[room][k]), (room, k)
        assert a.tasks[room] == b.tasks[room]


def same_weights(path_a, path_b) -> None:
    a = torch.load(path_a, weights_only=True)["state_dict"]
    b = torch.load(path_b, weights_only=True)["state_dict"]
    assert len(a) == 6 and a.keys() == b.keys()  # 3 linear layers' weights and biases
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_local_launcher_maps_in_order_and_stack_groups_follow_train_stack():
    assert LocalLauncher().map(divmod, [(7, 2), (9, 4)]) == [(3, 1), (2, 1)]
    cfgs = [TrainConfig(method=m, seed=s) for m, s in [("bc", 0), ("iql_ca", 0), ("iql_so", 1), ("bc", 1)]]
    # the IQL family in one stack (in the order given), then the BC runs
    assert stack_groups(cfgs) == [[1, 2], [0, 3]]


def test_rooms_evaluated_apart_merge_to_one_evaluator_call(actors):
    whole = Evaluator(**KW)(load_policy(actors[0]))
    merged = merge_rooms([evaluate_room(str(actors[0]), room, KW) for room in KW["scenarios"]])
    same_result(merged, whole)
    assert merged.rates["Overall"] == whole.rates["Overall"]
    with pytest.raises(ValueError, match="room 'SEnv1' appears in two parts"):
        merge_rooms([merged, merged])


def test_ray_evaluation_equals_local(local_ray, actors):
    local = evaluate_checkpoints(actors, **KW)
    with make_launcher("ray") as launcher:
        assert launcher.started is False  # the module's Ray is reused, not restarted
        on_ray = evaluate_all(actors, launcher=launcher, **KW)
    assert len(on_ray) == 2
    for a, b in zip(on_ray, local):
        same_result(a, b)


def test_killed_ray_evaluation_task_is_retried_and_counted_once(local_ray, actors, tmp_path):
    attempts = tmp_path / "attempts"
    attempts.mkdir()

    def dies_once(path, room, kwargs):
        # every attempt leaves a file; the first attempt of (seed_1, SEnv2) kills its own worker process
        key = f"{Path(path).parent.name}_{room}"
        n = len(list(attempts.glob(f"{key}.*")))
        (attempts / f"{key}.{n}").touch()
        if key == "seed_1_SEnv2" and n == 0:
            os.kill(os.getpid(), signal.SIGKILL)
        return evaluate_room(path, room, kwargs)

    launcher = RayLauncher(max_retries=1)
    pieces = [(str(p), room, KW) for p in actors for room in KW["scenarios"]]
    parts = launcher.map(dies_once, pieces)
    tries = sorted(p.name for p in attempts.iterdir())
    assert tries == ["seed_1_SEnv1.0", "seed_1_SEnv2.0", "seed_1_SEnv2.1", "seed_2_SEnv1.0", "seed_2_SEnv2.0"]
    assert len(parts) == 4  # one result per piece: the retried piece counted once
    local = evaluate_checkpoints(actors, **KW)
    for k, ref in enumerate(local):
        same_result(merge_rooms(parts[2 * k:2 * k + 2]), ref)
    # a piece that raises is not retried: its own exception, in one line
    with pytest.raises(FileNotFoundError):
        launcher.map(evaluate_room, [(str(tmp_path / "missing.pt"), "SEnv1", KW)])


def test_killed_training_piece_resumes_from_its_checkpoint_without_duplicate_rows(local_ray, dataset, tmp_path):
    def cfgs(root):
        return [TrainConfig(method=m, dataset=str(dataset), run_dir=str(root / m), steps=20, steps_per_epoch=10,
                            checkpoint_every=1, log_every=10, batch_size=32, hidden=(32, 32), fused=True,
                            action_low=(ROB.v_min, -ROB.w_max), action_high=(ROB.v_max, ROB.w_max))
                for m in ("iql_ca", "iql_so")]

    attempts = tmp_path / "attempts"

    def dies_at_step_15(cfgs, data, stack):
        # the first attempt kills its worker after step 10's checkpoint and logged row
        from fanav_trl.learn.data import load_dataset
        from fanav_trl.learn.training import train_stack

        first = not attempts.exists()
        attempts.mkdir(exist_ok=True)
        (attempts / str(len(list(attempts.iterdir())))).touch()

        def callback(step, losses):
            if first and step == 15:
                os.kill(os.getpid(), signal.SIGKILL)

        return train_stack(cfgs, load_dataset(data), callback=callback)

    reference = train_runs(cfgs(tmp_path / "ref"))  # in this process, uninterrupted
    (results,) = RayLauncher(max_retries=1).map(dies_at_step_15, [(cfgs(tmp_path / "ray"), str(dataset), True)])
    assert sorted(p.name for p in attempts.iterdir()) == ["0", "1"]
    assert [(r.step, r.resumed_from) for r in results] == [(20, 10), (20, 10)]
    for ref, got in zip(reference, results):
        same_weights(ref.actor_path, got.actor_path)
        for name in ("loss_actor", "loss_value", "loss_qvalue"):  # each logged step once, the same values
            rows = (Path(got.run_dir) / "logs" / "scalars" / f"{name}.csv").read_text().split()
            assert rows == (Path(ref.run_dir) / "logs" / "scalars" / f"{name}.csv").read_text().split()
            assert [r.split(",")[0] for r in rows] == ["10", "20"]


def _micro(tmp_path, dataset, tag, *extra):
    return ["budget=demo", f"name={tmp_path / tag}", f"dataset={dataset}", f"run_root={tmp_path / tag / 'runs'}",
            "train.steps=20", "train.steps_per_epoch=10", "train.log_every=10", "train.batch_size=32",
            "train.hidden=32,32", "eval.trials=1", "eval.tasks=2", "eval.max_steps=15", "n_boot=200",
            "select=validation", "select_rooms=SEnv1", "select_tasks=2", *extra]


def _numbers(folder: Path) -> dict:
    """summary.json without its timings, with the run folders relative to the launcher's own tree."""
    s = json.loads((folder / "summary.json").read_text())
    for k in ("timings", "eval_seconds_per_room", "name"):
        s.pop(k)
    s["sittings"] = [{k: v for k, v in x.items() if k in ("trained", "reused", "selection_episodes")}
                     for x in s["sittings"]]
    return json.loads(json.dumps(s).replace(str(folder), "TREE"))


def test_compare_on_ray_gives_local_numbers_and_files(local_ray, dataset, tmp_path):
    assert compare.main(_micro(tmp_path, dataset, "local")) == 0
    assert compare.main(_micro(tmp_path, dataset, "ray", "launcher=ray")) == 0
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    assert _numbers(on_ray) == _numbers(local)
    sel = json.loads((on_ray / "summary.json").read_text())["selection"]
    assert set(sel) == {"BC", "IQL-DM", "IQL-SO", "IQL-CA"} and all(v["0"]["step"] in (10, 20) for v in sel.values())
    for f in ("table.csv", "table_ci.csv", "paired.csv", "episodes.json"):
        assert (on_ray / f).read_bytes() == (local / f).read_bytes(), f
    # the training pieces wrote the same run folders: the same final actors, bit for bit
    for m in ("bc", "iql_dm", "iql_so", "iql_ca"):
        same_weights(local / "runs" / m / "seed_0" / "actor.pt", on_ray / "runs" / m / "seed_0" / "actor.pt")


def test_evaluate_recipe_on_ray_writes_local_files(local_ray, actors, tmp_path):
    run = actors[0].parent.parent
    opts = {**evaluate_recipe.DEFAULTS, "rooms": "SEnv1,SEnv2", "trials": 1, "tasks": 2, "max_steps": 15}
    evaluate_recipe.evaluate(str(run), {**opts, "out": str(tmp_path / "local")})
    evaluate_recipe.evaluate(str(run), {**opts, "out": str(tmp_path / "ray"), "launcher": "ray"})
    for f in ("table.csv", "table.md", "seed_1_rates.csv", "seed_2_rates.csv"):
        assert (tmp_path / "ray" / f).read_bytes() == (tmp_path / "local" / f).read_bytes(), f
    run_json = json.loads((tmp_path / "ray" / "run.json").read_text())
    assert run_json["command"].endswith("launcher=ray")


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_or_malformed_ray_address_is_one_line(local_ray, dataset, tmp_path):
    port = _closed_port()
    with pytest.raises(ValueError, match=rf"no Ray head answers there .*`ray start --head --port={port}`") as e:
        check_ray_address(f"127.0.0.1:{port}", timeout=2)
    assert "\n" not in str(e.value)
    with pytest.raises(SystemExit, match="compare.py: ray.address=127.0.0.1:.*: no Ray head answers") as e:
        compare.main(_micro(tmp_path, dataset, "bad", "launcher=ray", f"ray.address=127.0.0.1:{port}"))
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="expected host:port of a Ray head"):
        make_launcher("ray", address="nohost")
    with pytest.raises(SystemExit, match="launcher='slurm': use local or ray"):
        compare.main(_micro(tmp_path, dataset, "bad", "launcher=slurm"))
    check_ray_address("")  # empty: a local Ray


# ---------------------------------------------------------------------------------------- collection
import fanav_trl.collect as collect_lib  # noqa: E402
from fanav_trl.learn.data import OUTCOMES, load_dataset  # noqa: E402
from fanav_trl.segments import denormals_flushed  # noqa: E402

DEMO = Path(__file__).resolve().parents[1] / "results" / "demonstrator" / "demonstrator.pt"
# the committed demonstrator at its default noise, no injection: segments of 600 frames, 900 rows
NATURAL = ["policy=demonstrator", f"demonstrator={DEMO}", "total=900", "num_envs=4", "frames_per_batch=25",
           "segment=600", "seed=5", "progress=false"]
# the clean PlannerExpert with near-miss injection (p_arm adapted segment by segment)
NEAR_MISS = ["policy=expert", "inject=near_miss", "noise=none", "total=800", "num_envs=4", "frames_per_batch=25",
             "segment=300", "seed=3", "progress=false"]


def _parse(out, settings, *extra):
    from fanav_trl.config import parse_config

    return parse_config(collect_lib.CollectConfig, [f"out={out}", *settings, *extra])


def same_collection(a, b) -> None:
    """Two dataset folders hold the same rows, in the same order, and the same counts and stats."""
    da, db = load_dataset(a), load_dataset(b)
    assert da.counts == db.counts
    for o in OUTCOMES:
        ta, tb = da.data[o], db.data[o]
        assert set(ta.keys(True, True)) == set(tb.keys(True, True))
        for k in ta.keys(True, True):
            assert torch.equal(ta[k], tb[k]), (o, k)
    ma, mb = (json.loads((Path(p) / "metadata.json").read_text()) for p in (a, b))
    for m in (ma, mb):
        m["stats"].pop("seconds")
    assert ma["stats"] == mb["stats"] and ma["config"] == mb["config"] and ma["state"] == mb["state"]


def test_collection_on_ray_gives_local_rows_and_a_killed_segment_is_retried(local_ray, tmp_path, monkeypatch):
    collect_lib.run(_parse(tmp_path / "local", NATURAL))
    attempts = tmp_path / "attempts"
    attempts.mkdir()

    def dies_once(cfg, segment, p_arm):
        # every attempt leaves a file; the first attempt of segment 1 kills its own worker process
        n = len(list(attempts.glob(f"{segment}.*")))
        (attempts / f"{segment}.{n}").touch()
        if segment == 1 and n == 0:
            os.kill(os.getpid(), signal.SIGKILL)
        return collect_lib.simulate_segment(cfg, segment, p_arm)

    class Dying(RayLauncher):
        def submit(self, fn, args, **kw):
            return super().submit(dies_once, args, **kw)

    # begun here (one segment), resumed on Ray: launcher and in_flight are not part of the dataset's identity
    collect_lib.run(_parse(tmp_path / "ray", NATURAL, "max_segments=1"))
    # as open_launcher builds it: the workers in this process's float mode (else every segment is refused)
    monkeypatch.setattr(collect_lib, "open_launcher",
                        lambda cfg: Dying(max_retries=1, flush_denormal=denormals_flushed()))
    meta = collect_lib.run(_parse(tmp_path / "ray", NATURAL, "launcher=ray", "in_flight=2"))
    assert meta["complete"]
    same_collection(tmp_path / "ray", tmp_path / "local")
    segments = meta["state"]["segment"]
    assert segments >= 2  # segment 0 here, then 1 (killed once) on Ray, two at a time
    tries = sorted(p.name for p in attempts.iterdir())
    # segment 1 ran twice (killed, retried), every later stored segment once, segment 0 never on Ray (committed);
    # at most one segment simulated past the end (cancelled)
    assert "1.0" in tries and "1.1" in tries and not any(t.startswith("0.") for t in tries)
    assert {f"{k}.0" for k in range(1, segments)} <= set(tries)
    assert len(tries) - segments in (0, 1), tries


def test_segment_from_other_kernels_or_bad_launcher_is_refused_in_one_line(local_ray, tmp_path):
    cfg = _parse(tmp_path / "ds", NEAR_MISS, "total=100")
    src = collect_lib.AheadSegments(cfg, LocalLauncher())
    flushed = denormals_flushed()
    src.environment["kernels"]["aten"] = "OTHER"  # as if this driver computed with other ATen kernels
    src.environment["flush_denormal"] = not flushed  # and in the other float mode
    with pytest.raises(SystemExit, match=rf"^\[collect\] segment 0 was simulated in another environment than "
                                         rf"this process's \(differs in: flush_denormal \({flushed} != "
                                         rf"{not flushed}\), kernels.aten \('.*' != 'OTHER'\)\)") as e:
        src.take(0, cfg.p_arm)
    assert "\n" not in str(e.value)
    with pytest.raises(SystemExit, match="launcher='slurm': use local or ray"):
        collect_lib.run(_parse(tmp_path / "bad", NEAR_MISS, "launcher=slurm"))
    with pytest.raises(SystemExit, match=r"^\[collect\] workers=3: a segment is one task of 3 CPUs on one node, and "
                                         r"the largest Ray node has 2; lower workers") as e:
        collect_lib.run(_parse(tmp_path / "big", NEAR_MISS, "launcher=ray", "workers=3"))
    assert "\n" not in str(e.value) and ray.is_initialized()  # refused before any task; the module's Ray kept
    with pytest.raises(SystemExit, match="in_flight=-1 must be >= 0"):
        collect_lib.run(_parse(tmp_path / "bad", NEAR_MISS, "in_flight=-1"))
    assert not (tmp_path / "bad").exists()


def test_comparison_collects_on_the_drivers_ray_under_the_kernel_pin(local_ray, tmp_path, monkeypatch):
    """compare.py's collection stage with launcher=ray: a pinned child process joins the driver's Ray, whose
    workers compute under fanav_trl.kernels.PIN (this process is not pinned): the rows of a local collection.
    With near-miss injection one segment runs at a time."""
    from fanav_trl import protocol
    from fanav_trl.kernels import PIN, SWITCH

    for k in (*PIN, SWITCH):
        monkeypatch.delenv(k, raising=False)
    settings = ["collect.policy=expert", "collect.noise=none", "collect.inject=near_miss", "collect.total=300",
                "collect.num_envs=2", "collect.segment=200", "collect.seed=3", "collect.progress=false"]
    _, local = protocol.stage_data(compare.load_config([f"data_dir={tmp_path / 'local'}", *settings]))
    launcher = RayLauncher()
    src = collect_lib.AheadSegments(_parse(tmp_path / "x", NEAR_MISS, "launcher=ray", "in_flight=4"), launcher)
    assert src.window == 1  # near-miss injection: the next segment's p_arm depends on this one's rows
    src.flight.clear()  # nothing submitted; the launcher stays open for the stage below
    _, on_ray = protocol.stage_data(compare.load_config([f"data_dir={tmp_path / 'ray'}", *settings]), launcher)
    assert on_ray["complete"] and on_ray["stats"]["kernels"]["mkl_cbwr"] == "AVX2"
    same_collection(tmp_path / "ray", tmp_path / "local")
    assert ray.is_initialized()  # the child left the driver's Ray running
