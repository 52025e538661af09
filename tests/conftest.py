import numpy as np
import pytest

from rpod.config import load_scenario


@pytest.fixture(scope="session")
def sc():
    return load_scenario()


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def small_policy(tmp_path_factory):
    """A briefly trained (not docking) policy file of the shipped architecture, for export/codegen/SIL tests."""
    from rpod.train.checkpoint import atomic_save
    from rpod.train.config import train_config_from_table
    from rpod.train.ppo import docking_trainer

    sc = load_scenario()
    cfg = train_config_from_table(sc.train, num_envs=32, rollout_steps=16, minibatches=2, epochs=2)
    out = tmp_path_factory.mktemp("small_policy")
    tr = docking_trainer(sc, cfg, out, seed=0)
    tr.evaluate = None
    tr.train(total_steps=32 * 16 * 3, progress=False, tensorboard=False)
    atomic_save(tr.policy_payload(), out / "policy.pt")
    return out / "policy.pt"


@pytest.fixture(scope="session")
def small_c_dir(small_policy, tmp_path_factory):
    """small_policy exported to ONNX and generated to C (float): (onnx path, C directory)."""
    from rpod.export.codegen import generate
    from rpod.export.onnx_export import export_policy

    root = tmp_path_factory.mktemp("small_c")
    onnx_path = root / "policy.onnx"
    export_policy(small_policy, onnx_path, n_verify=512)
    generate(onnx_path, root / "c", prefix="rpod_policy", precision="float")
    return onnx_path, root / "c"
