"""bench/pi3_profile.py: every op of a traced forward lands in one kind, and the kinds add up."""

from bench import pi3_profile


def test_scopes_fall_into_their_kinds():
  kind = pi3_profile.kind_of
  assert kind("Pi3/decoder_3/attn/qkv/dot_general") == "dense layers (GEMM)"
  assert kind("Pi3/encoder/patch_embed/proj/conv_general_dilated") == "dense layers (GEMM)"
  assert kind("Pi3/decoder_3/mlp/fc1/cond/branch_0_fun/dot_general") == "dense layers (GEMM)"
  assert kind("Pi3/decoder_3/mlp/fc1/convert_element_type") == "casts (weights unless held, activations)"
  assert kind("Pi3/decoder_3/attn/dot_general") == "attention: q k^T, softmax, p v"
  assert kind("Pi3/decoder_3/attn/reduce_max") == "attention: q k^T, softmax, p v"
  assert kind("Pi3/decoder_3/attn/cond/branch_0_fun/dot_general") == "attention: q k^T, softmax, p v"
  assert kind("Pi3/decoder_3/attn/transpose") == "q/k norms, RoPE, head layout"
  assert kind("Pi3/decoder_3/attn/q_norm/reduce_sum") == "q/k norms, RoPE, head layout"
  assert kind("Pi3/encoder/blocks_0/norm1/reduce_sum") == "layer norms"
  assert kind("Pi3/decoder_3/mlp/mul") == "MLP activation"
  assert kind("Pi3/decoder_3/add") == "everything else (residuals, heads' reshapes)"


def test_tiny_profile_accounts_for_the_forward():
  r = pi3_profile.profile("tiny", runs=2)
  kinds = r["kinds"]
  assert set(kinds) <= {k for k, _ in pi3_profile.KINDS}
  assert kinds["dense layers (GEMM)"] > 0 and kinds["attention: q k^T, softmax, p v"] > 0
  # Ops run inside the forward: together they cannot be a small part of it (nor wildly more).
  assert 0.1 * r["wall_s"] < sum(kinds.values()) < 3 * r["wall_s"]
  assert 0 <= r["idle_s"] < r["wall_s"]


def test_bf16_weights_held_as_read_are_not_cast_per_forward():
  cast = "casts (weights unless held, activations)"
  as_float32 = pi3_profile.profile("tiny", runs=1, dtype="bfloat16")["calls"]
  held = pi3_profile.profile("tiny", runs=1, dtype="bfloat16", hold_as_read=True)["calls"]
  # Op counts, not times. Held, the weights are not cast; the activations into and out of the
  # float32 heads still are (tiny: 174 casts a forward, 54 held).
  assert held.get(cast, 0) < 0.5 * as_float32[cast]
