"""The satellite-augmented metric model: frozen Pi3 on the ground views, a trainable Pi3 clone on the
satellite patch, bidirectional cross-attention between the two, and the heads D_beta, D_C, D_dX.

What X and T are. Pi3 returns `local_points` X_i (B, N, H, W, 3) in each camera's own OpenCV frame and
`camera_poses` (camera -> a shared frame that Pi3 pins to no view, so it is arbitrary). We take
    X_i = local_points_i                 (camera i's frame, scale-free)
    T_i = T_1^-1 T_i                     (camera i -> camera 1, so T_1 = I; `geometry.relative_to_first`)
so the reconstruction lives in the first camera's frame, the one the offset C maps into the satellite
frame (origin on the ground under the patch centre, x east, y north, z up; SYNTHETIC.md).

Composition, eq. (1) of the paper, T'_i = [C_r T_r,i ; beta T_t,i + C_t], X'_i = beta (X_i + dX_i):
    X'_i          = beta (X_i + dX_i)                                  metric, camera i's frame
    T'_i rotation = C_r T_r,i                                          camera i -> satellite frame
    T'_i transl.  = beta T_t,i + C_t            (pose_composition="paper", eq. (1) as printed)
                  = beta C_r T_t,i + C_t        (pose_composition="similarity", the default)
    points_sat_i  = T'_i X'_i = C_r T_r,i beta (X_i + dX_i) + T'_i transl.
The algebra: with "similarity", points_sat_i = C_r (beta (T_r,i (X_i + dX_i) + T_t,i)) + C_t, i.e. the
whole first-camera reconstruction (with dX rotated into it) scaled by beta and moved rigidly by C:
exactly a similarity transform, so the views stay consistent with each other. With "paper", the
rotation C_r turns every camera but not the baseline T_t,i between cameras: T_t,i is a vector in
camera-1 coordinates (x right, y down, z forward) added unrotated to the satellite-frame C_t, and
since C_r also carries the camera -> satellite axis change (a forward motion would become an "up"
motion), the views disagree unless C_r = I. Both forms coincide for the first view (T_1 = I), and
for every view when C_r = I. X' and the scale-target beta_hat (losses) are camera-frame quantities
and do not depend on C.
"""

import dataclasses
import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from satjax import geometry
from satjax.models.blocks import BidirectionalBlock, gelu, layer_norm
from satjax.models.heads import CorrectionHead, OffsetHead, ScaleHead
from satjax.models.pi3 import Pi3, Pi3Config, flat_intermediates, normalize_images
from satjax.models.vit import DinoV2, ViTConfig


FROZEN_KEYS = ("ground",)  # top-level param keys that never train (the frozen Pi3)


