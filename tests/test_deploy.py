"""fanav_trl.deploy: the observation as NavEnv builds it, the exported graph as the torch actor, the adapters."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from fanav_trl.deploy import (
    GOAL_RANGE,
    OBS_RANGE,
    ObservationBuilder,
    beam_angles,
    export_policy,
    laserscan_to_ranges,
    pointcloud_to_ranges,
)
from fanav_trl.deploy.export import ONNX_OPSET, PolicyGraph
from fanav_trl.learn.models import load_actor
from fanav_trl.sim.env import NavEnv

ROOT = Path(__file__).resolve().parents[1]
ACTOR = ROOT / "results" / "demonstrator" / "demonstrator.pt"
STEPS, ENVS = 100, 10  # 1,000 recorded observations

# A subprocess preamble: the repository off sys.path (its .venv's site-packages kept) and these top-level
# packages unimportable (a meta-path hook ahead of the editable install's finder)
_BLOCK = """
import sys, importlib.abc
ROOT = {root!r}
sys.path[:] = [p for p in sys.path
               if p not in ("", ".", ROOT) and not (p.startswith(ROOT) and "site-packages" not in p)]
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {blocked!r}:
            raise ImportError("blocked: " + name)
sys.meta_path.insert(0, _Block())
for name in {blocked!r}:
    try:
        __import__(name)
    except ImportError:
        pass
    else:
        raise SystemExit(name + " is importable")
