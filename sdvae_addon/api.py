"""The Python API for scripts (no Blender needed): load a detail model, encode maps, decode codes, sample.

    from sdvae_addon.api import DetailModel
    model = DetailModel.load("default")              # a shipped name, a .safetensors file or a training run folder
    z = model.encode(map_mm)                         # (Z,) identity code of a (H, W) map in mm
    smile = model.decode(z, {"mouthSmile_L": 0.8, "mouthSmile_R": 0.8}, age_years=70)   # (H, W) mm: G(z, t)
    z_new = model.sample(4, seed=0)                  # (4, Z) identities from the latent prior
    old_smiles = model.generate(z_new, "mouthSmile_L=0.8,mouthSmile_R=0.8", age_years=70)  # (4, H, W) mm
    older = model.edit(scan_mm, target_age_years=70, source_age_years=40)   # scan + G(z, 70) - G(z, 40)

Expressions are a (E,) code over the face model's blendshape names (`model.expression_names`), a dict of
name -> value, or a "name=value,..." string. Ages are in years (16-68 trained; outside extrapolates).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .errors import CheckpointError, ShapeError


@dataclasses.dataclass
class DetailModel:
    net: object  # SDVAE (torch, eval mode)
    expression_names: tuple[str, ...]
    prior: object | None  # GaussianMixturePrior
    source: str
    edit_head: object | None = None  # model.edit_head.EditHead, beside the checkpoint (residual edits use it)

    @classmethod
    def load(cls, name_or_path="default", device: str = "cpu") -> DetailModel:
        from .model import checkpoint

        loaded = checkpoint.load(name_or_path, device=device)
        names = tuple(loaded.meta.get("code_names") or ())
        if len(names) != loaded.config.expressions:
            names = tuple(f"e{k:02d}" for k in range(loaded.config.expressions))
        from .model.edit_head import load_beside

        head = load_beside(loaded.path, names, loaded.config.size)
        return cls(loaded.model, names, loaded.prior, str(loaded.path), head)

    @property
    def latent(self) -> int:
        return self.net.config.latent

    @property
    def size(self) -> int:
        return self.net.config.size

    def expression(self, spec) -> np.ndarray:
        """(E,) float32 code from a code, a {name: value} dict or a "name=value,..." string."""
        from .corpus.expressions import expression_code, parse_expression_arg

        if spec is None:
            return np.zeros(len(self.expression_names), np.float32)
        if isinstance(spec, str):
            return parse_expression_arg(spec, self.expression_names)
        if isinstance(spec, dict):
            return expression_code(spec, self.expression_names)
        code = np.asarray(spec, np.float32)
        if code.shape[-1] != len(self.expression_names):
            raise ShapeError(f"expression code must have {len(self.expression_names)} entries, got {code.shape}")
        return code

    def encode(self, map_mm) -> np.ndarray:
        """(H, W) -> (Z,) or (B, H, W) -> (B, Z): the posterior mean identity code of maps in mm."""
        import torch

        x = np.asarray(map_mm, np.float32)
        single = x.ndim == 2
        if single:
            x = x[None]
        if x.ndim != 3 or x.shape[1:] != (self.size, self.size):
            raise ShapeError(f"maps must be ({self.size}, {self.size}) or (B, {self.size}, {self.size}), got {x.shape}")
        if not np.isfinite(x).all():
            raise ShapeError("the map contains NaN or infinity")
        with torch.no_grad():
            mu, _ = self.net.encode(torch.from_numpy(x)[:, None])
        out = mu.numpy()
        return out[0] if single else out

    def decode(self, z_id, expression=None, age_years: float | np.ndarray = 30.0) -> np.ndarray:
        """Identity codes (Z,) or (B, Z), an expression, ages in years -> (H, W) or (B, H, W) mm."""
        import torch

        from .model.net import normalise_age

        z = np.asarray(z_id, np.float32)
        single = z.ndim == 1
        z = np.atleast_2d(z)
        if z.shape[1] != self.latent:
            raise ShapeError(f"identity codes must have {self.latent} entries, got {z.shape[1]}")
        code = np.array(np.broadcast_to(self.expression(expression), (len(z), len(self.expression_names))))
        age = np.array(np.broadcast_to(np.asarray(age_years, np.float32), (len(z),)))
        if not (np.isfinite(z).all() and np.isfinite(code).all()):
            raise ShapeError("codes must be finite numbers")
        from .model import check_age

        for a in np.unique(age):
            check_age(float(a))
        with torch.no_grad():
            out = self.net.decode(
                torch.from_numpy(z), torch.from_numpy(code), torch.from_numpy(normalise_age(age.astype(np.float32)))
            )
        maps = out[:, 0].numpy()
        if not np.isfinite(maps).all():
            raise CheckpointError(f"{self.source} decoded NaN or infinity: the checkpoint is damaged; copy it again")
        return maps[0] if single else maps

    def edit(
        self,
        source_map_mm,
        z_id=None,
        source_expression=None,
        source_age_years: float | np.ndarray = 30.0,
        target_expression=None,
        target_age_years: float | np.ndarray = 30.0,
        mode: str = "residual",
        local: bool = True,
        denoise: bool = False,
    ) -> np.ndarray:
        """A map (H, W) or maps (B, H, W) in mm moved to a target expression and age.

        "residual" (default; for maps from a file, scan or fit): source + G(z, target) - G(z, source), plus the
        edit head's change of the source itself when the checkpoint has one and `local` (its own furrows deepened
        and its capture noise taken out, per expression): the map keeps its own detail and gains the model's
        change; at the source state it comes back exactly (unless `denoise`: the head also takes out what it reads
        as the source's capture noise, at every state; for scans and fits, not clean maps). "direct":
        G(z, target). `z_id` None: the maps' own codes (encoded). Expressions as in `decode`; the source state is
        what the map shows (neutral and 30 years unless given)."""
        from .runtime import EDIT_MODES, residual_edit

        if mode not in EDIT_MODES:
            raise ShapeError(f"edit mode must be one of {EDIT_MODES}, got {mode!r}")
        x = np.asarray(source_map_mm, np.float32)
        single = x.ndim == 2
        x = x[None] if single else x
        if x.ndim != 3 or x.shape[1:] != (self.size, self.size):
            raise ShapeError(f"maps must be ({self.size}, {self.size}) or (B, {self.size}, {self.size}), got {x.shape}")
        z = self.encode(x) if z_id is None else np.atleast_2d(np.asarray(z_id, np.float32))
        if len(z) != len(x):
            raise ShapeError(f"{len(x)} source maps but {len(z)} identity codes: give one code per map")
        target = self.decode(z, target_expression, target_age_years)
        if mode == "direct":
            return target[0] if single else target
        source = self.decode(z, source_expression, source_age_years)
        b, e = len(z), len(self.expression_names)
        codes = [np.broadcast_to(self.expression(spec), (b, e)) for spec in (source_expression, target_expression)]
        ages = [np.broadcast_to(np.asarray(a, np.float32), (b,)) for a in (source_age_years, target_age_years)]
        same = np.all(codes[0] == codes[1], axis=1) & (ages[0] == ages[1])
        source[same] = target[same]  # at the source state the edit is the map itself, whatever the batch order
        out = residual_edit(x, target, source)
        if local and self.edit_head is not None:
            out += self.edit_head.change(x, codes[0], codes[1], ages[0], denoise, ages[1])
        return out[0] if single else out

    def generate(self, z_id, expression=None, age_years: float | np.ndarray = 30.0) -> np.ndarray:
        """Sampled identities' maps, (H, W) or (B, H, W) mm: decoded at the reference state (neutral,
        `model.REFERENCE_AGE`) and moved to the expression and age by the residual edit (`edit`), as the add-on
        shows a sampled face; without an edit head, `decode`. This is what to call for a face that has no map of
        its own: the default checkpoint's decoder folds expression and age into the identity code, and the edit
        head carries how the person's own furrows and skin change."""
        if self.edit_head is None:
            return self.decode(z_id, expression, age_years)
        from .model import REFERENCE_AGE

        base = self.decode(z_id, None, REFERENCE_AGE)
        return self.edit(base, z_id, None, REFERENCE_AGE, expression, age_years)

    def sample(self, n: int = 1, seed: int = 0) -> np.ndarray:
        """(n, Z) identity codes drawn from the latent prior (a standard normal if the model has none)."""
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ShapeError(f"seed {seed!r} is not allowed: give a whole number >= 0")
        if self.prior is not None:
            return self.prior.sample(n, seed)
        return np.random.default_rng(seed).standard_normal((n, self.latent)).astype(np.float32)
