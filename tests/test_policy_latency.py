"""bench/policy_latency.py runs on the three backends and prints ordered percentiles (numbers, not speed)."""

import re

from conftest import load_script


def _load(name):
    return load_script(f"bench/{name}.py", name)


def test_policy_latency_percentiles_are_ordered(capsys):
    bench = _load("policy_latency")
    result = bench.main(["iters=30", "warmup=3", "threads=1"])
    out = capsys.readouterr().out
    row = r"^(torch eager|exported program \(pt2\)|onnxruntime)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)"
    rows = {m.group(1).strip(): tuple(map(float, m.group(2, 3, 4))) for m in re.finditer(row, out, re.M)}
    assert set(rows) == {"torch eager", "exported program (pt2)", "onnxruntime"}
    for name, (p50, p95, p99) in rows.items():
        assert 0 < p50 <= p95 <= p99, (name, p50, p95, p99)
        assert abs(result[name][2] - p99) < 1e-3  # the printed row is the returned one
    assert re.search(r"^control period budget\s+200\.000", out, re.M)
    assert "30 timed steps per backend after 3 warm-up steps" in out
    diff = float(re.search(r"largest action difference between the backends: ([\d.e+-]+)", out).group(1))
    assert diff <= 1e-5  # the three backends compute the same action
