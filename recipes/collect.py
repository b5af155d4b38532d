"""Collect D_exp / D_col (and timeouts) in SEnv1 with TorchRL collectors; resumable after a kill.

Usage::

    python recipes/collect.py                                  # 200k transitions, 9:1, SEnv1
    python recipes/collect.py out=data/small total=5000 policy=expert noise=gaussian workers=2
    python recipes/collect.py policy=results/rl_policy/rl_policy.pt noise_scale=1   # an RL policy, as sampled
    python recipes/collect.py inject=near_miss noise=none      # the old way: clean mean + injected branches
    python recipes/collect.py calibrate=1                      # choose the noise level (no collection)
    python recipes/collect.py launcher=ray ray.address=HEAD_IP:6379   # segments as Ray tasks (the same rows)

Every setting is a field of :class:`fanav_trl.collect.CollectConfig` (the library's collection: this
script reads the command line and calls :func:`fanav_trl.collect.run`); override any with ``key=value``
(typed and checked by :mod:`fanav_trl.config`).

What it does
------------
A *stochastic* data policy drives ``num_envs`` robots of a batched ``NavEnv`` per worker on random
start/goal pairs, through ``torchrl.collectors.Collector`` (``workers=1``) or ``MultiSyncCollector``
(``workers>1``, one process per worker).  :class:`fanav_trl.learn.data.EpisodeSplitter` splits its
own episodes by outcome, as in the paper: successes go to D_exp, collisions to D_col, timeouts to
the timeout store (kept apart, unused by default).  The stored ``"action"`` of every row is the
action the env executed (the sampled one, not the policy's mean).

* ``policy``: ``auto`` (the LiDAR demonstrator checkpoint at ``demonstrator`` if it exists, else the
  privileged ``PlannerExpert``), ``demonstrator`` (that checkpoint, required), ``expert``, or the path
  of any actor checkpoint written by :func:`fanav_trl.learn.models.save_actor` (e.g. an RL policy,
  ``results/rl_policy/rl_policy.pt``; the same actor family as the demonstrator).
* ``noise`` (:class:`fanav_trl.demonstrator.NoiseConfig`): ``sample`` draws from the actor's own
  TanhNormal with its scale multiplied by ``noise_scale`` (``1``: the policy's own distribution, the
  natural choice for an RL policy; the DAgger demonstrator was fitted by regression, so its scale
  head is untrained, about 1, and ``noise_scale`` sets its spread); ``gaussian`` adds white noise of
  std ``noise_std`` = (v [m/s], w [rad/s]) to the mean action; ``correlated`` adds an AR(1)
  (Ornstein-Uhlenbeck) noise of stationary std ``noise_std`` and coefficient ``noise_corr`` per 0.2 s
  step; ``none`` is the deterministic mean.  The PlannerExpert has no distribution: ``gaussian``,
  ``correlated`` or ``none`` only.
* The default ``noise=sample noise_scale=0.424`` is the level that calibration chose for the
  committed demonstrator on random SEnv1 tasks (``results/datasets/calibration_demonstrator.json``,
  written by ``python recipes/collect.py calibrate=1 noise_scale=0.4 calib_tol=0.02
  calib_budget_s=900``: 5 points of 20k frames, 11 min with one worker): its own episodes there
  succeeded 79.8%, collided 15.3% and timed out 5.0% (262 episodes), a collision share of 9.4% of
  the success + collision rows (target 10%; the points at 0.40-0.44 measured 8.6-9.4%, at 0.48
  12.0%), so a collection comes out near 9:1 by itself (the side that fills first drops its
  surplus episodes until the other is full).
* ``inject``: ``none`` (default: every row is the data policy's own action) or ``near_miss``
  (:mod:`fanav_trl.injection`): an *armed* episode (probability ``p_arm``) follows the policy until it
  comes within ``near_range`` m of an obstacle, then a bad controller drives until the end; armed
  episodes that still succeed are dropped (their actions are not the policy's), and ``p_arm`` adapts
  after every segment so that the success:collision *row* ratio approaches
  ``exp_ratio : 1 - exp_ratio``.  Without injection nothing adapts: the ratio comes from the noise.
* Either way, once a side reached its target its further episodes are dropped (not stored; counted
  in ``metadata.json`` ``stats.dropped``) until the other side reaches its own.

The same rows on any x86-64 CPU
-------------------------------
The script first re-executes itself under :data:`fanav_trl.kernels.PIN` (numpy's, ATen's and MKL's
AVX2 kernels; a CPU's own AVX-512 kernels round some results differently, and one differing bit
changes a trajectory from that step on).  ``metadata.json`` records the kernels in force
(``stats.kernels``); a resume under other kernels is refused.  ``FANAV_PIN_KERNELS=0`` collects
with the CPU's own kernels.

On Ray (``launcher=ray``)
------------------------
With the ``distributed`` extra, ``launcher=ray`` simulates the segments as Ray tasks
(:class:`fanav_trl.segments.AheadSegments`; a local Ray, or ``ray.address=HOST:PORT`` to join a
cluster) and this process stores them in order, so the dataset, its counts and its statistics are
those of ``launcher=local``, row for row.  With ``inject=none`` a segment's rows depend on its seeds
only, so ``in_flight`` segments (default: the cluster's CPUs // ``workers``) run at once and the
ones past the end are cancelled; with ``inject=near_miss`` the next segment's ``p_arm`` depends on the
last one's rows, so one segment runs at a time.  The workers get this process's kernel pin as Ray
environment variables, and a segment simulated under other kernels is refused in one line.  A
segment whose worker dies is run again (``ray.max_retries``); only this process writes the folder.
``launcher``, ``ray.*`` and ``in_flight`` are not part of the dataset's identity: a run begun on Ray
resumes locally and the other way round.

Calibration (``calibrate=1``)
-----------------------------
:func:`calibrate_noise` searches the noise level (``noise_scale`` for ``sample``, a factor on
``noise_std`` for ``gaussian`` / ``correlated``, starting from the configured value) so that the
policy's own episodes (no injection) give a collision share of the success + collision *rows* near
``1 - exp_ratio``.  Every point runs ``calib_frames`` env frames with the same segment rule as the
collection (episodes started within the budget, run to their end) on NavEnv's *random* tasks of
``scenario`` (``tasks=None``), with seeds of their own (``SeedSequence([seed, 0, 0xCA1])``, never a
collection segment's): no evaluation or validation task is read.  The search brackets the target
(doubling or halving the level), then interpolates, for at most ``calib_points`` points (and no
point that would end after ``calib_budget_s`` seconds), stopping early within ``calib_tol`` (10%) of it;
the point measured closest to the target is chosen.  It prints and writes ``calib_out`` (default
``results/datasets/calibration_<policy name>.json``): the chosen settings, every point's success /
collision / timeout rates and row share, and the wall time.  Nothing is collected.
``calibration=<that file>`` collects with the noise it chose (the file must match the policy
checkpoint, scenario, robot and noise kind) and records it in ``metadata.json``.

``metadata.json`` (every setting that determines the data, the counts and statistics) and the
segment rule behind exact resume are described in :mod:`fanav_trl.collect`: rerunning *the same
command* after a kill (``kill -9`` included) produces the same dataset, row for row, as an
uninterrupted run (tested in ``tests/test_collect.py``).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# the library's names, also read from this script by recipes/compare.py, bench/ and the tests
from fanav_trl.collect import (  # noqa: E402, F401
    CollectConfig,
    adapt_p_arm,
    build_collector,
    check_config,
    measure_policy,
    resolve_policy,
    run,
    run_calibration,
    segment_seeds,
)
from fanav_trl.config import parse_config  # noqa: E402
from fanav_trl.kernels import reexec_pinned  # noqa: E402
from fanav_trl.noise_calibration import (  # noqa: E402, F401
    CALIBRATION_KIND,
    calibrate_noise,
    calibration_seeds,
    load_calibration,
    policy_digest,
)


def parse_cli(argv: list[str], cfg: CollectConfig | None = None) -> CollectConfig:
    """``key=value`` over :class:`CollectConfig`'s defaults (or over the values of ``cfg``)."""
    return parse_config(CollectConfig if cfg is None else cfg, argv)


def main(argv=None) -> int:
    cfg = parse_cli(sys.argv[1:] if argv is None else argv)
    run(cfg)
    return 0


if __name__ == "__main__":
    reexec_pinned()  # numpy / torch / MKL at their AVX2 kernels: the same rows on any x86-64 CPU (fanav_trl.kernels)
    raise SystemExit(main())
