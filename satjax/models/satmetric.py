"""The satellite-augmented metric model: frozen Pi3 on the ground views, a trainable Pi3 clone on the
satellite patch, bidirectional cross-attention between the two, and the heads D_beta, D_C, D_dX.

Inputs and outputs are the sample contract of docs/conventions.md. View 0 is the query camera:
the one the prior (x, y, yaw) belongs to and whose pose C predicts; a learned query-view embedding
on its tokens tells the fusion which view that is. Padded views (view_mask False) are hidden from
Pi3's global attention, the fusion and every pooling, so they change nothing on the real views.

What X and T are. Pi3 returns `local_points` X_i (B, N, H, W, 3) in each camera's own OpenCV frame and
`camera_poses` (camera -> a shared frame that Pi3 pins to no view, so it is arbitrary). We take
    X_i = local_points_i                 (camera i's frame, scale-free)
    T_i = T_0^-1 T_i          (camera i -> camera 0, so T_0 = I; `geometry.relative_to_first`)
so the reconstruction lives in the query camera's frame, the one the offset C maps into the
satellite frame (metres, origin on the ground under the patch centre, z up; docs/conventions.md).

Composition, eq. (1) of the paper, T'_i = [C_r T_r,i ; beta T_t,i + C_t], X'_i = beta (X_i + dX_i):
    X'_i          = beta (X_i + dX_i)                                  metric, camera i's frame
    T'_i rotation = C_r T_r,i                                          camera i -> satellite frame
    T'_i transl.  = beta T_t,i + C_t            (pose_composition="paper", eq. (1) as printed)
                  = beta C_r T_t,i + C_t        (pose_composition="similarity", the default)
    points_sat_i  = T'_i X'_i = C_r T_r,i beta (X_i + dX_i) + T'_i transl.
The algebra: with "similarity", points_sat_i = C_r (beta (T_r,i (X_i + dX_i) + T_t,i)) + C_t, i.e. the
whole camera-0 reconstruction (with dX rotated into it) scaled by beta and moved rigidly by C:
exactly a similarity transform, so the views stay consistent with each other. With "paper", the
rotation C_r turns every camera but not the baseline T_t,i between cameras: T_t,i is a vector in
camera-0 coordinates (x right, y down, z forward) added unrotated to the satellite-frame C_t, and
since C_r also carries the camera -> satellite axis change (a forward motion would become an "up"
motion), the views disagree unless C_r = I. Both forms coincide for view 0 (T_0 = I), and
for every view when C_r = I. X' and the scale-target beta_hat (losses) are camera-frame quantities
and do not depend on C.

Ablations (the paper's Table 6) are config switches: `use_satellite=False` ("w/o Sat": ground-only
self-attention fusion, no clone, no f_sat), `use_correction=False` ("w/o Correction": dX = 0), and
`ground_only_baseline=True` runs a "w/o Sat" beta and C beside the full model, on its own params and
the frozen ground tokens, so one training run reports both rows.
"""

import dataclasses
import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from satjax import geometry
from satjax.models import precision
from satjax.models.blocks import BidirectionalBlock, Block, gelu, layer_norm
from satjax.models.heads import CorrectionHead, OffsetHead, ScaleHead
from satjax.models.pi3 import (Pi3, Pi3Config, check_finite, check_image_shape,
                               check_image_values, flat_intermediates, is_concrete,
                               normalize_images, trunk_params)
from satjax.models.vit import DinoV2, ViTConfig




