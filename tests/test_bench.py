"""The training profile benchmark runs and accounts for its step (numbers, not speed, are checked)."""

import re

from conftest import load_script


def _load(name):
    return load_script(f"bench/{name}.py", name)


def test_train_profile_categories_add_up_to_the_profiled_step(capsys):
    prof = _load("train_profile")
    prof.main(["compile=0", "precision=fp32", "steps=2", "warmup=1", "threads=1"])
    out = capsys.readouterr().out
    wall = float(re.search(r"([\d.]+) ms under the profiler", out).group(1))
    cats = dict(re.findall(r"^(matmul|elementwise|adam|sampling|other|host)\s+([\d.]+)", out, re.M))
    assert set(cats) == {"matmul", "elementwise", "adam", "sampling", "other", "host"}
    # host is the remainder, so the categories sum to the profiled wall time (to the printed rounding)
    assert abs(sum(map(float, cats.values())) - wall) < 0.05 + 0.01 * wall
    assert float(cats["matmul"]) > 0 and float(cats["adam"]) > 0
    # the matmul FLOPs of one protocol step (15 IQL + 5 BC runs at obs 40, 256x256, batch 256)
    assert "10.81 GFLOP per step" in out
