"""Training runs: losses go down, V separates crash from success states, exact resume, refusals."""

import json
import math

import pytest
import torch

from fanav_trl.learn.models import load_actor
from fanav_trl.learn.training import Run, TrainConfig, synthetic_rows, train

torch.set_num_threads(1)

TINY = dict(hidden=(32, 32), batch_size=32, progress=False, steps_per_epoch=10, checkpoint_every=2, log_every=10)


@pytest.fixture(scope="module")
def data():
    return {
        "exp": synthetic_rows(120, "exp", seed=0),
        "col": synthetic_rows(30, "col", seed=1, first_episode=1000),
    }


def _fixed_batch(data, n=256):
    g = torch.Generator().manual_seed(123)
    exp = data["exp"][torch.randint(0, data["exp"].shape[0], (n - n // 4,), generator=g)]
    col = data["col"][torch.randint(0, data["col"].shape[0], (n // 4,), generator=g)]
    return torch.cat([exp, col], 0).exclude("episode", "step")


def _loss_with(run, sd, prefix, value_from):
    """Losses of ``run`` when the ``prefix`` parameters come from ``value_from`` (others from ``sd``)."""
    mixed = {k: (value_from[k] if k.startswith(prefix) else v) for k, v in sd.items()}
    run.loss.load_state_dict(mixed)


def test_short_iql_ca_run_lowers_losses_and_ranks_collision_states_lower(tmp_path, data):
    cfg = TrainConfig(
        method="iql_ca", run_dir=str(tmp_path / "ca"), steps=400, ratio=0.1, hidden=(64, 64), batch_size=64,
        progress=False, steps_per_epoch=100, checkpoint_every=4, log_every=100,
    )  # fmt: skip
    res = train(cfg, data)
    assert res.step == 400 and len(res.history) == 4
    first, last = res.history[0], res.history[-1]
    # logged window means of the Q and actor losses fall
    assert last["loss_qvalue"] < 0.7 * first["loss_qvalue"]
    assert last["loss_actor"] < first["loss_actor"] - 0.5
    # V on collision states ends below V on success states, and below the start
    assert last["v_col"] < last["v_exp"] - 1.0
    assert last["v_precrash"] < last["v_exp"] - 1.0
    assert last["q_crash"] < first["q_crash"]  # moving toward r_c = -10
    assert last["r_crash"] == pytest.approx(-10.0)
    assert 0 < last["ess_exp"] <= 1.0 and last["updates_per_s"] > 0
    # each loss, on one fixed batch and under the final targets, is lower with the trained parameters
    init = Run(cfg, data, torch.device("cpu"))
    init_sd = {k: v.clone() for k, v in init.loss.state_dict().items()}
    final_sd = torch.load(tmp_path / "ca" / "checkpoints" / "ckpt_00000400.pt", weights_only=True)["loss"]
    batch = _fixed_batch(data)
    for prefix, fn in (
        ("value_network_params", "value_loss"),
        ("qvalue_network_params", "qvalue_loss"),
        ("actor_network_params", "actor_loss"),
    ):
        _loss_with(init, final_sd, prefix, init_sd)
        before = getattr(init.loss, fn)(init.prep(batch.clone()))[0].item()
        init.loss.load_state_dict(final_sd)
        after = getattr(init.loss, fn)(init.prep(batch.clone()))[0].item()
        assert after < before, (fn, before, after)
    # the CSV logger wrote one row per logged step
    rows = (tmp_path / "ca" / "logs" / "scalars" / "v_col.csv").read_text().split()
    assert [int(r.split(",")[0]) for r in rows] == [100, 200, 300, 400]
    actor = load_actor(res.actor_path)
    assert actor.fanav_config["metadata"]["method"] == "iql_ca"


class _Kill(Exception):
    pass


def test_kill_and_resume_equals_uninterrupted(tmp_path, data):
    base = dict(method="iql_ca", steps=60, ratio=0.1, seed=3, **TINY)
    a = train(TrainConfig(run_dir=str(tmp_path / "a"), **base), data)

    def kill(step, _):
        if step == 47:
            raise _Kill()

    cfg_b = TrainConfig(run_dir=str(tmp_path / "b"), **base)
    with pytest.raises(_Kill):
        train(cfg_b, data, callback=kill)
    assert sorted(p.name for p in (tmp_path / "b" / "checkpoints").iterdir()) == [
        "ckpt_00000020.pt",
        "ckpt_00000040.pt",
    ]
    b = train(cfg_b, data)
    assert b.resumed_from == 40 and b.step == 60
    sd_a = torch.load(tmp_path / "a" / "checkpoints" / "ckpt_00000060.pt", weights_only=True)
    sd_b = torch.load(tmp_path / "b" / "checkpoints" / "ckpt_00000060.pt", weights_only=True)
    assert sd_a["loss"].keys() == sd_b["loss"].keys()
    assert all(torch.equal(sd_a["loss"][k], sd_b["loss"][k]) for k in sd_a["loss"])
    assert any("target_qvalue" in k for k in sd_a["loss"])
    ra = torch.load(a.actor_path, weights_only=True)["state_dict"]
    rb = torch.load(b.actor_path, weights_only=True)["state_dict"]
    assert all(torch.equal(ra[k], rb[k]) for k in ra)
    # the logs of the resumed run hold each step once
    steps = [int(r.split(",")[0]) for r in (tmp_path / "b" / "logs" / "scalars" / "loss_actor.csv").read_text().split()]
    assert steps == [10, 20, 30, 40, 50, 60]
    # rerunning a finished run does nothing more
    assert train(cfg_b, data).step == 60


def test_refuses_other_method_or_settings(tmp_path, data):
    run_dir = str(tmp_path / "r")
    train(TrainConfig(method="iql_ca", run_dir=run_dir, steps=20, **TINY), data)
    with pytest.raises(ValueError) as err:
        train(TrainConfig(method="iql_so", run_dir=run_dir, steps=20, **TINY), data)
    assert "method" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ValueError) as err:
        train(TrainConfig(method="iql_ca", run_dir=run_dir, steps=20, expectile=0.9, **TINY), data)
    assert "expectile" in str(err.value) and "\n" not in str(err.value)
    # a checkpoint copied under another method's config is refused by the checkpoint itself
    other = tmp_path / "o"
    train(TrainConfig(method="iql_so", run_dir=str(other), steps=10, **TINY), data)
    (other / "checkpoints" / "ckpt_00000020.pt").write_bytes(
        (tmp_path / "r" / "checkpoints" / "ckpt_00000020.pt").read_bytes()
    )
    with pytest.raises(ValueError) as err:
        train(TrainConfig(method="iql_so", run_dir=str(other), steps=30, **TINY), data)
    assert "iql_ca checkpoint" in str(err.value)
    # a longer run of the same settings resumes
    assert train(TrainConfig(method="iql_ca", run_dir=run_dir, steps=30, **TINY), data).resumed_from == 20
    # a checkpoint written before a TrainConfig field existed reads it at its default (here: the FISOR and
    # DWBC settings, added after the first checkpoints were written); another value is refused
    path = tmp_path / "r" / "checkpoints" / "ckpt_00000030.pt"
    sd = torch.load(path, weights_only=True)
    sd["fingerprint"] = {k: v for k, v in sd["fingerprint"].items() if not k.startswith(("feasibility_", "dwbc_"))}
    torch.save(sd, path)
    assert train(TrainConfig(method="iql_ca", run_dir=run_dir, steps=40, **TINY), data).resumed_from == 30
    with pytest.raises(ValueError, match="dwbc_alpha"):
        train(TrainConfig(method="iql_ca", run_dir=run_dir, steps=50, dwbc_alpha=2.0, **TINY), data)


def test_non_finite_loss_stops_naming_step_and_checkpoint(tmp_path, data, monkeypatch):
    cfg = TrainConfig(method="iql_ca", run_dir=str(tmp_path / "n"), steps=60, ratio=0.1, **TINY)
    poisoned = []
    orig = Run.prep

    def prep(self, td):  # from step 26 on, every batch carries NaN rewards
        td = orig(self, td)
        if poisoned:
            td.set(("next", "reward"), td.get(("next", "reward")) * float("nan"))
        return td

    monkeypatch.setattr(Run, "prep", prep)
    with pytest.raises(FloatingPointError) as err:
        train(cfg, data, callback=lambda step, _: poisoned.append(step) if step == 25 else None)
    msg = str(err.value)
    assert "step 26" in msg and "ckpt_00000020.pt" in msg and "loss_qvalue" in msg and "\n" not in msg


@pytest.mark.parametrize("method", ["iql_so", "iql_dm", "bc"])
def test_baselines_run(tmp_path, data, method):
    res = train(TrainConfig(method=method, run_dir=str(tmp_path / method), steps=20, **TINY), data)
    keys = set(res.history[-1])
    if method == "bc":
        assert "loss_actor" in keys and "loss_qvalue" not in keys
    else:
        assert {"loss_actor", "loss_qvalue", "loss_value", "v_exp"} <= keys
    if method == "iql_dm":
        natural = 240 / (960 + 240) * 32  # 6.4 col rows per batch at the union's own share
        assert res.history[-1]["col_rows"] == pytest.approx(natural, abs=1.5)
    if method == "iql_so":
        assert res.history[-1]["col_rows"] == 0.0
    cfg = json.loads((tmp_path / method / "config.json").read_text())
    assert cfg["method"] == method and cfg["expectile"] == 0.7 and cfg["loss_function"] == "l2"


def test_shared_actor_batch_and_crash_oversampling(tmp_path, data):
    cfg = TrainConfig(method="iql_ca", run_dir=str(tmp_path / "s"), steps=10, actor_batch="shared", ratio=0.1,
                      crash_oversample=4, **TINY)  # fmt: skip
    run = Run(cfg, data, torch.device("cpu"))
    assert run.actor_rb is None
    assert run.col_td.shape[0] == 240 + 3 * 30  # 30 crash rows counted 4 times
    assert train(cfg, data).step == 10


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"method": "cql"}, "method"),
        ({"ratio": 2.0}, "ratio"),
        ({"batch_size": 0}, "batch_size"),
        ({"actor_batch": "both"}, "actor_batch"),
        ({"action_high": (0.5,)}, "action_high"),
    ],
)
def test_bad_config_one_line_errors(tmp_path, data, kwargs, needle):
    base = dict(TINY, run_dir=str(tmp_path / "x"), steps=5)
    base.update(kwargs)
    with pytest.raises(ValueError) as err:
        train(TrainConfig(**base), data)
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_bad_data_one_line_errors(tmp_path, data):
    cfg = TrainConfig(run_dir=str(tmp_path / "d"), steps=5, **TINY)
    with pytest.raises(ValueError, match="D_col is empty"):
        train(cfg, {"exp": data["exp"]})
    fast = data["exp"].clone()
    fast["action"][0, 0] = 0.9  # 0.9 m/s is outside the robot's 0.5 m/s
    with pytest.raises(ValueError, match="actions leave"):
        train(cfg, {"exp": fast, "col": data["col"]})
    with pytest.raises(ValueError, match="lack"):
        train(cfg, {"exp": data["exp"].exclude(("next", "reward")), "col": data["col"]})
    with pytest.raises(ValueError, match="no training data"):
        train(cfg)


def _write_dataset_folder(tmp_path):
    from fanav_trl.learn.data import DatasetWriter, Episode

    ds = tmp_path / "ds"
    with DatasetWriter(ds, {"robot": "turtlebot"}, capacity={"exp": 320, "col": 80, "timeout": 0}) as w:
        for outcome, n, seed in (("exp", 40, 0), ("col", 10, 1)):
            rows = synthetic_rows(n, outcome, seed=seed)
            for e in range(n):
                ep = rows[e * 8 : (e + 1) * 8].exclude("episode", "is_exp")
                ep.set("regime", torch.zeros(8, 1, dtype=torch.int64))
                w.add(Episode(outcome=outcome, data=ep, regime=0, source=e))
        w.commit()
    return ds


def _train_recipe():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
    import train as recipe

    return recipe


def test_dataset_folder_and_recipe_end_to_end(tmp_path):
    """Write a dataset folder with DatasetWriter, then train from its path through recipes/train.py."""
    ds, recipe = _write_dataset_folder(tmp_path), _train_recipe()
    argv = [f"dataset={ds}", f"run_dir={tmp_path / 'runs'}", "steps=20", "hidden=32,32", "batch_size=32",
            "steps_per_epoch=10", "log_every=10", "progress=false", "seeds=0,1"]  # fmt: skip
    results = recipe.main(argv)
    assert [r.step for r in results] == [20, 20]
    cfg = json.loads((tmp_path / "runs" / "seed_1" / "config.json").read_text())
    assert cfg["seed"] == 1 and cfg["dataset"] == str(ds) and cfg["action_high"][0] == pytest.approx(0.5)
    sd0 = torch.load(results[0].actor_path, weights_only=True)["state_dict"]
    sd1 = torch.load(results[1].actor_path, weights_only=True)["state_dict"]
    assert not all(torch.equal(sd0[k], sd1[k]) for k in sd0)  # seeds differ
    with pytest.raises(SystemExit, match="unknown setting"):
        recipe.parse_cli(["lr_actor=1e-3"])


@pytest.mark.parametrize("method", ["fisor", "dwbc"])
def test_the_peer_methods_train_through_the_recipe(tmp_path, method):
    """``recipes/train.py method=fisor|dwbc`` trains, records the method and writes a weights-only actor."""
    from fanav_trl.learn.models import load_actor

    ds, recipe = _write_dataset_folder(tmp_path), _train_recipe()
    argv = [f"dataset={ds}", f"run_dir={tmp_path / 'runs'}", f"method={method}", "steps=20", "hidden=32,32",
            "batch_size=32", "steps_per_epoch=10", "log_every=10", "progress=false"]  # fmt: skip
    (result,) = recipe.main(argv)
    assert result.step == 20 and result.resumed_from == 0
    assert [row["step"] for row in result.history] == [10, 20]  # log_every=10
    assert all(math.isfinite(v) for row in result.history for k, v in row.items() if k.startswith("loss_"))
    cfg = json.loads((result.run_dir / "config.json").read_text())
    assert cfg["method"] == method and cfg["steps"] == 20
    actor = load_actor(result.actor_path)
    assert actor.fanav_config["obs_dim"] == 8  # synthetic_rows: 8-float observations


def test_learn_wing_does_not_import_the_simulator():
    import subprocess
    import sys

    code = (
        "import sys; import fanav_trl.learn.training, fanav_trl.learn.buffers, fanav_trl.learn.losses; "
        "bad = [m for m in sys.modules if m.split('.')[0] == 'pybullet' or m in ('fanav_trl.sim.world', "
        "'fanav_trl.sim.env', 'fanav_trl.sim.lidar')]; print(bad); assert not bad"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr


def test_yaml_config_matches_paper_defaults():
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "recipes"))
    import train as recipe

    cfg, seeds = recipe.parse_cli([f"config={root / 'recipes' / 'configs' / 'train.yaml'}", "steps=50"])
    default = TrainConfig()
    assert seeds is None and cfg.steps == 50
    assert {k: v for k, v in cfg.to_dict().items() if k != "steps"} == {
        k: v for k, v in default.to_dict().items() if k != "steps"
    }
    assert (cfg.lr, cfg.batch_size, cfg.expectile, cfg.gamma, cfg.tau, cfg.ratio) == (
        3e-4,
        256,
        0.7,
        0.99,
        0.005,
        0.015,
    )


