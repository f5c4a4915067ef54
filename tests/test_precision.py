"""satjax.models.precision: 16-bit products summed in float32 on CPU (lax's own dot elsewhere), and
weights held in the dtype a function reads them in (on Pi3: tests/test_pi3.py)."""

import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from satjax.models import precision

DIMS = (((1,), (0,)), ((), ()))  # (M, K) x (K, N)


def operands(dtype):
  a = jax.random.normal(jax.random.key(0), (24, 64)).astype(dtype)
  b = jax.random.normal(jax.random.key(1), (64, 32)).astype(dtype)
  return a, b


def dot_result_types(module_text: str) -> list[str]:
  """The element types of the stablehlo.dot_general results in a lowered module."""
  return re.findall(r"stablehlo\.dot_general.*-> tensor<[\dx]*x(\w+)>", module_text)


@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float16])
def test_a_16_bit_product_is_summed_in_float32_on_cpu_and_cast_back(dtype):
  a, b = operands(dtype)
  out = jax.jit(lambda a, b: precision.dot_general(a, b, DIMS))(a, b)
  assert out.dtype == dtype
  summed = jax.lax.dot_general(a, b, DIMS, preferred_element_type=jnp.float32).astype(dtype)
  np.testing.assert_array_equal(np.asarray(out, np.float32), np.asarray(summed, np.float32))
  cpu = jax.jit(lambda a, b: precision.dot_general(a, b, DIMS)).lower(a, b).as_text()
  assert dot_result_types(cpu) == ["f32"]


def test_elsewhere_the_dot_is_lax_own():
  a, b = operands(jnp.bfloat16)
  exported = jax.export.export(jax.jit(lambda a, b: precision.dot_general(a, b, DIMS)),
                               platforms=["cuda", "tpu"])(a, b)
  # One dot per platform, each summing into bfloat16 as lax does: no float32 result, no cast.
  assert set(dot_result_types(exported.mlir_module())) == {"bf16"}


def test_float32_is_untouched():
  a, b = operands(jnp.float32)
  ours = jax.make_jaxpr(lambda a, b: precision.dot_general(a, b, DIMS))(a, b)
  lax = jax.make_jaxpr(lambda a, b: jax.lax.dot_general(a, b, DIMS))(a, b)
  assert str(ours) == str(lax)
  x = jnp.ones((2, 3, 5, 7))
  assert str(jax.make_jaxpr(precision.matmul)(x, jnp.swapaxes(x, -1, -2))) == str(
      jax.make_jaxpr(jnp.matmul)(x, jnp.swapaxes(x, -1, -2)))


def test_batched_matmul_broadcasts_as_jnp_matmul():
  probs = jax.random.uniform(jax.random.key(2), (2, 4, 9, 11)).astype(jnp.bfloat16)
  v = jax.random.normal(jax.random.key(3), (1, 4, 11, 8)).astype(jnp.bfloat16)
  out = jax.jit(precision.matmul)(probs, v)
  assert out.shape == (2, 4, 9, 8) and out.dtype == jnp.bfloat16
  summed = jnp.matmul(probs, v, preferred_element_type=jnp.float32).astype(jnp.bfloat16)
  np.testing.assert_array_equal(np.asarray(out, np.float32), np.asarray(summed, np.float32))


def dot_types(module_text: str) -> list[tuple[str, str, str]]:
  """(lhs, rhs, result) element types of every stablehlo.dot_general in a lowered module."""
  return re.findall(r"stablehlo\.dot_general.*: \(tensor<[\dx]*x(\w+)>, tensor<[\dx]*x(\w+)>\)"
                    r" -> tensor<[\dx]*x(\w+)>", module_text)


def test_a_bfloat16_dense_layer_and_matmul_train_on_bfloat16_products_summed_in_float32():
  x = jax.random.normal(jax.random.key(4), (2, 3, 16))
  layer, plain = precision.Dense(8, dtype=jnp.bfloat16), nn.Dense(8, dtype=jnp.bfloat16)
  params = layer.init(jax.random.key(5), x)
  shapes = lambda p: jax.tree.map(jnp.shape, p)
  assert shapes(params) == shapes(plain.init(jax.random.key(5), x))  # the same parameters
  v = jax.random.normal(jax.random.key(6), (1, 8, 5))  # broadcast over the 2 of x's batch

  def loss(p, x, v, layer, mm):
    y = layer.apply(p, x)  # (2, 3, 8) bf16
    return jnp.sum(mm(y, v.astype(jnp.bfloat16)).astype(jnp.float32) ** 2)

  grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2)), static_argnums=(3, 4))
  types = dot_types(grad.lower(params, x, v, layer, precision.matmul).as_text())
  assert types == [("bf16", "bf16", "f32")] * 6, types  # forward 2, backward 2 per product
  ours = grad(params, x, v, layer, precision.matmul)
  theirs = grad(params, x, v, plain, jnp.matmul)  # lax's own bf16 dots
  for g, r in zip(jax.tree.leaves(ours), jax.tree.leaves(theirs)):
    assert g.dtype == r.dtype and np.isfinite(g).all()
    np.testing.assert_allclose(g, r, rtol=0.05, atol=0.05 * np.abs(r).max())


def test_cast_as_read_keeps_a_leaf_read_any_other_way():
  params = {"cast": jnp.ones(3), "both": jnp.ones(3), "plain": jnp.ones(3), "in_jit": jnp.ones(3),
            "two": jnp.ones(3)}
  half = lambda x: x.astype(jnp.bfloat16)

  def fn(p):
    inner = jax.jit(lambda a: half(a) * 2)(p["in_jit"])
    return (half(p["cast"]), half(p["both"]) + 1, p["both"] * 2, p["plain"], inner,
            half(p["two"]), p["two"].astype(jnp.float16))

  held = precision.cast_as_read(fn, params)
  assert {k: v.dtype for k, v in held.items()} == {
      "cast": jnp.bfloat16, "both": jnp.float32, "plain": jnp.float32, "in_jit": jnp.bfloat16,
      "two": jnp.float32}


def test_held_dtypes_look_inside_remat_and_platform_branches():
  """A training step's blocks are rematerialised and its CPU dots choose a branch per platform: a
  leaf cast there is still only read in bfloat16, unless one branch reads it another way."""
  params = {k: jax.ShapeDtypeStruct((3,), jnp.float32) for k in ("remat", "branches", "mixed")}
  half = lambda x: x.astype(jnp.bfloat16)

  def fn(p):
    r = jax.checkpoint(lambda a: half(a) * 2)(p["remat"])
    b = jax.lax.platform_dependent(p["branches"], cpu=lambda a: half(a) + 1,
                                   default=lambda a: half(a) * 3)
    m = jax.lax.platform_dependent(p["mixed"], cpu=lambda a: half(a),
                                   default=lambda a: half(a * 2))
    return r, b, m

  assert precision.held_dtypes(fn, params) == {
      "remat": jnp.bfloat16, "branches": jnp.bfloat16, "mixed": jnp.float32}