@dataclasses.dataclass(frozen=True)
class SatMetricConfig:
  pi3: Pi3Config = dataclasses.field(default_factory=Pi3Config)
  fusion_dim: int = 256            # d: width of F_S, F_G and the cross-attention
  fusion_heads: int = 8
  fusion_layers: int = 2           # bidirectional (without the satellite: self-attention) blocks
  fusion_mlp_dim: int = 1024
  offset_hidden: int = 256         # D_C MLP width
  rotation: str = "yaw"            # C_r: "yaw" (about gravity) | "6d" (Gram-Schmidt, full SO(3))
                                   # | "prior" (the prior's heading: orientation known)
  beta_prior: float = 10.0         # initial beta: metres per Pi3 unit
  translation_scale: float = 10.0  # metres per unit of the raw C_t output
  height_prior: float = 1.65       # initial height of camera 0 above the ground plane, metres
  pose_composition: str = "similarity"  # "similarity" | "paper"; see the module docstring
  satellite_input_size: int = 518  # the clone's input: the patch resized to this (a multiple of 14)
  align_blocks: tuple[int, ...] = (5, 11, 17, 23)       # encoder blocks merged into f_G / f_S
  align_scales: tuple[float, ...] = (4.0, 2.0, 1.0, 0.5)  # their resampling of the patch grid
  align_dim: int = 128             # width of f_G and f_S
  use_satellite: bool = True       # False: "w/o Sat", no clone, no cross-attention, no f_sat
  use_correction: bool = True      # False: "w/o Correction", dX = 0, no correction head
  ground_only_baseline: bool = False  # out["baseline"]: "w/o Sat" beta, C on params["baseline"]

  def __post_init__(self):
    p = self.pi3.encoder.patch_size
    if self.satellite_input_size % p or self.satellite_input_size <= 0:
      raise ValueError(f"satellite_input_size must be a multiple of {p} and > 0, got "
                       f"{self.satellite_input_size}")
    # log(beta_prior) is D_beta's offset: 0 made beta 0 and a negative one NaN, silently; a zero
    # translation_scale froze C_t at the prior.
    for name in ("beta_prior", "translation_scale"):
      value = getattr(self, name)
      if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0 (metres), got {value}")
    if not math.isfinite(self.height_prior):
      raise ValueError(f"height_prior must be finite (metres), got {self.height_prior}")
    if self.fusion_heads <= 0 or self.fusion_dim % self.fusion_heads:
      raise ValueError(f"fusion_dim {self.fusion_dim} must be a multiple of fusion_heads "
                       f"{self.fusion_heads} > 0")
    if self.fusion_layers < 1:  # beta and C read the satellite stream: with no layer, no ground
      raise ValueError(f"fusion_layers must be >= 1 (for a model without the satellite use "
                       f"use_satellite=False), got {self.fusion_layers}")
    if len(self.align_blocks) != len(self.align_scales) or not self.align_blocks:
      raise ValueError(f"align_blocks {self.align_blocks} and align_scales {self.align_scales} "
                       "must be non-empty and of the same length")
    if max(self.align_blocks) >= self.pi3.encoder.depth:
      raise ValueError(f"align_blocks {self.align_blocks} exceed the encoder depth "
                       f"{self.pi3.encoder.depth}")
    if self.rotation not in ("yaw", "6d", "prior"):
      raise ValueError(f"rotation must be 'yaw', '6d' or 'prior', got {self.rotation!r}")
    if self.pose_composition not in ("similarity", "paper"):
      raise ValueError(f"pose_composition must be 'similarity' or 'paper', got "
                       f"{self.pose_composition!r}")
    if self.ground_only_baseline and not self.use_satellite:
      raise ValueError("ground_only_baseline compares with the satellite model; with "
                       "use_satellite=False the model is that baseline already")

  @classmethod
  def large(cls, **overrides) -> "SatMetricConfig":
    """The released Pi3 backbone with a 256-wide, 2-layer fusion."""
    return cls(**{"pi3": Pi3Config.large(), **overrides})

  @classmethod
  def tiny(cls, **overrides) -> "SatMetricConfig":
    """The Pi3 parity-fixture dims, a 32-wide fusion and a 42 px satellite: for tests and CPU demos."""
    return cls(**{"pi3": Pi3Config.tiny(), "fusion_dim": 32, "fusion_heads": 2, "fusion_layers": 2,
                  "fusion_mlp_dim": 64, "offset_hidden": 32, "satellite_input_size": 42,
                  "align_blocks": (0, 1), "align_scales": (2.0, 1.0), "align_dim": 16, **overrides})

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)

  @classmethod
  def from_dict(cls, d: dict[str, Any]) -> "SatMetricConfig":
    unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
      raise ValueError(f"SatMetricConfig has no fields {unknown}"
                       + (" (satellite_size is now satellite_input_size)"
                          if "satellite_size" in unknown else ""))
    return cls(**{**d, "pi3": Pi3Config.from_dict(d["pi3"]), "align_blocks": tuple(d["align_blocks"]),
                  "align_scales": tuple(d["align_scales"])})


