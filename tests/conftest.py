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
    from rpod.train.run import train_smoke_policy

    return train_smoke_policy(tmp_path_factory.mktemp("small_policy"))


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


@pytest.fixture(scope="session")
def apollo_c_dir(tmp_path_factory):
    """The shipped policy exported to ONNX and generated to C (float), for the certify tests."""
    from rpod.cli import DEFAULT_POLICY
    from rpod.export.codegen import generate
    from rpod.export.onnx_export import export_policy

    root = tmp_path_factory.mktemp("apollo_cert")
    onnx_path = root / "policy.onnx"
    export_policy(DEFAULT_POLICY, onnx_path, n_verify=256)
    generate(onnx_path, root / "c", prefix="rpod_policy", precision="float")
    return onnx_path, root / "c"