# ---------------------------------------------------------------------------------------- the module layout

# the training code's modules, lowest first: each imports (module level or inside a function) only those before it
LAYERS = ("trainconfig", "probes", "synthetic", "run", "engines", "runfolder", "fit", "training")
# what training.py and run.py offered before they were split; recipes, bench and tests import these paths
TRAINING_NAMES = (
    "CKPT_FORMAT METHODS MethodSpec RESUME_NEUTRAL Run TrainConfig TrainResult Engine ReferenceEngine StackedEngine "
    "NonFiniteLoss fit open_run OpenedRun diagnostics synthetic_rows train train_seeds train_stack"
)
RUN_NAMES = (
    "CKPT_FORMAT RESUME_NEUTRAL STACK_VARYING TRAIN_KEYS PRECRASH_STEPS PROBE_ROWS TrainConfig Run config_diff "
    "diagnostics synthetic_rows"
)


def _learn_imports(name):
    """The fanav_trl.learn.<module> names that fanav_trl/learn/<name>.py imports anywhere in its source."""
    import ast
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "fanav_trl" / "learn" / f"{name}.py"
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        mods = [a.name for a in node.names] if isinstance(node, ast.Import) else []
        if isinstance(node, ast.ImportFrom) and node.module:
            mods = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        out.update(m.split(".")[2] for m in mods if m.startswith("fanav_trl.learn."))
    return out


