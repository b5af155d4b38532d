"""fanav_trl.config: typed key=value overrides over dataclass defaults and YAML presets."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest
import yaml

from fanav_trl.config import known_keys, merge_config, parse_config, resolved_yaml


@dataclass
class Train:
    steps: int = 1000
    lr: float = 3e-4


@dataclass
class Settings:
    steps: int = 100
    lr: float = 0.001
    progress: bool = True
    ratio: float | str = 0.015
    dataset: str | None = None
    seeds: list[int] = field(default_factory=lambda: [0])
    rooms: tuple[str, ...] = ("SEnv1",)
    noise_std: tuple[float, ...] = (0.05, 0.1)
    budget: str = ""
    train: Train = field(default_factory=Train)


@dataclass
class Checked:
    steps: int = 1

    def __post_init__(self):
        if self.steps < 1:
            raise ValueError(f"steps={self.steps} must be >= 1\n(a second line that is not shown)")


def write(path, data) -> str:
    path.write_text(yaml.safe_dump(data))
    return str(path)


def test_defaults_come_from_the_dataclass():
    assert parse_config(Settings, []) == Settings()
    assert known_keys(Settings) == ["steps", "lr", "progress", "ratio", "dataset", "seeds", "rooms", "noise_std",
                                    "budget", "train"]  # fmt: skip


def test_values_are_typed_as_users_type_them():
    cfg = parse_config(Settings, ["steps=2e4", "lr=3e-4", "progress=false", "ratio=0.02", "dataset=none"])
    assert (cfg.steps, cfg.lr, cfg.progress, cfg.ratio, cfg.dataset) == (20000, 3e-4, False, 0.02, None)
    assert type(cfg.steps) is int and type(cfg.ratio) is float
    assert parse_config(Settings, ["ratio=natural"]).ratio == "natural"
    assert parse_config(Settings, ["dataset=data/x"]).dataset == "data/x"
    assert parse_config(Settings, ["dataset="]).dataset is None  # an empty optional is none
    for word, value in (("true", True), ("no", False), ("1", True), ("0", False)):
        assert parse_config(Settings, [f"progress={word}"]).progress is value


def test_lists_and_tuples_as_comma_separated_values():
    cfg = parse_config(Settings, ["seeds=0,1,2", "rooms=SEnv1,SEnv2", "noise_std=0.1,0.3"])
    assert cfg.seeds == [0, 1, 2] and cfg.rooms == ("SEnv1", "SEnv2") and cfg.noise_std == (0.1, 0.3)
    assert parse_config(Settings, ["seeds=[3, 4]"]).seeds == [3, 4]
    assert parse_config(Settings, ["seeds="]).seeds == []


def test_unknown_key_lists_the_known_ones():
    with pytest.raises(SystemExit) as err:
        parse_config(Settings, ["step=5"])
    assert str(err.value) == ("unknown setting 'step'; known keys: steps, lr, progress, ratio, dataset, seeds, "
                              "rooms, noise_std, budget, train")  # fmt: skip
    with pytest.raises(SystemExit, match=r"unknown setting 'train.step'; known keys of train: steps, lr$"):
        parse_config(Settings, ["train.step=5"])


def test_bad_values_name_the_key_and_the_type():
    cases = {
        "steps=abc": "setting steps='abc': expected an int",
        "steps=5.5": "setting steps='5.5': expected an int",
        "lr=fast": "setting lr='fast': expected a number",
        "progress=maybe": "setting progress='maybe': expected true or false",
        "steps=inf": "setting steps='inf': expected an int",
        "seeds=0,x": "setting seeds='0,x': expected comma-separated values, each an int (e.g. 0,1,2)",
        "seeds=[0, 1": "setting seeds='[0, 1': expected comma-separated values, each an int (e.g. 0,1,2)",
        "noise_std=0.1,y": "setting noise_std='0.1,y': expected comma-separated values, each a number (e.g. 0.05,0.3)",
        "train=5": "setting train is a section: set its keys as train.<key>=..., known keys: steps, lr",
        "steps": "argument 'steps' is not key=value (e.g. steps=500); known keys: steps, lr, progress",
    }
    for arg, message in cases.items():
        with pytest.raises(SystemExit) as err:
            parse_config(Settings, [arg])
        assert str(err.value).startswith(message), (arg, str(err.value))
        assert "\n" not in str(err.value)


def test_nested_sections_by_dotted_keys():
    cfg = parse_config(Settings, ["train.steps=7", "train.lr=0.5"])
    assert cfg.train == Train(steps=7, lr=0.5) and cfg.steps == 100


def test_preset_then_overrides_whatever_their_order_on_the_line(tmp_path):
    preset = write(tmp_path / "p.yaml", {"steps": 10, "lr": 0.1, "seeds": [5, 6], "train": {"steps": 3}})
    cfg = parse_config(Settings, ["steps=20", f"budget={preset}"], preset_key="budget")
    assert (cfg.steps, cfg.lr, cfg.seeds, cfg.train.steps, cfg.train.lr) == (20, 0.1, [5, 6], 3, 3e-4)
    assert cfg.budget == preset  # a schema field named like the preset key records the preset


def test_presets_by_name_from_a_folder(tmp_path):
    write(tmp_path / "compare_demo.yaml", {"steps": 50})
    write(tmp_path / "compare_full.yaml", {"steps": 300000})
    kw = {"preset_key": "budget", "presets_dir": tmp_path, "preset_pattern": "compare_{}.yaml"}
    assert parse_config(Settings, [], default_preset="demo", **kw).steps == 50
    assert parse_config(Settings, ["budget=full"], default_preset="demo", **kw).steps == 300000
    with pytest.raises(SystemExit, match=r"unknown budget 'huge': no file .*compare_huge.yaml; known: demo, full"):
        parse_config(Settings, ["budget=huge"], **kw)


def test_a_preset_is_checked_like_the_command_line(tmp_path):
    bad_key = write(tmp_path / "k.yaml", {"stepz": 1})
    with pytest.raises(SystemExit, match=r"k.yaml: unknown setting 'stepz'; known keys: steps, lr,"):
        parse_config(Settings, [f"config={bad_key}"], preset_key="config")
    bad_type = write(tmp_path / "t.yaml", {"train": {"steps": "many"}})
    with pytest.raises(SystemExit, match=r"t.yaml: setting train.steps='many': expected an int$"):
        parse_config(Settings, [f"config={bad_type}"], preset_key="config")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(SystemExit, match="a preset must be a mapping"):
        parse_config(Settings, [f"config={tmp_path / 'list.yaml'}"], preset_key="config")


def test_post_init_errors_are_one_line():
    assert parse_config(Checked, ["steps=3"]).steps == 3
    with pytest.raises(SystemExit) as err:
        parse_config(Checked, ["steps=0"])
    assert str(err.value) == "steps=0 must be >= 1"


def test_an_instance_gives_the_defaults():
    cfg = parse_config(Settings(steps=9, rooms=("A", "B")), ["lr=0.5"])
    assert (cfg.steps, cfg.rooms, cfg.lr) == (9, ("A", "B"), 0.5)


def test_resolved_yaml_is_a_preset_that_gives_the_same_config(tmp_path):
    cfg = parse_config(Settings, ["seeds=1,2", "ratio=natural", "train.steps=4", "rooms=A,B"])
    text = resolved_yaml(cfg)
    assert "seeds: [1, 2]\n" in text and "ratio: natural\n" in text and "  steps: 4\n" in text
    (tmp_path / "resolved.yaml").write_text(text)
    assert parse_config(Settings, [f"config={tmp_path / 'resolved.yaml'}"], preset_key="config") == cfg
    assert yaml.safe_load(resolved_yaml(merge_config(Settings, ["steps=3"])))["steps"] == 3


def test_train_recipe_rules_are_explicit_and_printed(tmp_path):
    """recipes/train.py: what the recipe decides itself is a None field with its rule, the resolved
    config names every rule that decided a value, and the printed text reproduces the run as config=."""
    from conftest import load_script

    train = load_script("recipes/train.py", "train_recipe_config_test")
    cfg, rules = train.resolve(train.parse_options(["steps=20000", "method=bc"]))
    assert (cfg.fused, cfg.compile, cfg.run_dir) == (True, True, "runs/bc_seed0")
    assert [r.split(":")[0] for r in rules] == ["fused=true", "compile=true", "run_dir=runs/bc_seed0"]
    cfg, rules = train.resolve(train.parse_options(["steps=19999", "seeds=0,1"]))
    assert (cfg.compile, cfg.run_dir) == (False, "runs/iql_ca")
    cfg, rules = train.resolve(train.parse_options(["steps=50000", "fused=false", "run_dir=x"]))
    assert (cfg.fused, cfg.compile, cfg.run_dir) == (False, False, "x")  # compile follows fused
    assert [r.split(":")[0] for r in rules] == ["compile=false"]
    cfg, rules = train.resolve(train.parse_options(["steps=50000", "compile=false"]))
    assert (cfg.fused, cfg.compile) == (True, False) and len(rules) == 2  # given: no rule
    opts = train.parse_options(["steps=30000", "seeds=3,4", "hidden=64,64", "vectorized=false"])
    cfg, rules = train.resolve(opts)
    text = train.resolved_text(opts, cfg, rules)
    assert text.count("# rule: ") == 3 and "seeds: [3, 4]\n" in text and "vectorized: false\n" in text
    (tmp_path / "resolved.yaml").write_text(text)
    again = train.parse_options([f"config={tmp_path / 'resolved.yaml'}"])
    cfg2, rules2 = train.resolve(again)
    assert cfg2 == cfg and rules2 == [] and (again.seeds, again.vectorized) == ([3, 4], False)
    # parse_cli keeps the library's view: TrainConfig's own defaults, no recipe rule
    lib, seeds = train.parse_cli(["steps=30000", "seeds=3"])
    assert (lib.fused, lib.compile, lib.run_dir, seeds) == (False, False, "runs/iql_ca_seed0", [3])
    ds = tmp_path / "ds"
    ds.mkdir()
    (ds / "metadata.json").write_text('{"config": {"robot": "turtlebot"}}')
    cfg, rules = train.resolve(train.parse_options([f"dataset={ds}", "steps=100"]))
    assert "action_low, action_high: robot 'turtlebot' of the dataset's metadata" in rules
    assert cfg.action_high[0] == 0.5 and cfg.action_low[0] == 0.0  # turtlebot: v in [0, 0.5] m/s
    cfg, rules = train.resolve(train.parse_options([f"dataset={ds}", "action_high=0.3,1.0"]))
    assert cfg.action_high == (0.3, 1.0) and not any(r.startswith("action") for r in rules)
