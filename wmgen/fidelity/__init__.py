"""Imagination checked against the simulator.

From a state of a fresh drive, an action plan runs twice: in the world model's prior
(imagination, decoded by any registered decoder) and in a fork of the simulator (the other
vehicles react as they do). Every decoded frame is scored against the frame the simulator
renders under the same actions, beside two baselines computed the same way: *frozen* (the
last real frame repeated) and *ego-warp* (the last real frame moved by the simulator's true
ego-motion: a static world). ``wmgen fidelity`` is the command; ``run_fidelity`` the function.

* ``wmgen.fidelity.plans`` — the named action plans (``replay``, pushes, braking, ...).
* ``wmgen.fidelity.scores`` — the baselines' warps, per-frame scores, the collision reading.
* ``wmgen.fidelity.fork`` — one drive: expert warm-up, snapshots, imagination and simulation.
* ``wmgen.fidelity.run`` — the config, workers, aggregation and the markdown table.
"""
