"""Looking at runs: videos and plots now; Rerun recordings of real against imagined later.

Only the command line and callbacks import this package; training never does.
"""
