"""Pi3 (yyfz/Pi3, class `Pi3`): DINOv2 encoder, alternating frame/global RoPE decoder, heads.

Parameter names mirror the upstream PyTorch module tree (`decoder.3.attn.qkv.weight` is
`decoder_3/attn/qkv/kernel` here), so `convert.py` is a rename table.
"""

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from satjax import geometry
from satjax.models import precision, rope
from satjax.models.blocks import stacked_block
from satjax.models.vit import DinoV2, ViTConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclasses.dataclass(frozen=True)
class HeadDecoderConfig:
  """One upstream `TransformerDecoder` (the point, conf or camera decoder): project the
  2 x dec_width trunk tokens to `width`, `depth` frame-wise RoPE blocks, project to `out_dim`."""
  width: int = 1024    # upstream dec_embed_dim
  depth: int = 5
  num_heads: int = 16  # upstream dec_num_heads
  mlp_dim: int = 4096  # width * upstream mlp_ratio
  out_dim: int = 1024  # the input width of the LinearPts3d / camera head behind it


HEAD_DECODERS = ("point_decoder", "conf_decoder", "camera_decoder")  # Pi3Config fields, param names
HEADS = HEAD_DECODERS + ("point_head", "conf_head", "camera_head")  # what decodes the trunk's tokens


COMPUTE_DTYPES = ("float32", "bfloat16", "float16")


@dataclasses.dataclass(frozen=True)
class Pi3Config:
  encoder: ViTConfig = dataclasses.field(default_factory=ViTConfig)
  dec_width: int = 1024       # must equal encoder.width: there is no projection in between
  dec_depth: int = 36         # even blocks frame-wise, odd blocks global
  dec_heads: int = 16
  dec_mlp_dim: int = 4096
  dec_registers: int = 5
  rope_base: float = 100.0    # the trunk's and the head decoders' RoPE2D
  point_decoder: HeadDecoderConfig = dataclasses.field(default_factory=HeadDecoderConfig)
  conf_decoder: HeadDecoderConfig = dataclasses.field(default_factory=HeadDecoderConfig)
  camera_decoder: HeadDecoderConfig = dataclasses.field(
      default_factory=lambda: HeadDecoderConfig(out_dim=512))
  compute_dtype: str = "float32"  # "bfloat16" on accelerators; params stay float32
  remat: bool = False         # rematerialise every transformer block in the backward pass

  def __post_init__(self):
    if self.compute_dtype not in COMPUTE_DTYPES:
      raise ValueError(f"Pi3Config.compute_dtype must be one of {COMPUTE_DTYPES}, got "
                       f"{self.compute_dtype!r}")

  @classmethod
  def large(cls, **overrides) -> "Pi3Config":
    """The released model (958.7M parameters)."""
    return cls(**overrides)

  @classmethod
  def tiny(cls, **overrides) -> "Pi3Config":
    """The dims of the tiny upstream parity fixture (0.58M parameters)."""
    head = lambda out_dim: HeadDecoderConfig(width=48, depth=2, num_heads=3, mlp_dim=192,
                                             out_dim=out_dim)
    return cls(**{"encoder": ViTConfig(width=64, depth=2, num_heads=2, mlp_dim=256, pos_grid=5),
                  "dec_width": 64, "dec_depth": 4, "dec_heads": 2, "dec_mlp_dim": 256,
                  "point_decoder": head(40), "conf_decoder": head(40), "camera_decoder": head(32),
                  **overrides})

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)

  @classmethod
  def from_dict(cls, d: dict[str, Any]) -> "Pi3Config":
    unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
      raise ValueError(f"Pi3Config has no fields {unknown} (a config written by an older satjax? "
                       "the head decoders are now point_decoder / conf_decoder / camera_decoder)")
    heads = {k: HeadDecoderConfig(**d[k]) for k in HEAD_DECODERS if k in d}
    return cls(**{**d, "encoder": ViTConfig(**d["encoder"]), **heads})


def normalize_images(images: jax.Array) -> jax.Array:
  """[0, 1] RGB -> ImageNet-normalised float32, the input of the DINOv2 encoder."""
  return (images.astype(jnp.float32) - jnp.array(IMAGENET_MEAN)) / jnp.array(IMAGENET_STD)


