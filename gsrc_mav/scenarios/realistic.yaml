# For flying a real SITL autopilot (ArduPilot, PX4) in real time through the emulator: the paper's channel and
# schemes at a control rate and speeds a multicopter can follow. Ours throughout (not the paper's Section V).
name: realistic
timing:
  tti: 0.1            # T = 100 ms: a 10 Hz velocity-setpoint stream, as GCS offboard loops commonly use
  n_tti: 300          # 30 s of flight
  n_m: 9
channel:
  environment: urban
  bandwidth_hz: 5.0e+4   # B = 50 kHz: t_CC = 1.5 ms (mean LoS SNR at p_0) to 7.6 ms (at threshold), Eq. 4
link:
  k_max: 3
  t_rep: 5.0e-3       # (K_max - 1) T_rep = 10 ms, well inside T
queue:
  q_max: 10
  budget: true
actions:
  vx: [-10, -8, -6, -4, -2, 0, 2, 4, 6, 8, 10]   # m/s: the paper's 11 x 11 action grid, scaled to a multicopter
  vy: [-10, -8, -6, -4, -2, 0, 2, 4, 6, 8, 10]
  vz: [0]
trajectory:
  kind: line
  p0: [80.0, 80.0, 20.0]
  velocity: [6.0, 4.0, 0.0]   # the paper's (3000, 2000, 0) direction at 7.2 m/s
  radius: 500.0
emulation:
  time_scale: 1.0     # real time: the autopilot's own clock
