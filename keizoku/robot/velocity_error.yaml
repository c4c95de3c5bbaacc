# Velocity-error model of the walking gait (thesis Eqs. 4.7-4.9, Table 4.1's form), read by
# keizoku.world_model.localization.LocalizationNode (LocalizationConfig.walk_error).
# Written by `keizoku identify velocity-error` (keizoku/benchmarks/localize.py) from walks in sim
# scored against ground truth (identification only: the estimator never reads ground truth).
# The local velocity is N(gait target + bias, diag(sigma^2)) per 25 ms filter step;
# x y z in m/s, roll pitch yaw in rad/s. Edit freely; comments are not kept on a rewrite.
schema: keizoku.velocity_error/1
walk:
  bias:
    x: 0.001745
    y: -0.000157
    z: 4.0e-05
    roll: 4.2e-05
    pitch: 0.000137
    yaw: -4.6e-05
  sigma:
    x: 0.027796
    y: 0.085841
    z: 0.010127
    roll: 0.055025
    pitch: 0.023973
    yaw: 0.020879
  identified:
    tool: keizoku identify velocity-error
    date: '2026-12-13'
    scene: flat
    seeds:
    - 0
    loops: 1
    windows: 67
    walking_s: 70.9
    window_s: 1.0
    step_s: 0.025
    widen: 1.5