class Fusion(nn.Module):
  """Projects F_G (and F_S) to d, marks the query view, runs `layers` blocks, normalises.

  With the satellite, the blocks are bidirectional cross-attention (the paper's fusion); without it
  (`use_satellite=False`: "w/o Sat" and the in-run baseline) they are pre-norm self-attention over
  the ground tokens of all views. Either way the tokens of padded views are masked as keys.

  With the satellite, beta and C read the satellite stream only: the last layer's ground update and
  the final ground norm feed F~_G, which only D_dX reads. With `correction` they are named
  `correction_*` (fusion/layers_{L-1}/correction_attn, .../correction_mlp, .../correction_norm2,
  fusion/correction_norm), so optim's default groups train them in stage 2 with D_dX: in stage 1
  the zero-initialised D_dX passes them no gradient, and as "metric" they would never train.
  """
  dim: int
  num_heads: int
  layers: int
  mlp_dim: int
  use_satellite: bool = True
  dtype: Any = jnp.float32
  correction: bool = False

  @nn.compact
  def __call__(self, ground: jax.Array, view_mask: jax.Array,
               sat: jax.Array | None = None) -> tuple[jax.Array | None, jax.Array]:
    # ground (B, N, P, 2C) decoder patch tokens, view_mask (B, N) bool, sat (B, M, 2C) or None
    if (sat is not None) != self.use_satellite:
      raise ValueError(f"Fusion(use_satellite={self.use_satellite}) got sat={sat is not None}")
    B, N, P, _ = ground.shape
    ground = precision.Dense(self.dim, dtype=self.dtype, name="ground_proj")(ground)  # (B, N, P, d)
    # The fusion sees the ground tokens as one unordered set; C is view 0's pose, so mark view 0.
    query = self.param("query_view_embed", nn.initializers.normal(0.02), (self.dim,))
    ground = ground.at[:, 0].add(query.astype(ground.dtype)).reshape(B, N * P, self.dim)
    mask = jnp.repeat(view_mask, P, axis=1)  # (B, N*P)
    if not self.use_satellite:
      for i in range(self.layers):
        ground = Block(self.num_heads, self.mlp_dim, dtype=self.dtype, name=f"layers_{i}")(
            ground, key_mask=mask)
      return None, layer_norm("ground_norm", self.dtype)(ground)
    sat = precision.Dense(self.dim, dtype=self.dtype, name="sat_proj")(sat)  # (B, M, d)
    tail = "correction" if self.correction else "ground"  # what only F~_G, D_dX's input, reads
    for i in range(self.layers):
      sat, ground = BidirectionalBlock(self.num_heads, self.mlp_dim, self.dtype,
                                       tail if i == self.layers - 1 else "ground",
                                       name=f"layers_{i}")(sat, ground, mask)
    return layer_norm("sat_norm", self.dtype)(sat), layer_norm(f"{tail}_norm", self.dtype)(ground)


class AlignmentFPN(nn.Module):
  """FPN-style merge of several encoder blocks and the image itself into one feature map of width
  `dim` at the image's resolution.

  Level i (a block's (B, h, w, C) patch tokens) is normalised, projected to `dim` and resampled to
  `scales[i]` times the patch grid; then top-down from the coarsest level: upsample, add the next
  finer level, 3x3 conv + GELU. The result is upsampled to the image and added to a pixel level
  (3x3 conv + GELU + 1x1 on the image), then projected. The pixel level is what lets a splatted
  feature belong to its own pixel: the encoder's grid is 14 pixels a cell (metres on a facade),
  and a feature blurred across a depth edge lands in the BEV where the other side's point fell.
  Shared by both views.
  """
  dim: int
  scales: tuple[float, ...]

  @nn.compact
  def __call__(self, levels: list[jax.Array], image: jax.Array) -> jax.Array:
    """levels: (B, h, w, C) each; image (B, H, W, 3) in [0, 1] -> (B, H, W, dim)."""
    B, h, w, _ = levels[0].shape
    feats = []
    for i, (x, s) in enumerate(zip(levels, self.scales)):
      x = nn.Dense(self.dim, name=f"lateral_{i}")(nn.LayerNorm(1e-6, name=f"norm_{i}")(x))
      size = (max(1, round(h * s)), max(1, round(w * s)))
      feats.append(jax.image.resize(x, (B, *size, self.dim), "linear"))  # (B, h*s, w*s, dim)
    order = sorted(range(len(feats)), key=lambda i: self.scales[i])  # coarsest first
    y = gelu(nn.Conv(self.dim, (3, 3), name=f"smooth_{order[0]}")(feats[order[0]]))
    for i in order[1:]:
      y = jax.image.resize(y, feats[i].shape, "linear") + feats[i]
      y = gelu(nn.Conv(self.dim, (3, 3), name=f"smooth_{i}")(y))
    pixels = gelu(nn.Conv(self.dim, (3, 3), name="pixels_conv")(image.astype(jnp.float32) - 0.5))
    pixels = nn.Dense(self.dim, name="pixels_proj")(pixels)
    y = jax.image.resize(y, (*image.shape[:3], self.dim), "linear") + pixels
    return nn.Dense(self.dim, name="out")(y)


