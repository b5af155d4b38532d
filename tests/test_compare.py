"""recipes/compare.py on a micro budget: tiny dataset, tens of updates, 1 seed, 2 tasks per room."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import pytest
import yaml
from conftest import write_micro_dataset

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

import compare  # noqa: E402

from fanav_trl import evaluate  # noqa: E402
from fanav_trl.learn.runfolder import actor_files_equal  # noqa: E402


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A D_exp / D_col folder in the env's observation layout (40 = 36 LiDAR bins + 4), 8-step episodes."""
    ds = tmp_path_factory.mktemp("data") / "ds"
    write_micro_dataset(ds)
    return ds


def micro(tmp_path, dataset, *extra):
    return [f"name={tmp_path / 'res'}", f"dataset={dataset}", f"run_root={tmp_path / 'runs'}",
            "train.steps=20", "train.steps_per_epoch=10", "train.log_every=10", "train.batch_size=32",
            "train.hidden=32,32", "eval.trials=1", "eval.tasks=2", "eval.max_steps=15", "n_boot=200",
            "select_tasks=2", *extra]


@pytest.fixture
def eval_calls(monkeypatch):
    """Every evaluation that is not read from the cache: ``(actor paths, evaluator settings)`` per call."""
    calls = []
    real = evaluate.evaluate_checkpoints

    def counting(paths, **kw):
        calls.append(([Path(p) for p in paths], kw))
        return real(paths, **kw)

    monkeypatch.setattr(evaluate, "evaluate_checkpoints", counting)
    return calls


def file_states(root: Path) -> dict:
    """``{actor file: (inode, mtime in ns, bytes)}`` of every ``*.pt`` under ``root`` but checkpoints."""
    return {p: (p.stat().st_ino, p.stat().st_mtime_ns, p.read_bytes()) for p in sorted(root.glob("**/*.pt"))
            if "checkpoints" not in p.parts}


