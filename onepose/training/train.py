"""Train the GATs matcher on the synthetic data of `onepose.training.data`
(CPU or GPU, reproducible from a seed).

    python -m onepose.training.train --data DATA --out runs/gats

Writes out/log.jsonl (loss, validation precision/recall), out/checkpoint.pt (resumable; tensors only, loaded
with weights_only=True) and out/best.safetensors (best validation F1) that `onepose/weights/` ships.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from onepose.features.matching import mutual_nn
from onepose.models.gats import (
    GATs,
    GATsConfig,
    load_model,
    mutual_matches,
    sample_leaves,
    save_model,
)


@dataclass(frozen=True)
class TrainConfig:
    model: GATsConfig = field(default_factory=GATsConfig)
    steps: int = 2400
    batch_size: int = 4  # samples per optimiser step (gradient accumulation: samples differ in size)
    lr: float = 1e-3
    lr_decay_every: int = 800  # halve the learning rate every this many steps
    grad_clip: float = 0.5
    focal_alpha: float = 0.5
    focal_gamma: float = 2.0
    # 2D and 3D subsampled per sample (the reference code pads to 1000 / 2000; smaller here for CPU training)
    max_keypoints: int = 768
    max_points: int = 1536
    val_every: int = 200
    seed: int = 0
    init: str | None = None  # weights file to start from (fine-tuning; its architecture), else identity init


@dataclass
class Sample:
    query: np.ndarray  # (N, D) query descriptors
    points: np.ndarray  # (M, D) mean track descriptors
    leaves: np.ndarray  # (M, L, D)
    leaf_mask: np.ndarray  # (M, L)
    assignment: np.ndarray  # (N,) index into the M points or -1


class TrainingObjects:
    """All objects of one split held in memory (a few MB each)."""

    def __init__(self, folder: Path):
        paths = sorted(Path(folder).glob("[0-9]*[0-9].npz"))
        if not paths:
            raise FileNotFoundError(
                f"{folder}: no training objects (*.npz); generate them with python -m onepose.training.data"
            )
        self.objects = []
        for path in paths:
            with np.load(path, allow_pickle=False) as f:
                self.objects.append({k: f[k] for k in f.files})
        self.queries = [
            (o, q) for o, obj in enumerate(self.objects) for q in range(len(obj["query_offsets"]) - 1)
        ]

    def __len__(self) -> int:
        return len(self.queries)

    def sample(
        self,
        index: int,
        num_leaves: int,
        rng: np.random.Generator | None,
        max_keypoints: int | None = None,
        max_points: int | None = None,
    ) -> Sample:
        """Query `index` against its object's points; rng None: every keypoint and point,
        deterministic leaves."""
        o, q = self.queries[index]
        obj = self.objects[o]
        s = slice(obj["query_offsets"][q], obj["query_offsets"][q + 1])
        desc = obj["query_descriptors"][s].astype(np.float32)
        assignment = obj["query_assignment"][s].astype(np.int64)
        leaves, leaf_mask = sample_leaves(obj["track_offsets"], obj["track_descriptors"], num_leaves, rng)
        points = obj["point_descriptors"]
        if rng is not None and max_points and len(points) > max_points:
            keep = np.sort(rng.choice(len(points), max_points, replace=False))
            remap = np.full(len(points), -1, np.int64)
            remap[keep] = np.arange(len(keep))
            assignment = np.where(assignment >= 0, remap[np.maximum(assignment, 0)], -1)
            points, leaves, leaf_mask = points[keep], leaves[keep], leaf_mask[keep]
        if rng is not None and max_keypoints and len(desc) > max_keypoints:
            keep = np.sort(rng.choice(len(desc), max_keypoints, replace=False))
            desc, assignment = desc[keep], assignment[keep]
        return Sample(desc, points, leaves, leaf_mask, assignment)


def focal_loss(
    confidence: torch.Tensor, assignment: torch.Tensor, alpha: float, gamma: float
) -> torch.Tensor:
    """Focal loss on a (N, M) dual-softmax confidence matrix: GT pairs are positives,
    every other entry a negative."""
    c = confidence.clamp(1e-6, 1 - 1e-6)
    rows = torch.nonzero(assignment >= 0).squeeze(1)
    c_pos = c[rows, assignment[rows]]
    # negatives summed over the whole matrix, then the positives' share taken out (no (N, M) boolean gather)
    neg_sum = (c.pow(gamma) * (1 - c).log()).sum() - (c_pos.pow(gamma) * (1 - c_pos).log()).sum()
    loss = -(1 - alpha) * neg_sum / max(c.numel() - len(rows), 1)
    if len(rows):
        loss = loss - alpha * ((1 - c_pos).pow(gamma) * c_pos.log()).mean()
    return loss


def to_tensors(sample: Sample, device: torch.device) -> tuple[torch.Tensor, ...]:
    return (
        torch.from_numpy(sample.query)[None].to(device),
        torch.from_numpy(sample.points)[None].to(device),
        torch.from_numpy(sample.leaves)[None].to(device),
        torch.from_numpy(sample.leaf_mask)[None].to(device),
    )


def match_quality(matches: np.ndarray, assignment: np.ndarray) -> tuple[int, int, int]:
    """(correct, predicted, ground-truth positives) of (K, 2) keypoint-point matches."""
    correct = int((assignment[matches[:, 0]] == matches[:, 1]).sum()) if len(matches) else 0
    return correct, len(matches), int((assignment >= 0).sum())


def precision_recall(counts: np.ndarray) -> dict[str, float]:
    correct, predicted, positives = counts.sum(0)
    p, r = correct / max(predicted, 1), correct / max(positives, 1)
    return {"precision": float(p), "recall": float(r), "f1": float(2 * p * r / max(p + r, 1e-12))}


VAL_THRESHOLDS = (0.01, 0.02, 0.05, 0.1, 0.2, 0.3)


@torch.no_grad()
def validate(model: GATs, data: TrainingObjects, device: torch.device) -> dict:
    """Precision / recall of mutual matches at several confidence thresholds; the best F1's threshold is the
    model's operating point (selected on synthetic validation objects only)."""
    model.eval()
    counts = {t: [] for t in VAL_THRESHOLDS}
    for i in range(len(data)):
        sample = data.sample(i, model.config.num_leaves, None)
        confidence = model(*to_tensors(sample, device))[0].cpu()
        matches, scores = mutual_matches(confidence, 0.0)
        for t in VAL_THRESHOLDS:
            counts[t].append(match_quality(matches[scores > t], sample.assignment))
    model.train()
    by_threshold = {t: precision_recall(np.array(c)) for t, c in counts.items()}
    best = max(VAL_THRESHOLDS, key=lambda t: by_threshold[t]["f1"])
    return {
        **by_threshold[best],
        "threshold": best,
        "by_threshold": {str(t): v for t, v in by_threshold.items()},
    }