BASELINE_KEYS = ("fusion", "beta_head", "offset_head")  # what params["baseline"] holds


def _modules(config: SatMetricConfig, use_satellite: bool) -> dict[str, nn.Module]:
  """The modules besides the two Pi3s, by their params key."""
  mods = {
      "fusion": Fusion(config.fusion_dim, config.fusion_heads, config.fusion_layers,
                       config.fusion_mlp_dim, use_satellite, jnp.dtype(config.pi3.compute_dtype),
                       correction=use_satellite and config.use_correction),
      "beta_head": ScaleHead(config.beta_prior),
      "offset_head": OffsetHead(config.offset_hidden, config.rotation, config.translation_scale,
                                config.height_prior),
      "align": AlignmentFPN(config.align_dim, config.align_scales),
  }
  if config.use_correction:
    mods["correction_head"] = CorrectionHead(config.pi3.encoder.patch_size)
  return mods


@functools.partial(jax.jit, static_argnums=1)
def _init_new_modules(rng: jax.Array, config: SatMetricConfig) -> dict[str, Any]:
  C2, d, C = 2 * config.pi3.dec_width, config.fusion_dim, config.pi3.encoder.width
  # Param shapes do not depend on the token counts: one view of 4 tokens does.
  ground, sat, fused = jnp.zeros((1, 1, 4, C2)), jnp.zeros((1, 4, C2)), jnp.zeros((1, 4, d))
  view_mask, prior = jnp.ones((1, 1), bool), jnp.zeros((1, 3))

  def init(mods, use_satellite, rng):
    args = {"fusion": (ground, view_mask, sat if use_satellite else None), "beta_head": (fused,),
            "offset_head": (fused, prior), "correction_head": (fused, 1, 2, 2),
            "align": ([jnp.zeros((1, 2, 2, C))] * len(config.align_blocks),
                      jnp.zeros((1, 4, 4, 3)))}
    rngs = jax.random.split(rng, len(mods))
    return {name: mod.init(r, *args[name])["params"] for (name, mod), r in zip(mods.items(), rngs)}

  rng, baseline_rng = jax.random.split(rng)
  params = init(_modules(config, config.use_satellite), config.use_satellite, rng)
  if config.ground_only_baseline:
    mods = _modules(config, use_satellite=False)
    params["baseline"] = init({k: mods[k] for k in BASELINE_KEYS}, False, baseline_rng)
  return params


def init_params(rng: jax.Array, config: SatMetricConfig, pi3_params: Any) -> dict[str, Any]:
  """{ground: pi3_params, satellite: an exact copy of its trunk (`pi3.trunk_params`: the clone's
  heads would be trained for nothing, as nothing reads them) in its own buffers, fusion, *_head,
  align}.

  Without the satellite there is no clone, without the correction no correction_head; with the
  baseline, `baseline` holds its own fusion, beta_head and offset_head.
  """
  ground_params = jax.tree.map(jnp.asarray, pi3_params)
  params = {"ground": ground_params}
  if config.use_satellite:
    params["satellite"] = jax.tree.map(lambda x: jnp.array(x, copy=True),
                                       trunk_params(ground_params))
  return {**params, **_init_new_modules(rng, config)}