def test_training_modules_import_only_lower_layers():
    for i, name in enumerate(LAYERS):
        upward = _learn_imports(name) & set(LAYERS[i:])
        assert upward == set(), f"learn/{name}.py imports {sorted(upward)} (at or above its layer in {LAYERS})"
    # the seams that keep the layers apart: the probe diagnostics and the config need no run
    assert _learn_imports("probes") == set()
    assert _learn_imports("trainconfig") == {"device", "fused", "methods"}
    assert _learn_imports("device") == set()  # the device rules: below every training module
    assert "runfolder" not in _learn_imports("engines") and "engines" not in _learn_imports("runfolder")


@pytest.mark.parametrize(("module", "names"), [("training", TRAINING_NAMES), ("run", RUN_NAMES)])
def test_split_modules_keep_their_names(module, names):
    import importlib

    mod = importlib.import_module(f"fanav_trl.learn.{module}")
    assert [n for n in names.split() if n not in mod.__all__ or not hasattr(mod, n)] == []
    # one object, defined once: training.X is run.X is <home>.X
    from fanav_trl.learn import engines, fit, probes, runfolder, synthetic, trainconfig

    homes = {"TrainConfig": trainconfig, "config_diff": trainconfig, "diagnostics": probes, "fit": fit,
             "OpenedRun": runfolder, "ReferenceEngine": engines, "synthetic_rows": synthetic}  # fmt: skip
    for n, home in homes.items():
        if n in names.split():
            assert getattr(mod, n) is getattr(home, n)


