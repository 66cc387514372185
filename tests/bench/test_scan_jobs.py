"""`station bench scan --jobs`: seedlings scanned in parallel processes give the figures of a
serial run (each scan has its own clock, simulator and seed)."""

from pathlib import Path

from station.bench import scan as bench_scan
from station.cli import build_parser
from station.commands.scan_cmd import DEFAULT_PROFILE, DEFAULT_STATION
from station.config import load_profile, load_station


def test_jobs_is_an_option_of_bench_scan():
    args = build_parser().parse_args(["bench", "scan", "--sim", "--jobs", "2"])
    assert args.jobs == 2 and args.func is bench_scan._run


def _comparable(r: dict) -> dict:
    """A scan's result without the real-time write phase and the sway model object."""
    phases = {k: v for k, v in r["phases"].items() if k != "write"}
    sm = r["sway"]
    return {**{k: v for k, v in r.items() if k not in ("phases", "sway")}, "phases": phases,
            "sway": (sm.natural_freq_hz, sm.damping_ratio, sm.sigma, sm.omega)}


def test_parallel_scans_equal_serial_scans(tmp_path: Path):
    # binned as `_run` bins it: `size` only scales the image-gain figures, the cameras render
    # at the station's own size (unbinned, every capture here was a 1280 x 916 frame)
    st, prof = bench_scan.binned(load_station(DEFAULT_STATION), 96, 69), load_profile(DEFAULT_PROFILE)
    calls = lambda tag: [(st, prof, seed, 1, (96, 69), 96, "adaptive", None, tmp_path / f"{tag}{seed}")  # noqa: E731
                         for seed in (3, 8)]
    serial = bench_scan._scan_many(1, calls("s"))
    parallel = bench_scan._scan_many(2, calls("p"))
    assert [r["seed"] for r in parallel] == [3, 8]
    assert [_comparable(r) for r in parallel] == [_comparable(r) for r in serial]
    assert all(len(r["views"]) == 1 for r in serial)
