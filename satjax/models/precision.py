"""16-bit compute at XLA:CPU's speed: GEMMs summed in float32, weights cast once.

XLA:CPU multiplies bfloat16 matrices (YNNPACK, on the AMX units where the CPU has them) about 5x
faster when asked for a float32 result than for a bfloat16 one, which it computes slower than a
float32 GEMM (bench/RESULTS.md, "bfloat16 on the CPU"). So on CPU a low-precision product is summed
into float32 and then cast back: the same result dtype, at least the same accuracy. Elsewhere the
dot is lax's own; GPUs and TPUs sum bfloat16 in float32 anyway, and a float32 result there would
make the backward pass's GEMMs float32 (as it does on CPU: there the cotangents are float32).

Weights stay float32 for training, and a 16-bit model casts each one as it reads it, every call.
On a CPU that cast is memory-bound and about half the op time of Pi3-large's bfloat16 forward.
`cast_as_read` casts, once, the leaves a function only ever reads in one narrower dtype: for
inference, where no optimizer needs the float32 copy.
"""

import functools
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.extend
import jax.numpy as jnp


def dot_general(lhs: jax.Array, rhs: jax.Array, dimension_numbers, precision=None,
                preferred_element_type=None) -> jax.Array:
  """`lax.dot_general`; on CPU a product of 16-bit floats is summed in float32 (see the module)."""
  product = lambda sum_dtype: jax.lax.dot_general(lhs, rhs, dimension_numbers, precision,
                                                  preferred_element_type=sum_dtype)
  return _summed_in_float32_on_cpu(product, preferred_element_type, jnp.result_type(lhs, rhs))


def matmul(a: jax.Array, b: jax.Array) -> jax.Array:
  """`jnp.matmul`; on CPU a product of 16-bit floats is summed in float32 (see the module)."""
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


def cast_as_read(fn: Callable, params: Any, *args) -> Any:
  """`params` with every leaf that `fn(params, *args)` only ever casts to one narrower dtype
  held in that dtype, the other leaves as they are: `fn`'s results are bit for bit the same, and it
  no longer casts them on every call. `args` may be arrays or `jax.ShapeDtypeStruct`s (only traced).
  """
  closed = jax.make_jaxpr(fn)(params, *args)
  leaves, treedef = jax.tree.flatten(params)
  reads = _read_dtypes(closed.jaxpr)

  def cast(leaf, var):
    dtypes = reads[var]
    if len(dtypes) == 1 and None not in dtypes:
      dtype, = dtypes
      if dtype.itemsize < jnp.dtype(leaf.dtype).itemsize:
        return leaf.astype(dtype)
    return leaf

  return treedef.unflatten([cast(l, v) for l, v in zip(leaves, closed.jaxpr.invars)])


def _read_dtypes(jaxpr) -> dict:
  """{input var: the dtypes its uses cast it to}; None stands for any other use (an output too).
  Uses inside a nested jit count as the uses of the var that the jit is given."""
  reads = {v: set() for v in jaxpr.invars}
  for eqn in jaxpr.eqns:
    nested = eqn.primitive.name in ("jit", "pjit")  # the primitive's name differs across versions
    inner = _read_dtypes(eqn.params["jaxpr"].jaxpr) if nested else None
    for i, v in enumerate(eqn.invars):
      if isinstance(v, jax.extend.core.Literal) or v not in reads:
        continue
      if inner is not None:
        reads[v] |= inner[eqn.params["jaxpr"].jaxpr.invars[i]]
      elif eqn.primitive.name == "convert_element_type":
        reads[v].add(jnp.dtype(eqn.params["new_dtype"]))
      else:
        reads[v].add(None)
  for v in jaxpr.outvars:
    if not isinstance(v, jax.extend.core.Literal) and v in reads:
      reads[v].add(None)
  return reads