def test_probe_rows_counts_and_own_generator():
    from fanav_trl.learn.probes import PRECRASH_STEPS, PROBE_ROWS, draw_probes

    exp = synthetic_rows(200, "exp", seed=0)  # 1600 rows: more than PROBE_ROWS
    col = synthetic_rows(30, "col", seed=1, first_episode=1000)  # 240 rows, 30 crashes
    state = torch.get_rng_state()
    a = draw_probes(exp, col, seed=7, device=torch.device("cpu"))
    assert torch.equal(torch.get_rng_state(), state)  # the draw leaves torch's global stream alone
    assert PROBE_ROWS == 1024 and PRECRASH_STEPS == 5
    assert {k: td.shape[0] for k, td in a.items()} == {"exp": 1024, "col": 240, "crash": 30, "precrash": 150}
    assert bool(a["crash"].get(("next", "terminated")).all())
    assert "episode" not in a["exp"].keys() and "step" not in a["col"].keys()
    progress = a["precrash"].get("observation")[:, 0] * 8  # feature 0 is t / length: steps 2..6 of 8
    assert sorted(set(progress.round().long().tolist())) == [2, 3, 4, 5, 6]
    b = draw_probes(exp, col, seed=7, device=torch.device("cpu"))
    c = draw_probes(exp, col, seed=8, device=torch.device("cpu"))
    assert torch.equal(a["exp"].get("observation"), b["exp"].get("observation"))
    assert not torch.equal(a["exp"].get("observation"), c["exp"].get("observation"))
    assert draw_probes(exp, None, seed=7, device=torch.device("cpu"))["col"] is None