def is_concrete(x) -> bool:
  """True for an array with values (an eager call), False for a tracer (under jit or grad)."""
  return x is not None and not isinstance(x, jax.core.Tracer)


def check_finite(name: str, x) -> np.ndarray:
  """Host-side: raises ValueError naming `name`, its shape and the first non-finite index."""
  x = np.asarray(x)
  bad = ~np.isfinite(x)
  if bad.any():
    raise ValueError(f"{name} {x.shape}: {int(bad.sum())} non-finite values, the first at "
                     f"{tuple(int(i) for i in np.argwhere(bad)[0])}")
  return x


def check_image_values(name: str, x) -> None:
  """Host-side: RGB finite and in [0, 1] (the model normalises by itself; 0..255 is refused)."""
  x = check_finite(name, x)
  if not x.size:
    return
  lo, hi = float(x.min()), float(x.max())
  if hi > 1:
    raise ValueError(f"{name} {x.shape} reach {hi:g} > 1: 0..255? divide by 255")
  if lo < 0:
    raise ValueError(f"{name} {x.shape} go down to {lo:g} < 0; the model takes RGB in [0, 1] "
                     "(it normalises by itself)")


def check_image_shape(shape: tuple[int, ...], patch_size: int = 14) -> None:
  """Pi3 takes (B, N, H, W, 3) images with H and W multiples of the patch size."""
  if len(shape) != 5 or shape[-1] != 3:
    raise ValueError(f"Pi3 takes images of shape (B, N, H, W, 3); got {tuple(shape)}")
  H, W = shape[2], shape[3]
  if H % patch_size or W % patch_size:
    nearest = lambda s: max(patch_size, round(s / patch_size) * patch_size)
    raise ValueError(
        f"Pi3 needs H and W to be multiples of {patch_size}; got images of shape {tuple(shape)}. "
        f"The nearest valid size is {nearest(H)}x{nearest(W)}.")


class TransformerDecoder(nn.Module):
  """Upstream `TransformerDecoder`: project, frame-wise RoPE blocks (no LayerScale), project."""
  config: HeadDecoderConfig
  rope_base: float
  dtype: Any = jnp.float32
  remat: bool = False

  @nn.compact
  def __call__(self, x: jax.Array, pos: jax.Array) -> jax.Array:
    cfg = self.config
    x = precision.Dense(cfg.width, dtype=self.dtype, name="projects")(x)
    block = stacked_block(self.remat)
    for i in range(cfg.depth):
      x = block(cfg.num_heads, cfg.mlp_dim, rope_base=self.rope_base, dtype=self.dtype,
                name=f"blocks_{i}")(x, pos)
    return precision.Dense(cfg.out_dim, dtype=self.dtype, name="linear_out")(x)


def unpatchify(x: jax.Array, N: int, h: int, w: int, channels: int, patch_size: int) -> jax.Array:
  """(B, N*h*w, channels*p*p) tokens, channel slowest (pixel_shuffle order) -> (B, N, h*p, w*p, c)."""
  B, p, c = x.shape[0], patch_size, channels
  x = x.reshape(B, N, h, w, c, p, p).transpose(0, 1, 2, 5, 3, 6, 4)  # (B, N, h, p, w, p, c)
  return x.reshape(B, N, h * p, w * p, c)


class LinearPts3d(nn.Module):
  """One Linear per patch token to channels x 14 x 14 pixels, unpacked like pixel_shuffle."""
  channels: int
  patch_size: int = 14

  @nn.compact
  def __call__(self, tokens: jax.Array, B: int, N: int, h: int, w: int) -> jax.Array:
    p, c = self.patch_size, self.channels
    x = nn.Dense(c * p * p, name="proj")(tokens)  # (BN, h*w, c*p*p), channel slowest
    return unpatchify(x.reshape(B, N * h * w, c * p * p), N, h, w, c, p)  # (B, N, H, W, c)


