# Thermal estimator parameters per joint class (keizoku.world_model.thermal; thesis ch. 3).
# Written by keizoku.world_model.thermal.save_thermal_file / write_identified: edit values freely,
# but comments other than this header are not kept when the identification tool rewrites the file.
#
# Model (Eq. 3.4 in the torque form of Eq. 3.12):  dT/dt = k_h * tau^2 - k_c * (T - T_a)
#   k_h        heat coefficient K'_h            [degC / (N^2 m^2 s)]
#   k_c        radiation coefficient K_c         [1/s]   (time constant 1/k_c)
#   T_max_c    limit on the estimate, Eq. 3.14   [degC]  (margin below the 150-155 degC winding cut-off)
#   T_a_c      ambient temperature               [degC]
#   horizon_s  look-ahead of Eq. 3.14            [s]     (thesis: 120 s)
# Optional corrections of the heat input (all 0 = the thesis's model; see the module docstring):
#   alpha_per_k    copper: k_h(T_w) = k_h*(1 + alpha*(T_w - T_a)), k_h at ambient   [1/K]
#   winding_ratio  winding above the node, T_w = T + (rho/k_c)*q (rho x the steady rise) [-]
#   winding_lag_s  heat reaches the node through the winding's lag                  [s]
# `keizoku identify thermal` fits all of them (Eqs. 3.5-3.10 extended; --thesis-model: k_h, k_c only).
# Classes are the drive classes of keizoku/robot/description.py (DRIVES). `defaults` fill keys a
# class leaves out; `joints` may override single joints by name (same keys).
schema: keizoku.thermal_params/1
defaults:
  T_max_c: 100.0
  T_a_c: 25.0
  horizon_s: 120.0
  alpha_per_k: 0.0
  winding_ratio: 0.0
  winding_lag_s: 0.0
classes:
  hip_yaw:
    k_h: 4.1e-05
    k_c: 0.0055
    source: R_e/C = 1.0e-3 K/(A^2 s) (what both STARO Table 3.2 rows give) over JAXON k_tau^2; k_c STARO normal (k_tau 4.92 N m/A)
  hip_roll:
    k_h: 1.6e-05
    k_c: 0.0055
    source: STARO Table 3.2 normal joint (= R_e/C 1.0e-3 over k_tau 7.87 N m/A)
  hip_pitch:
    k_h: 1.05e-05
    k_c: 0.0056
    source: STARO Table 3.2 water-cooled (double motor, k_tau 9.84 N m/A)
  knee:
    k_h: 1.05e-05
    k_c: 0.0056
    source: STARO Table 3.2 water-cooled (double motor, k_tau 9.84 N m/A)
  ankle_pitch:
    k_h: 2.9e-05
    k_c: 0.0055
    source: R_e/C = 1.0e-3 K/(A^2 s) (what both STARO Table 3.2 rows give) over JAXON k_tau^2; k_c STARO normal (k_tau 5.90 N m/A)
  ankle_roll:
    k_h: 4.1e-05
    k_c: 0.0055
    source: R_e/C = 1.0e-3 K/(A^2 s) (what both STARO Table 3.2 rows give) over JAXON k_tau^2; k_c STARO normal (k_tau 4.95 N m/A)
  waist_roll:
    k_h: 4.0e-06
    k_c: 0.0055
    source: R_e/C = 1.0e-3 K/(A^2 s) (what both STARO Table 3.2 rows give) over JAXON k_tau^2; k_c STARO normal (double motor, k_tau 15.7 N m/A)
  waist_pitch:
    k_h: 4.0e-06
    k_c: 0.0055
    source: R_e/C = 1.0e-3 K/(A^2 s) (what both STARO Table 3.2 rows give) over JAXON k_tau^2; k_c STARO normal (double motor, k_tau 15.7 N m/A)
  waist_yaw:
    k_h: 1.6e-05
    k_c: 0.0055
    source: R_e/C = 1.0e-3 K/(A^2 s) (what both STARO Table 3.2 rows give) over JAXON k_tau^2; k_c STARO normal (k_tau 7.87 N m/A)
  small:
    k_h: 1.6e-05
    k_c: 0.0045
    source: 'arms and neck, light mounting: R_e/C = 1.4e-3 K/(A^2 s) over k_tau^2 (9.45 N m/A), 222 s time constant'
