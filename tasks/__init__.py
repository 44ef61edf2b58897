"""The testbed's tasks, registered as Gymnasium ids when this package is imported.

Registration uses string entry points, so no task module (and no MuJoCo) is
imported until ``gymnasium.make``. Both ``import tasks; gymnasium.make("testbed/MountainCar-v1")``
and ``gymnasium.make("tasks:testbed/MountainCar-v1")`` work.
"""

from __future__ import annotations

import gymnasium

from testbed import gl

# The task modules import mujoco and dm_control, and MuJoCo reads MUJOCO_GL once, when it is
# first imported: the backend is chosen here, before any of them (registering imports none).
gl.configure()

#: Every registered id with a one-line description, in the order ``testbed list`` shows.
DESCRIPTIONS: dict[str, str] = {}

#: The random start velocity range of MountainCarRandomVelocity-v1, in units/s.
RANDOM_VELOCITY_RANGE = (-3.0, 3.0)


def _register(env_id: str, entry_point: str, description: str, max_episode_steps: int,
              **kwargs) -> None:
    DESCRIPTIONS[env_id] = description
    if env_id not in gymnasium.registry:
        gymnasium.register(id=env_id, entry_point=entry_point, max_episode_steps=max_episode_steps,
                           kwargs=kwargs)


_register("testbed/MountainCar-v1", "tasks.mountain_car:MountainCarEnv",
          "Underactuated car on a sin(3x) hill; throttle left/right; starts at rest", 200)
_register("testbed/MountainCarRandomVelocity-v1", "tasks.mountain_car:MountainCarEnv",
          "Mountain car starting with a random velocity in "
          f"[{RANDOM_VELOCITY_RANGE[0]}, {RANDOM_VELOCITY_RANGE[1]}] units/s", 200,
          initial_velocity_range=RANDOM_VELOCITY_RANGE)
_register("testbed/MountainCarContinuous-v1", "tasks.mountain_car:MountainCarEnv",
          "Mountain car with a continuous throttle in [-1, 1]", 200, continuous=True)
_register("testbed/Racing-v0", "tasks.racing:RacingEnv",
          "Top-down racing on a new random closed track each reset; steer, gas, brake", 1000)
_register("testbed/RacingDiscrete-v0", "tasks.racing:RacingEnv",
          "Racing with the paper's three actions: forward, left, right", 1000,
          action_set="paper")
_register("testbed/RacingDiscrete5-v0", "tasks.racing:RacingEnv",
          "Racing with CarRacing's five actions: nothing, left, right, gas, brake", 1000,
          action_set="carracing")
_register("testbed/Warehouse-v0", "tasks.warehouse:WarehouseEnv",
          "A camera robot in a random warehouse of shelving aisles; (linear, angular) velocity",
          1000)
_register("testbed/WarehouseDiscrete-v0", "tasks.warehouse:WarehouseEnv",
          "Warehouse robot with the paper's three actions: straight, left, right", 1000,
          action_set="paper")


def expert_action(env: gymnasium.Env):
    """The scripted demonstrator's action for the current state of a testbed environment."""
    unwrapped = env.unwrapped
    if not hasattr(unwrapped, "expert_action"):
        raise TypeError(f"{unwrapped!r} has no scripted demonstrator (expert_action)")
    return unwrapped.expert_action()