def orthonormalize(m: jax.Array) -> jax.Array:
  """Nearest rotation to a (..., 3, 3) matrix whose rows are first normalised to unit length."""
  m = m / jnp.maximum(jnp.linalg.norm(m, axis=-1, keepdims=True), 1e-12)
  u, _, vt = jnp.linalg.svd(m)
  d = jnp.linalg.det(u @ vt)
  flip = jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d], axis=-1)  # (..., 3)
  return (u * flip[..., None, :]) @ vt


class ResConvBlock(nn.Module):
  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    C = x.shape[-1]
    f = x
    for name in ("res_conv1", "res_conv2", "res_conv3"):
      f = nn.relu(nn.Dense(C, name=name)(f))
    return x + f


class CameraHead(nn.Module):
  """Residual MLPs, mean over patch tokens, MLP, then translation and a 3x3 rotation via SVD."""

  @nn.compact
  def __call__(self, tokens: jax.Array) -> jax.Array:
    C = tokens.shape[-1]
    f = ResConvBlock(name="res_conv_1")(ResConvBlock(name="res_conv_0")(tokens))
    f = f.mean(axis=1)  # (BN, C): average over the patch grid
    self.sow("intermediates", "camera_pooled", f)
    f = nn.relu(nn.Dense(C, name="more_mlps_0")(f))
    f = nn.relu(nn.Dense(C, name="more_mlps_2")(f))
    t = nn.Dense(3, name="fc_t")(f)    # (BN, 3)
    r = nn.Dense(9, name="fc_rot")(f)  # (BN, 9), a row-major 3x3
    self.sow("intermediates", "camera_fc_t", t)
    self.sow("intermediates", "camera_fc_rot", r)
    return geometry.make_pose(orthonormalize(r.reshape(-1, 3, 3)), t)  # (BN, 4, 4)


