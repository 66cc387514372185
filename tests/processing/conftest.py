import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from farm_rig import ROOT, RedisServer  # noqa: E402


@pytest.fixture
def redis_server(tmp_path):
    r = RedisServer(tmp_path / "redis").start()
    yield r
    r.stop()


@pytest.fixture
def noise_scan():
    """A complete scan of noise images (no calibration: the verify and contact-sheet
    stages run on it; the reconstruction would refuse it)."""
    from station.config import load_profile, load_station
    from station.registry import Registry
    from station.scan.folder import ScanFolder

    st = load_station(ROOT / "profiles/station-sim.yaml")
    pr = load_profile(ROOT / "profiles/massoniana-1y.yaml")
    pr = dataclasses.replace(pr, reconstruct=dataclasses.replace(pr.reconstruct, sfm="never"))

    def make(data_dir: Path, plant: str = "F1", views: int = 4):
        f = ScanFolder.create(data_dir, plant, pr, st, {}, time.time(), views, ["front", "oblique"])
        rng = np.random.default_rng(5)
        for v in range(views):
            for c in ("front", "oblique"):
                f.write_view(c, v, v * 5.0, rng.integers(0, 256, (36, 48, 3), dtype=np.uint8), {})
        f.set_status("complete")
        Registry(data_dir).register_scan(f)
        return f
    return make


@pytest.fixture
def s3_server(monkeypatch):
    """moto's S3 server on a free port (the farm's object-store path through s3fs)."""
    pytest.importorskip("moto.server", reason="moto[server] is not installed (pip install -e '.[dev]')")
    from moto.server import ThreadedMotoServer

    from farm_rig import free_port

    for k, v in {"AWS_ACCESS_KEY_ID": "farm-test", "AWS_SECRET_ACCESS_KEY": "farm-test",
                 "AWS_DEFAULT_REGION": "us-east-1"}.items():
        monkeypatch.setenv(k, v)
    port = free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    yield f"http://127.0.0.1:{port}"
    server.stop()
