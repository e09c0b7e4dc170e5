# The built-in scenario of Wu et al., IEEE TWC 2024, Section V. Values the paper omits are marked "ours"
# (docs/design.md §3); every one is a field you can change with --set or in a copy of this file.
name: paper
timing:
  tti: 0.001          # T = 1 ms
  n_tti: 99           # N_TTI
  n_m: 9              # N_M, Eq. 9
channel:
  environment: urban  # ours: the Al-Hourani urban preset sets a = 9.61, b = 0.16, eta_LoS = 1 dB, eta_NLoS = 20 dB
                      # (set a, b, eta_los_db, eta_nlos_db here to override the preset one by one)
  carrier_hz: 5.0e9   # f_c = 5 GHz
  alpha: 2.0          # ours: free space
  power_dbm: 18.0     # P
  noise_dbm: -104.0   # sigma^2
  gamma_th_db: 5.5    # gamma_th
  bandwidth_hz: 1.0e6 # ours: B = 1 MHz
  n_cc_bytes: 104     # N_CC
  bs_position: [0.0, 0.0, 0.0]   # ours
link:
  k_max: 3            # ours (the paper's figures sweep 1..5)
  t_rep: 5.0e-5       # T_rep = 50 us
queue:
  q_max: 10           # Q_max
  budget: true        # ours: each command runs for at most T (docs/design.md §3)
actions:
  vx: [-5000, -4000, -3000, -2000, -1000, 0, 1000, 2000, 3000, 4000, 5000]
  vy: [-5000, -4000, -3000, -2000, -1000, 0, 1000, 2000, 3000, 4000, 5000]
  vz: [0]
trajectory:
  kind: line          # ours: g_i = p_0 + i T (3000, 2000, 0)
  p0: [80.0, 80.0, 20.0]
  velocity: [3000.0, 2000.0, 0.0]
  seed: 7
  radius: 500.0       # ours: R
fleet:
  vehicles: 1         # the paper's single UAV (beyond the paper: N vehicles sharing the BS, docs/design.md §3)
  sharing: parallel
emulation:
  time_scale: 100.0   # wall seconds per emulated second
