"""Learning and acting: the state-space model, free-energy loss, trainer, planner and agent.

It reaches environments only through ``gymnasium.make`` and datasets only through the data
layer's reader (:mod:`testbed.datasets`), never MuJoCo or the simulation core.
"""
