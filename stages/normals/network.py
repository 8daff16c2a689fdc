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

With ``local_ngf`` > 0 the generator is pix2pixHD's two-scale one (:class:`LocalEnhancer`): the
global generator runs on the input reduced 2 x 2 (exactly as the stage reduces a crop for it,
:func:`downsample_input`) and a local branch at the full resolution adds its features to the
global's last feature map, so the fine detail of the full-resolution image (wrinkles, the rim)
reaches the output instead of being lost to the upsampling. Its output is a residual on the
upsampled global prediction whose last layer starts at zero: an untrained enhancer predicts
exactly what upsampling the global generator's output did (:func:`build_generator`).

Reference: Wang et al. 2018, "High-Resolution Image Synthesis and Semantic Manipulation with
Conditional GANs" (pix2pixHD), the ``GlobalGenerator`` and ``LocalEnhancer``; the paper's §3.2 eq. (1).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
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
    the shipped CPU checkpoint uses a reduced width. ``local_ngf`` > 0 adds pix2pixHD's local
    enhancer (:class:`LocalEnhancer`, its ``ngf`` half the global's as in pix2pixHD, so the two
    feature maps add) with ``local_blocks`` residual blocks; 0 = the global generator alone.
    """

    ngf: int = 64
    n_down: int = 4
    n_blocks: int = 9
    prior_skip: bool = True
    max_channels: int = 1024
    local_ngf: int = 0
    local_blocks: int = 3

    def __post_init__(self) -> None:
        for name in ("ngf", "n_down", "n_blocks", "max_channels", "local_ngf", "local_blocks"):
            v = getattr(self, name)
            low = 0 if name in ("n_blocks", "local_ngf", "local_blocks") else 1
            if not isinstance(v, int) or isinstance(v, bool) or v < low:
                raise ValueError(f"NetConfig.{name} must be an int >= {low}, got {v!r}")
        if self.local_ngf and 2 * self.local_ngf != min(self.ngf, self.max_channels):
            raise ValueError(f"NetConfig.local_ngf must be half of ngf ({self.ngf}) so the local and global "
                             f"features add, got {self.local_ngf}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "NetConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown network config keys {sorted(unknown)}; expected a subset of {sorted(known)}")
        return cls(**d)

    def global_part(self) -> "NetConfig":
        """The config of the global generator alone (the local fields at their defaults)."""
        return replace(self, local_ngf=0, local_blocks=NetConfig.__dataclass_fields__["local_blocks"].default)

    @property
    def multiple(self) -> int:
        """Input H and W must be multiples of this."""
        return 2 ** (self.n_down + (1 if self.local_ngf else 0))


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

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The last feature map, before the output convolution: (B, 9, H, W) -> (B, ngf, H, W)."""
        return self.model[:-2](x)

    def decode(self, feats: torch.Tensor, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """The output of :meth:`forward` from :meth:`features` of ``x``."""
        return _head(self.model[-2:](feats), x, self.config.prior_skip)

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
        _check_input(x, self.config.multiple)
        return _head(self.model(x), x, self.config.prior_skip)


def _check_input(x: torch.Tensor, m: int) -> None:
    if x.ndim != 4 or x.shape[1] != IN_CHANNELS:
        raise ValueError(f"network input must be (B, {IN_CHANNELS}, H, W), got {tuple(x.shape)}")
    if x.shape[2] % m or x.shape[3] % m:
        raise ValueError(f"network input H and W must be multiples of {m}, got {tuple(x.shape[2:])}")


def _head(y: torch.Tensor, x: torch.Tensor, prior_skip: bool) -> dict[str, torch.Tensor]:
    """Raw output (B, 8, H, W) -> unit front / back normals (prior added first) and mask logits."""
    raw = torch.tanh(y[:, :6])
    if prior_skip:
        raw = raw + x[:, 3:9]
    front, back = raw[:, 0:3], raw[:, 3:6]
    front = front / torch.sqrt(_square_norm(front).clamp_min(1e-12))  # F.normalize(dim=1, eps=1e-6)
    back = back / torch.sqrt(_square_norm(back).clamp_min(1e-12))
    return {"front": front, "back": back, "mask_logits": y[:, 6:8]}


def _square_norm(n: torch.Tensor) -> torch.Tensor:
    """|n|^2 over the 3 channels of n (B, 3, H, W) -> (B, 1, H, W).

    Spelled out because torch's CPU reduction over the channel dimension
    (``linalg.vector_norm(dim=1)``, what ``F.normalize`` calls) strides across the H x W planes
    and is ~100x slower on a 512^2 batch (README, "What made it faster")."""
    a, b, c = n[:, 0:1], n[:, 1:2], n[:, 2:3]
    return a * a + b * b + c * c


def _unit(n: torch.Tensor) -> torch.Tensor:
    """Rows of n (B, 3, H, W) at unit length; zero where |n| <= 1e-8 (numpy ``infer._unit``)."""
    s = _square_norm(n)
    return torch.where(s > 1e-16, n / torch.sqrt(s.clamp_min(1e-16)), torch.zeros_like(n))


def downsample_input(x: torch.Tensor) -> torch.Tensor:
    """The network input of the picture reduced 2 x 2: (B, 9, H, W) -> (B, 9, H/2, W/2).

    The same arithmetic as the stage's reduction of a crop (``infer._resize`` of the masked
    uint8 image, the mask averaged and thresholded at 0.5, ``infer._resize_normals`` of the body
    renders), so the global generator of a :class:`LocalEnhancer` sees what it would see run
    alone at the lower resolution. The mask is read back from the RGB channels: they are 0
    exactly off the person (``dataset.sample_arrays``), and never 0 on it (a uint8 value
    maps to k / 127.5 - 1, which is never 0).
    """
    rgb = x[:, 0:3]
    m = (rgb != 0).any(dim=1, keepdim=True).to(x.dtype)
    m_low = (F_.avg_pool2d(m, 2) > 0.5).to(x.dtype)
    img = torch.round((rgb + 1.0) * 127.5) * m                     # the masked uint8 image
    rgb_low = (torch.round(F_.avg_pool2d(img, 2)) / 127.5 - 1.0) * m_low
    out = [rgb_low]
    for n in (x[:, 3:6], x[:, 6:9]):
        support = (n.abs().sum(dim=1, keepdim=True) > 0).to(x.dtype)
        keep = F_.avg_pool2d(support, 2) > 0.5
        out.append(torch.where(keep, _unit(F_.avg_pool2d(n, 2)), torch.zeros((), dtype=x.dtype)))
    return torch.cat(out, dim=1)


class LocalEnhancer(nn.Module):
    """pix2pixHD's two-scale generator: the global generator at H/2 plus a local branch at H.

    ``local = up(blocks(down(x) + G.features(downsample_input(x))))`` (pix2pixHD's
    ``LocalEnhancer``: 7x7 conv, one 3x3 stride-2 conv to the global's width, residual blocks,
    one 3x3 stride-2 deconv, 7x7 conv to 8 channels), and the output is the global generator's
    prediction upsampled bilinearly (pixel centres aligned, as ``infer._upsample``) plus
    ``local``: normals renormalised, mask logits added. The last convolution starts at zero, so
    before training the enhancer gives exactly the upsampled global prediction.

    Parameters
    ----------
    config : NetConfig
        With ``local_ngf`` > 0.
    """

    def __init__(self, config: NetConfig):
        super().__init__()
        if not config.local_ngf:
            raise ValueError("LocalEnhancer needs NetConfig.local_ngf > 0")
        self.config = config
        self.global_ = GlobalGenerator(config.global_part())
        lf = config.local_ngf
        self.down = nn.Sequential(nn.ReflectionPad2d(3), nn.Conv2d(IN_CHANNELS, lf, 7), nn.InstanceNorm2d(lf),
                                  nn.ReLU(True), nn.Conv2d(lf, 2 * lf, 3, stride=2, padding=1),
                                  nn.InstanceNorm2d(2 * lf), nn.ReLU(True))
        out = nn.Conv2d(lf, OUT_CHANNELS, 7)
        nn.init.zeros_(out.weight)
        nn.init.zeros_(out.bias)
        self.up = nn.Sequential(*[ResnetBlock(2 * lf) for _ in range(config.local_blocks)],
                                nn.ConvTranspose2d(2 * lf, lf, 3, stride=2, padding=1, output_padding=1),
                                nn.InstanceNorm2d(lf), nn.ReLU(True), nn.ReflectionPad2d(3), out)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Run both scales; the same input and output as :meth:`GlobalGenerator.forward`."""
        _check_input(x, self.config.multiple)
        x_low = downsample_input(x)
        grad = torch.is_grad_enabled() and any(p.requires_grad for p in self.global_.parameters())
        with torch.set_grad_enabled(grad):          # a frozen global generator keeps no graph
            g = self.global_.features(x_low)
            low = self.global_.decode(g, x_low)
        d = self.up(self.down(x) + g)
        up = lambda t: F_.interpolate(t, scale_factor=2, mode="bilinear", align_corners=False)  # noqa: E731
        return {"front": _unit(up(low["front"]) + d[:, 0:3]), "back": _unit(up(low["back"]) + d[:, 3:6]),
                "mask_logits": up(low["mask_logits"]) + d[:, 6:8]}


def build_generator(config: NetConfig) -> nn.Module:
    """The generator a config declares: :class:`LocalEnhancer` when ``local_ngf`` > 0, else
    :class:`GlobalGenerator`."""
    return LocalEnhancer(config) if config.local_ngf else GlobalGenerator(config)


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
