"""Learning and acting: the state-space model, free-energy loss, trainer, planner and agent.

Filled in by the model (issue 6) and planner (issue 7) work; it reaches environments only
through ``gymnasium.make`` and datasets only through their files, never mujoco.
"""

#: Training presets (see training.trainer.preset); here so the CLI can list them without torch.
PRESETS = ("paper", "cpu", "debug")
#: Learning-rate schedules of TrainConfig.lr_schedule, here for the same reason.
LR_SCHEDULES = ("constant", "cosine")
