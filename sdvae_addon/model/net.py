"""The SDVAE networks (paper §3.2): encoder E (identity posterior), decoder G_f(z_id, z_exp, z_age), and the
expression and age discriminators behind a gradient-reversal layer.

Shapes: B batch, Z identity latent, E expression coefficients (53 for ICT-FaceKit), H = W = config.size.
Maps enter and leave in millimetres, scaled by `config.map_scale_mm` inside the network (unit-variance-ish).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from torch import nn

from ..errors import ShapeError
from . import AGE_MAX, AGE_MIN, normalise_age  # noqa: F401  (re-exported)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild the networks from a checkpoint (stored as its JSON metadata)."""

    size: int = 256  # map resolution (power of two, >= 16)
    latent: int = 128  # identity code length Z (paper: 4..256)
    expressions: int = 53  # expression code length E (the face model's blendshapes)
    channels: tuple[int, ...] = (8, 16, 32, 64, 128, 256)  # per resolution level, fine to coarse
    deep_from: int = 128  # levels with at least this many channels get a second convolution (cheap: low res)
    bottleneck: int = 4  # spatial size of the coarsest feature map
    disc_hidden: int = 256  # discriminator MLP width
    map_scale_mm: float = 0.1  # maps are divided by this inside the network
    positional: bool = True  # learned per-texel feature maps in the decoder (the maps have a fixed UV layout)
    # The decoder's own widths, fine to coarse like `channels` (None: the same as the encoder's). A capacity knob:
    # the finest levels (128², 256²) cost most of the decoder's FLOPs.
    decoder_channels: tuple[int, ...] | None = None
    # A linear path beside the convolutions: K fixed basis maps (the training maps' principal components, set by
    # `init_from_pca`) whose coefficients the encoder reads off the map and the decoder computes from (z_id,
    # expression, age). At initialisation the network is exactly PCA-K; training adds the conditional and
    # nonlinear part. 0: none (checkpoints from before it).
    basis: int = 0
    # A local output stage (`model.refine`, fitted in closed form after training): each texel of the decoded map
    # becomes a linear function of its (2R+1)² neighbourhood, its signed square, its magnitude and 1, with weights
    # per block of a refine_blocks² grid (bilinear between block centres). Nothing else in the decoder sees the
    # linear path's reconstruction to correct it (the convolutions run beside it); this stage does. 0: none.
    refine_radius: int = 0
    refine_blocks: int = 16

    def __post_init__(self):
        if self.size < 16 or self.size & (self.size - 1):
            raise ShapeError(f"size must be a power of two >= 16, got {self.size}")
        if not 1 <= self.latent <= 1024:
            raise ShapeError(f"latent must be in 1..1024, got {self.latent}")
        if self.size // 2 ** len(self.channels) != self.bottleneck:
            # Fewer levels for small test maps: keep the finest channels, drop the coarse ones.
            levels = int(math.log2(self.size // self.bottleneck))
            if levels < 1:
                raise ShapeError(f"size {self.size} is too small for a {self.bottleneck}² bottleneck")
            object.__setattr__(
                self,
                "channels",
                tuple(self.channels[:levels])
                if levels <= len(self.channels)
                else tuple(self.channels) + (self.channels[-1],) * (levels - len(self.channels)),
            )
        if not 0 <= self.basis <= 1024:
            raise ShapeError(f"basis must be in 0..1024, got {self.basis}")
        if not 0 <= self.refine_radius <= 4:
            raise ShapeError(f"refine radius must be in 0..4, got {self.refine_radius}")
        if self.refine_radius and (self.refine_blocks < 1 or self.size % self.refine_blocks):
            raise ShapeError(f"refine blocks must divide the map size {self.size}, got {self.refine_blocks}")
        if self.decoder_channels is not None:
            dec = tuple(int(c) for c in self.decoder_channels)
            if any(c < 1 for c in dec):
                raise ShapeError(f"decoder channels must be positive, got {list(dec)}")
            n = len(self.channels)
            # Same adaptation as `channels`: keep the finest levels, repeat the coarsest one.
            dec = dec[:n] if len(dec) >= n else dec + (dec[-1],) * (n - len(dec))
            object.__setattr__(self, "decoder_channels", dec)

    @property
    def decoder_widths(self) -> tuple[int, ...]:
        """The decoder's channels per level, fine to coarse."""
        return self.decoder_channels if self.decoder_channels is not None else self.channels

    def with_fine_channels(self, n: int, levels: int = 2) -> ModelConfig:
        """This configuration with the decoder's `levels` finest stages (128² and 256² at size 256) n wide."""
        widths = list(self.decoder_widths)
        widths[:levels] = [int(n)] * min(levels, len(widths))
        return dataclasses.replace(self, decoder_channels=tuple(widths))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["channels"] = list(self.channels)
        if self.decoder_channels is None:
            del d["decoder_channels"]  # unchanged files for the default: checkpoints and ONNX metadata compare equal
        else:
            d["decoder_channels"] = list(self.decoder_channels)
        if not self.basis:
            del d["basis"]
        if not self.refine_radius:  # earlier files' configurations stay byte for byte what they were
            del d["refine_radius"], d["refine_blocks"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ShapeError(f"unknown model settings {sorted(unknown)}: the checkpoint is from a newer version")
        d = dict(d)
        d.setdefault("positional", False)  # checkpoints from before the positional maps
        d.setdefault("basis", 0)  # checkpoints from before the linear path
        for key in ("channels", "decoder_channels"):
            if d.get(key) is not None:
                d[key] = tuple(int(c) for c in d[key])
        return cls(**d)


def _block(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.InstanceNorm2d(cout, affine=True), nn.ELU())


def refine_feature_count(radius: int) -> int:
    return (2 * radius + 1) ** 2 + 3


def _refine_taps(x: torch.Tensor, radius: int) -> list[torch.Tensor]:
    """The (2R+1)² shifted copies of (B, 1, H, W) x, row-major offsets, zero outside the map: shifted slices, no
    FLOPs (the features `refine_features` stacks and `refine_apply` accumulates)."""
    h, w, r = x.shape[-2], x.shape[-1], int(radius)
    p = nn.functional.pad(x, (r, r, r, r))
    return [p[:, :, dy : dy + h, dx : dx + w] for dy in range(2 * r + 1) for dx in range(2 * r + 1)]


def refine_features(x: torch.Tensor, radius: int) -> torch.Tensor:
    """(B, 1, H, W) mm -> (B, F, H, W): the (2R+1)² neighbourhood (`_refine_taps`), the signed square x·|x|, |x|
    and 1 (`ModelConfig.refine_radius`)."""
    return torch.cat([*_refine_taps(x, radius), x * x.abs(), x.abs(), torch.ones_like(x)], dim=1)


def refine_identity(radius: int, blocks: int) -> torch.Tensor:
    """(F, L, L) weights of a stage that leaves the map as it is (the centre tap 1)."""
    w = torch.zeros(refine_feature_count(radius), blocks, blocks)
    w[(2 * radius + 1) ** 2 // 2] = 1.0
    return w


def refine_weight_map(weights: torch.Tensor, size: int) -> torch.Tensor:
    """(F, L, L) per-block weights -> (F, size, size): bilinear between block centres (clamped at the edges; as
    `edit_head.upsample`)."""
    return nn.functional.interpolate(weights[None], size=(size, size), mode="bilinear", align_corners=False)[0]


def refine_apply(x: torch.Tensor, weights: torch.Tensor, radius: int, weight_map: torch.Tensor | None = None):
    """(B, 1, H, W) mm and (F, L, L) per-block weights -> (B, 1, H, W) mm: Σ_f feature_f · weight_f, the weights
    bilinear between block centres (`refine_weight_map`; or `weight_map`, (F, H, W), already so). Accumulated one
    feature at a time: no (B, F, H, W) stack (in ONNX a chain of multiply-adds on the map)."""
    wmap = refine_weight_map(weights.to(x.dtype), x.shape[-2]) if weight_map is None else weight_map.to(x.dtype)
    n = (2 * int(radius) + 1) ** 2
    out = x * x.abs() * wmap[n] + x.abs() * wmap[n + 1] + wmap[n + 2]
    for i, tap in enumerate(_refine_taps(x, radius)):
        out = out + tap * wmap[i]
    return out


class Encoder(nn.Module):
    """E: map (B, 1, H, W) mm -> identity posterior mean and log-variance, (B, Z) each."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        layers, cin = [], 1
        for c in cfg.channels:
            layers.append(_block(cin, c, 2))
            if c >= cfg.deep_from:
                layers.append(_block(c, c, 1))
            cin = c
        self.features = nn.Sequential(*layers)
        self.fc = nn.Linear(cin * cfg.bottleneck**2, 2 * cfg.latent)
        self.scale = cfg.map_scale_mm
        if cfg.basis:
            # The decoder's basis and its centre, shared (not stored twice: `SDVAE` ties them).
            self.register_buffer("basis", torch.zeros(cfg.basis, cfg.size, cfg.size), persistent=False)
            self.register_buffer("basis_mean", torch.zeros(1, 1, cfg.size, cfg.size), persistent=False)
            self.project = nn.Linear(cfg.basis, cfg.latent, bias=False)
        else:
            self.project = None

    def forward(self, map_mm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = map_mm / self.scale
        h = self.features(x)  # (B, C, 4, 4)
        mu, logvar = self.fc(h.flatten(1)).chunk(2, dim=1)
        if self.project is not None:  # + the linear path: the map's coordinates on the basis
            # (B, K); the basis is float16 in ONNX files (`export_onnx`), a no-op cast here
            coords = (x - self.basis_mean).flatten(1) @ self.basis.flatten(1).to(x.dtype).T
            mu = mu + self.project(coords)
        return mu, logvar.clamp(-12.0, 8.0)


class Decoder(nn.Module):
    """G_f: (z_id (B, Z), expression (B, E), age_norm (B,)) -> map (B, 1, H, W) mm.

    The conditions enter at the bottleneck and again at every resolution (as per-channel biases), so expression
    and age can shape details at every scale. With `positional`, every resolution also adds a learned feature map
    (and the output a learned mean map): detail maps live in one fixed UV layout, and convolutions alone cannot
    tell where on the face they are, which is where a wrinkle must go. It adds parameters, not FLOPs.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        chans = list(reversed(cfg.decoder_widths))  # coarse to fine
        cond = cfg.latent + cfg.expressions + 1
        self.bottleneck = cfg.bottleneck
        self.c0 = chans[0]
        self.fc = nn.Linear(cond, chans[0] * cfg.bottleneck**2)
        self.ups = nn.ModuleList()
        self.films = nn.ModuleList()
        self.pos = nn.ParameterList()
        cin, res = chans[0], cfg.bottleneck
        for c in chans:
            res *= 2
            if cfg.positional:
                self.pos.append(nn.Parameter(torch.zeros(1, c, res, res)))
            extra = [_block(c, c, 1)] if c >= cfg.deep_from else []
            self.ups.append(nn.Sequential(nn.Upsample(scale_factor=2, mode="nearest"), _block(cin, c, 1), *extra))
            self.films.append(nn.Linear(cfg.expressions + 1, c))
            cin = c
        self.out = nn.Conv2d(cin, 1, 3, 1, 1)
        self.mean = nn.Parameter(torch.zeros(1, 1, res, res)) if cfg.positional else None
        self.scale = cfg.map_scale_mm
        if cfg.basis:
            self.register_buffer("basis", torch.zeros(cfg.basis, res, res))  # (K, H, W), unit-norm rows
            self.register_buffer("basis_mean", torch.zeros(1, 1, res, res))  # the centre the encoder projects from
            self.coef = nn.Linear(cond, cfg.basis)
        else:
            self.coef = None
        self.refine_radius, self.size = cfg.refine_radius, res
        if cfg.refine_radius:  # the identity until `refine.fit_refine` sets it
            self.register_buffer("refine_weights", refine_identity(cfg.refine_radius, cfg.refine_blocks))
            # the weights per texel, for ONNX export (`freeze_refine`): a constant of the graph, not a resize per call
            self.register_buffer("refine_map", torch.zeros(0), persistent=False)

    def freeze_refine(self) -> None:
        """Bake the output stage's per-texel weights into `refine_map` (export_onnx does, before tracing)."""
        if self.refine_radius:
            self.refine_map = refine_weight_map(self.refine_weights.float(), self.size).detach()

    def forward(
        self, z_id: torch.Tensor, expression: torch.Tensor, age_norm: torch.Tensor, refine: bool = True
    ) -> torch.Tensor:
        cond = torch.cat([expression, age_norm[:, None]], dim=1)  # (B, E + 1)
        h = self.fc(torch.cat([z_id, cond], dim=1)).view(-1, self.c0, self.bottleneck, self.bottleneck)
        for i, (up, film) in enumerate(zip(self.ups, self.films, strict=True)):
            h = up(h) + film(cond)[:, :, None, None]
            if self.mean is not None:
                h = h + self.pos[i]
        out = self.out(h)
        if self.mean is not None:
            out = out + self.mean
        if self.coef is not None:
            coef = self.coef(torch.cat([z_id, cond], dim=1))  # (B, K)
            out = out + (coef @ self.basis.flatten(1).to(coef.dtype)).view_as(out)  # fp16 in ONNX files
        out = out * self.scale  # (B, 1, H, W) mm
        if self.refine_radius and refine:  # `refine=False`: the map the stage reads (what `fit_refine` fits on)
            baked = self.refine_map if self.refine_map.numel() else None
            out = refine_apply(out, self.refine_weights, self.refine_radius, baked)
        return out


class GradReverse(torch.autograd.Function):
    """Identity forward; gradient multiplied by −λ backward (Ganin & Lempitsky's gradient-reversal layer)."""

    @staticmethod
    def forward(ctx, x, lam):
        ctx.lam = float(lam)
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad):
        return -ctx.lam * grad, None


def grad_reverse(x: torch.Tensor, lam: float) -> torch.Tensor:
    return GradReverse.apply(x, lam)


class Discriminator(nn.Module):
    """A 3-layer MLP telling coupled (z_id, code) pairs from independent ones (logit > 0: coupled).

    The code (E values for expression, 1 for age) is repeated to about Z values so both inputs weigh alike.
    """

    def __init__(self, latent: int, code: int, hidden: int):
        super().__init__()
        self.repeat = max(1, round(latent / code))
        self.net = nn.Sequential(
            nn.Linear(latent + code * self.repeat, hidden),
            nn.LeakyReLU(0.2),
            nn.Linear(hidden, hidden),
            nn.LeakyReLU(0.2),
            nn.Linear(hidden, 1),
        )

    def forward(self, z_id: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([z_id, code.repeat(1, self.repeat)], dim=1)).squeeze(1)


class SDVAE(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.config = cfg
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)
        self.d_exp = Discriminator(cfg.latent, cfg.expressions, cfg.disc_hidden)
        self.d_age = Discriminator(cfg.latent, 1, cfg.disc_hidden)
        if cfg.basis:  # one basis: the encoder reads the decoder's buffers (stored once, loaded in place)
            self.encoder.basis = self.decoder.basis
            self.encoder.basis_mean = self.decoder.basis_mean

    def _apply(self, fn, *args, **kwargs):  # .to() / .cuda() copy buffers per module: tie them again
        out = super()._apply(fn, *args, **kwargs)
        if self.config.basis:
            self.encoder.basis = self.decoder.basis
            self.encoder.basis_mean = self.decoder.basis_mean
        return out

    def encode(self, map_mm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 1, H, W) or (B, H, W) mm -> (mu, logvar), (B, Z) each."""
        if map_mm.dim() == 3:
            map_mm = map_mm[:, None]
        if map_mm.shape[-2:] != (self.config.size, self.config.size):
            raise ShapeError(f"maps must be {self.config.size}x{self.config.size}, got {tuple(map_mm.shape[-2:])}")
        return self.encoder(map_mm)

    def decode(
        self, z_id: torch.Tensor, expression: torch.Tensor, age_norm: torch.Tensor, refine: bool = True
    ) -> torch.Tensor:
        """-> (B, 1, H, W) mm. `refine=False`: without the decoder's output stage (where it has one)."""
        if expression.shape[-1] != self.config.expressions:
            raise ShapeError(
                f"expression codes must have {self.config.expressions} entries, got {expression.shape[-1]}"
            )
        if z_id.shape[-1] != self.config.latent:
            raise ShapeError(f"identity codes must have {self.config.latent} entries, got {z_id.shape[-1]}")
        return self.decoder(z_id, expression, age_norm, refine=refine)

    def parameter_count(self, part: str | None = None) -> int:
        mods = {
            "encoder": self.encoder,
            "decoder": self.decoder,
            "discriminators": nn.ModuleList([self.d_exp, self.d_age]),
        }
        target = mods[part] if part else self
        return sum(p.numel() for p in target.parameters())


def init_from_pca(net: SDVAE, mean_mm, components, std_mm, mask, logvar: float = -4.0) -> None:
    """Set the linear path from a PCA of training maps, so that the untrained network reconstructs exactly as
    PCA-K does and its identity code is the whitened PCA coordinates (unit variance, as the KL prior expects).

    Args: mean_mm (P,) and components (K, P) orthonormal rows over the texels where `mask` (H, W) is True; std_mm
    (K,) the standard deviation of each coordinate over the training maps (singular value / sqrt(N - 1)).
    The convolutional paths start silent (zero output layer and zero identity weights), `logvar` is the initial
    posterior log-variance (small: the coordinates must survive the reparameterisation noise).
    """
    cfg = net.config
    K = cfg.basis
    components = np.asarray(components, np.float32)
    if components.shape[0] != K:
        raise ShapeError(f"the network has a {K}-map basis, the PCA {components.shape[0]} components")
    mask = np.asarray(mask, bool)
    n = min(K, cfg.latent)
    std = np.maximum(np.asarray(std_mm, np.float64) / cfg.map_scale_mm, 1e-6)
    grid = np.zeros((K, cfg.size, cfg.size), np.float32)
    grid[:, mask] = components
    centre = np.zeros((cfg.size, cfg.size), np.float32)
    centre[mask] = np.asarray(mean_mm, np.float32) / cfg.map_scale_mm
    with torch.no_grad():
        dec, enc = net.decoder, net.encoder
        dec.basis.copy_(torch.from_numpy(grid))
        dec.basis_mean.copy_(torch.from_numpy(centre)[None, None])
        if dec.mean is not None:
            dec.mean.copy_(dec.basis_mean)
        dec.out.weight.zero_()
        dec.out.bias.zero_()
        dec.coef.weight.zero_()
        dec.coef.bias.zero_()
        dec.coef.weight[:n, :n] = torch.diag(torch.as_tensor(std[:n], dtype=torch.float32))
        enc.project.weight.zero_()
        enc.project.weight[:n, :n] = torch.diag(torch.as_tensor(1.0 / std[:n], dtype=torch.float32))
        z = cfg.latent
        enc.fc.weight.zero_()
        enc.fc.bias.zero_()
        enc.fc.bias[z:] = float(logvar)
