"""Policy files: round trip, and refusal of corrupt, foreign or mismatched files with a clear message."""

import numpy as np
import pytest
import torch

from rpod.scenario.config import DEFAULT_CONFIG, load_scenario
from rpod.train.checkpoint import CheckpointError, atomic_save, load_policy
from rpod.train.hyperparams import train_config_from_table
from rpod.train.policy import TorchPolicyController
from rpod.train.ppo import docking_trainer

SMALL = dict(num_envs=16, rollout_steps=8, minibatches=2, epochs=1, policy_hidden=[16, 16], value_hidden=[8, 4],
             imitation_iterations=0)


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory):
    sc = load_scenario(DEFAULT_CONFIG)
    cfg = train_config_from_table(sc.train, **SMALL)
    out = tmp_path_factory.mktemp("run")
    tr = docking_trainer(sc, cfg, out, seed=0)
    tr.evaluate = None  # keep it fast: no edge test, so write the policy file directly
    tr.train(total_steps=16 * 8 * 2, progress=False, tensorboard=False)
    atomic_save(tr.policy_payload(), out / "policy.pt")
    return out / "policy.pt", tr


def test_round_trip(policy_file, sc):
    path, tr = policy_file
    b = load_policy(path, sc)
    assert b.scenario_hash == sc.hash and b.meta["env_steps"] == 256 and b.policy_hidden == [16, 16]
    np.testing.assert_allclose(b.action_limit.numpy(), sc.action_limit)
    assert len(b.sha256) == 64 and b.meta["git_commit"]
    # the deployed controller applies flip -> normalise -> actor mean -> clip -> scale
    x = np.zeros((1, 13))
    x[0, 0] = -20.0
    x[0, 6:10] = sc.q_nominal
    ctrl = TorchPolicyController(path, sc)
    z = tr.obs_norm.normalize(torch.from_numpy(x))
    want = tr.actor(z).clamp(-1, 1).detach().numpy() * sc.action_limit
    np.testing.assert_allclose(ctrl(x), want, rtol=1e-5, atol=1e-3)


def test_rejects_garbage(tmp_path):
    bad = tmp_path / "garbage.pt"
    bad.write_bytes(b"\x00not a checkpoint" * 10)
    with pytest.raises(CheckpointError, match="not a readable torch checkpoint"):
        load_policy(bad)
    with pytest.raises(CheckpointError, match="no such file"):
        load_policy(tmp_path / "missing.pt")


def test_rejects_foreign_torch_file(tmp_path):
    p = tmp_path / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(3)}}, p)
    with pytest.raises(CheckpointError, match="not an rpod policy file"):
        load_policy(p)


def test_rejects_truncated_and_tampered(policy_file, tmp_path):
    path, _ = policy_file
    data = path.read_bytes()
    t = tmp_path / "truncated.pt"
    t.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError):
        load_policy(t)
    obj = torch.load(path, weights_only=True)
    obj["actor"]["mean_net.0.weight"] = torch.zeros(3, 3)
    p = tmp_path / "wrong_shape.pt"
    torch.save(obj, p)
    with pytest.raises(CheckpointError, match="do not match"):
        load_policy(p)
    obj = torch.load(path, weights_only=True)
    del obj["normalizer"]
    torch.save(obj, p)
    with pytest.raises(CheckpointError, match="missing entries normalizer"):
        load_policy(p)


def test_rejects_other_scenario(policy_file, tmp_path):
    path, _ = policy_file
    other = tmp_path / "heavy.toml"
    other.write_text(DEFAULT_CONFIG.read_text().replace("mass_kg = 30322.9", "mass_kg = 40000.0"))
    with pytest.raises(CheckpointError, match="trained on scenario"):
        load_policy(path, load_scenario(other))
