"""Training losses of the normal network (paper §3.2, eq. 2).

``L_total = L_n(N_g, N_i) + L_per(N_g, N_i) + L_s`` (eq. 2), with

* ``L_n``  : L1 between predicted and ground-truth front/back normals inside the mask;
* ``L_per``: perceptual loss, L1 between VGG-19 features of the (masked) predicted and
  ground-truth normal maps, pix2pixHD layer weights 1/32, 1/16, 1/8, 1/4, 1 on relu1_1 ...
  relu5_1. VGG-19 weights are read from a file the user gives, in torchvision's
  ``vgg19().state_dict()`` layout (keys ``features.<i>.weight`` / ``features.<i>.bias``;
  a ``features``-only state dict with keys ``<i>.weight`` is accepted too). Without a file
  the term is off, and the trainer says so in its log and in the checkpoint metadata;
* ``L_s``  : the mask term. The paper writes it as an L1 between the body-prior normal map and
  the image mask, whose purpose is that the prior is aligned with the image silhouette. The
  body prior is an input here (it is not optimised while the network trains), so that literal
  term has no gradient; we keep its role by having the network predict the front and back
  silhouettes (two mask logits) and penalising the L1 between the predicted and the true mask.
  The literal body-vs-image silhouette L1 is logged as ``body_silhouette_l1`` (a diagnostic of
  how well the prior fits).

Optional (flag ``--gan``): the pix2pixHD LSGAN adversarial term and the discriminator
feature-matching term, with :class:`~stages.normals.network.MultiscaleDiscriminator`.

Tensors are (B, C, H, W) float32; masks (B, 1, H, W) float32 in {0, 1}.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F_

from pipeline.errors import InputError

# torchvision's vgg19().features: conv (C) / relu (R) / maxpool (M), by index.
#   0 C 1 R 2 C 3 R 4 M | 5 C 6 R 7 C 8 R 9 M | 10 C 11 R 12 C 13 R 14 C 15 R 16 C 17 R 18 M
#   19 C 20 R 21 C 22 R 23 C 24 R 25 C 26 R 27 M | 28 C 29 R 30 C 31 R 32 C 33 R 34 C 35 R 36 M
VGG19_CFG = (64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M", 512, 512, 512, 512, "M", 512, 512, 512, 512, "M")
VGG19_SLICES = (1, 6, 11, 20, 29)               # relu1_1, relu2_1, relu3_1, relu4_1, relu5_1
VGG19_WEIGHTS = (1 / 32, 1 / 16, 1 / 8, 1 / 4, 1.0)  # pix2pixHD VGGLoss
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def vgg19_features() -> nn.Sequential:
    """An untrained VGG-19 ``features`` module with torchvision's layer indices (37 modules)."""
    layers: list[nn.Module] = []
    c_in = 3
    for v in VGG19_CFG:
        if v == "M":
            layers.append(nn.MaxPool2d(2, 2))
        else:
            layers += [nn.Conv2d(c_in, v, 3, padding=1), nn.ReLU(inplace=False)]
            c_in = v
    return nn.Sequential(*layers)


def load_vgg19_features(path: str | Path) -> nn.Sequential:
    """VGG-19 ``features`` with weights from a torchvision-layout state-dict file.

    Raises
    ------
    InputError
        When the file is missing, not a torch state dict, or its tensors do not match VGG-19.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "VGG-19 weights file not found (expected a torchvision vgg19 state dict, .pth)")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file
        raise InputError(path, f"not a readable torch state dict ({type(exc).__name__}: {exc})") from None
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict):
        raise InputError(path, f"expected a state dict (dict of tensors), got {type(sd).__name__}")
    feats = {k[len("features."):]: v for k, v in sd.items() if k.startswith("features.")}
    if not feats:
        feats = {k: v for k, v in sd.items() if k.split(".")[0].isdigit()}
    net = vgg19_features()
    try:
        net.load_state_dict(feats, strict=True)
    except RuntimeError as exc:
        msg = str(exc).splitlines()
        raise InputError(path, "tensors do not match torchvision's VGG-19 features "
                               f"(keys features.0.weight ... features.34.bias): {' '.join(msg[:3])}") from None
    for p in net.parameters():
        p.requires_grad_(False)
    return net.eval()


class VGGPerceptual(nn.Module):
    """pix2pixHD perceptual loss on normal maps: sum_l w_l |phi_l(a) - phi_l(b)|_1.

    Normal maps in [-1, 1] are mapped to [0, 1] and ImageNet-normalised first. The VGG weights
    are frozen; gradients flow to the first argument only.
    """

    def __init__(self, features: nn.Sequential):
        super().__init__()
        self.slices = nn.ModuleList()
        start = 0
        for end in VGG19_SLICES:
            self.slices.append(nn.Sequential(*[features[i] for i in range(start, end + 1)]))
            start = end + 1
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))
        for p in self.parameters():
            p.requires_grad_(False)

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        x = ((a + 1) / 2 - self.mean) / self.std
        y = ((b + 1) / 2 - self.mean) / self.std
        loss = a.new_zeros(())
        for w, s in zip(VGG19_WEIGHTS, self.slices):
            x, y = s(x), s(y)
            loss = loss + w * F_.l1_loss(x, y.detach())
        return loss


def masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """L_n: mean over masked pixels of the per-pixel L1 (sum over the 3 channels)."""
    n = mask.sum().clamp_min(1.0)
    return ((pred - target).abs().sum(1, keepdim=True) * mask).sum() / n


def mask_l1(mask_logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """L_s as trained here: L1 between the predicted silhouettes (sigmoid of the 2 logits) and the mask."""
    return (torch.sigmoid(mask_logits) - mask).abs().mean()


def body_silhouette_l1(body_front: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The paper's literal L_s: L1 between the body prior's silhouette and the image mask (no gradient)."""
    body_mask = (body_front.abs().sum(1, keepdim=True) > 0).float()
    return (body_mask - mask).abs().mean()


