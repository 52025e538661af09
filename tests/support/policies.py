"""Policy files the tests fly besides the shipped one."""

from pathlib import Path

# The policy that PPO alone trained (configs/apollo-ppo.toml, seed 2), kept in the model's history when the
# warm-started policy replaced it: the braking property is proved on it, and the fault campaign's planted
# upset makes it collide.
FORMER_POLICY = Path(__file__).resolve().parents[2] / "models" / "apollo" / "history" / "741796022299" / "policy.pt"

# The shipped recipe's warm start as it was before its actor fitted on navigation errors (imitation_nav_noise
# = 0, seed 3), kept in the model's history: it flies the final approach so close to the docked state that
# it extrapolates to hard braking just off it and refutes the braking property (the shipped policy proves it).
QUIET_WARM_START = Path(__file__).resolve().parents[2] / "models" / "apollo" / "history" / "5872a1cab326" / "policy.pt"
