"""rpod: learned 6-DOF docking controllers, from PPO training to verified C99 flight code."""

__version__ = "0.1.0"