def compose_metric(local_points: jax.Array, relative_poses: jax.Array, delta_points: jax.Array,
                   beta: jax.Array, C_r: jax.Array, C_t: jax.Array,
                   pose_composition: str = "similarity") -> dict[str, jax.Array]:
  """Eq. (1): X' = beta (X + dX), T' = [C_r T_r, beta (C_r) T_t + C_t], points_sat = T' X'.

  local_points, delta_points (B, N, H, W, 3); relative_poses (B, N, 4, 4) camera -> camera 0;
  beta (B,); C_r (B, 3, 3); C_t (B, 3). See the module docstring for the two pose compositions.
  """
  b = beta[:, None, None, None, None]
  metric_points = b * (local_points + delta_points)  # (B, N, H, W, 3), camera frames, metres
  R = jnp.einsum("bij,bnjk->bnik", C_r, relative_poses[..., :3, :3])  # (B, N, 3, 3)
  t = beta[:, None, None] * relative_poses[..., :3, 3]  # (B, N, 3), metres, camera-0 axes
  if pose_composition == "similarity":
    t = jnp.einsum("bij,bnj->bni", C_r, t)
  elif pose_composition != "paper":
    raise ValueError(f"pose_composition must be 'similarity' or 'paper', got {pose_composition!r}")
  poses = geometry.make_pose(R, t + C_t[:, None])  # (B, N, 4, 4), camera -> satellite frame
  return {"metric_local_points": metric_points, "metric_camera_poses": poses,
          "points_sat": geometry.transform_points(poses, metric_points)}


def _encoder_levels(inter: dict[str, jax.Array], blocks: tuple[int, ...], enc: ViTConfig,
                    h: int, w: int) -> list[jax.Array]:
  """The patch tokens of the chosen encoder blocks as (B', h, w, C) maps."""
  first = 1 + enc.num_registers
  return [inter[f"enc_block_{i}"][:, first:].astype(jnp.float32).reshape(-1, h, w, enc.width)
          for i in blocks]


def _channels_hint(shape: tuple[int, ...]) -> str:
  """Channels first puts the 3 just before (H, W): (B, N, 3, H, W), (B, 3, S, S)."""
  if len(shape) >= 4 and shape[-1] != 3 and shape[-3] == 3:
    axis = len(shape) - 3
    return f"; it looks channels-first: move axis {axis} last (jnp.moveaxis(x, {axis}, -1))"
  return ""


def _check_float(name: str, x: jax.Array) -> None:
  if not jnp.issubdtype(x.dtype, jnp.floating):
    hint = ": divide by 255 (x.astype(np.float32) / 255)" if x.dtype == jnp.uint8 else ""
    raise ValueError(f"{name} {tuple(x.shape)} has dtype {x.dtype}; the model takes float RGB in "
                     f"[0, 1]{hint}")


def check_inputs(config: SatMetricConfig, images: jax.Array, satellite: jax.Array | None,
                 prior: jax.Array, view_mask: jax.Array | None = None) -> None:
  """Raises ValueError naming the argument and its shape when `forward`'s inputs break the contract.

  Shapes and dtypes only, so it runs under jit; `check_input_values` checks the values.
  """
  shape = tuple(images.shape)
  if len(shape) != 5 or shape[-1] != 3:
    hint = _channels_hint(shape) or (
        "; a single view is images[:, None]" if len(shape) == 4 and shape[-1] == 3 else "")
    raise ValueError(f"images must be (B, N, H, W, 3) RGB, channels last; got {shape}{hint}")
  _check_float("images", images)
  check_image_shape(shape, config.pi3.encoder.patch_size)
  if 0 in shape:  # an empty axis passed the checks above, then divided by zero in the attention
    raise ValueError(f"images {shape} is empty: the model takes B >= 1 samples of N >= 1 views "
                     "(view 0 the query camera), H and W >= the patch size")
  B, N = shape[:2]
  if config.use_satellite:  # without it the satellite is ignored
    if satellite is None:
      raise ValueError("satellite is None, but the model uses it (use_satellite=True)")
    sat = tuple(satellite.shape)
    if len(sat) != 4 or sat[-1] != 3 or sat[1] != sat[2] or not sat[1]:
      raise ValueError(f"satellite must be (B, S, S, 3), a square RGB patch, channels last; got "
                       f"{sat}{_channels_hint(sat)}")
    _check_float("satellite", satellite)
    if sat[0] != B:
      raise ValueError(f"images {shape} and satellite {sat} have different batch sizes")
  if tuple(prior.shape) != (B, 3):
    raise ValueError(f"prior must be (B, 3) = ({B}, 3), the (x, y, yaw) of the query camera in the "
                     f"satellite frame; got {tuple(prior.shape)}")
  if view_mask is not None and (tuple(view_mask.shape) != (B, N) or view_mask.dtype != jnp.bool_):
    raise ValueError(f"view_mask must be (B, N) = ({B}, {N}) bool; got {tuple(view_mask.shape)} "
                     f"{view_mask.dtype}")


