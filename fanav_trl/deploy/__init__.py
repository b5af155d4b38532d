"""Running a trained actor outside the simulator: observation building, exported graphs, sensor adapters.

Imports neither PyBullet, nor :mod:`fanav_trl.sim` (beyond what ``import fanav_trl`` registers for
gymnasium), nor the training code, nor TorchRL; ``import fanav_trl.deploy`` needs numpy alone, and
:func:`export_policy` / :class:`PolicyGraph` (imported on first use) need torch.

* :class:`ObservationBuilder` -- raw ranges + goal (d, phi) + velocity (v, w) -> the 40 floats.
* :func:`export_policy` -- the deterministic action, observation building and action bounds inside,
  as one ONNX (opset 18) or ``torch.export`` (``.pt2``) graph.
* :func:`laserscan_to_ranges` -- ROS ``sensor_msgs/LaserScan`` fields -> the 1080-beam layout.
* :func:`pointcloud_to_ranges` -- a 3-D LiDAR cloud -> the same layout.
"""

from __future__ import annotations

import importlib

from fanav_trl.deploy.observation import GOAL_RANGE, OBS_RANGE, ObservationBuilder
from fanav_trl.deploy.scan import beam_angles, laserscan_to_ranges, pointcloud_to_ranges

_LAZY = {"export_policy": "fanav_trl.deploy.export", "PolicyGraph": "fanav_trl.deploy.export",
         "FORMATS": "fanav_trl.deploy.export", "ONNX_OPSET": "fanav_trl.deploy.export"}

__all__ = ["FORMATS", "GOAL_RANGE", "OBS_RANGE", "ONNX_OPSET", "ObservationBuilder", "PolicyGraph", "beam_angles",
           "export_policy", "laserscan_to_ranges", "pointcloud_to_ranges"]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'fanav_trl.deploy' has no attribute {name!r}")
