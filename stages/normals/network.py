"""The body-conditioned normal network of the paper (§3.2, eq. 1): a pix2pixHD global generator.

``N_f, N_b = Net_pix2pixhd(I_rgb, Render(M_smpl))`` (eq. 1). The input is the RGB image
(background set to 0) stacked with the front and back normal renders of the body prior; the
output is the front and back normal maps, plus one mask logit per side (used by the mask term
L_s of eq. 2, see :mod:`stages.normals.losses`)::

    input (B, 9, H, W)                                   output
    +-------------------+                                +---------------------+
    | RGB in [-1, 1]  3 |   7x7 conv, ngf                | front normal      3 |  unit length
    | body front n    3 |   n_down x (3x3 s2 conv, x2 ch)| back normal       3 |  unit length
    | body back n     3 |   n_blocks x residual block    | mask logit f, b   2 |
    +-------------------+   n_down x (3x3 s2 deconv)     +---------------------+
                            7x7 conv -> 8 channels
    every conv but the last: instance norm + ReLU; reflection padding as in pix2pixHD.

Normals are in the camera frame of DESIGN §2 (x right, y up, z towards the viewer); the back
map has n_z < 0. With ``prior_skip`` (default on) the body prior normals are added to the raw
normal output before normalisation, so the network learns the clothing's deviation from the
body; where the prior is empty (background or loose clothing) it must predict the whole normal.

H and W must be multiples of ``2 ** n_down``.

Reference: Wang et al. 2018, "High-Resolution Image Synthesis and Semantic Manipulation with
Conditional GANs" (pix2pixHD), the ``GlobalGenerator``; the paper's §3.2 eq. (1).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F_

IN_CHANNELS = 9       # RGB + body front normal + body back normal
OUT_CHANNELS = 8      # front normal, back normal, mask logits (front, back)


@dataclass(frozen=True)
class NetConfig:
    """Shape of a :class:`GlobalGenerator` (stored in every checkpoint).

    pix2pixHD's global generator is ``ngf=64, n_down=4, n_blocks=9`` (~45 M parameters);
    the shipped CPU checkpoint uses a reduced width.
    """

    ngf: int = 64
    n_down: int = 4
    n_blocks: int = 9
    prior_skip: bool = True
    max_channels: int = 1024

    def __post_init__(self) -> None:
        for name in ("ngf", "n_down", "n_blocks", "max_channels"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < (1 if name != "n_blocks" else 0):
                raise ValueError(f"NetConfig.{name} must be a positive int, got {v!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "NetConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown network config keys {sorted(unknown)}; expected a subset of {sorted(known)}")
        return cls(**d)

    @property
    def multiple(self) -> int:
        """Input H and W must be multiples of this."""
        return 2 ** self.n_down


class ResnetBlock(nn.Module):
    """pix2pixHD residual block: x + IN(conv3(ReLU(IN(conv3(x)))))), reflection padding."""

    def __init__(self, ch: int):
        super().__init__()
        self.body = nn.Sequential(
            nn.ReflectionPad2d(1), nn.Conv2d(ch, ch, 3), nn.InstanceNorm2d(ch), nn.ReLU(True),
            nn.ReflectionPad2d(1), nn.Conv2d(ch, ch, 3), nn.InstanceNorm2d(ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class GlobalGenerator(nn.Module):
    """pix2pixHD global generator with the normal-map head of eq. (1).

    Parameters
    ----------
    config : NetConfig
    """

    def __init__(self, config: NetConfig = NetConfig()):
        super().__init__()
        self.config = config
        c = config
        ch = lambda i: min(c.ngf * 2 ** i, c.max_channels)  # noqa: E731
        layers: list[nn.Module] = [nn.ReflectionPad2d(3), nn.Conv2d(IN_CHANNELS, ch(0), 7),
                                   nn.InstanceNorm2d(ch(0)), nn.ReLU(True)]
        for i in range(c.n_down):
            layers += [nn.Conv2d(ch(i), ch(i + 1), 3, stride=2, padding=1), nn.InstanceNorm2d(ch(i + 1)), nn.ReLU(True)]
        layers += [ResnetBlock(ch(c.n_down)) for _ in range(c.n_blocks)]
        for i in range(c.n_down, 0, -1):
            layers += [nn.ConvTranspose2d(ch(i), ch(i - 1), 3, stride=2, padding=1, output_padding=1),
                       nn.InstanceNorm2d(ch(i - 1)), nn.ReLU(True)]
        layers += [nn.ReflectionPad2d(3), nn.Conv2d(ch(0), OUT_CHANNELS, 7)]
        self.model = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Run the generator.

        Parameters
        ----------
        x : (B, 9, H, W) float32
            RGB in [-1, 1] (background 0), body front normals, body back normals (zeros off the body).

        Returns
        -------
        dict with
            ``front``, ``back`` : (B, 3, H, W) unit normals (camera frame, not yet masked);
            ``mask_logits`` : (B, 2, H, W) logits of the front and back masks.
        """
        if x.ndim != 4 or x.shape[1] != IN_CHANNELS:
            raise ValueError(f"network input must be (B, {IN_CHANNELS}, H, W), got {tuple(x.shape)}")
        m = self.config.multiple
        if x.shape[2] % m or x.shape[3] % m:
            raise ValueError(f"network input H and W must be multiples of {m}, got {tuple(x.shape[2:])}")
        y = self.model(x)
        raw = torch.tanh(y[:, :6])
        if self.config.prior_skip:
            raw = raw + x[:, 3:9]
        front = F_.normalize(raw[:, 0:3], dim=1, eps=1e-6)
        back = F_.normalize(raw[:, 3:6], dim=1, eps=1e-6)
        return {"front": front, "back": back, "mask_logits": y[:, 6:8]}


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