@dataclasses.dataclass(frozen=True)
class SatMetricConfig:
  pi3: Pi3Config = dataclasses.field(default_factory=Pi3Config)
  fusion_dim: int = 256            # d: width of F_S, F_G and the cross-attention
  fusion_heads: int = 8
  fusion_layers: int = 2           # bidirectional blocks
  fusion_mlp_dim: int = 1024
  offset_hidden: int = 256         # D_C MLP width
  rotation: str = "yaw"            # C_r: "yaw" (about gravity) | "6d" (Gram-Schmidt, full SO(3))
  beta_prior: float = 10.0         # initial beta: metres per Pi3 unit
  translation_scale: float = 10.0  # metres per unit of the raw C_t output
  height_prior: float = 1.65       # initial height of camera 1 above the ground plane, metres
  pose_composition: str = "similarity"  # "similarity" | "paper"; see the module docstring
  satellite_size: int = 518        # the satellite patch is resized to this (a multiple of 14)
  align_blocks: tuple[int, ...] = (5, 11, 17, 23)       # encoder blocks merged into f_G / f_S
  align_scales: tuple[float, ...] = (4.0, 2.0, 1.0, 0.5)  # their resampling of the patch grid
  align_dim: int = 128             # width of f_G and f_S

  def __post_init__(self):
    p = self.pi3.encoder.patch_size
    if self.satellite_size % p:
      raise ValueError(f"satellite_size must be a multiple of {p}, got {self.satellite_size}")
    if len(self.align_blocks) != len(self.align_scales) or not self.align_blocks:
      raise ValueError(f"align_blocks {self.align_blocks} and align_scales {self.align_scales} "
                       "must be non-empty and of the same length")
    if max(self.align_blocks) >= self.pi3.encoder.depth:
      raise ValueError(f"align_blocks {self.align_blocks} exceed the encoder depth "
                       f"{self.pi3.encoder.depth}")
    if self.rotation not in ("yaw", "6d"):
      raise ValueError(f"rotation must be 'yaw' or '6d', got {self.rotation!r}")
    if self.pose_composition not in ("similarity", "paper"):
      raise ValueError(f"pose_composition must be 'similarity' or 'paper', got "
                       f"{self.pose_composition!r}")

  @classmethod
  def large(cls, **overrides) -> "SatMetricConfig":
    """The released Pi3 backbone with a 256-wide, 2-layer fusion."""
    return cls(**{"pi3": Pi3Config.large(), **overrides})

  @classmethod
  def tiny(cls, **overrides) -> "SatMetricConfig":
    """The Pi3 parity-fixture dims, a 32-wide fusion and a 42 px satellite: for tests and CPU demos."""
    return cls(**{"pi3": Pi3Config.tiny(), "fusion_dim": 32, "fusion_heads": 2, "fusion_layers": 2,
                  "fusion_mlp_dim": 64, "offset_hidden": 32, "satellite_size": 42,
                  "align_blocks": (0, 1), "align_scales": (2.0, 1.0), "align_dim": 16, **overrides})

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)

  @classmethod
  def from_dict(cls, d: dict[str, Any]) -> "SatMetricConfig":
    return cls(**{**d, "pi3": Pi3Config.from_dict(d["pi3"]), "align_blocks": tuple(d["align_blocks"]),
                  "align_scales": tuple(d["align_scales"])})


class CrossViewFusion(nn.Module):
  """Projects F_S, F_G to d, runs `fusion_layers` bidirectional blocks, normalises: F~_S, F~_G."""
  config: SatMetricConfig

  @nn.compact
  def __call__(self, sat: jax.Array, ground: jax.Array) -> tuple[jax.Array, jax.Array]:
    # sat (B, M, 2C) satellite decoder patch tokens; ground (B, N*P, 2C) ground ones, view-major
    cfg = self.config
    dtype = jnp.dtype(cfg.pi3.compute_dtype)
    sat = nn.Dense(cfg.fusion_dim, dtype=dtype, name="sat_proj")(sat)           # (B, M, d)
    ground = nn.Dense(cfg.fusion_dim, dtype=dtype, name="ground_proj")(ground)  # (B, N*P, d)
    for i in range(cfg.fusion_layers):
      sat, ground = BidirectionalBlock(cfg.fusion_heads, cfg.fusion_mlp_dim, dtype,
                                       name=f"layers_{i}")(sat, ground)
    return layer_norm("sat_norm", dtype)(sat), layer_norm("ground_norm", dtype)(ground)


class AlignmentFPN(nn.Module):
  """FPN-style merge of several encoder blocks into one feature map of width `dim`.

  Level i (a block's (B, h, w, C) patch tokens) is normalised, projected to `dim` and resampled to
  `scales[i]` times the patch grid; then top-down from the coarsest level: upsample, add the next
  finer level, 3x3 conv + GELU. Output (B, h*max(scales), w*max(scales), dim), shared by both views.
  """
  dim: int
  scales: tuple[float, ...]

  @nn.compact
  def __call__(self, levels: list[jax.Array]) -> jax.Array:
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
    return nn.Dense(self.dim, name="out")(y)


