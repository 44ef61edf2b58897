"""``testbed experiment sample-efficiency``: active inference against DQN (paper, figure 8).

Every (agent, budget in episodes, seed) cell is one job, run on a local process pool or on
Ray (:mod:`~testbed.experiments.runner`). A finished cell is written atomically to
``OUT/cells/<cell>.json`` (:mod:`~testbed.experiments.store`), so a killed experiment
resumes where it stopped. ``results.csv``, ``results.json`` (mean and spread per agent and
budget) and ``figure.png`` are rebuilt from the cells at the end
(:mod:`~testbed.experiments.report`). The arms and protocols are data
(:mod:`~testbed.experiments.protocols`).

Part of the application layer: it composes tasks, datasets and training.
"""