def test_compare_micro_budget_writes_table_iii_shaped_files(tmp_path, dataset, eval_calls):
    argv = micro(tmp_path, dataset, "select=validation")
    assert compare.main(argv) == 0
    # selection: 4 runs x 2 snapshots (steps 10, 20) x 2 validation tasks of SEnv1, then the 4 selected
    # policies on the evaluation trials; the selection never ran an evaluation trial
    val = [(paths, kw) for paths, kw in eval_calls if kw["split"] == "validation"]
    trials = [(paths, kw) for paths, kw in eval_calls if kw["split"] == "trials"]
    assert len(val) + len(trials) == len(eval_calls)
    assert sorted(p.name for paths, _ in val for p in paths) == ["actor_00000010.pt"] * 4 + ["actor_00000020.pt"] * 4
    assert all((kw["scenarios"], kw["trials"], kw["tasks"]) == (["SEnv1"], 1, 2) for _, kw in val)
    assert sum(len(paths) for paths, _ in trials) == 4
    out = tmp_path / "res"
    for f in ("table.csv", "table.md", "table_ci.csv", "table_ci.md", "table_with_paper.csv", "paired.csv",
              "paired.md", "fig5_SEnv3.png", "tradeoff.png", "episodes.json", "summary.json", "config.yaml",
              "command.txt"):
        assert (out / f).is_file(), f
    rows = list(csv.DictReader(open(out / "table.csv")))
    assert [(r["method"], r["metric"]) for r in rows] == [
        (m, k) for m in ("BC", "IQL-DM", "IQL-SO", "IQL-CA") for k in ("SR", "CR", "TR")]
    assert list(rows[0]) == ["method", "metric"] + [f"{r}_{s}" for r in ("SEnv1", "SEnv2", "SEnv3", "Overall")
                                                      for s in ("mean", "std")]
    for m in ("BC", "IQL-DM", "IQL-SO", "IQL-CA"):  # every room's SR + CR + TR = 100 %
        per = {r["metric"]: r for r in rows if r["method"] == m}
        for room in ("SEnv1", "SEnv2", "SEnv3", "Overall"):
            total = sum(float(per[k][f"{room}_mean"]) for k in ("SR", "CR", "TR"))
            assert total == pytest.approx(100.0, abs=0.02)
            # 1 seed x 1 trial x 2 tasks: every per-room rate is 0, 50 or 100 %
            if room != "Overall":
                assert all(float(per[k][f"{room}_mean"]) in (0.0, 50.0, 100.0) for k in per)
    # the caption names the room files the columns are
    import hashlib
    digest = hashlib.sha256((compare.ROOT / "envs" / "SEnv3.yaml").read_bytes()).hexdigest()[:12]
    assert f"SEnv3 = `envs/SEnv3.yaml` (sha256 {digest})" in (out / "table.md").read_text()
    # the paper's rows sit beside ours
    paper = [r["method"] for r in csv.DictReader(open(out / "table_with_paper.csv"))]
    assert paper[:6] == ["BC (ours)"] * 3 + ["BC (paper)"] * 3
    ci = list(csv.DictReader(open(out / "table_ci.csv")))
    assert len(ci) == 12 and all(float(r["SEnv1_lo"]) <= float(r["SEnv1_mean"]) <= float(r["SEnv1_hi"]) for r in ci)
    paired = list(csv.DictReader(open(out / "paired.csv")))
    # vs BC: 3 methods; vs IQL-SO: IQL-DM, IQL-CA; vs IQL-CA: IQL-DM; x (SR, CR) x (3 rooms + Overall)
    assert len(paired) == (3 + 2 + 1) * 2 * 4
    assert sorted({(r["method"], r["baseline"]) for r in paired}) == [
        ("IQL-CA", "BC"), ("IQL-CA", "IQL-SO"), ("IQL-DM", "BC"), ("IQL-DM", "IQL-CA"), ("IQL-DM", "IQL-SO"),
        ("IQL-SO", "BC")]
    # episodes: 2 tasks per room per method, outcome flags consistent with the table
    eps = json.loads((out / "episodes.json").read_text())
    sr1 = 100 * sum(eps["BC"]["0"]["SEnv1"]["success"][0]) / 2
    assert sr1 == float(next(r for r in rows if r["method"] == "BC" and r["metric"] == "SR")["SEnv1_mean"])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["select"] == "validation" and summary["selection_episodes"] == 4 * 2 * 2
    sel = summary["selection"]["IQL-CA"]["0"]
    assert sel["step"] in (10, 20) and Path(sel["actor"]) == out / "actors" / "iql_ca_seed0.pt"
    # the selected policies, copied to results/<name>/actors/ (what the evaluation trials ran)
    assert sorted(p.name for p in (out / "actors").iterdir() if ".eval_" not in p.name) == [
        "README.md", "bc_seed0.pt", "iql_ca_seed0.pt", "iql_dm_seed0.pt", "iql_so_seed0.pt", "selection.json"]
    for display, per in summary["selection"].items():
        m = next(k for k, v in summary["actors"].items() if v["method"] == display)
        assert summary["actors"][m]["step"] == per["0"]["step"]
        method = summary["actors"][m]["method"].lower().replace("-", "_")
        assert actor_files_equal(out / "actors" / m,
                                 tmp_path / "runs" / method / "seed_0" / "actors" / f"actor_{per['0']['step']:08d}.pt")
    # validation tasks and evaluation tasks are disjoint
    val_tasks = {tuple(t.as_list()) for r in evaluate.evaluate_checkpoints(val[0][0][:1], **val[0][1])
                 for t in r.tasks["SEnv1"]}
    trial_tasks = {tuple(t.as_list()) for r in evaluate.evaluate_checkpoints(trials[0][0][:1], **trials[0][1])
                   for t in r.tasks["SEnv1"]}
    assert len(val_tasks) == 2 and len(trial_tasks) == 2 and not val_tasks & trial_tasks
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["train"]["steps"] == 20 and cfg["eval"]["tasks"] == 2
    assert cfg["collect"].startswith(f"not used: dataset={dataset} was given")  # not settings that were never applied
    assert (out / "command.txt").read_text().startswith("python recipes/compare.py name=")

    # rerun: training resumes as finished, no actor file is rewritten, every evaluation comes from the cache
    before, files = (out / "table.csv").read_text(), file_states(tmp_path)
    assert len(files) == 4 * 3 + 4  # per run: 2 snapshots + actor.pt; results/<name>/actors: 4
    eval_calls.clear()
    assert compare.main(argv) == 0
    assert (out / "table.csv").read_text() == before
    assert eval_calls == [] and file_states(tmp_path) == files