def lsgan_loss(preds: list[list[torch.Tensor]], real: bool) -> torch.Tensor:
    """pix2pixHD LSGAN: mean over scales of (D(x) - target)^2 on the last feature."""
    target = 1.0 if real else 0.0
    return sum(((p[-1] - target) ** 2).mean() for p in preds) / len(preds)


def feature_matching(fake: list[list[torch.Tensor]], real: list[list[torch.Tensor]]) -> torch.Tensor:
    """pix2pixHD feature-matching loss: L1 between D features of fake and real, all layers but the last."""
    total = fake[0][0].new_zeros(())
    n_layers = len(fake[0]) - 1
    for f_s, r_s in zip(fake, real):
        for f, r in zip(f_s[:-1], r_s[:-1]):
            total = total + F_.l1_loss(f, r.detach()) / (n_layers * len(fake))
    return total


@dataclass(frozen=True)
class LossWeights:
    """Weights of the terms of eq. (2) (and of the optional pix2pixHD terms)."""

    normal: float = 1.0
    perceptual: float = 1.0
    mask: float = 1.0
    adversarial: float = 1.0
    feature_matching: float = 10.0


def generator_loss(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], weights: LossWeights,
                   vgg: VGGPerceptual | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """Eq. (2) without the adversarial terms.

    Parameters
    ----------
    out : the generator's dict (``front``, ``back`` (B, 3, H, W), ``mask_logits`` (B, 2, H, W))
    batch : ``target_front``, ``target_back`` (B, 3, H, W), ``mask`` (B, 1, H, W), ``input`` (B, 9, H, W)
    weights : LossWeights
    vgg : the perceptual module, or None to leave L_per out

    Returns
    -------
    total : scalar tensor
    parts : dict of floats (``l_normal``, ``l_perceptual`` (NaN when off), ``l_mask``, ``body_silhouette_l1``)
    """
    m = batch["mask"]
    l_n = masked_l1(out["front"], batch["target_front"], m) + masked_l1(out["back"], batch["target_back"], m)
    l_s = mask_l1(out["mask_logits"], m.expand(-1, 2, -1, -1))
    total = weights.normal * l_n + weights.mask * l_s
    parts = {"l_normal": float(l_n.detach()), "l_mask": float(l_s.detach()),
             "body_silhouette_l1": float(body_silhouette_l1(batch["input"][:, 3:6], m))}
    if vgg is not None:
        l_p = vgg(out["front"] * m, batch["target_front"] * m) + vgg(out["back"] * m, batch["target_back"] * m)
        total = total + weights.perceptual * l_p
        parts["l_perceptual"] = float(l_p.detach())
    else:
        parts["l_perceptual"] = float("nan")
    return total, parts


def angular_error_deg(pred, target, mask) -> float:
    """Evaluation metric: mean angle in degrees between two normal maps over the mask's pixels.

    Parameters
    ----------
    pred, target : (H, W, 3) float (numpy; normalised here)
    mask : (H, W) bool

    Returns
    -------
    float, NaN for an empty mask.
    """
    import numpy as np

    pred, target, mask = np.asarray(pred, np.float64), np.asarray(target, np.float64), np.asarray(mask, bool)
    if pred.shape != target.shape or pred.shape[:2] != mask.shape or pred.ndim != 3 or pred.shape[2] != 3:
        raise ValueError(f"pred and target must be (H, W, 3) with mask (H, W), got {pred.shape}, "
                         f"{target.shape}, {mask.shape}")
    if not mask.any():
        return float("nan")
    a, b = pred[mask], target[mask]
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    return float(np.degrees(np.arccos(np.clip((a * b).sum(1), -1.0, 1.0))).mean())