"""


def _run_isolated(code: str, blocked: tuple[str, ...], tmp_path: Path) -> subprocess.CompletedProcess:
    script = tmp_path / "isolated.py"
    script.write_text(_BLOCK.format(root=str(ROOT), blocked=blocked) + code)
    return subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300,
                          cwd=str(tmp_path))


@pytest.fixture(scope="module")
def actor():
    torch.set_num_threads(1)
    return load_actor(ACTOR)


@pytest.fixture(scope="module")
def recorded(actor):
    """1,000 steps of NavEnv (10 robots x 100 steps, SEnv1, demonstrator sampling): raw keys and observations."""
    env = NavEnv("SEnv1", num_envs=ENVS, seed=7)
    keep = {k: [] for k in ("scan", "goal", "velocity", "observation")}
    try:
        td = env.reset()
        torch.manual_seed(0)
        with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
            for _ in range(STEPS):
                for k in keep:
                    keep[k].append(td[k].clone())
                td = actor(td)
                _, td = env.step_and_maybe_reset(td)
        consts = {"obs_range": env.obs_range, "goal_range": env.goal_range, "v_scale": env.v_scale,
                  "w_scale": env.w_scale, "angles": env.robot.lidar.angles(), "beams": env.robot.lidar.beams}
    finally:
        env.close()
    out = {k: torch.cat(v).numpy() for k, v in keep.items()}
    out.update(consts)
    return out


def _det_action(actor, obs: np.ndarray) -> np.ndarray:
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = actor(TensorDict({"observation": torch.from_numpy(obs)}, [len(obs)]))
    return td["action"].numpy()


# -- imports ---------------------------------------------------------------------------------------------------
def test_deploy_imports_no_simulator_no_training_no_torchrl():
    code = (
        "import sys, fanav_trl; before = set(sys.modules); import fanav_trl.deploy; "
        "new = set(sys.modules) - before; "
        "bad = sorted(m for m in new if m.split('.')[0] in ('pybullet', 'torch', 'torchrl', 'tensordict') "
        "or m.startswith(('fanav_trl.sim', 'fanav_trl.learn'))); assert not bad, bad; "
        "from fanav_trl.deploy import export_policy; assert 'torch' in sys.modules; "
        "bad = sorted(m for m in set(sys.modules) - before if m.split('.')[0] in ('pybullet', 'torchrl', 'tensordict') "
        "or m.startswith(('fanav_trl.sim', 'fanav_trl.learn', 'fanav_trl.evaluate'))); assert not bad, bad; "
        "assert 'pybullet' not in sys.modules; print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=str(ROOT))
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


# -- observation -------------------------------------------------------------------------------------------------
def test_layout_constants_are_the_simulators(recorded):
    b = ObservationBuilder.from_robot_file(ROOT / "envs" / "robots" / "turtlebot.yaml")
    assert (OBS_RANGE, GOAL_RANGE) == (recorded["obs_range"], recorded["goal_range"]) == (5.0, 10.0)
    assert (b.v_max, b.w_max, b.beams) == (recorded["v_scale"], recorded["w_scale"], recorded["beams"])
    assert b == ObservationBuilder() and b.obs_dim == 40
    np.testing.assert_array_equal(beam_angles(270.0, 1080), recorded["angles"])


def test_builder_equals_navenv_observation(recorded):
    obs = ObservationBuilder()(recorded["scan"], recorded["goal"], recorded["velocity"])
    ref = recorded["observation"]
    assert obs.shape == ref.shape == (STEPS * ENVS, 40) and obs.dtype == np.float32
    np.testing.assert_array_equal(obs[:, :36], ref[:, :36])  # the LiDAR sectors: bit for bit
    assert np.abs(obs - ref).max() <= 1e-6  # goal and velocity: from the float32 keys, to rounding
    assert (ref[:, :36] < 1).any() and (np.abs(ref[:, 38]) > 0).any()  # obstacles seen, robots moving
    one = ObservationBuilder()(recorded["scan"][5], recorded["goal"][5], recorded["velocity"][5])
    np.testing.assert_array_equal(one, obs[5])


def test_builder_values_and_bad_input():
    b = ObservationBuilder()
    r = np.full(1080, 7.0)
    r[30:60] = 1.0  # sector 1
    r[100] = np.inf
    obs = b(r, goal=(12.0, 3 * math.pi / 2), velocity=(0.25, -math.pi / 4))
    assert obs[0] == 1.0 and obs[1] == np.float32(0.2) and obs[3] == 1.0
    assert obs[36] == 1.0 and obs[37] == np.float32(-0.5)  # 270 deg wraps to -90 deg
    assert obs[38] == 0.5 and obs[39] == -0.5
    for bad in (np.full(1000, 1.0), np.full(1080, np.nan)):
        with pytest.raises(ValueError) as e:
            b(bad, (1.0, 0.0), (0.0, 0.0))
        assert "\n" not in str(e.value)
    with pytest.raises(ValueError):
        ObservationBuilder(sectors=7)


# -- the exported graph -----------------------------------------------------------------------------------------
def test_graph_reproduces_the_deterministic_actor(actor, recorded):
    graph = PolicyGraph.from_actor(actor)
    obs = recorded["observation"]
    ref = _det_action(actor, obs)
    with torch.no_grad():
        mine = graph.action_from_observation(torch.from_numpy(obs)).numpy()
        raw = graph(*(torch.from_numpy(recorded[k]) for k in ("scan", "goal", "velocity"))).numpy()
    np.testing.assert_array_equal(mine, ref)  # same observation: bit for bit
    assert np.abs(raw - ref).max() <= 1e-5  # from the raw keys
    lo, hi = np.array(actor.fanav_config["action_low"]), np.array(actor.fanav_config["action_high"])
    assert (ref >= lo).all() and (ref <= hi).all() and ref[:, 0].std() > 0.01


def test_onnx_equals_torch_actor_in_a_process_without_torch(actor, recorded, tmp_path):
    path = export_policy(actor, tmp_path / "policy.onnx", format="onnx")
    import onnx

    model = onnx.load(str(path))
    assert [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] == [ONNX_OPSET] == [18]
    assert [i.name for i in model.graph.input] == ["ranges", "goal", "velocity"]
    assert [o.name for o in model.graph.output] == ["action"]
    assert [d.dim_param or d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim] == ["batch", 1080]
    layout = json.loads({p.key: p.value for p in model.metadata_props}["fanav_trl.layout"])
    assert (layout["sectors"], layout["obs_range"], layout["goal_range"]) == (36, 5.0, 10.0)
    np.savez(tmp_path / "inputs.npz", ranges=recorded["scan"], goal=recorded["goal"], velocity=recorded["velocity"])
    code = """
