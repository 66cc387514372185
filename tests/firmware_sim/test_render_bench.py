"""`station bench render`: the command is registered and its figures have the agreed keys."""

from station.bench import render as bench_render
from station.cli import build_parser


def test_bench_render_is_a_station_bench_command():
    args = build_parser().parse_args(["bench", "render", "--frames", "2", "--json", "x.json"])
    assert args.func is bench_render._run and args.frames == 2 and args.json == "x.json"
    assert args.scan_views == 72 and not args.no_reference


def test_measure_reports_images_per_second_and_memory():
    fig = bench_render.measure(frames=1, resolutions=((160, 115), (320, 229)))
    assert set(fig["images_per_s"]) == {"160x115", "320x229"}
    assert all(v > 0 for v in fig["images_per_s"].values())
    assert set(fig["capture_images_per_s"]) == {"160x115", "320x229"}  # two cameras, own processes
    assert all(v > 0 for v in fig["capture_images_per_s"].values())
    assert set(fig["capture_one_process_images_per_s"]) == set(fig["capture_render_processes_speedup"]) \
        == {"160x115", "320x229"}
    assert set(fig["reference_images_per_s"]) == set(fig["speedup"]) == {"160x115", "320x229"}
    assert fig["peak_rss_mb"] > 50
    assert fig["triangles"] > 1000  # the default seedling, platter and block
    assert 0 < fig["antialiased_pixel_fraction"]["320x229"] < 0.5
    spread = fig["frame_s"]["320x229"]
    assert 0 < spread["min"] <= spread["median"] <= spread["max"]
