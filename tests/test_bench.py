"""The benchmarks run and account for what they time (numbers, not speed, are checked)."""

import re
from pathlib import Path

import pytest
from conftest import load_script

ROOT = Path(__file__).resolve().parents[1]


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


def test_shield_overhead_times_the_actor_and_both_shields(capsys):
    bench = _load("shield_overhead")
    out = bench.main(["batch=3", "iters=4", "warmup=1", "hidden=16",
                      f"risk={ROOT / 'results/shield/risk_critic_rl_bc_next/risk_critic.pt'}"])
    assert set(out["median_ms"]) == {"actor", "shield risk", "shield iql"}
    assert all(v > 0 for v in out["median_ms"].values())
    assert set(out["ratio"]) == {"shield risk", "shield iql"}
    text = capsys.readouterr().out  # the loaded critic's own size, not hidden=
    assert "batch 3, 4 steps, 1 thread(s), K = 15 offsets, risk critic 256x256, IQL critics 16x16, obs 40" in text


def test_shield_overhead_refuses_an_empty_batch():
    bench = _load("shield_overhead")
    with pytest.raises(SystemExit, match=r"^batch and iters must be >= 1$"):
        bench.parse(["batch=0"])


def test_eval_throughput_counts_the_episodes_and_steps_it_ran():
    rows = _load("eval_throughput").main(["rooms=SEnv1", "trials=1", "tasks=2"])
    assert list(rows) == ["SEnv1"] and rows["SEnv1"]["episodes"] == 2  # counted from the evaluation's outcomes
    assert 2 <= rows["SEnv1"]["robot_steps"] <= 2 * 200  # each episode 1..200 steps (the TurtleBot's limit)
    assert rows["SEnv1"]["wall_s"] > 0 and rows["SEnv1"]["rays_s"] > 0


def test_denormal_adam_times_each_share_three_ways():
    rows = _load("denormal_adam").main(["params=4096", "shares=0,0.5", "threads=1", "steps=1"])
    assert list(rows) == [0.0, 0.5]
    assert all(set(r) == {"ftz_off_ms", "ftz_on_ms", "flushed_ms"} and min(r.values()) > 0 for r in rows.values())
