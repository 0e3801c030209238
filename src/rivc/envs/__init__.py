"""Tasks: gymnasium environments with the paper's horizons (docs/method.md §6).

``import rivc`` registers ``VisualServo-v0`` (:mod:`rivc.envs.visual_servo`, T = 50) and
``PanTilt-v0`` (:mod:`rivc.envs.pan_tilt`, T = 30) with gymnasium, and ``PanTiltRobot-v0``
(:mod:`rivc.envs.robot.env`, T = 30: the real pan/tilt robot, ``config=PATH`` of a robot TOML
file; docs/robot.md).
"""

import gymnasium as gym

from rivc.envs.registry import make_env

if "VisualServo-v0" not in gym.registry:
    gym.register("VisualServo-v0", entry_point="rivc.envs.visual_servo:VisualServoEnv",
                 max_episode_steps=50)
if "PanTilt-v0" not in gym.registry:
    gym.register("PanTilt-v0", entry_point="rivc.envs.pan_tilt:PanTiltEnv",
                 max_episode_steps=30)
if "PanTiltRobot-v0" not in gym.registry:
    gym.register("PanTiltRobot-v0", entry_point="rivc.envs.robot.env:PanTiltRobotEnv",
                 max_episode_steps=30)

__all__ = ["make_env"]
