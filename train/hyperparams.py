"""Training hyper-parameters: the [train] table of the scenario file, typed and validated.

Names follow CleanRL's ppo_continuous_action.py where they mean the same thing. Where rpod departs from
the paper the key says so: the paper's exact choice is reachable by setting that key.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from rpod.scenario.reader import InvalidValue, key, read_table

IMITATION_EXPERTS = ("guidance", "baseline")


@dataclass(frozen=True)
class TrainConfig:
    total_steps: int = key(10_000_000, gt=0)    # env steps (paper: 600k episodes ~ 80 M steps)
    num_envs: int = key(512, gt=0)              # parallel envs in one torch batch (paper: batches of 128 episodes)
    rollout_steps: int = key(64, gt=0)          # steps per env between updates (paper: whole episodes)
    epochs: int = key(8, gt=0)                  # passes over each rollout
    minibatches: int = key(8, gt=0)
    gae_lambda: float = key(0.95, gt=0, le=1)   # paper: Monte-Carlo returns (lambda = 1)
    clip_eps: float = key(0.2)                  # initial PPO clip, adapted with the learning rate (paper)
    clip_eps_min: float = key(0.05)
    clip_eps_max: float = key(0.3)
    lr_actor: float = key(3e-4)                 # initial policy learning rate, adapted to hold kl_target (paper)
    lr_critic: float = key(1e-3)
    lr_min: float = key(1e-5)
    lr_max: float = key(3e-3)
    kl_target: float = key(0.01)                # paper: 0.001 (with 128-episode batches)
    adapt_factor: float = key(1.5)              # lr and clip multiplied/divided by this after each minibatch
    max_grad_norm: float = key(0.5)
    ent_coef: float = key(0.0)
    vf_coef: float = key(0.5)
    init_log_std: float = key(-1.2)
    obs_clip: float = key(10.0)
    policy_hidden: tuple[int, ...] = (130, 88, 60)
    value_hidden: tuple[int, ...] = (130, 25, 5)
    edge_test_every: int = key(1, gt=0)         # updates between deterministic 128-edge-case tests (paper: 1)
    edge_test_background: bool = key(True)      # run the test in a second process, beside the training (same selection)
    constraint_ramp_updates: int = key(1, gt=0)  # path-constraint penalties x min(1, (update + 1) / this) (ours)
    # adapt lr and clip once per update, from the batch KL (rpod.train.constrained)
    kl_adapt_per_update: bool = key(False)
    kl_early_stop: float = key(0.0, ge=0)       # > 0: end an update's epochs at a minibatch KL above this x kl_target
    lagrangian: bool = key(False)               # PPO-Lagrangian multipliers on the penalties instead of the ramp (ours)
    lagrange_init: float = key(0.0, ge=0)       # multipliers at the first update (1: the configured penalty weight)
    lagrange_lr: float = key(0.01, ge=0)        # the most a multiplier moves per update
    lagrange_max: float = key(3.0, ge=0)
    lagrange_target_rate: float = key(1e-3, gt=0)  # violation rate (per transition) the multipliers aim at
    range_scale: float = key(1.0)               # training episodes start in the training range widened by this (ours)
    outer_fraction: float = key(0.0, ge=0, le=1)  # this fraction of them starts in the outer half of each interval
    # warm start by imitation (rpod.train.imitation): DAgger of an expert controller before PPO (0: none)
    imitation_iterations: int = key(0, ge=0)    # DAgger iterations after the expert's own rollout
    imitation_expert: str = key("guidance")     # "guidance" (rpod.control.guidance) or "baseline"
    imitation_envs: int = key(1024, gt=0)       # episodes per rollout
    imitation_steps_per_fit: int = key(1500, gt=0)  # minibatch steps of the fit after each rollout
    imitation_batch: int = key(2048, gt=0)
    imitation_lr: float = key(1e-3, gt=0)       # Adam, cosine-annealed to 1/100 over the warm start
    imitation_beta: float = key(0.5, ge=0, le=1)  # the expert's share of the first mixed rollout, halved per iteration
    imitation_range_scale: float = key(1.2)     # the warm start's initial states: the training range widened by this
    imitation_final_weight: float = key(0.0, ge=0)  # extra loss weight of the states within imitation_final_range_m
    imitation_final_range_m: float = key(0.0, ge=0)  # port distance of the final approach (m)
    imitation_nav_noise: float = key(0.0, ge=0)  # the actor sees this x [dispersions]' navigation errors
    critic_warmup_updates: int = key(0, ge=0)   # PPO updates after the warm start that train only the critic
    checkpoint_every: int = key(5, gt=0)        # updates between checkpoints
    threads: int = key(2, gt=0)
    extra: dict = key(default_factory=dict, compare=False, read=False)

    def __post_init__(self) -> None:
        if self.batch_size % self.minibatches:
            raise InvalidValue("minibatches", f"must divide train.num_envs * train.rollout_steps "
                                              f"({self.num_envs} * {self.rollout_steps})")
        if not self.range_scale >= 1.0:
            raise InvalidValue("range_scale", f"must be at least 1 (the training range itself), got {self.range_scale}")
        if self.imitation_expert not in IMITATION_EXPERTS:
            raise InvalidValue("imitation_expert", f"must be one of {', '.join(IMITATION_EXPERTS)}, "
                                                   f"got {self.imitation_expert!r}")
        if not self.imitation_range_scale >= 1.0:
            raise InvalidValue("imitation_range_scale", f"must be at least 1, got {self.imitation_range_scale}")
        if self.lagrange_init > self.lagrange_max:
            raise InvalidValue("lagrange_init", f"must be at most train.lagrange_max ({self.lagrange_max}), "
                                                f"got {self.lagrange_init}")

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.rollout_steps

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("extra")
        d["policy_hidden"] = list(self.policy_hidden)
        d["value_hidden"] = list(self.value_hidden)
        return d


def train_config_from_table(table: dict, source: str = "<memory>", **overrides: object) -> TrainConfig:
    """Build a TrainConfig from the [train] table of file `source` (unknown keys are an error), after applying
    the overrides that are not None."""
    merged = dict(table)
    merged.update({k: v for k, v in overrides.items() if v is not None})
    return read_table(TrainConfig, merged, "train", source)