def _modules(config: SatMetricConfig) -> dict[str, nn.Module]:
  p = config.pi3.encoder.patch_size
  return {
      "fusion": CrossViewFusion(config),
      "beta_head": ScaleHead(config.beta_prior),
      "offset_head": OffsetHead(config.offset_hidden, config.rotation, config.translation_scale,
                                config.height_prior),
      "correction_head": CorrectionHead(p),
      "align": AlignmentFPN(config.align_dim, config.align_scales),
  }


@functools.partial(jax.jit, static_argnums=1)
def _init_new_modules(rng: jax.Array, config: SatMetricConfig) -> dict[str, Any]:
  C2, d, C = 2 * config.pi3.dec_width, config.fusion_dim, config.pi3.encoder.width
  mods = _modules(config)
  r = jax.random.split(rng, 5)
  tokens, fused = jnp.zeros((1, 4, C2)), jnp.zeros((1, 4, d))  # param shapes do not depend on counts
  return {
      "fusion": mods["fusion"].init(r[0], tokens, tokens)["params"],
      "beta_head": mods["beta_head"].init(r[1], fused)["params"],
      "offset_head": mods["offset_head"].init(r[2], fused)["params"],
      "correction_head": mods["correction_head"].init(r[3], fused, 1, 2, 2)["params"],
      "align": mods["align"].init(r[4], [jnp.zeros((1, 2, 2, C))] * len(config.align_blocks))["params"],
  }


def init_params(rng: jax.Array, config: SatMetricConfig, pi3_params: Any) -> dict[str, Any]:
  """{ground: pi3_params, satellite: an exact copy in its own buffers, fusion, *_head, align}."""
  ground_params = jax.tree.map(jnp.asarray, pi3_params)
  return {
      "ground": ground_params,
      "satellite": jax.tree.map(lambda x: jnp.array(x, copy=True), ground_params),
      **_init_new_modules(rng, config),
  }


