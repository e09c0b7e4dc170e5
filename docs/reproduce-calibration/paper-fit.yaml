# The paper scenario with the constants the paper does not state calibrated to its three reductions vs
# TUCF (VA-QOM -40.61 %, DeepPro -86.92 %, GSRC -91.51 %). Written by
#   gsrc-mav reproduce --calibrate --out /tmp/runs/cal --runs 1000 --workers 2 --bandwidths-khz 100,120,150,200,300,500,1000
# Chosen: B = 500 kHz, TUCF/VA-QOM link proactive; ours at that point VA-QOM -42.39 %,
# DeepPro -95.90 %, GSRC -96.57 %: distance (largest |ours - paper|) 9.0 pp.
# Every other value is paper.yaml's (see it for what is the paper's and what is ours).
name: paper-fit
timing:
  tti: 0.001
  n_tti: 99
  n_m: 9
channel:
  environment: urban
  carrier_hz: 5.0e9
  alpha: 2.0
  power_dbm: 18.0
  noise_dbm: -104.0
  gamma_th_db: 5.5
  bandwidth_hz: 500000.0
  n_cc_bytes: 104
  bs_position:
  - 0.0
  - 0.0
  - 0.0
link:
  k_max: 3
  t_rep: 5.0e-05
queue:
  q_max: 10
  budget: true
actions:
  vx:
  - -5000
  - -4000
  - -3000
  - -2000
  - -1000
  - 0
  - 1000
  - 2000
  - 3000
  - 4000
  - 5000
  vy:
  - -5000
  - -4000
  - -3000
  - -2000
  - -1000
  - 0
  - 1000
  - 2000
  - 3000
  - 4000
  - 5000
  vz:
  - 0
trajectory:
  kind: line
  p0:
  - 80.0
  - 80.0
  - 20.0
  velocity:
  - 3000.0
  - 2000.0
  - 0.0
  seed: 7
  radius: 500.0
fleet:
  vehicles: 1
  sharing: parallel
emulation:
  time_scale: 100.0
schemes:
  tucf:
    link: proactive
  vaqom:
    link: proactive