def avg_nn_quality(data: TrainingObjects) -> dict[str, float]:
    """The Avg + NN baseline on the same samples: mutual nearest neighbours of mean track descriptors."""
    counts = []
    for i in range(len(data)):
        sample = data.sample(i, 1, None)
        counts.append(match_quality(mutual_nn(sample.query, sample.points)[0], sample.assignment))
    return precision_recall(np.array(counts))


def train(train_dir: Path, val_dir: Path, out_dir: Path, config: TrainConfig, device: torch.device) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    train_data, val_data = TrainingObjects(train_dir), TrainingObjects(val_dir)
    model = (load_model(config.init) if config.init else GATs(config.model)).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    schedule = torch.optim.lr_scheduler.StepLR(optimizer, config.lr_decay_every, 0.5)
    checkpoint = out_dir / "checkpoint.pt"
    start, best = 0, {"f1": -1.0}
    if checkpoint.exists():  # resume: tensors and plain numbers only, so weights_only loading works
        state = torch.load(checkpoint, map_location=device, weights_only=True)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        schedule.load_state_dict(state["schedule"])
        start, best = int(state["step"]), {"f1": float(state["best_f1"])}
        rng = np.random.default_rng([config.seed, start])
    baseline = avg_nn_quality(val_data)
    initial = validate(model, val_data, device) if start == 0 else None  # the identity initialisation
    info = {
        "config": asdict(config),
        "train_objects": len(train_data.objects),
        "train_queries": len(train_data),
        "val_objects": len(val_data.objects),
        "val_queries": len(val_data),
        "val_avg_nn": baseline,
        "val_initial": initial,
        "device": str(device),
    }
    (out_dir / "info.json").write_text(json.dumps(info, indent=1))
    log = (out_dir / "log.jsonl").open("a")
    t0 = time.perf_counter()
    model.train()
    bar = tqdm(range(start, config.steps), desc="train gats", unit="step", initial=start, total=config.steps)
    for step in bar:
        losses = []
        for _ in range(config.batch_size):
            sample = train_data.sample(
                int(rng.integers(len(train_data))),
                config.model.num_leaves,
                rng,
                config.max_keypoints,
                config.max_points,
            )
            confidence = model(*to_tensors(sample, device))[0]
            loss = focal_loss(
                confidence,
                torch.from_numpy(sample.assignment).to(device),
                config.focal_alpha,
                config.focal_gamma,
            )
            (loss / config.batch_size).backward()
            losses.append(loss.item())
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        optimizer.step()
        optimizer.zero_grad()
        schedule.step()
        record = {
            "step": step + 1,
            "loss": float(np.mean(losses)),
            "lr": schedule.get_last_lr()[0],
            "seconds": time.perf_counter() - t0,
        }
        bar.set_postfix(loss=f"{record['loss']:.4f}")
        if (step + 1) % config.val_every == 0 or step + 1 == config.steps:
            record["val"] = validate(model, val_data, device)
            if record["val"]["f1"] > best["f1"]:
                best = {**record["val"], "step": step + 1}
                model.config = replace(model.config, match_threshold=record["val"]["threshold"])
                save_model(
                    model,
                    out_dir / "best.safetensors",
                    {"step": step + 1, "val": record["val"], "train_seconds": record["seconds"]},
                )
            torch.save(
                {
                    "model": model.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    "schedule": schedule.state_dict(),
                    "step": step + 1,
                    "best_f1": best["f1"],
                },
                checkpoint,
            )
        log.write(json.dumps(record) + "\n")
        log.flush()
    info.update({"best": best, "train_seconds": time.perf_counter() - t0})
    (out_dir / "info.json").write_text(json.dumps(info, indent=1))
    return info


