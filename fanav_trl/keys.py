"""The TensorDict keys where the two wings meet (the one place they are documented).

Env / collector side (``fanav_trl.sim.env.NavEnv``), per robot of a batch ``[N]``:

=====================  =======  ===========================================================
key                    shape    meaning
=====================  =======  ===========================================================
``observation``        (D,)     policy input, float32: ``lidar_bins`` min-pooled ranges
                                 ``min(r, obs_range)/obs_range`` (obs_range 5 m), then goal
                                 distance ``min(d, 10)/10``, goal angle ``phi/pi`` in the robot
                                 frame, ``v/v_max``, ``w/w_max``.  D = lidar_bins + 4 (40).
``scan``               (1080,)  full LiDAR ranges, metres (misses = max range)
``goal``               (2,)     goal (d [m], phi [rad], wrapped to (-pi, pi]) in robot frame
``velocity``           (2,)     current (v [m/s], w [rad/s])
``pose``               (3,)     (x [m], y [m], theta [rad]); privileged (expert, plots)
``collision``          (1,)     bool, the disc touched an obstacle this step
``success``            (1,)     bool, within goal radius this step
``action``             (2,)     (v_cmd [m/s], w_cmd [rad/s]), clipped to the robot profile
``("next", "reward")`` (1,)     paper reward: r_s, r_c or c1 * (d_t - d_{t+1})
``("next", "terminated")`` (1,) success or collision
``("next", "truncated")``  (1,) step limit reached
=====================  =======  ===========================================================

Dataset side (``fanav_trl.learn.data``), one row per transition; per-row scalars have shape (1,):

=============================  =============================================================
``is_exp``                     bool, True for rows of D_exp (set again by RatioReplayBuffer)
``episode``                    int64 global episode id
``step``                       int64 index of the transition in its episode
``regime``                     int64 collection regime of the episode (0 clean, 1 armed but not
                               triggered, 2 noise burst, 3 drive-at-goal, 4 frozen turn)
``injected``                   bool, this action came from an injected bad controller
``pose``, ``goal``             as above (kept for plots and diagnostics; never a policy input)
``("next", "observation")``    the observation after the step; also ``("next", "pose")``,
                               ``("next", "success")``, ``("next", "collision")``,
                               ``("next", "reward")``, ``("next", "terminated")``,
                               ``("next", "truncated")``, ``("next", "done")``
``scan``                       only when collected with ``keep_scan=True`` (1080 floats a row)
=============================  =============================================================
"""

OBSERVATION = "observation"
ACTION = "action"
IS_EXP = "is_exp"
EPISODE = "episode"
STEP = "step"
