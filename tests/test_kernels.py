"""fanav_trl.kernels: a script re-executes itself under the AVX2 pin, reports the kernels in force, and a
collection begun under other kernels is refused on resume."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from fanav_trl.kernels import PIN, SWITCH, call_pinned, check_kernels, in_force, pinned

CHILD = """
import json, sys
import numpy, torch  # loaded before the pin, as a recipe's imports are
from fanav_trl.kernels import in_force, reexec_pinned
print("started", flush=True)
reexec_pinned()
print(json.dumps({**in_force(), "argv": sys.argv[1:]}))
"""


def _child(env_extra):
    env = {k: v for k, v in os.environ.items() if k not in PIN and k != SWITCH}
    env.update(env_extra)
    res = subprocess.run([sys.executable, "-c", CHILD, "a=1", "b=two"], env=env, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = res.stdout.strip().splitlines()
    return lines, json.loads(lines[-1])


def test_reexec_pins_every_library_and_keeps_the_command_line():
    lines, k = _child({})
    assert lines.count("started") == 2  # ran once unpinned, then once more after the exec
    assert k["argv"] == ["a=1", "b=two"]
    assert k["aten"] in ("AVX2", "DEFAULT") and k["numpy_avx512"] == []
    assert k["mkl_cbwr"] == "AVX2" and k["mkl_instructions"] == "AVX2"


def test_switch_off_keeps_the_cpus_own_kernels():
    import torch

    lines, k = _child({SWITCH: "0"})
    assert lines.count("started") == 1
    assert k["aten"] == torch.backends.cpu.get_cpu_capability() and k["mkl_cbwr"] == ""


def test_pinned_reads_every_variable():
    assert pinned(dict(PIN))
    assert not pinned({**PIN, "ATEN_CPU_CAPABILITY": "avx512"})
    assert not pinned({k: v for k, v in PIN.items() if k != "MKL_CBWR"})


def test_resume_under_other_kernels_is_refused_in_one_line():
    now = in_force()
    check_kernels(None, "data/x")  # a collection with no record (before the pin): nothing to compare
    check_kernels(dict(now), "data/x")
    other = {**now, "aten": "AVX512" if now["aten"] != "AVX512" else "AVX2"}
    with pytest.raises(SystemExit, match=r"^\[collect\] data/x was begun under other numeric kernels "
                                         r"\(differs in: aten \('AVX\w+' != 'AVX\w+'\)\); resume it with "
                                         r"recipes/collect.py") as ei:
        check_kernels(other, "data/x")
    assert "\n" not in str(ei.value)


def test_call_pinned_runs_in_a_pinned_child_and_restores_this_environment(monkeypatch):
    for k in (*PIN, SWITCH):
        monkeypatch.delenv(k, raising=False)
    k = call_pinned(in_force)
    assert k["aten"] in ("AVX2", "DEFAULT") and k["numpy_avx512"] == [] and k["mkl_cbwr"] == "AVX2", k
    assert not any(v in os.environ for v in PIN)  # this process's environment as it was
    with pytest.raises(SystemExit, match="was begun under other numeric kernels"):  # the child's exit, here
        call_pinned(check_kernels, {"aten": "NONE"}, "data/x")
    monkeypatch.setenv(SWITCH, "0")
    assert call_pinned(in_force)["mkl_cbwr"] == ""  # switched off: in this process