def check_input_values(images, satellite, prior, view_mask=None) -> None:
  """Host-side (numpy) value checks of `forward`'s inputs, which `forward` runs itself on the
  concrete ones (an eager call): everything finite (padded views too: a masked key's weight is 0,
  and 0 * NaN is NaN), images and satellite in [0, 1], view 0 a real view. Raises ValueError
  naming the argument. None skips an argument."""
  for name, x in {"images": images, "satellite": satellite}.items():
    if x is not None:
      check_image_values(name, x)
  if prior is not None:
    check_finite("prior", prior)
  if view_mask is not None:
    first = np.asarray(view_mask)[:, 0]
    if not first.all():
      raise ValueError(f"view_mask[:, 0] must be True (view 0 is the query camera, the one the "
                       f"prior and C belong to); it is False for samples "
                       f"{np.flatnonzero(~first).tolist()}")


def _fuse_and_regress(mods: dict[str, nn.Module], params: dict[str, Any], ground_tokens: jax.Array,
                      view_mask: jax.Array, prior: jax.Array, sat_tokens: jax.Array | None = None):
  """Fusion, then D_beta and D_C on the fused satellite tokens or, without a satellite, on the
  ground stream pooled over its real views. Returns beta, C_r, C_t and the fused ground tokens."""
  fused_sat, fused_ground = mods["fusion"].apply({"params": params["fusion"]}, ground_tokens,
                                                 view_mask, sat_tokens)  # (B, M, d), (B, N*P, d)
  if fused_sat is None:
    pooled, mask = fused_ground, jnp.repeat(view_mask, ground_tokens.shape[2], axis=1)
  else:
    pooled, mask = fused_sat, None
  beta = mods["beta_head"].apply({"params": params["beta_head"]}, pooled, mask)
  C_r, C_t = mods["offset_head"].apply({"params": params["offset_head"]}, pooled, prior, mask)
  return beta, C_r, C_t, fused_ground


