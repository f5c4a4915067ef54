"""bench/pi3_profile.py: every op of a traced forward lands in one kind, and the kinds add up."""

from bench import pi3_profile


def test_scopes_fall_into_their_kinds():
  kind = pi3_profile.kind_of
  assert kind("Pi3/decoder_3/attn/qkv/dot_general") == "dense layers (GEMM)"
  assert kind("Pi3/encoder/patch_embed/proj/conv_general_dilated") == "dense layers (GEMM)"
  assert kind("Pi3/decoder_3/mlp/fc1/cond/branch_0_fun/dot_general") == "dense layers (GEMM)"
  assert (kind("Pi3/decoder_3/mlp/fc1/convert_element_type")
          == "casts (weights unless held, activations)")
  assert kind("Pi3/decoder_3/attn/dot_general") == "attention: q k^T, softmax, p v"
  assert kind("Pi3/decoder_3/attn/reduce_max") == "attention: q k^T, softmax, p v"
  assert kind("Pi3/decoder_3/attn/cond/branch_0_fun/dot_general") == "attention: q k^T, softmax, p v"
  assert kind("Pi3/decoder_3/attn/transpose") == "q/k norms, RoPE, head layout"
  assert kind("Pi3/decoder_3/attn/q_norm/reduce_sum") == "q/k norms, RoPE, head layout"
  assert kind("Pi3/encoder/blocks_0/norm1/reduce_sum") == "layer norms"
  assert kind("Pi3/decoder_3/mlp/mul") == "MLP activation"
  assert kind("Pi3/decoder_3/add") == "everything else (residuals, heads' reshapes)"


# The shape of XLA:CPU's compiled text: fusions XLA made may carry no metadata of their own.
HLO = """
%fused_computation.7 (param_0.1: f32[4,8]) -> bf16[4,8] {
  %param_0.1 = f32[4,8]{1,0} parameter(0)
  ROOT %convert.3 = bf16[4,8]{1,0} convert(%param_0.1), metadata={op_name="jit(f)/Pi3/decoder_3/attn/split"}
}

%fused_computation.9 (param_0.2: bf16[4,8], param_1.2: bf16[8,16]) -> f32[4,16] {
  %param_0.2 = bf16[4,8]{1,0} parameter(0)
  %param_1.2 = bf16[8,16]{1,0} parameter(1)
  ROOT %dot.5 = f32[4,16]{1,0} dot(%param_0.2, %param_1.2), lhs_contracting_dims={1}, rhs_contracting_dims={0}
}

ENTRY %main.2 (x.1: f32[4,8], w.1: bf16[8,16]) -> f32[4,16] {
  %x.1 = f32[4,8]{1,0} parameter(0), metadata={op_name="x"}
  %w.1 = bf16[8,16]{1,0} parameter(1), metadata={op_name="w"}
  %convert_fusion = bf16[4,8]{1,0} fusion(%x.1), kind=kLoop, calls=%fused_computation.7
  %cast = bf16[4,8]{1,0} convert(%convert_fusion), metadata={op_name="jit(f)/Pi3/decoder_3/mlp/fc1/convert_element_type"}
  ROOT %ynn_fusion = f32[4,16]{1,0} fusion(%cast, %w.1), kind=kCustom, calls=%fused_computation.9
}
"""


def test_ops_without_metadata_take_the_scope_of_what_they_fuse_or_read():
  scopes = pi3_profile.op_scopes(HLO)
  assert scopes["cast"] == "Pi3/decoder_3/mlp/fc1/convert_element_type"
  assert scopes["convert_fusion"] == "Pi3/decoder_3/attn/split"  # the first op inside it
  # a dot with no metadata, reading fc1's cast: fc1's GEMM
  assert pi3_profile.kind_of(scopes["ynn_fusion"]) == "dense layers (GEMM)"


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
