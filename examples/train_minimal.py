"""A minimal WildHands-style training loop on handdata shards (needs the `torch` extra).

A tiny CNN sees hand crops (HandCropDataset) drawn from a weighted mix of datasets (MixtureSampler) and learns
2D joints (normalised crop coordinates) and root-relative 3D joints, both masked by joint validity, the grasp
class (cross-entropy that ignores "no grasp", class 8) and the hand mask where one exists. Every batch is checked
before it is used. Run:
    python examples/train_minimal.py demo/arctic_p2 demo/assemblyhands demo/visor --weights 2 1 1 --steps 50
"""

from __future__ import annotations

import argparse

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader

from handdata.loaders.torch import HandCropDataset, MixtureSampler

NO_GRASP = 8


class TinyHandNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(3, 16, 3, stride=2, padding=1), nn.ReLU(), nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.ReLU())  # 64 px -> 8 x 8
        self.mask = nn.Conv2d(64, 1, 1)
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(64 * 8 * 8 + 80, 128), nn.ReLU(),
                                  nn.Linear(128, 21 * 2 + 21 * 3 + 9))

    def forward(self, image: torch.Tensor, kpe: torch.Tensor) -> dict:
        x = F.interpolate(image.permute(0, 3, 1, 2).float() / 255, size=64, mode="bilinear", align_corners=False)
        feat = self.features(x)
        out = self.head(torch.cat([feat.flatten(1), kpe], 1))
        return {"j2d": out[:, :42].view(-1, 21, 2), "j3d": out[:, 42:105].view(-1, 21, 3), "grasp": out[:, 105:],
                "mask": self.mask(feat)}


def check_batch(batch: dict, size: int) -> None:
    """A malformed batch stops the run: shapes, dtypes and finite values of everything the losses read."""
    n = batch["image"].shape[0]
    expected = {"image": (n, 224, 224, 3), "joints_2d_norm": (n, 21, 2), "joints_3d": (n, 21, 3),
                "joints_valid": (n, 21), "kpe": (n, 80), "mask": (n, 224, 224), "grasp": (n,)}
    for key, shape in expected.items():
        if tuple(batch[key].shape) != shape:
            raise ValueError(f"batch {key}: shape {tuple(batch[key].shape)}, expected {shape}")
    for key in ("joints_2d_norm", "joints_3d", "kpe"):
        if not torch.isfinite(batch[key]).all():
            raise ValueError(f"batch {key}: not finite")
    if batch["image"].dtype != torch.uint8 or not ((batch["grasp"] >= 0) & (batch["grasp"] <= NO_GRASP)).all():
        raise ValueError("batch image dtype or grasp range")


def losses(pred: dict, batch: dict) -> dict:
    valid = batch["joints_valid"].float()
    j2d = (F.l1_loss(pred["j2d"], batch["joints_2d_norm"], reduction="none").sum(-1) * valid).sum() / valid.sum().clamp(min=1)
    has_3d = (valid * batch["has_3d"].float()[:, None])
    target = batch["joints_3d"] - batch["joints_3d"][:, :1]  # root-relative (mano21 joint 0, the wrist)
    j3d = (F.l1_loss(pred["j3d"] - pred["j3d"][:, :1], target, reduction="none").sum(-1) * has_3d).sum() \
        / has_3d.sum().clamp(min=1)
    grasp = F.cross_entropy(pred["grasp"], batch["grasp"], ignore_index=NO_GRASP) \
        if (batch["grasp"] != NO_GRASP).any() else pred["grasp"].sum() * 0
    target_mask = F.interpolate(batch["mask"][:, None].float(), size=pred["mask"].shape[-2:], mode="area")
    has_mask = batch["has_mask"].float()[:, None, None, None]
    mask = (F.binary_cross_entropy_with_logits(pred["mask"], target_mask, reduction="none") * has_mask).sum() \
        / (has_mask.sum() * target_mask[0].numel()).clamp(min=1)
    return {"j2d": j2d, "j3d": 10 * j3d, "grasp": grasp, "mask": mask}


def train(datasets: list[str], weights: list[float], steps: int = 50, batch_size: int = 16, workers: int = 2,
          layers: tuple[str, ...] = ("hands23",), seed: int = 0, lr: float = 2e-3) -> list[float]:
    """Train for `steps` batches; returns the total loss of each step."""
    torch.manual_seed(seed)
    crops = HandCropDataset(datasets, layers=layers)
    sampler = MixtureSampler(crops, weights, num_samples=steps * batch_size, seed=seed)
    loader = DataLoader(crops, batch_size=batch_size, sampler=sampler, num_workers=workers, drop_last=True,
                        persistent_workers=False)
    model = TinyHandNet()
    optimiser = torch.optim.Adam(model.parameters(), lr=lr)
    history = []
    for step, batch in enumerate(loader):
        check_batch(batch, 224)
        parts = losses(model(batch["image"], batch["kpe"]), batch)
        total = sum(parts.values())
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
        history.append(float(total.detach()))
        if step % 10 == 0:
            print(f"step {step:3d} loss {history[-1]:.4f} " + " ".join(f"{k} {float(v.detach()):.4f}" for k, v in parts.items()))
    return history


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("datasets", nargs="+", help="handdata dataset folders")
    parser.add_argument("--weights", type=float, nargs="+", help="one per dataset (default: equal)")
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    history = train(args.datasets, args.weights or [1.0] * len(args.datasets), args.steps, args.batch_size, args.workers)
    print(f"loss: first 5 steps {sum(history[:5]) / 5:.4f}, last 5 {sum(history[-5:]) / 5:.4f}")


if __name__ == "__main__":
    main()
