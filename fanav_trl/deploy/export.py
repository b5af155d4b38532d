"""One graph from raw sensor values to the deterministic action: :func:`export_policy`.

:class:`PolicyGraph` (a plain ``torch.nn.Module``, no TorchRL inside) takes

* ``ranges`` ``[B, 1080]`` float32 metres (increasing beam angle, ``+inf`` allowed),
* ``goal`` ``[B, 2]`` float32 = (d [m], phi [rad]) in the robot frame,
* ``velocity`` ``[B, 2]`` float32 = (v [m/s], w [rad/s]), the last applied command,

builds the observation as :class:`~fanav_trl.deploy.observation.ObservationBuilder` does
(min-pooling into sectors, clipping at 5 m / 10 m, normalisation by v_max / w_max, goal angle
wrapped into (-pi, pi]) and returns ``action`` ``[B, 2]`` = (v [m/s], w [rad/s]): the actor's
deterministic action, which for our ``TanhNormal(tanh_loc=False, low, high)`` actor (see
:mod:`fanav_trl.learn.models`) is TorchRL's ``deterministic_sample``: the Gaussian's mean ``loc``
(first half of the MLP output, as ``NormalParamExtractor`` splits it) through the distribution's
transforms, ``SafeTanhTransform`` (``tanh`` clamped to +-(1 - 1e-6), float32's resolution) and
the affine map ``(high + low) / 2 + (high - low) / 2 * t``. The scale head is not in the graph.

Formats (:func:`export_policy`):

* ``"pt2"``: ``torch.export.export`` with a dynamic batch dimension, saved by
  ``torch.export.save``; load with ``torch.export.load(path).module()`` (torch only).
* ``"onnx"``: ``torch.onnx.export(..., dynamo=True)``, opset :data:`ONNX_OPSET` (18), one file
  with the weights inside, inputs ``ranges``, ``goal``, ``velocity`` and output ``action``, a
  dynamic batch dimension; run it with ``onnxruntime`` alone. The dynamo exporter is used because
  it goes through the same ``torch.export`` program as ``"pt2"`` (one graph, two files), is
  torch 2.13's default and supported path, whereas the TorchScript exporter (``dynamo=False``)
  is deprecated since torch 2.9 and warns on every call; it needs ``onnxscript`` (pinned with
  ``onnx`` and ``onnxruntime`` in the ``deploy`` extra).

Neither file needs torchrl, tensordict or fanav_trl to run.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import torch
from torch import nn

from fanav_trl.deploy.observation import ANGLE_TOLERANCE, ObservationBuilder

__all__ = ["PolicyGraph", "export_policy", "FORMATS", "ONNX_OPSET", "INPUT_NAMES", "OUTPUT_NAMES"]

FORMATS = ("onnx", "pt2")
ONNX_OPSET = 18
INPUT_NAMES = ("ranges", "goal", "velocity")
OUTPUT_NAMES = ("action",)


def _actor_parts(actor) -> tuple[nn.Module, torch.Tensor, torch.Tensor, int]:
    """(MLP, low, high, obs_dim) of a ``fanav_trl.learn.models.make_actor`` actor, without importing it."""
    cfg = getattr(actor, "fanav_config", None)
    if cfg is None:
        raise ValueError("export_policy needs an actor built by fanav_trl.learn.models.make_actor / load_actor "
                         "(no fanav_config found)")
    try:
        net = actor.module[0].module  # TensorDictModule(Sequential(MLP, NormalParamExtractor))
        mlp = net[0]
    except (AttributeError, IndexError, TypeError):
        raise ValueError("export_policy: the actor is not the make_actor layout "
                         "(ProbabilisticActor(TensorDictModule(Sequential(MLP, NormalParamExtractor))))") from None
    low = torch.as_tensor(cfg["action_low"], dtype=torch.float32)
    high = torch.as_tensor(cfg["action_high"], dtype=torch.float32)
    return mlp, low, high, int(cfg["obs_dim"])


class PolicyGraph(nn.Module):
    """Raw ranges, goal (d, phi), velocity (v, w) -> deterministic action (see the module doc).

    Args:
        mlp: the actor's network before ``NormalParamExtractor`` (output ``2 * act_dim``: loc, then
            the scale pre-activation); copied, so later training does not change the graph.
        low, high: action bounds ``[act_dim]``.
        builder: the observation layout (:class:`ObservationBuilder`, default the paper's robot).
    """

    def __init__(self, mlp: nn.Module, low: torch.Tensor, high: torch.Tensor,
                 builder: ObservationBuilder | None = None):
        super().__init__()
        import copy

        self.builder = builder if builder is not None else ObservationBuilder()
        self.mlp = copy.deepcopy(mlp).float().eval()
        for p in self.mlp.parameters():
            p.requires_grad_(False)
        low = torch.as_tensor(low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(high, dtype=torch.float32).reshape(-1)
        self.act_dim = int(low.numel())
        # TanhNormal's _PatchedAffineTransform(loc=(high + low) / 2, scale=(high - low) / 2), in float32
        self.register_buffer("mid", (high + low) / 2)
        self.register_buffer("halfwidth", (high - low) / 2)
        self.tanh_lim = 1.0 - torch.finfo(torch.float32).resolution  # SafeTanhTransform's clamp
        b = self.builder
        self.sectors, self.per_sector = b.sectors, b.beams // b.sectors
        self.inv_obs_range = float(torch.tensor(1.0 / b.obs_range, dtype=torch.float32))

    @classmethod
    def from_actor(cls, actor, builder: ObservationBuilder | None = None) -> PolicyGraph:
        mlp, low, high, obs_dim = _actor_parts(actor)
        builder = builder if builder is not None else ObservationBuilder()
        if builder.obs_dim != obs_dim:
            raise ValueError(f"the actor takes {obs_dim} observation floats but the builder makes "
                             f"{builder.obs_dim} ({builder.sectors} sectors + 4); pass ObservationBuilder(sectors=...)")
        return cls(mlp, low, high, builder)

    def observation(self, ranges: torch.Tensor, goal: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
        """The ``[B, sectors + 4]`` observation (float32) from the raw inputs."""
        b = self.builder
        pooled = ranges.reshape(-1, self.sectors, self.per_sector).amin(dim=-1)
        lidar = torch.clamp(pooled, max=b.obs_range) * self.inv_obs_range
        d = torch.clamp(goal[:, 0:1], max=b.goal_range) / b.goal_range
        phi = goal[:, 1:2]
        x = math.pi - phi
        wrapped = math.pi - (x - torch.floor(x / (2 * math.pi)) * (2 * math.pi))
        inside = (phi > -math.pi - ANGLE_TOLERANCE) & (phi <= math.pi + ANGLE_TOLERANCE)
        phi = torch.where(inside, phi, wrapped) / math.pi
        v = velocity[:, 0:1] / b.v_max
        w = velocity[:, 1:2] / b.w_max
        return torch.cat([lidar, d, phi, v, w], dim=-1)

    def action_from_observation(self, obs: torch.Tensor) -> torch.Tensor:
        """TanhNormal's deterministic sample of the actor for ``obs`` ``[B, D]``."""
        loc = self.mlp(obs)[..., : self.act_dim]
        t = torch.clamp(torch.tanh(loc), -self.tanh_lim, self.tanh_lim)
        return self.mid + self.halfwidth * t

    def forward(self, ranges: torch.Tensor, goal: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
        return self.action_from_observation(self.observation(ranges, goal, velocity))


def _example_inputs(builder: ObservationBuilder, batch: int = 2) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(0)
    ranges = 0.3 + 10.0 * torch.rand(batch, builder.beams, generator=g)
    goal = torch.stack([5.0 * torch.rand(batch, generator=g), torch.rand(batch, generator=g) * 6.0 - 3.0], 1)
    vel = torch.stack([0.5 * torch.rand(batch, generator=g), torch.rand(batch, generator=g) * 3.0 - 1.5], 1)
    return ranges, goal, vel


def _exported_program(graph: PolicyGraph) -> torch.export.ExportedProgram:
    batch = torch.export.Dim("batch", min=1, max=1 << 16)
    shapes = {"ranges": {0: batch}, "goal": {0: batch}, "velocity": {0: batch}}
    with torch.no_grad():
        return torch.export.export(graph, _example_inputs(graph.builder), dynamic_shapes=shapes, strict=False)


def export_policy(actor, path: str | os.PathLike, format: str = "onnx", *,
                  builder: ObservationBuilder | None = None) -> Path:
    """Write the actor's deterministic policy, observation building included, as one graph.

    Args:
        actor: a ``make_actor`` / ``load_actor`` actor (``fanav_config`` with obs_dim and bounds).
        path: output file (``.onnx`` or ``.pt2`` by convention; the parent is created).
        format: ``"onnx"`` (opset :data:`ONNX_OPSET`, dynamo exporter) or ``"pt2"`` (``torch.export``).
        builder: the observation layout (default: 1080 beams, 36 sectors, 5 m, 10 m, the paper's
            v_max / w_max); its ``sectors + 4`` must match the actor's obs_dim.

    Returns:
        The path written. Inputs ``ranges [B, beams]``, ``goal [B, 2]``, ``velocity [B, 2]``
        (float32), output ``action [B, 2]`` (see the module doc).
    """
    if format not in FORMATS:
        raise ValueError(f"format={format!r} is not one of {', '.join(map(repr, FORMATS))}")
    graph = PolicyGraph.from_actor(actor, builder)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ep = _exported_program(graph)
    if format == "pt2":
        torch.export.save(ep, str(path))
        return path
    import logging
    import warnings

    log = logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)  # "torchvision is not installed" notices of the op registry
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            prog = torch.onnx.export(ep, f=None, input_names=list(INPUT_NAMES),
                                     output_names=list(OUTPUT_NAMES),
                                     opset_version=ONNX_OPSET, dynamo=True, external_data=False, verbose=False)
    finally:
        log.setLevel(level)
    prog.save(str(path), external_data=False)
    _annotate_onnx(path, graph)
    return path


def _annotate_onnx(path: Path, graph: PolicyGraph) -> None:
    """Name the dynamic batch dimension ``batch`` and store the layout in the model's metadata."""
    import json

    import onnx

    model = onnx.load(str(path))
    g = model.graph
    batch = {d.dim_param for v in list(g.input) + list(g.output) for d in v.type.tensor_type.shape.dim[:1]
             if d.dim_param}
    for v in list(g.input) + list(g.output) + list(g.value_info):
        for d in v.type.tensor_type.shape.dim:
            if d.dim_param in batch:
                d.dim_param = "batch"
    b = graph.builder
    meta = {
        "fanav_trl.inputs": f"ranges [batch, {b.beams}] float32 m (increasing beam angle, +inf allowed); "
                            "goal [batch, 2] float32 (d m, phi rad, robot frame); "
                            "velocity [batch, 2] float32 (v m/s, w rad/s, last command)",
        "fanav_trl.output": "action [batch, 2] float32 (v m/s, w rad/s), deterministic, inside the bounds",
        "fanav_trl.layout": json.dumps({"beams": b.beams, "sectors": b.sectors, "obs_range": b.obs_range,
                                        "goal_range": b.goal_range, "v_max": b.v_max, "w_max": b.w_max,
                                        "action_low": (graph.mid - graph.halfwidth).tolist(),
                                        "action_high": (graph.mid + graph.halfwidth).tolist()}),
    }
    for k, v in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(model, str(path))
