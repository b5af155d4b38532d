"""Can the failure information reach the actor?  Diagnostics on trained runs' checkpoints.

IQL-CA puts D_col rows into the critic's batches only; its actor learns from them through the
advantage weights ``exp(beta * A)``, ``A = min Q_target(s, a) - V(s)``, on D_exp rows.  The functions
here measure each link of that chain on a run's saved networks (``recipes/critic_diagnostics.py``
runs them on a folder of runs and writes the report), one module per link:

* :mod:`~fanav_trl.diagnostics.checkpoint` -- :func:`load_run`: the actor, twin Q (online and target)
  and V of a run, rebuilt from a training checkpoint (``<run>/checkpoints/ckpt_<step>.pt``,
  ``torch.load(weights_only=True)``) as modules; :func:`deterministic` actions;
* :mod:`~fanav_trl.diagnostics.advantage` -- :func:`actor_weights` / :func:`ess`: the actor's weights and
  their effective sample size ``(sum w)^2 / (n sum w^2)`` (the definition of
  :func:`fanav_trl.learn.training.diagnostics`), 1 = uniform weights, i.e. behaviour cloning of D_exp;
  :func:`nearest_neighbours` / :func:`neighbour_spread`: the std of A among the k nearest D_exp states
  (observation space, exact brute force) next to its global std: A can only move the actor where it
  differs between similar states;
* :mod:`~fanav_trl.diagnostics.contrast` -- :func:`action_contrast`: min Q over a grid of actions around
  the data action, at near-obstacle states (:func:`near_obstacle`): does the critic prefer another
  action there, and by how much?
* :mod:`~fanav_trl.diagnostics.distance` -- :func:`policy_distance` / :func:`policy_distances`: mean
  normalised distance of deterministic actions between two policies, against the seed-to-seed spread
  of BC;
* :mod:`~fanav_trl.diagnostics.states` -- :func:`observations_at`, :func:`sample_states`,
  :func:`rollout_states`: observations built by the simulator's own code
  (:class:`~fanav_trl.sim.env.NavSim` LiDAR and :meth:`~fanav_trl.sim.env.NavSim.observe`) at given
  poses, at sampled task states, or along a policy's rollouts on a room's validation tasks;
* :mod:`~fanav_trl.diagnostics.valuemap` -- :func:`value_map` / :func:`save_value_maps`: V(x, y) over a
  room for a fixed goal (heading at the goal, v = w = 0), cells where the robot's disc overlaps an
  obstacle masked, drawn side by side;
* :mod:`~fanav_trl.diagnostics.ranking` -- :func:`branch_crashes`: ground-truth collisions of candidate
  actions by branched rollouts from recorded states (:func:`pre_crash_rows`: the states just before a
  rollout's collisions); :func:`state_ranking` / :func:`ranking_metrics` /
  :func:`paired_ranking_difference`: does a score (risk critic, IQL's ``V - min Q``) rank them by outcome?

:func:`~fanav_trl.diagnostics.pool.exp_pool` draws the fixed pool of D_exp rows (states and data actions)
they are measured on; :mod:`~fanav_trl.diagnostics.tensors` holds what they share (float32 conversion,
chunked network calls).
Every name is importable from ``fanav_trl.diagnostics``.  Units: actions are (v [m/s], w [rad/s]);
observations follow :mod:`fanav_trl.sim.observation` (``lidar_bins`` min-pooled sectors / 5 m, goal
distance / 10 m, goal angle / pi, v / v_max, w / w_max).
"""

from __future__ import annotations

from fanav_trl.diagnostics.advantage import (
    MAX_WEIGHT,
    NeighbourSpread,
    actor_weights,
    ess,
    nearest_neighbours,
    neighbour_spread,
)
from fanav_trl.diagnostics.checkpoint import RunModels, checkpoint_steps, deterministic, load_run
from fanav_trl.diagnostics.contrast import ActionContrast, action_contrast, near_obstacle, offsets
from fanav_trl.diagnostics.distance import policy_distance, policy_distances
from fanav_trl.diagnostics.pool import exp_pool
from fanav_trl.diagnostics.ranking import (
    branch_crashes,
    paired_ranking_difference,
    pre_crash_rows,
    ranking_metrics,
    state_ranking,
)
from fanav_trl.diagnostics.states import make_sim, observations_at, rollout_states, sample_states
from fanav_trl.diagnostics.tensors import CHUNK, Tensorish
from fanav_trl.diagnostics.valuemap import ValueMap, save_value_maps, value_map

__all__ = [
    "RunModels",
    "checkpoint_steps",
    "load_run",
    "actor_weights",
    "ess",
    "nearest_neighbours",
    "neighbour_spread",
    "NeighbourSpread",
    "near_obstacle",
    "action_contrast",
    "ActionContrast",
    "offsets",
    "policy_distance",
    "policy_distances",
    "deterministic",
    "exp_pool",
    "make_sim",
    "observations_at",
    "sample_states",
    "rollout_states",
    "value_map",
    "ValueMap",
    "save_value_maps",
    "branch_crashes",
    "state_ranking",
    "pre_crash_rows",
    "ranking_metrics",
    "paired_ranking_difference",
    "MAX_WEIGHT",
    "CHUNK",
    "Tensorish",
]