class Pi3(nn.Module):
  """Pi3 on (B, N, H, W, 3) images in [0, 1], H and W multiples of 14.

  view_mask (B, N) bool flags the real views of each sample: the global decoder blocks hide the
  tokens of the others (padding) from every query, so padded views change nothing on the real
  ones; the frame-wise blocks and the heads never mix views. None: every view is real (the same
  outputs, bit for bit, as an all-True mask).

  Returns:
    points        (B, N, H, W, 3) camera_poses applied to local_points: one shared frame
    local_points  (B, N, H, W, 3) per-camera points (x*exp(z), y*exp(z), exp(z))
    conf          (B, N, H, W, 1) confidence logits
    camera_poses  (B, N, 4, 4)    camera-to-shared-frame; no view is pinned to the identity
    decoder_features (B, N, T, 2*dec_width) `[block L-2 | block L-1]` decoder tokens, the first
                  `dec_registers` of the T being register tokens: what the heads decode from.
  With `trunk_only` it returns decoder_features alone, and has no params of the HEADS
  (`trunk_params`): the satellite clone, whose heads nothing reads (satmetric).
  Applying with `mutable="intermediates"` also returns the upstream intermediates by name.
  """
  config: Pi3Config
  trunk_only: bool = False

  @nn.compact
  def __call__(self, images: jax.Array, view_mask: jax.Array | None = None) -> dict[str, jax.Array]:
    cfg = self.config
    p = cfg.encoder.patch_size
    check_image_shape(images.shape, p)
    if is_concrete(images):  # an eager call; under jit the caller checks (the data pipeline does)
      check_image_values("images", images)
    if cfg.encoder.width != cfg.dec_width:
      raise ValueError(f"Pi3 needs encoder.width == dec_width, got {cfg.encoder.width} and "
                       f"{cfg.dec_width}")
    B, N, H, W, _ = images.shape
    if view_mask is not None and (view_mask.shape != (B, N) or view_mask.dtype != jnp.bool_):
      raise ValueError(f"view_mask must be ({B}, {N}) bool for images {tuple(images.shape)}; got "
                       f"{tuple(view_mask.shape)} {view_mask.dtype}")
    h, w, R, C = H // p, W // p, cfg.dec_registers, cfg.dec_width
    dtype = jnp.dtype(cfg.compute_dtype)

    x = normalize_images(images)
    enc = DinoV2(cfg.encoder, dtype, cfg.remat, name="encoder")(x.reshape(B * N, H, W, 3))
    tokens = enc["x_norm_patchtokens"]  # (BN, P, C)
    for name, value in enc.items():
      self.sow("intermediates", name, value)

    # Decoder trunk: 5 registers in front of every view; even blocks attend within a view,
    # odd blocks across the N views of one sample (view-major, so flat index b*N + n).
    register = self.param("register_token", nn.initializers.normal(1e-6), (1, 1, R, C))
    x = jnp.concatenate([jnp.broadcast_to(register[0], (B * N, R, C)).astype(tokens.dtype), tokens],
                        axis=1)  # (BN, T, C)
    T = x.shape[1]
    pos = rope.grid_positions(h, w, R)[None]  # (1, T, 2), broadcast over sequences
    # None is the all-True mask, and every mask passes a barrier, so XLA cannot specialise the
    # attention for a constant one: the kernels it then emits round the softmax differently in the
    # last bit. So None, a constant and a runtime all-True mask give the same bits.
    view_mask = jnp.ones((B, N), bool) if view_mask is None else view_mask
    token_mask = jax.lax.optimization_barrier(jnp.repeat(view_mask, T, axis=1))  # (B, N*T)
    self.sow("intermediates", "dec_tokens_in", x)
    self.sow("intermediates", "pos", jnp.broadcast_to(pos, (B * N, T, 2)))
    block = stacked_block(cfg.remat)
    last_two = []
    for i in range(cfg.dec_depth):
      if i % 2 == 0:
        x = block(cfg.dec_heads, cfg.dec_mlp_dim, 0.01, True, cfg.rope_base, dtype,
                  name=f"decoder_{i}")(x.reshape(B * N, T, C), pos)
      else:
        x = block(cfg.dec_heads, cfg.dec_mlp_dim, 0.01, True, cfg.rope_base, dtype,
                  name=f"decoder_{i}")(x.reshape(B, N * T, C), jnp.tile(pos, (1, N, 1)), token_mask)
      x = x.reshape(B * N, T, C)
      self.sow("intermediates", f"dec_block_{i}", x)
      if i >= cfg.dec_depth - 2:
        last_two.append(x)
    hidden = jnp.concatenate(last_two, axis=-1)  # (BN, T, 2C)
    self.sow("intermediates", "hidden", hidden)
    if self.trunk_only:
      return {"decoder_features": hidden.reshape(B, N, T, 2 * C)}

    def head_decoder(name):
      out = TransformerDecoder(getattr(cfg, name), cfg.rope_base, dtype, cfg.remat,
                               name=name)(hidden, pos)
      self.sow("intermediates", f"{name}_out", out)
      return out[:, R:].astype(jnp.float32)  # patch tokens only; the heads run in float32

    point_tokens, conf_tokens, camera_tokens = (head_decoder(name) for name in HEAD_DECODERS)

    xyz = LinearPts3d(3, p, name="point_head")(point_tokens, B, N, h, w)  # (B, N, H, W, 3)
    z = jnp.exp(xyz[..., 2:])
    local_points = jnp.concatenate([xyz[..., :2] * z, z], axis=-1)
    conf = LinearPts3d(1, p, name="conf_head")(conf_tokens, B, N, h, w)  # (B, N, H, W, 1)
    camera_poses = CameraHead(name="camera_head")(camera_tokens).reshape(B, N, 4, 4)
    points = geometry.transform_points(camera_poses, local_points)
    return {
        "points": points,
        "local_points": local_points,
        "conf": conf,
        "camera_poses": camera_poses,
        "decoder_features": hidden.reshape(B, N, T, 2 * C),
    }


def trunk_params(params: dict[str, Any]) -> dict[str, Any]:
  """The params `Pi3(config, trunk_only=True)` takes: all but the HEADS'."""
  return {k: v for k, v in params.items() if k not in HEADS}


def flat_intermediates(state: dict[str, Any]) -> dict[str, jax.Array]:
  """{name: array} from the 'intermediates' collection of `Pi3.apply(..., mutable=...)`."""
  flat = {}
  for path, value in jax.tree_util.tree_flatten_with_path(
      state["intermediates"], is_leaf=lambda v: isinstance(v, tuple))[0]:
    flat[path[-1].key] = value[0]  # sow stores a one-element tuple
  return flat