def test_rerun_of_final_actors_keeps_them_and_their_cached_evaluations(tmp_path, dataset, eval_calls):
    """select=final publishes each run's actor.pt and evaluates the copy: a rerun must leave both alone."""
    argv = micro(tmp_path, dataset, "select=final", "methods=bc,iql_ca")
    assert compare.main(argv) == 0
    assert sorted(p.name for paths, _ in eval_calls for p in paths) == ["bc_seed0.pt", "iql_ca_seed0.pt"]
    files = file_states(tmp_path)
    assert sorted(p.name for p in files) == ["actor.pt"] * 2 + ["actor_00000010.pt"] * 2 + ["actor_00000020.pt"] * 2 + [
        "bc_seed0.pt", "iql_ca_seed0.pt"]
    eval_calls.clear()
    assert compare.main(argv) == 0
    assert eval_calls == [] and file_states(tmp_path) == files
    summary = json.loads((tmp_path / "res" / "summary.json").read_text())
    assert summary["selection_episodes"] == 0
    assert summary["actors"] == {"bc_seed0.pt": {"method": "BC", "seed": 0, "step": 20},
                                 "iql_ca_seed0.pt": {"method": "IQL-CA", "seed": 0, "step": 20}}


def test_the_peer_methods_run_in_a_comparison_paired_with_bc_and_iql_ca(tmp_path, dataset):
    """methods=bc,iql_ca,fisor,dwbc: FISOR-style and DWBC get table rows, published actors, and paired
    differences against BC and against IQL-CA (issue 16's rows)."""
    assert compare.main(micro(tmp_path, dataset, "select=final", "methods=bc,iql_ca,fisor,dwbc")) == 0
    out = tmp_path / "res"
    assert [r["method"] for r in csv.DictReader(open(out / "table.csv"))][::3] == ["BC", "IQL-CA", "FISOR-style",
                                                                                  "DWBC"]
    assert {p.name for p in (out / "actors").glob("*.pt")} == {"bc_seed0.pt", "iql_ca_seed0.pt", "fisor_seed0.pt",
                                                                "dwbc_seed0.pt"}
    paired = list(csv.DictReader(open(out / "paired.csv")))
    assert sorted({(r["method"], r["baseline"]) for r in paired}) == [
        ("DWBC", "BC"), ("DWBC", "IQL-CA"), ("FISOR-style", "BC"), ("FISOR-style", "IQL-CA"), ("IQL-CA", "BC")]
    assert len(paired) == 5 * 2 * 4  # pairs x (SR, CR) x (3 rooms + Overall)