import numpy as np, onnxruntime as ort
x = np.load("inputs.npz")
opts = ort.SessionOptions(); opts.intra_op_num_threads = 1; opts.inter_op_num_threads = 1
s = ort.InferenceSession("policy.onnx", opts, providers=["CPUExecutionProvider"])
a = s.run(None, {k: x[k] for k in ("ranges", "goal", "velocity")})[0]
a1 = s.run(None, {k: x[k][:1] for k in ("ranges", "goal", "velocity")})[0]
np.save("onnx_action.npy", a); np.save("onnx_action1.npy", a1)
assert not any(m.split(".")[0] in ("torch", "torchrl", "tensordict", "fanav_trl") for m in sys.modules)
print("ok")
"""
    out = _run_isolated(code, ("torch", "torchrl", "tensordict", "fanav_trl"), tmp_path)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]
    a = np.load(tmp_path / "onnx_action.npy")
    ref = _det_action(actor, recorded["observation"])
    assert a.shape == (STEPS * ENVS, 2)
    assert np.abs(a - ref).max() <= 1e-5
    assert np.abs(np.load(tmp_path / "onnx_action1.npy") - ref[:1]).max() <= 1e-5  # batch 1


def test_pt2_equals_torch_actor_in_a_process_without_torchrl(actor, recorded, tmp_path):
    path = export_policy(actor, tmp_path / "policy.pt2", format="pt2")
    n = 200
    torch.save({k: torch.from_numpy(recorded[k][:n]) for k in ("scan", "goal", "velocity")}, tmp_path / "in.pt")
    code = """
import torch
x = torch.load("in.pt")
m = torch.export.load("policy.pt2").module()
with torch.no_grad():
    torch.save(m(x["scan"], x["goal"], x["velocity"]), "pt2_action.pt")
