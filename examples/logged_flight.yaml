# A logged flight as the target: the paper's setting flying 10 s of examples/flight.tlog (a circle of 120 m at
# 12 m/s, written by examples/flight_logs.py) over its 99 TTIs, so the track is flown 101 times faster than logged,
# at the paper's speeds (1212 m/s; the line's is 3606 m/s).
#   gsrc-mav simulate --scenario examples/logged_flight.yaml --scheme all --runs 500
# The ULog of the same flight: --set trajectory.kind=ulog --set trajectory.file=flight.ulg
name: logged-flight
trajectory:
  kind: tlog
  file: flight.tlog         # relative to this file
  position: local           # LOCAL_POSITION_NED; global: GLOBAL_POSITION_INT through the tangent plane
  start: 10.0               # g_0: the track 10 s after its first position (2 s into the circle)
  end: 20.0                 # g_99: 10 s later
