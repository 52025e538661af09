"""rpod.train: PPO for the docking policy, the vectorised and Gymnasium envs, checkpoints.

Importing it registers the Gymnasium environment `rpod/ApolloDocking-v0`.
"""

import gymnasium as gym

ENV_ID = "rpod/ApolloDocking-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="rpod.train.gym_env:ApolloDockingEnv")