def main() -> None:
    p = argparse.ArgumentParser(description="Train the GATs 2D-3D matcher on synthetic objects")
    p.add_argument(
        "--data",
        type=Path,
        required=True,
        help="folder with train/ and val/ from python -m onepose.training.data",
    )
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--steps", type=int, default=TrainConfig.steps)
    p.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    p.add_argument("--lr-decay-every", type=int, default=TrainConfig.lr_decay_every)
    p.add_argument("--val-every", type=int, default=TrainConfig.val_every)
    p.add_argument("--model-dim", type=int, default=GATsConfig.model_dim)
    p.add_argument("--stages", type=int, default=GATsConfig.num_stages)
    p.add_argument(
        "--no-aggregation", action="store_true", help="ablation: mean descriptors + self/cross layers only"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lr", type=float, default=TrainConfig.lr)
    p.add_argument("--init", type=Path, help="start from these weights (fine-tuning) instead of the identity")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    model = (
        load_model(args.init).config
        if args.init
        else GATsConfig(model_dim=args.model_dim, num_stages=args.stages, aggregation=not args.no_aggregation)
    )
    config = replace(
        TrainConfig(),
        model=model,
        lr=args.lr,
        init=str(args.init) if args.init else None,
        steps=args.steps,
        batch_size=args.batch_size,
        lr_decay_every=args.lr_decay_every,
        val_every=args.val_every,
        seed=args.seed,
    )
    info = train(args.data / "train", args.data / "val", args.out, config, torch.device(args.device))
    print(
        json.dumps(
            {"best": info["best"], "val_avg_nn": info["val_avg_nn"], "train_seconds": info["train_seconds"]},
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
