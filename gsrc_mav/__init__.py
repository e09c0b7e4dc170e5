"""gsrc-mav: the GSRC framework (Wu et al., IEEE TWC 2024) as a MAVLink link emulator and simulator.

Layers, each importing only from those below it:

- ``model/``     the paper's parts (channel, repetition, queues, kinematics, generators, trajectories, metrics,
                 scenario, draws); time is an argument, randomness is passed in.
- ``sim/``       the event engine (one episode at a time) and the array engine (many runs at once).
- ``rl/``        the Gymnasium environment, DeepPro's DQN and its checkpoints.
- ``experiments/`` Section V: plan, jobs, executors, aggregation, report, figures, calibration (above ``rl/``).
- ``mavlink/``   frames, the endpoint, signing, the shared clock; ``records`` the run files.
- ``station``    the ground station process (``emulator/`` the proxy and ``vehicle_sim/`` the vehicle sit here too).
- ``cli/``       commands, the launcher and its dashboard; ``benchmarks/`` beside it.
"""

from .model.generators import register_generator

# The DQN generator lives in rl/, above the model: registered here by entry point, imported on first use.
register_generator("dqn", "gsrc_mav.rl.checkpoint:factory")
