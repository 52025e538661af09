import os
import shutil

import numpy as np
import pytest

from rpod.scenario.config import DEFAULT_CONFIG, load_scenario

# Tools that .ci/run installs (apt): under CI=true a test that needs one of them fails when it is missing,
# so CI cannot go green with whole test files skipped; on a developer's machine the test skips, saying why.
CI_TOOLS = {
    "gcc": "the C compiler of the build",
    "clang": "apt: clang",
    "g++": "apt: g++",
    "cmake": "apt: cmake",
    "lcov": "apt: lcov",
    "cppcheck": "apt: cppcheck",
    "valgrind": "apt: valgrind",
    "arm-none-eabi-gcc": "apt: gcc-arm-none-eabi libnewlib-arm-none-eabi",
    "arm-none-eabi-size": "apt: binutils-arm-none-eabi (a dependency of gcc-arm-none-eabi)",
    "arm-none-eabi-objdump": "apt: binutils-arm-none-eabi (a dependency of gcc-arm-none-eabi)",
    "qemu-system-arm": "apt: qemu-system-arm",
    "llvm-mca": "apt: llvm (its llvm-mca has the Cortex-M4 and M7 scheduling models)",
    "libFuzzer runtime": "apt: libclang-rt-14-dev (clang's libFuzzer/ASan/UBSan runtime)",
}


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def check_tool(name: str, present: bool | None = None) -> None:
    """Return if tool `name` is there (on PATH unless `present` says); else fail under CI=true, skip locally."""
    if name not in CI_TOOLS:
        raise KeyError(f"{name!r} is not a tool .ci/run installs (CI_TOOLS)")
    if present is None:
        present = shutil.which(name) is not None
    if present:
        return
    why = f"{name} not installed ({CI_TOOLS[name]})"
    if in_ci():
        pytest.fail(f"CI=true and {why}: .ci/run should have installed it", pytrace=False)
    pytest.skip(why)


def require_module(name: str, extra: str):
    """Import and return Python module `name` of the optional extra `extra` (which the dev extra includes):
    under CI=true a missing one fails, locally the test skips, saying why."""
    try:
        return __import__(name)
    except ImportError:
        why = f"{name} not installed (pip install 'rpod[{extra}]'; the dev extra includes it)"
        if in_ci():
            pytest.fail(f"CI=true and {why}", pytrace=False)
        pytest.skip(why)


@pytest.fixture(scope="session")
def ray_module():
    """The `ray` module (extra rpod[ray], in dev): fails under CI=true when missing, skips locally."""
    return require_module("ray", "ray")


@pytest.fixture(scope="session")
def mpmath_module():
    """The `mpmath` module (in the dev extra): fails under CI=true when missing, skips locally."""
    return require_module("mpmath", "dev")


@pytest.fixture(scope="session")
def require_tool():
    """check_tool as a fixture: `def test_x(require_tool): require_tool("valgrind")`."""
    return check_tool


@pytest.fixture(scope="session")
def sc():
    return load_scenario(DEFAULT_CONFIG)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def small_policy(tmp_path_factory):
    """A briefly trained (not docking) policy file of the shipped architecture, for export/codegen/SIL tests."""
    from rpod.train.session import train_smoke_policy

    return train_smoke_policy(tmp_path_factory.mktemp("small_policy"))


@pytest.fixture(scope="session")
def small_c_dir(small_policy, tmp_path_factory):
    """small_policy exported to ONNX and generated to C (float): (onnx path, C directory)."""
    from rpod.export.codegen.generate import generate
    from rpod.export.onnx_export import export_policy

    root = tmp_path_factory.mktemp("small_c")
    onnx_path = root / "policy.onnx"
    export_policy(small_policy, onnx_path, n_verify=512)
    generate(onnx_path, root / "c", prefix="rpod_policy", precision="float")
    return onnx_path, root / "c"


def _exported_and_generated(policy, root):
    """`policy` exported to ONNX and generated to float C under `root`: (onnx path, C directory)."""
    from rpod.export.codegen.generate import generate
    from rpod.export.onnx_export import export_policy

    onnx_path = root / "policy.onnx"
    export_policy(policy, onnx_path, n_verify=256)
    generate(onnx_path, root / "c", prefix="rpod_policy", precision="float")
    return onnx_path, root / "c"


@pytest.fixture(scope="session")
def apollo_c_dir(tmp_path_factory):
    """The shipped policy exported to ONNX and generated to C (float), for the certify tests."""
    from rpod.common.paths import DEFAULT_POLICY

    return _exported_and_generated(DEFAULT_POLICY, tmp_path_factory.mktemp("apollo_cert"))


@pytest.fixture(scope="session")
def former_c_dir(tmp_path_factory):
    """The former PPO policy (tests/support/policies.py) exported to ONNX and generated to C (float)."""
    from policies import FORMER_POLICY

    return _exported_and_generated(FORMER_POLICY, tmp_path_factory.mktemp("former_cert"))


@pytest.fixture(scope="session")
def quiet_warm_start_c_dir(tmp_path_factory):
    """The warm start fitted without navigation errors (tests/support/policies.py), exported and generated."""
    from policies import QUIET_WARM_START

    return _exported_and_generated(QUIET_WARM_START, tmp_path_factory.mktemp("quiet_cert"))
