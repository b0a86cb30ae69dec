"""Shared fixtures."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from arm_bench import ArmBench, make_bench

from pbhw.control.kinematics import ArmKinematics
from pbhw.sim.scene import arm_xml_path


@pytest.fixture(scope="session")
def kinematics() -> ArmKinematics:
    return ArmKinematics(arm_xml_path())


@pytest.fixture
def bench(kinematics: ArmKinematics) -> Iterator[ArmBench]:
    b = make_bench(kinematics)
    yield b
    b.arm.close()


@pytest.fixture(scope="session")
def ray_cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A local Ray cluster (head node only, 2 CPUs) on the loopback address; its address."""
    import os
    import shutil
    import socket
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    ray_cli = Path(sys.executable).with_name("ray")
    # A test cluster on the loopback address, without Ray's token authentication; this process
    # connects to it as a client (Ray reads the mode when it is first imported).
    os.environ["RAY_AUTH_MODE"] = "disabled"
    try:
        import ray  # noqa: F401
    except ImportError:
        if os.environ.get("CI"):
            raise
        pytest.skip("Ray is not installed: pip install 'pbhw[ray]'")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # A short folder: Ray's socket paths must stay under the 107-character limit.
    temp = tempfile.mkdtemp(prefix="pbhw-ray-")
    env = {**os.environ, "RAY_AUTH_MODE": "disabled", "RAY_USAGE_STATS_ENABLED": "0"}
    start = [str(ray_cli), "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=2",
             "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={temp}"]  # fmt: skip
    subprocess.run(start, env=env, check=True, capture_output=True, timeout=180)
    try:
        yield f"127.0.0.1:{port}"
    finally:
        import ray as ray_module

        ray_module.shutdown()
        subprocess.run([str(ray_cli), "stop", "--force"], env=env, capture_output=True, timeout=120)
        shutil.rmtree(temp, ignore_errors=True)
