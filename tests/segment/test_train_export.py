"""Training (a few steps of a tiny model), its card, ONNX export and torch/onnxruntime agreement."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from station.segment import prep, segment_cloud  # noqa: E402
from station.segment.infer import load_model  # noqa: E402

# The exported graph must hold only operators of the standard ONNX domain.
STANDARD = {"Gather", "GatherElements", "Reshape", "Expand", "Sub", "Div", "Concat", "MatMul", "Add", "Mul",
            "Relu", "ReduceMax", "ReduceMean", "ReduceSum", "Sigmoid", "LeakyRelu", "BatchNormalization",
            "Unsqueeze", "Shape", "Constant", "Gemm", "Slice", "Squeeze", "Cast", "ConstantOfShape", "Transpose",
            "Identity", "Flatten", "Equal", "Where"}


def test_training_writes_the_model_and_its_card(tiny_model, tiny_data):
    card = json.loads((tiny_model / "model_card.json").read_text())
    assert card["model"] == "station" and card["file"] == "station.onnx"
    assert card["data"]["seeds"]["train"] == {"massoniana": [1000, 1002], "millet": [1001]}
    assert card["data"]["seeds"]["val"] == {"massoniana": [2000], "millet": [2001]}
    assert card["training"]["steps"] == 3 and card["hyper_parameters"]["seed"] == 5
    assert len(card["hyper_parameters"]["class_weights"]) == 3
    assert card["data"]["cost"]["seedlings_in_manifest"] == 5 and card["data"]["cost"]["by_status"] == {"ok": 5}
    assert 0 <= card["metrics"]["prior_correction"]["alpha"] <= 1
    assert 0 <= card["metrics"]["val_samples"]["val_miou"] <= 1
    md = (tiny_model / "model_card.md").read_text()
    assert "massoniana: seeds 1000, 1002" in md and "## Metrics (val split only)" in md


def test_the_same_seed_trains_the_same_model(tiny_data, tiny_model, tiny_args, tmp_path):
    from station.cli import main

    assert main(["train", "segmentation", "--data", str(tiny_data), "--out", str(tmp_path), "--epochs", "2",
                 "--max-steps", "3", "--seed", "5", *tiny_args]) == 0
    a = json.loads((tiny_model / "model_card.json").read_text())["metrics"]["history"]
    b = json.loads((tmp_path / "model_card.json").read_text())["metrics"]["history"]
    assert [r["loss"] for r in a] == [r["loss"] for r in b]


@pytest.mark.parametrize("kind", ["station", "pointnet2"])
def test_export_uses_standard_operators_and_matches_torch(kind, tmp_path):
    """The same weights and inputs through torch and through onnxruntime: logits agree to
    1e-4 (float32 operations in another order), with non-trivial batch-norm statistics."""
    from station.train.model import SegNet
    from station.train.segmentation import _tensors, export_onnx

    torch.manual_seed(0)
    cfg = prep.NetConfig(256, (prep.Level(64, 8, 0.1), prep.Level(16, 8, 0.2), prep.Level(4, 4, 0.4)))
    net = SegNet(kind, cfg, 0.25)
    for mod in net.modules():
        if isinstance(mod, torch.nn.BatchNorm1d):
            mod.running_mean.uniform_(-0.2, 0.2)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
    path = tmp_path / f"{kind}.onnx"
    export_onnx(net, path, {"name": kind, "version": "test", "net": cfg.to_dict(), "width": 0.25})
    m = onnx.load(str(path))
    ops = {(n.domain, n.op_type) for n in m.graph.node}
    assert all(d in ("", "ai.onnx") for d, _ in ops), ops
    assert {op for _, op in ops} <= STANDARD, {op for _, op in ops} - STANDARD
    sess, meta = load_model(str(path))
    assert meta["net"] == cfg.to_dict()
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-1, 1, (3, cfg.n_points, 3))
    feats = np.stack([prep.features(x, rng.integers(0, 255, (cfg.n_points, 3))) for x in xyz])
    inputs = prep.graph_inputs(xyz, feats, cfg, np.array([0, 3, 9]))
    net.eval()
    with torch.no_grad():
        want = net(*_tensors(inputs, cfg)).numpy()
    (got,) = sess.run(["logits"], {k: inputs[k] for k in prep.input_names(cfg)})
    assert got.shape == (3, cfg.n_points, 3)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_a_trained_model_labels_every_point_of_a_cloud(tiny_model):
    from firmware_sim.world.surface_dataset import surface_cloud

    xyz, rgb, _ = surface_cloud("millet", 1003, 5000)
    n = len(xyz)  # the seedling's 5000 and the calibration block's
    r = segment_cloud(xyz, rgb, model=str(tiny_model / "station.onnx"), max_passes=4)
    assert r.labels.shape == (n,) and r.labels.dtype == np.uint8 and r.labels.max() <= 2
    assert r.info["passes"] == 4 and r.info["points_voted"] < n  # the rest interpolated
    assert sum(r.info["counts"].values()) == n


def test_the_ball_radii_are_a_setting_recorded_in_the_card(tiny_data, tiny_args, tmp_path, capsys):
    from station.cli import main

    assert main(["train", "segmentation", "--data", str(tiny_data), "--out", str(tmp_path), "--epochs", "1",
                 "--max-steps", "1", "--radii", "0.1,0.2,0.4,0.8", *tiny_args]) == 0
    card = json.loads((tmp_path / "model_card.json").read_text())
    assert [lv[2] for lv in card["hyper_parameters"]["net"]["levels"]] == [0.1, 0.2, 0.4, 0.8]
    assert card["hyper_parameters"]["radii"] == [0.1, 0.2, 0.4, 0.8]
    with pytest.raises(SystemExit):
        main(["train", "segmentation", "--data", str(tiny_data), "--out", str(tmp_path), "--radii", "0.2,0.1,0.4,0.8"])
    assert "larger than the one before" in capsys.readouterr().err