def forward(config: SatMetricConfig, params: dict[str, Any], images: jax.Array,
            satellite: jax.Array | None, prior: jax.Array,
            view_mask: jax.Array | None = None) -> dict[str, Any]:
  """The full model on one batch of the sample contract (docs/conventions.md).

  Args:
    images (B, N, H, W, 3) float in [0, 1], H and W multiples of 14; view 0 is the query camera.
    satellite (B, S, S, 3) float in [0, 1]; ignored (may be None) with use_satellite=False.
    prior (B, 3): (x, y, yaw) of the query camera, metres in the satellite frame and radians
      counter-clockwise from its +x axis (the batch's `gps_noisy`).
    view_mask (B, N) bool: the real views (None: all). view_mask[:, 0] must be True.
  Returns
    local_points (B, N, H, W, 3)             X: Pi3's scale-free points, camera frames
    relative_poses (B, N, 4, 4)              T = T_0^-1 T_i: camera i -> camera 0, scale-free
    conf (B, N, H, W, 1)                     the ground Pi3 confidence logits
    beta (B,), C_r (B, 3, 3), C_t (B, 3)     metres per Pi3 unit; camera 0 -> satellite frame
    delta_points (B, N, H, W, 3)             dX, scale-free camera-frame units (0: no correction)
    metric_local_points (B, N, H, W, 3)      X' = beta (X + dX), metres, camera frames
    metric_camera_poses (B, N, 4, 4)         T', camera i -> satellite frame
    points_sat (B, N, H, W, 3)               T' X', metres, satellite frame (what the BEV splats)
    f_ground (B, N, H, W, align_dim)         per-pixel alignment features (AlignmentFPN: the
                                             encoder levels and the image's own pixels)
    f_sat (B, S, S, align_dim)               satellite alignment features at the input patch's
                                             resolution (its pixels are the pixel level), so its
                                             metres per pixel hold; absent with use_satellite=False
    pi3                                      the raw ground Pi3 outputs
    baseline                                 {beta, C_r, C_t} of the ground-only baseline, when on
  At init C is the prior: the level camera at (x, y, height_prior) looking along yaw.
  """
  cfg, enc = config, config.pi3.encoder
  check_inputs(cfg, images, satellite, prior, view_mask)
  concrete = lambda x: x if is_concrete(x) else None  # tracers are the jitted caller's to check
  check_input_values(concrete(images), concrete(satellite) if cfg.use_satellite else None,
                     concrete(prior), concrete(view_mask))
  p, R = enc.patch_size, cfg.pi3.dec_registers
  B, N, H, W, _ = images.shape
  h, w = H // p, W // p
  view_mask = jnp.ones((B, N), bool) if view_mask is None else view_mask
  prior = prior.astype(jnp.float32)
  mods = _modules(cfg, cfg.use_satellite)
  dtype = jnp.dtype(cfg.pi3.compute_dtype)

  # Ground branch: the base Pi3 (frozen in the paper: the trainer does not differentiate it, so
  # its backward costs nothing; a config that trains it gets its gradient).
  ground_params = params["ground"]
  pi3, state = Pi3(cfg.pi3).apply({"params": ground_params}, images, view_mask,
                                  mutable="intermediates")
  ground_levels = _encoder_levels(flat_intermediates(state), cfg.align_blocks, enc, h, w)
  ground_tokens = pi3["decoder_features"][:, :, R:].astype(jnp.float32)  # (B, N, P, 2C)

  # Satellite branch: the trainable clone on the resized patch.
  sat_tokens = None
  if cfg.use_satellite:
    S, s = satellite.shape[1], cfg.satellite_input_size
    sat_image = jax.image.resize(satellite.astype(jnp.float32), (B, s, s, 3), "linear")
    sat_out = Pi3(cfg.pi3, trunk_only=True).apply({"params": params["satellite"]},
                                                  sat_image[:, None])
    sat_tokens = sat_out["decoder_features"][:, 0, R:].astype(jnp.float32)  # (B, M, 2C)

  beta, C_r, C_t, fused_ground = _fuse_and_regress(mods, params, ground_tokens, view_mask, prior,
                                                   sat_tokens)
  if cfg.use_correction:
    delta = mods["correction_head"].apply({"params": params["correction_head"]}, fused_ground,
                                          N, h, w)  # (B, N, H, W, 3)
  else:
    delta = jnp.zeros_like(pi3["local_points"])
  relative = geometry.relative_to_first(pi3["camera_poses"])
  metric = compose_metric(pi3["local_points"], relative, delta, beta, C_r, C_t,
                          cfg.pose_composition)

  # Alignment features: the frozen ground encoder (params["ground"]["encoder"], no third copy) on
  # both views, merged by the shared trainable FPN.
  align = lambda levels, image: mods["align"].apply({"params": params["align"]}, levels, image)
  f_ground = align(ground_levels, images.reshape(B * N, H, W, 3))  # (B N, H, W, align_dim)
  out = {"local_points": pi3["local_points"], "relative_poses": relative, "conf": pi3["conf"],
         "beta": beta, "C_r": C_r, "C_t": C_t, "delta_points": delta, **metric,
         "f_ground": f_ground.reshape(B, N, H, W, cfg.align_dim)}
  if cfg.use_satellite:
    _, sat_state = DinoV2(enc, dtype).apply({"params": ground_params["encoder"]},
                                            normalize_images(sat_image), mutable="intermediates")
    sat_levels = _encoder_levels(flat_intermediates(sat_state), cfg.align_blocks, enc, s // p,
                                 s // p)
    out["f_sat"] = align(sat_levels, satellite)  # (B, S, S, align_dim)
  out["pi3"] = pi3

  if cfg.ground_only_baseline:  # "w/o Sat" on the same frozen tokens; its loss trains only it
    beta_b, C_r_b, C_t_b, _ = _fuse_and_regress(
        _modules(cfg, use_satellite=False), params["baseline"],
        jax.lax.stop_gradient(ground_tokens), view_mask, prior)
    out["baseline"] = {"beta": beta_b, "C_r": C_r_b, "C_t": C_t_b}
  return out