# --------------------------------------------------------------------------- discriminator
class NLayerDiscriminator(nn.Module):
    """pix2pixHD PatchGAN: returns the list of intermediate features (last = patch scores)."""

    def __init__(self, in_ch: int, ndf: int = 16, n_layers: int = 3):
        super().__init__()
        blocks: list[nn.Module] = [nn.Sequential(nn.Conv2d(in_ch, ndf, 4, 2, 2), nn.LeakyReLU(0.2, True))]
        nf = ndf
        for i in range(1, n_layers + 1):
            prev, nf = nf, min(nf * 2, 512)
            stride = 2 if i < n_layers else 1
            blocks.append(nn.Sequential(nn.Conv2d(prev, nf, 4, stride, 2), nn.InstanceNorm2d(nf), nn.LeakyReLU(0.2, True)))
        blocks.append(nn.Sequential(nn.Conv2d(nf, 1, 4, 1, 2)))
        self.blocks = nn.ModuleList(blocks)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats = []
        for b in self.blocks:
            x = b(x)
            feats.append(x)
        return feats


class MultiscaleDiscriminator(nn.Module):
    """pix2pixHD multiscale discriminator: ``num_d`` PatchGANs on 1x, 1/2x, 1/4x ... inputs.

    Its input is the generator input concatenated with the (real or predicted) normal maps,
    i.e. ``IN_CHANNELS + 6`` channels (conditional GAN).
    """

    def __init__(self, ndf: int = 16, n_layers: int = 3, num_d: int = 2):
        super().__init__()
        self.ds = nn.ModuleList([NLayerDiscriminator(IN_CHANNELS + 6, ndf, n_layers) for _ in range(num_d)])

    def forward(self, x: torch.Tensor) -> list[list[torch.Tensor]]:
        out = []
        for i, d in enumerate(self.ds):
            if i:
                x = F_.avg_pool2d(x, 3, stride=2, padding=1, count_include_pad=False)
            out.append(d(x))
        return out
