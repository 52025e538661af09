"""Policy files the tests fly besides the shipped one."""

from pathlib import Path

# The policy that PPO alone trained (configs/apollo-ppo.toml, seed 2), kept in the model's history when the
# warm-started policy replaced it: the braking property is proved on it (the shipped policy refutes it,
# docs/training.md), and the fault campaign's planted upset makes it collide.
FORMER_POLICY = Path(__file__).resolve().parents[2] / "models" / "apollo" / "history" / "741796022299" / "policy.pt"