assert not any(k.split(".")[0] in ("torchrl", "tensordict", "fanav_trl") for k in sys.modules)
print("ok")
"""
    out = _run_isolated(code, ("torchrl", "tensordict", "fanav_trl"), tmp_path)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]
    a = torch.load(tmp_path / "pt2_action.pt").numpy()
    assert path.is_file() and np.abs(a - _det_action(actor, recorded["observation"][:n])).max() <= 1e-5


def test_unknown_format_is_a_one_line_error(actor, tmp_path):
    with pytest.raises(ValueError) as e:
        export_policy(actor, tmp_path / "x.tflite", format="tflite")
    msg = str(e.value)
    assert "\n" not in msg and "'onnx'" in msg and "'pt2'" in msg and "tflite" in msg
    assert not (tmp_path / "x.tflite").exists()


# -- LaserScan adapter ----------------------------------------------------------------------------------------------
UTM = {"angle_min": math.radians(-135.0), "angle_increment": math.radians(0.25), "range_min": 0.023,
       "range_max": 30.0}  # Hokuyo UTM-30LX: 1081 steps, -135..+135 deg (each step 0.25 deg wide: 270.25 deg)
THETA = beam_angles()


def _wall_scan(angles, d=2.0, range_max=30.0):
    """Ranges of an infinite wall ``d`` m ahead (x = d); +inf where the ray misses it within range_max."""
    with np.errstate(divide="ignore"):
        r = np.where(np.cos(angles) > 0, d / np.cos(angles), np.inf)
    return np.where(r <= range_max, r, np.inf)


def test_utm30lx_wall_2m_ahead_within_2cm():
    a = UTM["angle_min"] + UTM["angle_increment"] * np.arange(1081)
    scan = _wall_scan(a)
    truth = _wall_scan(THETA)
    # bin j's centre lies between readings j and j + 1 (0.125 deg from each)
    both = np.isfinite(scan[:-1]) & np.isfinite(scan[1:])
    sees = np.isfinite(truth)
    for rule in ("chord", "min"):
        out = laserscan_to_ranges(ranges=scan, angle_max=math.radians(135.0), rule=rule, **UTM)
        assert out.shape == (1080,) and out.dtype == np.float32
        assert (out <= np.maximum(scan[:-1], scan[1:]).clip(max=30.0) + 1e-5).all()
        assert (out[~sees & ~both] == 30.0).all()
        assert (out[sees] <= truth[sees] + 1e-4).all()  # both rules err towards the obstacle
        err = np.abs(out - truth)
        if rule == "chord":  # every beam that sees the wall, 86.2 deg out, where the scan has returns around it
            assert both.sum() == 2 * 344 and np.array_equal(both & sees, both)
            assert err[both].max() < 0.02
        else:  # a return 0.125 deg off the centre: 2 cm holds to about 60 deg of incidence
            near = both & (np.abs(THETA) <= math.radians(60.0))
            assert near.sum() == 2 * 240 and err[near].max() < 0.02
    # the two beams where the wall leaves the scanner's 30 m: the nearer return, closer than the truth
    edge = sees & ~both
    out = laserscan_to_ranges(ranges=scan, **UTM)
    assert edge.sum() == 2 and np.array_equal(out[edge], np.fmin(scan[:-1], scan[1:])[edge].astype(np.float32))


@pytest.mark.parametrize("res_deg, angle_min_deg, n", [(0.1, -180.0, 3600), (0.5, -136.0, 545), (0.33, -140, 850)])
def test_other_resolutions_are_resampled(res_deg, angle_min_deg, n):
    a = math.radians(angle_min_deg) + math.radians(res_deg) * np.arange(n)
    scan = _wall_scan(a, d=1.5, range_max=8.0)
    truth = _wall_scan(THETA, d=1.5, range_max=8.0)
    out = laserscan_to_ranges(math.radians(angle_min_deg), math.radians(res_deg), scan, 0.05, 8.0)
    inner = np.abs(THETA) <= np.arccos(1.5 / 8.0) - 2 * math.radians(res_deg)  # away from the 8 m limit
    assert np.abs(out - truth)[inner].max() < 0.02
    # reversed scan (negative increment) gives the same
    rev = laserscan_to_ranges(a[-1], -math.radians(res_deg), scan[::-1], 0.05, 8.0)
    np.testing.assert_allclose(rev, out, atol=1e-6)


def test_obstacle_edges_never_farther_than_both_neighbours():
    a = UTM["angle_min"] + UTM["angle_increment"] * np.arange(1081)
    far = _wall_scan(a, d=4.0)
    with np.errstate(divide="ignore"):
        hit_panel = (np.cos(a) > 0) & (np.abs(np.tan(a)) <= 0.3)  # a panel x = 1 m, |y| <= 0.3 m
    scan = np.where(hit_panel, 1.0 / np.cos(a), far)
    lo, hi = scan[:-1], scan[1:]
    jump = hit_panel[:-1] != hit_panel[1:]
    assert jump.sum() == 2
    for rule in ("chord", "min"):
        out = laserscan_to_ranges(ranges=scan, rule=rule, **UTM)
        assert (out <= np.maximum(lo, hi).clip(max=30.0) + 1e-5).all()
        np.testing.assert_allclose(out[jump], np.minimum(lo, hi)[jump], atol=1e-6)  # the edge bin: the panel
        panel_bins = np.abs(np.tan(THETA)) <= 0.3
        np.testing.assert_allclose(out[panel_bins], 1.0 / np.cos(THETA[panel_bins]), atol=0.01)
    rng = np.random.default_rng(0)  # random scans with missing returns: the bound still holds
    for _ in range(20):
        s = rng.uniform(0.1, 12.0, 1081)
        s[rng.random(1081) < 0.1] = np.inf
        s[rng.random(1081) < 0.05] = np.nan
        out = laserscan_to_ranges(ranges=s, **UTM)
        bound = np.fmax(np.nan_to_num(s[:-1], nan=np.inf), np.nan_to_num(s[1:], nan=np.inf)).clip(max=30.0)
        assert (out <= bound + 1e-5).all() and np.isfinite(out).all()


def test_rep117_inf_nan_and_out_of_range_values():
    scan = np.full(1081, 5.0)
    scan[300] = np.nan  # invalid -> no return: its bins 299 and 300 take the other reading
    scan[500] = np.inf  # no return: the same
    scan[700] = -np.inf  # too close -> range_min
    scan[600:603] = np.inf  # three missing in a row: the two bins between them read max range
    scan[800] = 45.0  # beyond range_max: no return
    scan[900] = 0.001  # below range_min: range_min
    out = laserscan_to_ranges(ranges=scan, **UTM)
    assert out[299] == out[300] == out[499] == out[500] == out[799] == out[800] == 5.0
    assert out[600] == out[601] == 30.0 and out[599] == out[602] == 5.0
    assert out[699] == out[700] == out[899] == out[900] == np.float32(0.023)
    assert (laserscan_to_ranges(ranges=np.full(1081, np.inf), **UTM) == 30.0).all()
    assert (laserscan_to_ranges(ranges=np.full(1081, np.nan), **UTM) == 30.0).all()
    assert (laserscan_to_ranges(ranges=np.full(1081, 50.0), **{**UTM, "range_max": 60.0}) == 30.0).all()


def test_bad_scans_are_one_line_errors():
    cases = [
        dict(UTM, angle_min=math.radians(-120.0), ranges=np.ones(961)),  # 240 deg: does not cover 270
        dict(UTM, ranges=np.ones(1000)),  # 1000 readings from -135 deg stop short of +135
        dict(UTM, ranges=np.ones(1000), angle_max=math.radians(135.0)),  # wrong length for its angles
        dict(UTM, ranges=np.ones((2, 1081))),
        dict(UTM, ranges=np.ones(1081), rule="nearest"),
        dict(UTM, ranges=np.ones(1081), angle_increment=0.0),
        dict(UTM, ranges=np.ones(1081), range_min=5.0, range_max=1.0),
    ]
    for kw in cases:
        with pytest.raises(ValueError) as e:
            laserscan_to_ranges(**kw)
        assert "\n" not in str(e.value) and str(e.value)
    with pytest.raises(ValueError, match="does not cover|do not cover"):
        laserscan_to_ranges(**cases[0])
    with pytest.raises(ValueError, match="1000 readings"):
        laserscan_to_ranges(**cases[2])


# -- point clouds -----------------------------------------------------------------------------------------------------
def test_pointcloud_wall_and_height_band():
    ys = np.arange(-3.0, 3.0 + 1e-9, 0.002)
    zs = np.linspace(0.1, 1.0, 10)
    wall = np.stack(np.broadcast_arrays(3.0, ys[:, None], zs[None, :]), -1).reshape(-1, 3)  # x = 3 m, |y| <= 3
    rng = np.random.default_rng(1)
    floor = np.c_[rng.uniform(0.3, 2.5, 5000), rng.uniform(-2, 2, 5000), np.full(5000, 0.01)]  # below the band
    ceiling = np.c_[rng.uniform(0.3, 2.5, 5000), rng.uniform(-2, 2, 5000), np.full(5000, 2.0)]  # above it
    behind = np.c_[np.full(100, -1.0), np.linspace(-0.2, 0.2, 100), np.full(100, 0.5)]  # outside the 270 deg view
    junk = np.array([[np.nan, 0.0, 0.5], [1.0, np.inf, 0.5]])
    cloud = rng.permutation(np.concatenate([wall, floor, ceiling, behind, junk]))
    out = pointcloud_to_ranges(cloud, 0.05, 1.5)
    assert out.shape == (1080,) and out.dtype == np.float32
    inside = np.abs(THETA) <= math.radians(44.0)  # the wall spans +-45 deg
    np.testing.assert_allclose(out[inside], 3.0 / np.cos(THETA[inside]), atol=0.01)
    assert (out[np.abs(THETA) > math.radians(45.2)] == 30.0).all()  # no floor, ceiling or behind points leak in
    # the same cloud in a sensor frame 0.4 m above the floor
    shifted = cloud - np.array([0.0, 0.0, 0.4])
    np.testing.assert_array_equal(pointcloud_to_ranges(shifted, 0.05, 1.5, sensor_height=0.4), out)
    # a 360 deg layout sees the points behind at 1 m (bins around +-180 deg)
    full = pointcloud_to_ranges(cloud, 0.05, 1.5, fov_deg=360.0, beams=1440)
    assert abs(float(full[0]) - 1.0) < 0.02 and abs(float(full[-1]) - 1.0) < 0.02
    with pytest.raises(ValueError):
        pointcloud_to_ranges(np.ones((5, 2)), 0.0, 1.0)
    with pytest.raises(ValueError):
        pointcloud_to_ranges(cloud, 1.0, 0.5)


def test_scan_adapter_feeds_the_graph(actor, tmp_path):
    """End to end: a LaserScan through laserscan_to_ranges and the exported graph = the actor on its observation."""
    a = UTM["angle_min"] + UTM["angle_increment"] * np.arange(1081)
    ranges = laserscan_to_ranges(ranges=_wall_scan(a, d=1.2), **UTM)
    goal, vel = np.array([[3.0, 0.3]], np.float32), np.array([[0.2, 0.1]], np.float32)
    obs = ObservationBuilder()(ranges[None], goal, vel)
    with torch.no_grad():
        act = PolicyGraph.from_actor(actor)(torch.from_numpy(ranges[None]), torch.from_numpy(goal),
                                            torch.from_numpy(vel)).numpy()
    assert np.abs(act - _det_action(actor, obs)).max() <= 1e-6
    json.dumps(act.tolist())