def test_a_sitting_stopped_before_its_tables_leaves_the_last_tables_settings(tmp_path, dataset, monkeypatch):
    """config.yaml / command.txt describe the tables beside them: a later sitting that stops while
    training (a session ending) must not replace them with its own command."""
    out = tmp_path / "res"
    assert compare.main(micro(tmp_path, dataset, "select=final", "methods=bc")) == 0
    pair = (out / "config.yaml").read_text(), (out / "command.txt").read_text()
    assert "methods=bc" in pair[1] and yaml.safe_load(pair[0])["methods"] == ["bc"]

    def stopped(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(compare, "stage_train", stopped)
    with pytest.raises(KeyboardInterrupt):
        compare.main(micro(tmp_path, dataset, "select=final", "methods=bc,iql_so"))
    assert ((out / "config.yaml").read_text(), (out / "command.txt").read_text()) == pair


def test_method_by_method_sittings_reuse_published_actors_on_a_new_machine(tmp_path, dataset, eval_calls):
    """Sitting 1 trains and publishes BC; sitting 2, on a machine without sitting 1's run folders and eval
    caches, adds IQL-CA: BC is neither trained nor selected again, only evaluated from its published file."""
    out = tmp_path / "res"
    first = micro(tmp_path, dataset, "select=validation", "methods=bc")
    assert compare.main(first) == 0
    published = (out / "actors" / "bc_seed0.pt").read_bytes()
    record = json.loads((out / "actors" / "selection.json").read_text())
    assert list(record) == ["bc_seed0.pt"] and record["bc_seed0.pt"]["settings"]["train"]["steps"] == 20
    import shutil
    shutil.rmtree(tmp_path / "runs")  # a new machine: no run folders...
    for cache in (out / "actors").glob("*.eval_*.json"):
        cache.unlink()  # ...and no evaluation caches (they are not committed)
    eval_calls.clear()
    assert compare.main(micro(tmp_path, dataset, "select=validation", "methods=bc,iql_ca")) == 0
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["iql_ca"]  # BC was not trained again
    val = [p for paths, kw in eval_calls if kw["split"] == "validation" for p in paths]
    trials = [p.name for paths, kw in eval_calls if kw["split"] == "trials" for p in paths]
    assert len(val) == 2 and all("iql_ca" in p.parts for p in val)  # only IQL-CA's 2 snapshots were selected
    assert sorted(trials) == ["bc_seed0.pt", "iql_ca_seed0.pt"]
    assert (out / "actors" / "bc_seed0.pt").read_bytes() == published
    summary = json.loads((out / "summary.json").read_text())
    assert [(x["trained"], x["reused"]) for x in summary["sittings"]] == [
        (["bc seed 0"], []), (["iql_ca seed 0"], ["bc seed 0"])]
    assert summary["selection"]["BC"]["0"]["step"] == record["bc_seed0.pt"]["step"]
    assert {r["method"] for r in csv.DictReader(open(out / "table.csv"))} == {"BC", "IQL-CA"}
    # other settings (here more updates) or an altered file: nothing is reused, BC trains again
    (out / "actors" / "bc_seed0.pt").write_bytes(published[:-1] + bytes([published[-1] ^ 1]))
    assert compare.published_runs_of(micro(tmp_path, dataset, "select=validation", "methods=bc")) == {}
    (out / "actors" / "bc_seed0.pt").write_bytes(published)
    assert set(compare.published_runs_of(micro(tmp_path, dataset, "select=validation", "methods=bc,iql_ca"))) == {
        ("bc", 0), ("iql_ca", 0)}
    assert compare.published_runs_of(micro(tmp_path, dataset, "select=validation", "train.steps=30")) == {}


def test_each_seed_trains_its_own_run(tmp_path, dataset):
    """seeds=0,1: two run folders whose configs say seed 0 and seed 1 and whose actors differ."""
    import torch

    assert compare.main(micro(tmp_path, dataset, "mode=train", "methods=bc,iql_ca", "seeds=0,1")) == 0
    for m in ("bc", "iql_ca"):
        runs = [tmp_path / "runs" / m / f"seed_{s}" for s in (0, 1)]
        assert [json.loads((r / "config.json").read_text())["seed"] for r in runs] == [0, 1]
        a, b = (torch.load(r / "actor.pt", weights_only=True)["state_dict"] for r in runs)
        assert any(not torch.equal(a[k], b[k]) for k in a), m


def test_select_every_takes_its_multiples_and_the_final_snapshot(tmp_path, dataset, eval_calls):
    argv = micro(tmp_path, dataset, "select=validation", "select_every=20", "train.steps=30", "methods=bc,iql_ca")
    assert compare.main(argv) == 0
    val = [p.name for paths, kw in eval_calls if kw["split"] == "validation" for p in paths]
    assert sorted(val) == ["actor_00000020.pt"] * 2 + ["actor_00000030.pt"] * 2  # not step 10
    summary = json.loads((tmp_path / "res" / "summary.json").read_text())
    assert summary["selection_episodes"] == 2 * 2 * 2 and summary["select_every"] == 20
    assert {v["0"]["step"] for v in summary["selection"].values()} <= {20, 30}


def test_sweep_on_validation_tasks(tmp_path, dataset):
    argv = micro(tmp_path, dataset, "mode=sweep", "sweep.ratios=0,0.05,natural", "sweep.rooms=SEnv1",
                 "sweep.tasks=2", "train.steps=10", "train.engine=reference")
    assert compare.main(argv) == 0
    rows = list(csv.DictReader(open(tmp_path / "res" / "sweep.csv")))
    assert [r["rho"] for r in rows] == ["0.0", "0.05", "natural"]
    assert float(rows[2]["rho_value"]) == pytest.approx(80 / 400)  # D_col's share of the rows
    assert (tmp_path / "res" / "sweep.png").is_file()
    assert "mode=sweep" in (tmp_path / "res" / "sweep_command.txt").read_text()
    assert not (tmp_path / "res" / "command.txt").exists()  # the comparison's files are not the sweep's


def test_train_mode_times_fresh_runs_and_auto_precision(tmp_path, dataset):
    from fanav_trl.learn.fused import bf16_supported

    argv = micro(tmp_path, dataset, "mode=train", "train.precision=auto")
    assert compare.main(argv) == 0
    out = tmp_path / "res"
    t = json.loads((out / "train_timing.json").read_text())
    assert (t["runs"], t["steps"], t["fresh_runs"]) == (4, 20, True)
    assert t["precision"] == ("bf16" if bf16_supported("cpu")[0] else "fp32")
    assert t["updates_per_s"] == pytest.approx(4 * 20 / t["train_s"], rel=0.01)
    assert t["hours_for_300k_steps"] == pytest.approx(t["train_s"] * 15_000 / 3600, rel=0.01)
    assert t["cpu_steal_share"] is None or 0.0 <= t["cpu_steal_share"] <= 1.0
    for m in ("bc", "iql_dm", "iql_so", "iql_ca"):  # trained, nothing evaluated
        assert len(list((tmp_path / "runs").glob(f"**/{m}/seed_0/actor.pt"))) == 1, m
    assert (out / "train_command.txt").is_file() and not (out / "table.csv").exists()
    # a second call finds trained runs: no rate, since it would not cover the steps already done
    assert compare.main(argv) == 0
    assert json.loads((out / "train_timing.json").read_text())["updates_per_s"] is None


def test_bad_settings_are_refused(tmp_path, dataset):
    with pytest.raises(SystemExit, match="unknown budget 'huge'"):
        compare.load_config(["budget=huge"])
    with pytest.raises(SystemExit, match="unknown setting 'train.stepz'"):
        compare.load_config(["train.stepz=3"])
    with pytest.raises(SystemExit, match="methods=.*choose from"):
        compare.load_config(["methods=bc,ppo"])
    with pytest.raises(SystemExit, match="is not a folder"):
        compare.load_config([f"dataset={tmp_path / 'none'}"])
    with pytest.raises(SystemExit, match=r"select_every=15: use 0 \(every snapshot\) or a multiple .* = 10$"):
        compare.load_config(["select_every=15", "train.steps_per_epoch=10", "train.checkpoint_every=1"])
    with pytest.raises(SystemExit, match="unknown scenario 'SEnv9'"):
        compare.main(micro(tmp_path, dataset, "eval.rooms=SEnv9", "methods=bc", "train.steps=2"))


@pytest.mark.parametrize("budget", ["demo", "session", "full"])
def test_presets_load(budget):
    cfg = compare.load_config([f"budget={budget}"])
    assert cfg["methods"] == ["bc", "iql_dm", "iql_so", "iql_ca"]
    if budget == "full":  # the paper's protocol
        assert (cfg["collect"]["total"], cfg["train"]["steps"], len(cfg["seeds"])) == (200_000, 300_000, 5)
        assert (cfg["eval"]["trials"], cfg["eval"]["tasks"]) == (3, 50)
        # selection: snapshots at 50k, 100k, ..., 300k (6 per run) x 20 runs x 100 SEnv1 validation tasks
        assert (cfg["select"], cfg["select_every"], cfg["select_rooms"], cfg["select_tasks"]) == (
            "validation", 50_000, ["SEnv1"], 100)
        assert cfg["train"]["checkpoint_every"] * cfg["train"]["steps_per_epoch"] == 10_000  # resume points
        assert len(range(50_000, 300_001, 50_000)) * 20 * 100 == 12_000
    else:  # unchanged: every snapshot would be a candidate, but these presets take the final actors
        assert (cfg["select"], cfg["select_every"]) == ("final", 0)


def test_the_full_preset_collects_with_the_committed_datasets_settings(tmp_path, monkeypatch):
    """budget=full without dataset= collects as results/datasets/SEnv1_200k_rl/command.txt did: every
    collection setting its metadata records is the section's (after the calibration file's noise)."""
    from dataclasses import asdict

    from fanav_trl.collect import CollectConfig
    from fanav_trl.noise_calibration import load_calibration

    monkeypatch.chdir(ROOT)  # the preset's paths are relative to the repository, as recipes run
    cfg = compare.load_config(["budget=full"])
    c = cfg["collect"]
    mine = CollectConfig(out=str(tmp_path / "x"), robot=cfg["robot"], **{**c, "noise_std": tuple(c["noise_std"])})
    load_calibration(mine)
    mine = json.loads(json.dumps(asdict(mine)))  # tuples as lists, as the metadata holds them
    meta = json.loads((ROOT / "results" / "datasets" / "SEnv1_200k_rl" / "metadata.json").read_text())["config"]
    shared = [k for k in meta if k in mine and k not in ("out", "policy", "calibration")]
    assert len(shared) >= 20 and {k: mine[k] for k in shared} == {k: meta[k] for k in shared}
    assert (mine["noise"], mine["noise_scale"], mine["workers"]) == ("sample", 6.0, 1)
    assert Path(mine["policy"]).resolve() == Path(meta["policy"]).resolve() or \
        Path(meta["policy"]).name == Path(mine["policy"]).name == "rl_policy.pt"


def test_the_device_reaches_training_but_not_the_run_folder_name(tmp_path):
    cpu = compare.load_config(["budget=demo", f"dataset={tmp_path}"])
    gpu = compare.load_config(["budget=demo", f"dataset={tmp_path}", "train.device=cuda:0"])
    assert gpu["train"]["device"] == "cuda:0" and cpu["train"]["device"] == "cpu"
    assert compare.run_root_of(cpu, str(tmp_path)) == compare.run_root_of(gpu, str(tmp_path))  # resumable anywhere
    other = compare.load_config(["budget=demo", f"dataset={tmp_path}", "train.temperature=3"])
    assert compare.run_root_of(other, str(tmp_path)) != compare.run_root_of(cpu, str(tmp_path))


def test_cpu_readings_of_the_timings():
    """``train_timing.json``'s steal share: psutil's readings are /proc/stat's first line in seconds."""
    import os

    from fanav_trl.cputime import cpu_times, steal_share

    assert steal_share({"busy": 10, "idle": 60, "steal": 5}, {"busy": 70, "idle": 80, "steal": 25}) == 0.2
    same = {"busy": 1.0, "idle": 2.0, "steal": 0.0}
    assert steal_share(same, same) is None and steal_share(None, same) is None
    before = cpu_times()
    proc = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
    after = cpu_times()
    assert set(before) == {"busy", "idle", "steal"} and all(after[k] >= before[k] >= 0 for k in before)
    user, nice, system, idle, iowait, irq, softirq, steal = (x / os.sysconf("SC_CLK_TCK") for x in proc)
    assert before["busy"] - 1 <= user + nice + system + irq + softirq <= after["busy"] + 1
    assert before["idle"] - 1 <= idle + iowait <= after["idle"] + 1
    assert before["steal"] - 1 <= steal <= after["steal"] + 1
    assert 0.0 <= (steal_share(before, cpu_times()) or 0.0) <= 1.0


def test_command_line_settings_are_typed_and_bad_ones_refused():
    cfg = compare.load_config(["budget=demo", "methods=bc,iql_ca", "seeds=0,1,2", "train.steps=2e4", "eval.tasks=5",
                               "train.ratio=natural", "sweep.ratios=0,0.05,natural", "collect.noise_std=0.1,0.2",
                               "train.compile=yes", "sweep.seeds="])
    assert (cfg["methods"], cfg["seeds"], cfg["eval"]["tasks"]) == (["bc", "iql_ca"], [0, 1, 2], 5)
    assert cfg["train"]["steps"] == 20_000 and isinstance(cfg["train"]["steps"], int)
    assert cfg["train"]["ratio"] == "natural" and cfg["sweep"]["ratios"] == [0.0, 0.05, "natural"]
    assert cfg["collect"]["noise_std"] == [0.1, 0.2] and cfg["train"]["compile"] is True and cfg["sweep"]["seeds"] == []
    assert cfg["collect"]["total"] == 3000 and cfg["name"] == "demo"  # the preset under the command line
    for argv, match in ((["train.steps=1.5"], r"setting train.steps='1.5': expected an int"),
                        (["train.ratio=abc"], r"setting train.ratio='abc': expected a number or natural"),
                        (["sweep.ratios=0,abc"], r"setting sweep.ratios='abc': expected a number or natural"),
                        (["train.compile=maybe"], r"expected true or false"),
                        (["seeds=0,0"], r"seeds=\[0, 0\]: need a non-empty list of distinct ints"),
                        (["foo"], r"argument 'foo' is not key=value")):
        with pytest.raises(SystemExit, match=match) as err:
            compare.load_config(argv)
        assert "\n" not in str(err.value)


def test_the_collection_stage_collects_under_the_kernel_pin(tmp_path, monkeypatch):
    """Without dataset= the comparison collects, in a child process under fanav_trl.kernels.PIN (as
    recipes/collect.py does), whatever kernels this process runs with."""
    from fanav_trl import protocol
    from fanav_trl.kernels import PIN, SWITCH

    for k in (*PIN, SWITCH):
        monkeypatch.delenv(k, raising=False)
    cfg = compare.load_config([f"data_dir={tmp_path / 'ds'}", "collect.policy=expert", "collect.noise=none",
                               "collect.inject=near_miss", "collect.total=300", "collect.num_envs=2",
                               "collect.segment=200", "collect.seed=3", "collect.progress=false"])
    path, meta = protocol.stage_data(cfg)
    assert Path(path) == tmp_path / "ds" and meta["complete"]
    assert meta["counts"]["exp"] >= 270 and meta["counts"]["col"] >= 30  # 9:1 of 300 rows, whole episodes
    k = meta["stats"]["kernels"]
    assert k["aten"] in ("AVX2", "DEFAULT") and k["numpy_avx512"] == [] and k["mkl_cbwr"] == "AVX2", k
    assert not any(v in __import__("os").environ for v in PIN)
