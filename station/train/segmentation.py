"""`station train segmentation`: train, choose on val, export to ONNX, write the model card.

Reproducible from `seed` (numpy and torch generators, the order of the clouds, the
augmentation and the sampling all derive from it; torch runs single-process on CPU).
The model kept is the epoch with the best mIoU on the val split's fixed samples; the
test split is never read here. Outputs in `out`: <model>.onnx, model_card.json,
model_card.md (docs/segmentation.md).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import platform
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from station.atomic import write_bytes_atomic, write_json_atomic, write_text_atomic
from station.segment import prep
from station.segment.infer import CLASS_NAMES, META_KEY
from station.train import data as tdata
from station.train.model import SegNet


@dataclass
class TrainConfig:
    model: str = "station"  # or "pointnet2"
    seed: int = 0
    epochs: int = 40
    batch: int = 8
    lr: float = 2e-3
    weight_decay: float = 1e-4
    samples_per_cloud: int = 1  # samples of each train cloud per epoch
    patience: int = 10  # epochs without a better val mIoU before stopping
    time_budget_min: float | None = None  # stop after the epoch that passes it
    width: float = 0.5
    n_points: int = 2048
    # ball radii of the four set-abstraction levels, in the normalised frame (1 = half the
    # cloud's largest extent, ~150 mm on a station seedling: 0.05 ~ 7.5 mm)
    radii: tuple[float, float, float, float] = (0.05, 0.1, 0.2, 0.4)
    threads: int = 1
    limit_train: int | None = None
    extra_train: tuple[str, ...] = ()  # more train folders (surface samples); their clouds fill the epochs
    limit_val: int | None = None
    max_steps: int | None = None  # stop after this many optimiser steps (smoke tests)
    full_val: bool = True  # also measure the exported model on whole val clouds (onnxruntime)
    include_rejected: bool = False  # also train on DIR/rejected/train (reconstructions that failed QC)
    init: str | None = None  # start from this state dict (<model>.pt of an earlier run of the same net)
    augment: tdata.Augment = field(default_factory=tdata.Augment)

    def net(self) -> prep.NetConfig:
        n, r = self.n_points, self.radii
        return prep.NetConfig(n, (prep.Level(n // 4, 16, r[0]), prep.Level(n // 16, 16, r[1]),
                                  prep.Level(max(n // 64, 8), 16, r[2]), prep.Level(max(n // 256, 4), 8, r[3])))


def confusion(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.bincount(truth.astype(np.int64) * 3 + pred.astype(np.int64), minlength=9).reshape(3, 3)


def metrics(cm: np.ndarray) -> dict:
    """OA, per-class IoU and their mean (classes absent from truth and prediction: IoU 1)."""
    tp = np.diag(cm).astype(float)
    union = cm.sum(0) + cm.sum(1) - tp
    iou = np.where(union > 0, tp / np.maximum(union, 1), 1.0)
    return {"oa": round(float(tp.sum() / max(cm.sum(), 1)), 4), "miou": round(float(iou.mean()), 4),
            "iou": {n: round(float(v), 4) for n, v in zip(CLASS_NAMES, iou)}}


class Progress:
    """A one-line progress bar on stderr (no dependency)."""

    def __init__(self, total: int, label: str):
        self.total, self.label, self.t0, self.n = max(total, 1), label, time.perf_counter(), 0

    def step(self, note: str = "") -> None:
        self.n += 1
        f = self.n / self.total
        bar = "#" * int(28 * f) + "-" * (28 - int(28 * f))
        el = time.perf_counter() - self.t0
        sys.stderr.write(f"\r{self.label} [{bar}] {self.n}/{self.total} {el:5.0f}s {note}   ")
        if self.n >= self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _tensors(b: dict[str, np.ndarray], cfg: prep.NetConfig) -> list[torch.Tensor]:
    return [torch.from_numpy(b[k]) for k in prep.input_names(cfg)]


ALPHAS = tuple(float(a) for a in np.round(np.arange(0, 1.01, 0.1), 2))


def val_outputs(model: SegNet, fixed: list, cfg: prep.NetConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """(logits (n, 3), labels (n,)) of every fixed val batch."""
    model.eval()
    outs = []
    with torch.no_grad():
        for inputs, lab in fixed:
            outs.append((model(*_tensors(inputs, cfg)).numpy().reshape(-1, 3), lab.ravel()))
    return outs


def best_alpha(outs: list, weights: np.ndarray) -> tuple[float, dict, dict]:
    """(alpha, metrics at alpha, metrics at 0) for logits - alpha * log w, alpha in ALPHAS
    with the best mIoU on these outputs."""
    logw = np.log(np.maximum(weights, 1e-6))
    best, before = None, None
    for alpha in ALPHAS:
        m = metrics(sum(confusion((lg - alpha * logw).argmax(-1), lab) for lg, lab in outs))
        if alpha == 0:
            before = m
        if best is None or m["miou"] > best[1]["miou"] + 1e-9:
            best = (alpha, m)
    return best[0], best[1], before


def choose_prior_correction(model: SegNet, fixed: list, cfg: prep.NetConfig, weights: np.ndarray) -> dict:
    """Undo part of the class weighting's shift of the posterior, chosen on val only.

    A loss weighted by w_c learns scores shifted by log w_c (the rare stem over-predicted);
    logits - alpha * log w for the alpha in 0..1 with the best val mIoU is baked into the
    last layer's bias, so the exported model includes it."""
    alpha, m, before = best_alpha(val_outputs(model, fixed, cfg), weights)
    logw = np.log(np.maximum(weights, 1e-6))
    last = [mod for mod in model.head.modules() if isinstance(mod, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.bias -= torch.tensor(alpha * logw, dtype=last.bias.dtype)
    return {"alpha": alpha, "val_miou_before": before["miou"], "val_miou": m["miou"], "val_oa": m["oa"],
            "val_iou": m["iou"]}


def export_onnx(model: SegNet, path: Path, meta: dict) -> bytes:
    """The model as ONNX (opset 17, standard operators, dynamic batch), metadata attached."""
    import onnx

    cfg = model.cfg
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-1, 1, (cfg.n_points, 3))
    ex = prep.graph_inputs(xyz[None], prep.features(xyz, None)[None], cfg)
    args = tuple(_tensors(ex, cfg))
    names = prep.input_names(cfg)
    model.eval()
    buf = io.BytesIO()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(model, args, buf, input_names=names, output_names=["logits"], opset_version=17,
                          dynamic_axes={n: {0: "batch"} for n in names + ["logits"]}, dynamo=False)
    m = onnx.load_from_string(buf.getvalue())
    entry = m.metadata_props.add()
    entry.key, entry.value = META_KEY, json.dumps(meta)
    onnx.checker.check_model(m)
    blob = m.SerializeToString()
    write_bytes_atomic(path, blob)
    return blob


def full_cloud_metrics(onnx_path: Path, clouds: list[tdata.Cloud]) -> dict:
    """The exported model through segment_cloud on whole clouds (what ships)."""
    from station.segment.infer import segment_cloud

    cm = np.zeros((3, 3), np.int64)
    t = []
    for c in clouds:
        r = segment_cloud(c.xyz, c.rgb, model=str(onnx_path))
        cm += confusion(r.labels, c.label)
        t.append(r.info["time_s"]["total"])
    return {**metrics(cm), "confusion": cm.tolist(), "clouds": len(clouds),
            "infer_s_per_seedling": round(float(np.mean(t)) if t else 0.0, 3)}


def train(data: Path, out: Path, cfg: TrainConfig, log=print) -> dict:
    """Train one model; returns the model card (also written to `out`)."""
    t_start = time.perf_counter()
    data, out = Path(data), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    net = cfg.net()
    has_train = (data / "clouds" / "train").is_dir()
    train_clouds = tdata.load_split(data, "train", cfg.limit_train) if has_train or not cfg.extra_train else []
    if cfg.include_rejected and (data / "rejected" / "train").is_dir():
        rejected = tdata.load_split(data, "train", folder="rejected")
        log(f"also {len(rejected)} train clouds whose reconstruction failed its quality check (rejected/train)")
        train_clouds = sorted(train_clouds + rejected, key=lambda c: c.name)
    val_clouds = tdata.load_split(data, "val", cfg.limit_val)
    extra = [c for d in cfg.extra_train for c in tdata.load_split(Path(d), "train")]
    # the main folder's (reconstructed) clouds are repeated to be at least half of each epoch
    repeat = max(1, round(len(extra) / max(len(train_clouds), 1)))
    main_names = {c.name for c in train_clouds}
    if extra:
        log(f"extra train clouds: {len(extra)} from {', '.join(cfg.extra_train)}; the {len(train_clouds)} of "
            f"{data} repeated x{repeat} per epoch")
    if not (train_clouds or extra) or not val_clouds:
        raise tdata.DataFolderError(f"{data}: need train clouds (here or in --extra-train) and clouds/val "
                                    f"(found {len(train_clouds) + len(extra)} and {len(val_clouds)})")
    freq, weights = tdata.class_weights(train_clouds * repeat + extra)
    train_clouds = train_clouds * repeat + extra
    log(f"train {len(train_clouds)} clouds, val {len(val_clouds)}; class frequencies "
        f"{np.round(freq, 4).tolist()}, weights {np.round(weights, 3).tolist()}")
    vrng = np.random.default_rng(10_000 + cfg.seed)
    per_val = max(2, math.ceil(16 / len(val_clouds)))  # at least 16 fixed samples: a few clouds still count
    val_samples = [tdata.sample(c, net, vrng, None) for c in val_clouds for _ in range(per_val)]
    fixed_val = [tdata.batch_inputs(val_samples[i:i + cfg.batch], net) for i in range(0, len(val_samples), cfg.batch)]
    model = SegNet(cfg.model, net, cfg.width)
    if cfg.init:
        model.load_state_dict(torch.load(cfg.init, map_location="cpu", weights_only=True))
        log(f"initialised from {cfg.init}")
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = math.ceil(len(train_clouds) * cfg.samples_per_cloud / cfg.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=max(cfg.epochs * steps_per_epoch, 1),
                                                pct_start=0.1)
    loss_fn = torch.nn.CrossEntropyLoss(weight=torch.tensor(weights, dtype=torch.float32))
    best, best_state, history, steps, stale = None, None, [], 0, 0
    for epoch in range(1, cfg.epochs + 1):
        t_ep = time.perf_counter()
        model.train()
        order = [i for _ in range(cfg.samples_per_cloud) for i in rng.permutation(len(train_clouds))]
        bar = Progress(steps_per_epoch, f"epoch {epoch:3d}/{cfg.epochs}")
        tot_loss, cm = 0.0, np.zeros((3, 3), np.int64)
        for s in range(steps_per_epoch):
            picked = order[s * cfg.batch:(s + 1) * cfg.batch]
            items = [tdata.sample(train_clouds[i], net, rng, cfg.augment) for i in picked]
            inputs, lab = tdata.batch_inputs(items, net)
            labels = torch.from_numpy(lab)
            logits = model(*_tensors(inputs, net))
            loss = loss_fn(logits.reshape(-1, 3), labels.reshape(-1))
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            steps += 1
            tot_loss += float(loss.detach())
            cm += confusion(logits.detach().argmax(-1).numpy().ravel(), labels.numpy().ravel())
            bar.step(f"loss {tot_loss / (s + 1):.4f}")
            if cfg.max_steps is not None and steps >= cfg.max_steps:
                break
        tr = metrics(cm)
        # the epoch is judged as it would ship: after its best prior correction (on val)
        alpha, va, raw = best_alpha(val_outputs(model, fixed_val, net), weights)
        rec = {"epoch": epoch, "loss": round(tot_loss / max(s + 1, 1), 5), "train_oa": tr["oa"],
               "train_miou": tr["miou"], "val_oa": va["oa"], "val_miou": va["miou"], "val_iou": va["iou"],
               "val_alpha": alpha, "val_miou_uncorrected": raw["miou"],
               "seconds": round(time.perf_counter() - t_ep, 1)}
        history.append(rec)
        improved = best is None or va["miou"] > best["val_miou"]
        log(f"epoch {epoch}: loss {rec['loss']:.4f} train OA {tr['oa']:.4f} mIoU {tr['miou']:.4f} | val OA "
            f"{va['oa']:.4f} mIoU {va['miou']:.4f} IoU {va['iou']} (alpha {alpha}; uncorrected mIoU {raw['miou']:.4f}) "
            f"({rec['seconds']:.0f} s){' *' if improved else ''}")
        if improved:
            best, stale = rec, 0
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        else:
            stale += 1
        if stale >= cfg.patience:
            log(f"early stop: no better val mIoU for {cfg.patience} epochs")
            break
        if cfg.max_steps is not None and steps >= cfg.max_steps:
            break
        if cfg.time_budget_min is not None and time.perf_counter() - t_start > 60 * cfg.time_budget_min:
            log(f"time budget of {cfg.time_budget_min} min reached after epoch {epoch}")
            break
    model.load_state_dict(best_state)
    prior = choose_prior_correction(model, fixed_val, net, weights)
    log(f"prior correction on val: logits - {prior['alpha']} * log(weight): val mIoU {prior['val_miou_before']} -> "
        f"{prior['val_miou']}")
    train_s = time.perf_counter() - t_start
    version = f"{cfg.model}-s{cfg.seed}-e{best['epoch']}-{time.strftime('%Y%m%d', time.gmtime())}"
    meta = {"name": cfg.model, "version": version, "net": net.to_dict(), "features": list(prep.FEATURES),
            "classes": list(CLASS_NAMES), "colour": True, "width": cfg.width}
    onnx_path = out / f"{cfg.model}.onnx"
    buf = io.BytesIO()
    torch.save(best_state, buf)  # the chosen epoch's weights (before the prior correction), for --init
    write_bytes_atomic(out / f"{cfg.model}.pt", buf.getvalue())
    blob = export_onnx(model, onnx_path, meta)
    manifest = tdata.read_manifest(data)
    card = {
        "format": 1, "model": cfg.model, "version": version, "file": onnx_path.name,
        "sha256": hashlib.sha256(blob).hexdigest(), "bytes": len(blob),
        "parameters": int(sum(p.numel() for p in model.parameters())),
        "data": {"folder": str(data), "seeds": {"train": _seeds([n for n in main_names]),
                                                "val": _seeds([c.name for c in val_clouds])},
                 "train_clouds": len(main_names), "val_clouds": len(val_clouds),
                 "extra_train": {"folders": list(cfg.extra_train), "clouds": len(extra),
                                 "seeds": _seeds([c.name for c in extra]),
                                 "main_repeated": repeat},
                 "class_frequency_train": [round(float(v), 5) for v in freq],
                 "cost": data_cost(manifest)},
        "hyper_parameters": {**{k: v for k, v in asdict(cfg).items() if k != "augment"},
                             "augment": asdict(cfg.augment), "net": net.to_dict(),
                             "class_weights": [round(float(v), 4) for v in weights],
                             "optimiser": "AdamW, one-cycle learning rate", "loss": "class-weighted cross-entropy"},
        "metrics": {"val_samples": {k: best[k] for k in ("epoch", "val_oa", "val_miou", "val_iou", "val_alpha")},
                    "prior_correction": prior,
                    "history": history},
        "training": {"seconds": round(train_s, 1), "steps": steps, "epochs_run": len(history),
                     "torch": torch.__version__, "python": platform.python_version(),
                     "machine": f"{platform.machine()}, {cfg.threads} torch threads"},
    }
    if cfg.full_val:
        card["metrics"]["val_full_clouds"] = full_cloud_metrics(onnx_path, val_clouds)
        log(f"exported model on whole val clouds: {card['metrics']['val_full_clouds']}")
    write_json_atomic(out / "model_card.json", card)
    write_text_atomic(out / "model_card.md", card_markdown(card))
    return card


def _seeds(names: list[str]) -> dict:
    """{species: [seeds]} of cloud names <species>_<seed> (the clouds a run loaded)."""
    out: dict[str, list[int]] = {}
    for name in names:
        species, _, seed = name.rpartition("_")
        if seed.isdigit():
            out.setdefault(species, []).append(int(seed))
    return {k: sorted(set(v)) for k, v in sorted(out.items())}


def seeds_of(data: Path, split: str) -> dict:
    """{species: [seeds]} of the clouds present in a split (data/clouds/<split>, or
    data/<split> for the rejected folder)."""
    d = Path(data) / "clouds" / split if Path(data).name != "rejected" else Path(data) / split
    out: dict[str, list[int]] = {}
    for f in sorted(d.glob("*.npz")) if d.is_dir() else []:
        species, _, seed = f.stem.rpartition("_")
        if seed.isdigit():
            out.setdefault(species, []).append(int(seed))
    return {k: sorted(v) for k, v in out.items()}


COST_KEYS = ("scan_s", "reconstruction_s", "transfer_s", "cost_s")


def data_cost(manifest: dict) -> dict:
    """What making the data cost, from dataset.json's per-seedling wall seconds (scan,
    reconstruction, label transfer), with the seedlings per status and configuration."""
    rows = manifest.get("seedlings") or []
    rows = list(rows.values()) if isinstance(rows, dict) else list(rows)
    rows = [r for r in rows if isinstance(r, dict)]
    cost = sum(float(r.get(k) or 0.0) for r in rows for k in COST_KEYS)
    status: dict[str, int] = {}
    configs: dict[str, int] = {}
    for r in rows:
        status[str(r.get("status", "?"))] = status.get(str(r.get("status", "?")), 0) + 1
        key = (r.get("config") or {}).get("key", "?") if isinstance(r.get("config"), dict) else "?"
        configs[key] = configs.get(key, 0) + 1
    return {"seedlings_in_manifest": len(rows), "generator_seconds": round(cost, 1), "by_status": status,
            "by_config": configs}


def _seed_ranges(seeds: list[int]) -> str:
    """'1000-1019, 1030' for a sorted seed list."""
    if not seeds:
        return "none"
    out, a, prev = [], seeds[0], seeds[0]
    for cur in seeds[1:] + [None]:
        if cur is not None and cur == prev + 1:
            prev = cur
            continue
        out.append(str(a) if a == prev else f"{a}-{prev}")
        a = prev = cur
    return ", ".join(out)


def card_markdown(card: dict) -> str:
    m, d, h, t = card["metrics"], card["data"], card["hyper_parameters"], card["training"]
    lines = [f"# Model card: {card['model']} ({card['version']})", "",
             f"File `{card['file']}`, {card['bytes'] / 1e6:.2f} MB, {card['parameters']:,} parameters, "
             f"sha256 `{card['sha256'][:16]}…`. Classes: 0 pot, 1 stem, 2 leaf. See docs/segmentation.md.", "",
             "## Data", f"Folder `{d['folder']}`: {d['train_clouds']} train clouds, {d['val_clouds']} val clouds.", ""]
    for split, sp in d["seeds"].items():
        for species, seeds in sp.items():
            lines.append(f"- {split}, {species}: seeds {_seed_ranges(seeds)} ({len(seeds)})")
    lines += ["", f"Class frequencies (train): {d['class_frequency_train']}; loss weights median(F)/F_i: "
              f"{h['class_weights']}.", f"Data cost: {d['cost']['generator_seconds']} s of generator time over "
              f"{d['cost']['seedlings_in_manifest']} seedlings in dataset.json.", "", "## Hyper-parameters", ""]
    for k in ("model", "seed", "epochs", "batch", "lr", "weight_decay", "width", "n_points", "patience",
              "time_budget_min"):
        lines.append(f"- {k}: {h.get(k)}")
    lines += [f"- net: {h['net']}", f"- augmentation: {h['augment']}", "", "## Metrics (val split only)", "",
              f"Best epoch {m['val_samples']['epoch']} on fixed {card['hyper_parameters']['n_points']}-point samples, "
              f"each epoch after its best prior correction (alpha {m['val_samples'].get('val_alpha')}): "
              f"OA {m['val_samples']['val_oa']}, mIoU {m['val_samples']['val_miou']}, "
              f"IoU {m['val_samples']['val_iou']}."]
    if "val_full_clouds" in m:
        v = m["val_full_clouds"]
        lines.append(f"Exported model on {v['clouds']} whole val clouds (onnxruntime, voting): OA {v['oa']}, "
                     f"mIoU {v['miou']}, IoU {v['iou']}, {v['infer_s_per_seedling']} s per seedling.")
    lines += ["", "| epoch | loss | train OA | train mIoU | val OA | val mIoU | alpha | val mIoU uncorrected | s |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in m["history"]:
        lines.append(f"| {r['epoch']} | {r['loss']} | {r['train_oa']} | {r['train_miou']} | {r['val_oa']} | "
                     f"{r['val_miou']} | {r.get('val_alpha', '')} | {r.get('val_miou_uncorrected', '')} | {r['seconds']} |")
    lines += ["", "## Training", f"{t['seconds']} s, {t['steps']} steps, {t['epochs_run']} epochs, torch {t['torch']}, "
              f"{t['machine']}.", ""]
    return "\n".join(lines)
