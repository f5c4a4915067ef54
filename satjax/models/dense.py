"""Dense layers and matmuls whose bfloat16 products take XLA:CPU's fast path.

XLA:CPU multiplies bfloat16 matrices (YNNPACK, on the AMX units where the CPU has them) about 5x
faster when asked for a float32 result than for a bfloat16 one, which it computes slower than a
float32 GEMM (bench/RESULTS.md, "bfloat16 on the CPU"). So on CPU a low-precision product is summed
into float32 and then cast back: the same result dtype, at least the same accuracy. Elsewhere the
dot is lax's own; GPUs and TPUs sum bfloat16 in float32 anyway, and a float32 result there would
make the backward pass's GEMMs float32.
"""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp


def dot_general(lhs: jax.Array, rhs: jax.Array, dimension_numbers, precision=None,
                preferred_element_type=None) -> jax.Array:
  """`lax.dot_general`; on CPU a product of 16-bit floats is summed in float32 (module docstring)."""
  product = lambda sum_dtype: jax.lax.dot_general(lhs, rhs, dimension_numbers, precision,
                                                  preferred_element_type=sum_dtype)
  return _summed_in_float32_on_cpu(product, preferred_element_type, jnp.result_type(lhs, rhs))


def matmul(a: jax.Array, b: jax.Array) -> jax.Array:
  """`jnp.matmul`; on CPU a product of 16-bit floats is summed in float32 (module docstring)."""
  product = lambda sum_dtype: jnp.matmul(a, b, preferred_element_type=sum_dtype)
  return _summed_in_float32_on_cpu(product, None, jnp.result_type(a, b))


def _summed_in_float32_on_cpu(product, asked, operand_dtype) -> jax.Array:
  """product(preferred_element_type) as `asked`, or on CPU, for a 16-bit float result, summed in
  float32 and cast to it."""
  out_dtype = jnp.dtype(asked or operand_dtype)
  if not (jnp.issubdtype(out_dtype, jnp.floating) and out_dtype.itemsize == 2):
    return product(asked)
  return jax.lax.platform_dependent(cpu=lambda: product(jnp.float32).astype(out_dtype),
                                    default=lambda: product(asked))


Dense = functools.partial(nn.Dense, dot_general=dot_general)
