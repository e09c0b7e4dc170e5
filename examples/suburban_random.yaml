# A scenario of one's own: the paper's setting moved to a suburb, flying the random trajectory, with a longer
# repetition budget and one composed scheme beyond the paper's four.
#   gsrc-mav simulate --scenario examples/suburban_random.yaml --scheme tucf,vaqom,fb_pro_vaqom --runs 500
name: suburban-random
channel:
  environment: suburban     # Al-Hourani suburban: a = 4.88, b = 0.43, eta = 0.1 / 21 dB
  bandwidth_hz: 5.0e+5      # a narrower channel: longer t_CC (Eq. 4)
link:
  k_max: 4
  t_rep: 1.0e-4             # (K_max - 1) T_rep = 0.3 ms <= T
trajectory:
  kind: random
  seed: 21
  radius: 300.0
schemes:
  fb_pro_vaqom: {generator: feedback, link: proactive, queue: vaqom}
  tucf_pro: {generator: planned, link: proactive, queue: latest}