def split_trainable(params: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
  """(trainable, frozen): differentiate and optimise the first only; `merge_params` joins them."""
  trainable = {k: v for k, v in params.items() if k not in FROZEN_KEYS}
  frozen = {k: v for k, v in params.items() if k in FROZEN_KEYS}
  return trainable, frozen


def merge_params(trainable: dict[str, Any], frozen: dict[str, Any]) -> dict[str, Any]:
  return {**frozen, **trainable}


def compose_metric(local_points: jax.Array, relative_poses: jax.Array, delta_points: jax.Array,
                   beta: jax.Array, C_r: jax.Array, C_t: jax.Array,
                   pose_composition: str = "similarity") -> dict[str, jax.Array]:
  """Eq. (1): X' = beta (X + dX), T' = [C_r T_r, beta (C_r) T_t + C_t], points_sat = T' X'.

  local_points, delta_points (B, N, H, W, 3); relative_poses (B, N, 4, 4) camera -> camera 1;
  beta (B,); C_r (B, 3, 3); C_t (B, 3). See the module docstring for the two pose compositions.
  """
  b = beta[:, None, None, None, None]
  metric_points = b * (local_points + delta_points)  # (B, N, H, W, 3), camera frames, metres
  R = jnp.einsum("bij,bnjk->bnik", C_r, relative_poses[..., :3, :3])  # (B, N, 3, 3)
  t = beta[:, None, None] * relative_poses[..., :3, 3]  # (B, N, 3), metres, camera-1 axes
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


def forward(config: SatMetricConfig, params: dict[str, Any], images: jax.Array, satellite: jax.Array,
            prior_yaw: jax.Array | None = None) -> dict[str, Any]:
  """The full model on ground images (B, N, H, W, 3) and satellite patches (B, S, S', 3), in [0, 1].

  prior_yaw (B,): the GPS heading, radians counter-clockwise from north (default 0).
  Returns
    beta (B,), C_r (B, 3, 3), C_t (B, 3)     scale and camera-1 -> satellite-frame offset
    delta_points (B, N, H, W, 3)             dX, scale-free camera-frame units
    metric_local_points (B, N, H, W, 3)      X' = beta (X + dX), metres, camera frames
    metric_camera_poses (B, N, 4, 4)         T', camera -> satellite frame
    points_sat (B, N, H, W, 3)               T' X', metres, satellite frame (what the BEV splats)
    conf (B, N, H, W, 1)                     the ground Pi3 confidence logits
    relative_poses (B, N, 4, 4)              T = T_1^-1 T_i, the Pi3 poses relative to view 1
    f_ground (B, N, H, W, align_dim)         per-pixel alignment features (FPN output upsampled
                                             bilinearly from max(align_scales) x the patch grid)
    f_sat (B, S, S', align_dim)              satellite alignment features at the input patch's
                                             resolution (same upsampling), so its metres per pixel hold
    pi3                                      the raw ground Pi3 outputs
  """
  cfg, enc = config, config.pi3.encoder
  p, R = enc.patch_size, cfg.pi3.dec_registers
  B, N, H, W, _ = images.shape
  _, S, S2, _ = satellite.shape
  h, w, s = H // p, W // p, cfg.satellite_size // p
  mods = _modules(cfg)

  # Ground branch: the frozen Pi3, nothing upstream of it is differentiated.
  ground_params = jax.lax.stop_gradient(params["ground"])
  pi3, state = Pi3(cfg.pi3).apply({"params": ground_params}, jax.lax.stop_gradient(images),
                                  mutable="intermediates")
  ground_levels = _encoder_levels(flat_intermediates(state), cfg.align_blocks, enc, h, w)

  # Satellite branch: the trainable clone on the resized patch.
  sat_image = jax.image.resize(satellite.astype(jnp.float32),
                               (B, cfg.satellite_size, cfg.satellite_size, 3), "linear")
  sat_out = Pi3(cfg.pi3).apply({"params": params["satellite"]}, sat_image[:, None])
  sat_tokens = sat_out["decoder_features"][:, 0, R:].astype(jnp.float32)  # (B, M, 2C)
  ground_tokens = pi3["decoder_features"][:, :, R:].astype(jnp.float32).reshape(
      B, N * h * w, -1)  # (B, N*P, 2C), view-major

  fused_sat, fused_ground = mods["fusion"].apply({"params": params["fusion"]}, sat_tokens,
                                                 ground_tokens)  # (B, M, d), (B, N*P, d)
  beta = mods["beta_head"].apply({"params": params["beta_head"]}, fused_sat)
  C_r, C_t = mods["offset_head"].apply({"params": params["offset_head"]}, fused_sat, prior_yaw)
  delta = mods["correction_head"].apply({"params": params["correction_head"]}, fused_ground, N, h, w)

  relative = geometry.relative_to_first(pi3["camera_poses"])
  out = compose_metric(pi3["local_points"], relative, delta, beta, C_r, C_t, cfg.pose_composition)

  # Alignment features: the frozen ground encoder (params["ground"]["encoder"], no third copy) on
  # both views, merged by the shared trainable FPN.
  _, sat_state = DinoV2(enc, jnp.dtype(cfg.pi3.compute_dtype)).apply(
      {"params": ground_params["encoder"]}, normalize_images(sat_image), mutable="intermediates")
  sat_levels = _encoder_levels(flat_intermediates(sat_state), cfg.align_blocks, enc, s, s)
  align = lambda levels: mods["align"].apply({"params": params["align"]}, levels)
  f_ground = align(ground_levels)  # (B*N, h', w', a)
  f_ground = jax.image.resize(f_ground, (B * N, H, W, cfg.align_dim), "linear").reshape(
      B, N, H, W, cfg.align_dim)
  f_sat = jax.image.resize(align(sat_levels), (B, S, S2, cfg.align_dim), "linear")

  return {"beta": beta, "C_r": C_r, "C_t": C_t, "delta_points": delta, **out,
          "conf": pi3["conf"], "relative_poses": relative, "f_ground": f_ground, "f_sat": f_sat,
          "pi3": pi3}
