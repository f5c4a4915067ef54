"""Image files through cv2, with truncated files caught: cv2 decodes a truncated JPEG or PNG into a
partly grey image with only a warning, so the end markers are checked before decoding."""

import os

import cv2
import numpy as np

from satjax.data import BadSampleError

_JPEG_SOI, _JPEG_EOI = b"\xff\xd8", b"\xff\xd9"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def decode_image(data: bytes, name: str, flags: int = cv2.IMREAD_COLOR,
                 upright: bool = False) -> np.ndarray:
  """PNG/JPEG bytes -> the array cv2 returns (BGR for colour); BadSampleError naming `name` if the
  file is truncated or cannot be decoded. The pixels as stored, or with `upright` turned by the
  file's EXIF orientation as image viewers show them (a phone's portrait photo)."""
  if not data:  # cv2.imdecode asserts on an empty buffer instead of returning None
    raise BadSampleError(f"{name}: empty file (0 bytes)")
  tail = data.rstrip(b"\x00")[-12:]
  if data[:2] == _JPEG_SOI and not tail.endswith(_JPEG_EOI):
    raise BadSampleError(f"{name}: truncated JPEG (no end-of-image marker), {len(data)} bytes")
  if data[:8] == _PNG_SIGNATURE and b"IEND" not in tail:
    raise BadSampleError(f"{name}: truncated PNG (no IEND chunk), {len(data)} bytes")
  if flags != cv2.IMREAD_UNCHANGED and not upright:  # UNCHANGED keeps the stored grid already
    flags |= cv2.IMREAD_IGNORE_ORIENTATION  # the pixels as stored: K and depth describe them
  image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
  if image is None:
    raise BadSampleError(f"{name}: cannot be decoded by cv2 ({len(data)} bytes)")
  return image


def read_image(path: str | os.PathLike, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
  """An existing image file as RGB uint8 (colour) or as stored (other flags, e.g. 16-bit depth).
  Callers check existence first, so each dataset can name its own expected layout."""
  with open(path, "rb") as f:
    image = decode_image(f.read(), os.fspath(path), flags)
  return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if image.ndim == 3 and image.shape[2] == 3 else image