def test_checkpoint_copied_into_a_fresh_folder_resumes(tmp_path, data):
    """A checkpoint written through the run folder resumes in a fresh folder it is copied into."""
    from fanav_trl.learn.runfolder import checkpoint_path, list_checkpoints

    base = dict(method="iql_so", steps=20, **TINY)
    a = train(TrainConfig(run_dir=str(tmp_path / "a"), **base), data)
    assert [s for s, _ in list_checkpoints(a.run_dir)] == [20]
    dst = checkpoint_path(tmp_path / "b", 20)
    dst.parent.mkdir(parents=True)
    dst.write_bytes(checkpoint_path(a.run_dir, 20).read_bytes())
    b = train(TrainConfig(run_dir=str(tmp_path / "b"), **dict(base, steps=30)), data)
    assert (b.resumed_from, b.step, [r["step"] for r in b.history]) == (20, 30, [30.0])


def test_a_run_trained_further_than_steps_is_refused_not_returned(tmp_path, data):
    """Rerunning a finished run folder with fewer steps would hand back the longer-trained actor."""
    base = dict(method="bc", run_dir=str(tmp_path / "r"), **TINY)
    train(TrainConfig(steps=20, **base), data)
    before = (tmp_path / "r" / "config.json").read_bytes()
    with pytest.raises(ValueError, match=r"trained to step 20 > steps=10; pass steps >= 20") as err:
        train(TrainConfig(steps=10, **base), data)
    assert "\n" not in str(err.value)
    assert (tmp_path / "r" / "config.json").read_bytes() == before  # nothing on disk changed
    assert train(TrainConfig(steps=20, **base), data).step == 20  # the same steps still reopen it
