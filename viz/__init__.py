"""Looking at runs: Rerun recordings of real against imagined trajectories, planner trees,
beliefs and scenes (:mod:`viz.recording`, :mod:`viz.scene`), videos and plots.

Only the application layer and callbacks passed in import this package; training never does.
"""
