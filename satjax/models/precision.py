"""16-bit compute at XLA:CPU's speed: GEMMs summed in float32, weights cast once.

XLA:CPU multiplies bfloat16 matrices (YNNPACK, on the AMX units where the CPU has them) about 5x
faster when asked for a float32 result than for a bfloat16 one, which it computes slower than a
float32 GEMM (bench/RESULTS.md, "bfloat16 on the CPU"). So on CPU a low-precision product is summed
into float32 and then cast back: the same result dtype, at least the same accuracy. Elsewhere the
dot is lax's own; GPUs and TPUs sum bfloat16 in float32 anyway. The backward's products are summed
the same way, from a cotangent in the 16-bit dtype, as a plain 16-bit dot's backward takes it.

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
  """`lax.dot_general` for `nn.Dense`; on CPU, lhs (..., K) x rhs (K, N) of one 16-bit float
  dtype is summed in float32, forward and backward (see the module)."""
  plain = lambda: jax.lax.dot_general(lhs, rhs, dimension_numbers, precision,
                                      preferred_element_type=preferred_element_type)
  dense = (((lhs.ndim - 1,), (0,)), ((), ()))
  if (not _sixteen_bit(lhs, rhs, preferred_element_type) or precision is not None
      or rhs.ndim != 2 or dimension_numbers != dense):
    return plain()
  return jax.lax.platform_dependent(cpu=lambda: _dense_on_cpu(lhs, rhs), default=plain)


def matmul(a: jax.Array, b: jax.Array) -> jax.Array:
  """`jnp.matmul` of stacks of matrices; on CPU, of one 16-bit float dtype, summed in float32,
  forward and backward (see the module)."""
  if not _sixteen_bit(a, b, None) or min(a.ndim, b.ndim) < 2:
    return jnp.matmul(a, b)
  lead = jnp.broadcast_shapes(a.shape[:-2], b.shape[:-2])
  a, b = jnp.broadcast_to(a, lead + a.shape[-2:]), jnp.broadcast_to(b, lead + b.shape[-2:])
  return jax.lax.platform_dependent(cpu=lambda: _matmul_on_cpu(a, b),
                                    default=lambda: jnp.matmul(a, b))


def _sixteen_bit(a: jax.Array, b: jax.Array, asked) -> bool:
  dtype = jnp.dtype(a.dtype)
  return (dtype == b.dtype and jnp.issubdtype(dtype, jnp.floating) and dtype.itemsize == 2
          and (asked is None or jnp.dtype(asked) == dtype))


def _summed(a: jax.Array, b: jax.Array, dimension_numbers) -> jax.Array:
  """The product of a and b summed in float32, in their (16-bit) dtype."""
  return jax.lax.dot_general(a, b, dimension_numbers,
                             preferred_element_type=jnp.float32).astype(a.dtype)


# The backward products are summed in float32 too, from the cotangent in the operands' dtype (what
# a plain 16-bit dot's transpose takes). Left to jax, the transpose of the float32-summed dot would
# multiply a float32 cotangent by a 16-bit operand: XLA:CPU's float32 speed.
@jax.custom_vjp
def _dense_on_cpu(x: jax.Array, w: jax.Array) -> jax.Array:  # x (..., K) @ w (K, N)
  return _summed(x, w, (((x.ndim - 1,), (0,)), ((), ())))


def _dense_on_cpu_bwd(residuals, g):  # g (..., N)
  x, w = residuals
  g, lead = g.astype(x.dtype), tuple(range(x.ndim - 1))
  return (_summed(g, w, (((g.ndim - 1,), (1,)), ((), ()))),  # (..., K)
          _summed(x, g, ((lead, lead), ((), ()))))  # (K, N)


_dense_on_cpu.defvjp(lambda x, w: (_dense_on_cpu(x, w), (x, w)), _dense_on_cpu_bwd)


@jax.custom_vjp
def _matmul_on_cpu(a: jax.Array, b: jax.Array) -> jax.Array:  # (..., M, K) @ (..., K, N)
  batch = tuple(range(a.ndim - 2))
  return _summed(a, b, (((a.ndim - 1,), (b.ndim - 2,)), (batch, batch)))


def _matmul_on_cpu_bwd(residuals, g):  # g (..., M, N)
  a, b = residuals
  g, batch, n = g.astype(a.dtype), tuple(range(a.ndim - 2)), a.ndim
  return (_summed(g, b, (((n - 1,), (n - 1,)), (batch, batch))),  # (..., M, K)
          _summed(a, g, (((n - 2,), (n - 2,)), (batch, batch))))  # (..., K, N)


_matmul_on_cpu.defvjp(lambda a, b: (_matmul_on_cpu(a, b), (a, b)), _matmul_on_cpu_bwd)


Dense = functools.partial(nn.Dense, dot_general=dot_general)


def cast_as_read(fn: Callable, params: Any, *args) -> Any:
  """`params` with every leaf that `fn(params, *args)` only ever casts to one narrower dtype
  held in that dtype, the other leaves as they are: `fn`'s results are bit for bit the same, and it
  no longer casts them on every call. `args` may be arrays or `jax.ShapeDtypeStruct`s (only traced).
  """
  return jax.tree.map(lambda leaf, dtype: leaf if leaf.dtype == dtype else leaf.astype(dtype),
                      params, held_dtypes(fn, params, *args))


def held_dtypes(fn: Callable, params: Any, *args) -> Any:
  """The dtype `cast_as_read` holds each leaf of `params` in, as a pytree like `params`; params and
  args may be arrays or `jax.ShapeDtypeStruct`s (only traced)."""
  closed = jax.make_jaxpr(fn)(params, *args)
  leaves, treedef = jax.tree.flatten(params)
  reads = _read_dtypes(closed.jaxpr)

  def held(leaf, var):
    dtypes = reads[var]
    if len(dtypes) == 1 and None not in dtypes:
      dtype, = dtypes
      if dtype.itemsize < jnp.dtype(leaf.dtype).itemsize:
        return dtype
    return jnp.dtype(leaf.dtype)

  return treedef.unflatten([held(l, v) for l, v in zip(leaves, closed.jaxpr.invars)])


def _read_dtypes(jaxpr) -> dict:
  """{input var: the dtypes its uses cast it to}; None stands for any other use (an output too).
  Uses inside a nested jit, remat or cond count as the uses of the var that it is given."""
  reads = {v: set() for v in jaxpr.invars}
  for eqn in jaxpr.eqns:
    inner = _inner_jaxprs(eqn)
    for jaxpr_in, operands in inner:
      inner_reads = _read_dtypes(jaxpr_in)
      for v, v_in in zip(operands, jaxpr_in.invars):
        if not isinstance(v, jax.extend.core.Literal) and v in reads:
          reads[v] |= inner_reads[v_in]
    if inner:
      continue
    for v in eqn.invars:
      if isinstance(v, jax.extend.core.Literal) or v not in reads:
        continue
      if eqn.primitive.name == "convert_element_type":
        reads[v].add(jnp.dtype(eqn.params["new_dtype"]))
      else:
        reads[v].add(None)
  for v in jaxpr.outvars:
    if not isinstance(v, jax.extend.core.Literal) and v in reads:
      reads[v].add(None)
  return reads


def _inner_jaxprs(eqn) -> list:
  """[(jaxpr, the operands bound to its inputs)] of a call that runs its operands through inner
  jaxprs one to one: jit (named pjit in older jax), remat (checkpoint), every branch of a cond
  (`lax.platform_dependent` is one; its first operand is the branch index)."""
  name = eqn.primitive.name
  if name in ("jit", "pjit", "checkpoint", "remat2", "remat"):
    inner = eqn.params["jaxpr"]
    return [(getattr(inner, "jaxpr", inner), eqn.invars)]
  if name == "cond":
    return [(branch.jaxpr, eqn.invars[1:]) for branch in eqn.params["branches"]]
  return []
