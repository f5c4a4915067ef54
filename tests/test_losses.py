"""satjax.losses against the peers' reference values in the metric fixtures (losses.{json,npz}).

Every case and expected value comes from the fixture files, so the tests run unchanged on another
folder of the same format (env SATJAX_METRIC_FIXTURES). The `*_float64` entries are the reference;
the float32 runs get tolerances from how far the peers' own `*_float32` entries are from it
(`_f32_rtol`), never tighter than a few float32 ulps. The float64 runs (jax.enable_x64) use the
README's tolerances for exact formulas. Everything runs un-jitted on small arrays, to keep
compilations few. The training objective that combines these terms is tested in test_objective.py.
"""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from satjax import losses

close = np.testing.assert_allclose

EPS32 = float(np.finfo(np.float32).eps)
EPS64 = float(np.finfo(np.float64).eps)
RTOL64 = 1e-10  # README section 7: triplet, Huber, scale loss and geodesic in float64
RTOL32_FLOOR = 1e-6  # README section 7, float32 column (about 8 float32 ulps)


def _f32_rtol(ref64, peer32, floor: float = RTOL32_FLOOR, k: float = 4.0) -> float:
  """k times the relative error of the peer's own float32 run, at least `floor`."""
  ref64, peer32 = np.asarray(ref64, np.float64), np.asarray(peer32, np.float64)
  err = np.abs(peer32 - ref64) / np.maximum(np.abs(ref64), np.finfo(np.float64).tiny)
  return max(floor, k * float(err.max()))


@pytest.fixture(scope="module")
def fx(metric_fixtures):
  expected = json.loads((metric_fixtures / "losses.json").read_text())["expected"]
  with np.load(metric_fixtures / "losses.npz") as z:
    arrays = {k: z[k] for k in z.files}
  return expected, arrays


def _l1_cases(fx):
  expected, arrays = fx
  cases = expected["l1_optimal_scale"]
  assert cases, "no l1_optimal_scale cases in losses.json"
  for i, case in enumerate(cases):
    x, y, w = (arrays[f"l1_case{i}_{k}"] for k in "xyw")
    assert x.shape == y.shape == (case["n_points"], 3) and w.shape == (case["n_points"],)
    # 'unweighted' is w = 1, 'weighted_w' uses the stored w (README section 6).
    yield case["name"], x, y, None, case["unweighted"]
    yield case["name"] + "/w", x, y, w, case["weighted_w"]


def _opt(w):
  return None if w is None else jnp.asarray(w)


def _l1_objective(x, y, w, b):
  w = np.ones(len(x)) if w is None else np.asarray(w, np.float64)
  x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
  return float(np.sum(w[:, None] * np.abs(y - b * x)))


# --------------------------------------------------------------------------------------------------
# beta_hat


def test_beta_hat_float32_vs_reference(fx):
  for name, x, y, w, ref in _l1_cases(fx):
    got = float(losses.beta_hat(jnp.asarray(x), jnp.asarray(y), _opt(w)))
    rtol = _f32_rtol(ref["beta_hat"], ref["pi3_align_points_scale"]["float32"])
    close(got, ref["beta_hat"], rtol=rtol, err_msg=name)
    # The float32 breakpoint is (to rounding) as good as the reference one.
    close(_l1_objective(x, y, w, got), ref["objective_at_beta_hat"],
                               rtol=rtol, err_msg=name)


def test_beta_hat_float64_exact(fx):
  with jax.enable_x64(True):
    for name, x, y, w, ref in _l1_cases(fx):
      x64, y64 = jnp.asarray(x, jnp.float64), jnp.asarray(y, jnp.float64)
      w64 = None if w is None else jnp.asarray(w, jnp.float64)
      got = float(losses.beta_hat(x64, y64, w64))
      # An exact breakpoint: README's rtol 1e-12 (the peer agrees with brute force to 0.0).
      close(got, ref["beta_hat"], rtol=1e-12, err_msg=name)
      close(got, ref["weighted_median_formula"], rtol=1e-12, err_msg=name)
      close(_l1_objective(x, y, w, got), ref["objective_at_beta_hat"],
                                 rtol=1e-12, err_msg=name)


def test_beta_hat_is_a_minimum(fx):
  # Not just the reference number: no nearby scale has a lower L1 objective.
  for name, x, y, w, _ in _l1_cases(fx):
    b = float(losses.beta_hat(jnp.asarray(x), jnp.asarray(y), _opt(w)))
    f = _l1_objective(x, y, w, b)
    for step in (1e-3, 1e-5):
      assert f <= _l1_objective(x, y, w, b * (1 + step)) * (1 + 1e-7), name
      assert f <= _l1_objective(x, y, w, b * (1 - step)) * (1 + 1e-7), name


def test_beta_hat_scales_with_the_scene(fx):
  # Scaling the GT scene by s scales beta_hat by s; scaling the prediction divides it.
  beta_hat = jax.jit(losses.beta_hat)  # as the objective runs it; one program per case
  for name, x, y, w, _ in _l1_cases(fx):
    x, y = jnp.asarray(x), jnp.asarray(y)
    w = None if w is None else jnp.asarray(w)
    b = float(beta_hat(x, y, w))
    for s in (0.37, 3.0, 125.0):
      close(float(beta_hat(x, s * y, w)), s * b, rtol=4 * EPS32, err_msg=name)
      close(float(beta_hat(s * x, y, w)), b / s, rtol=4 * EPS32, err_msg=name)


def test_beta_hat_mask_equals_dropping_points(fx):
  name, x, y, w, _ = list(_l1_cases(fx))[-1]
  keep = np.arange(len(x)) % 3 != 1
  w = np.ones(len(x), np.float32) if w is None else w
  masked = losses.beta_hat(jnp.asarray(x), jnp.asarray(y), jnp.asarray(w), jnp.asarray(keep))
  dropped = losses.beta_hat(jnp.asarray(x[keep]), jnp.asarray(y[keep]), jnp.asarray(w[keep]))
  assert float(masked) == float(dropped), name
  # Nothing valid: 0, which the scale loss's sigma guards.
  assert float(losses.beta_hat(jnp.asarray(x), jnp.asarray(y), mask=jnp.zeros(len(x), bool))) == 0.0


def _lower_weighted_median(x, y, w):
  """The definition, in float64 numpy: the smallest ratio y/x whose cumulative weight w |x| reaches
  half the total (ratios of x = 0 left out)."""
  x, y = x.reshape(-1).astype(np.float64), y.reshape(-1).astype(np.float64)
  w = np.repeat(w.astype(np.float64), 3) * np.abs(x)
  keep = w > 0
  ratio, w = y[keep] / x[keep], w[keep]
  order = np.argsort(ratio, kind="stable")
  cum = np.cumsum(w[order])
  return ratio[order][np.argmax(cum >= 0.5 * cum[-1])]


def test_beta_hat_is_the_lower_weighted_median():
  # Negative and positive ratios, repeated ratios, zeros in x, and an exact tie at half the weight
  # (unit weights and |x| = 1, an even count), where the lower of the two middle ratios is the one.
  beta_hat = jax.jit(losses.beta_hat)  # as the objective runs it
  rng = np.random.default_rng(0)
  for case in range(6):
    n = int(rng.integers(5, 4000))
    x = rng.normal(size=(n, 3)).astype(np.float32)
    y = (rng.normal(1, 2, size=(n, 3)) * x).astype(np.float32)
    w = rng.uniform(0, 2, size=n).astype(np.float32)
    if case == 1:
      y[: n // 2] = y[n // 2: 2 * (n // 2)] = 3.0 * x[: n // 2]  # half the ratios repeated
    if case == 2:
      x[rng.uniform(size=x.shape) < 0.3] = 0.0
    if case == 3:
      n -= n % 2  # |x| = 1, distinct integer ratios: the cumulative weight meets 1.5 n exactly
      x, w = (np.sign(x) + (x == 0))[:n], np.ones(n, np.float32)
      y = (rng.permutation(3 * n).reshape(n, 3) * x).astype(np.float32)
    got = float(beta_hat(jnp.asarray(x), jnp.asarray(y), jnp.asarray(w)))
    want = _lower_weighted_median(x, y, w)
    assert got == np.float32(want), (case, n, got, want)
  # Weights float32 cannot sum: 2^24 at ratio 1, a thousand 1s at ratios 2..1001, then the rest.
  # Half the total is reached at ratio 1000; a float32 running sum never adds the 1s (it says 1e6).
  m = 1000
  x = np.ones((m + 2, 3), np.float32)
  y = np.concatenate([[1.0], np.arange(2, m + 2), [1e6]]).astype(np.float32)[:, None] * x
  w = np.array([2.0**24, *[1.0] * m, 2.0**24 + m - 2], np.float32)
  assert float(beta_hat(jnp.asarray(x), jnp.asarray(y), jnp.asarray(w))) == 1000.0


def test_beta_hat_gradient_is_that_of_its_ratio():
  # beta_hat is the ratio y_k / x_k of one coordinate k: its gradient is 1 / x_k on y_k, 0 elsewhere.
  rng = np.random.default_rng(1)
  x = jnp.asarray(rng.uniform(0.5, 2, size=(51, 3)), jnp.float32)
  y = jnp.asarray(rng.uniform(0.5, 2, size=(51, 3)), jnp.float32)
  b, g = jax.value_and_grad(lambda y: losses.beta_hat(x, y))(y)
  k = np.unravel_index(np.argmax(np.asarray(y / x) == float(b)), y.shape)
  assert np.count_nonzero(np.asarray(g)) == 1
  close(float(g[k]), 1.0 / float(x[k]), rtol=1e-6)


def test_beta_hat_bad_shapes():
  with pytest.raises(ValueError, match="same shape"):
    losses.beta_hat(jnp.ones((4, 3)), jnp.ones((5, 3)))
  with pytest.raises(ValueError, match="same shape"):
    losses.beta_hat(jnp.ones((4, 2)), jnp.ones((4, 2)))
  with pytest.raises(ValueError, match="weights must have shape"):
    losses.beta_hat(jnp.ones((4, 3)), jnp.ones((4, 3)), weights=jnp.ones((4, 3)))


# --------------------------------------------------------------------------------------------------
# Scale loss


def test_scale_loss_vs_reference(fx):
  ref = fx[0]["scale_loss"]
  assert ref["cases"]
  beta = np.array([c["beta"] for c in ref["cases"]])
  bhat = np.array([c["beta_hat"] for c in ref["cases"]])
  want = np.array([c["loss"] for c in ref["cases"]])
  f32 = lambda a: jnp.asarray(a, jnp.float32)
  got32 = losses.scale_loss(f32(beta), f32(bhat), ref["sigma"])
  # No float32 peer entry here: the README's float32 rtol; 0 is exact.
  close(np.asarray(got32), want, rtol=RTOL32_FLOOR, atol=0)
  with jax.enable_x64(True):
    got64 = losses.scale_loss(jnp.asarray(beta), jnp.asarray(bhat), ref["sigma"])
    close(np.asarray(got64), want, rtol=RTOL64, atol=0)


def test_scale_loss_guard_and_gradients():
  g = jax.grad(lambda b, bh: losses.scale_loss(b, bh), argnums=(0, 1))
  for b, bh in ((3.0, 0.0), (0.0, 0.0), (1.0, 1.0)):
    assert all(np.isfinite(float(v)) for v in g(b, bh)), (b, bh)
  with pytest.raises(ValueError, match="sigma"):
    losses.scale_loss(1.0, 0.0, sigma=0.0)


# --------------------------------------------------------------------------------------------------
# Rotation


def test_geodesic_vs_reference(fx):
  ref, arrays = fx[0]["geodesic_rotation"], fx[1]
  r1, r2 = arrays["geo_R1"], arrays["geo_R2"]
  want = np.asarray(ref["exact_arccos_clip_float64"])
  assert len(ref["names"]) == len(want) == len(r1) == len(r2)
  with jax.enable_x64(True):
    got = np.asarray(losses.geodesic_angle(jnp.float64(r1), jnp.float64(r2)))
  # The reference is an arccos, whose result carries its cosine's half-ulp rounding times
  # 1 / sin(theta) (e.g. 2.6e-9 relative at 1e-4 rad); atan2 does not, so allow that much.
  arccos_err = 4 * EPS64 / np.maximum(np.sin(want), 1e-300)
  allowed = RTOL64 * np.abs(want) + np.minimum(arccos_err, 1e-6)
  np.testing.assert_array_less(np.abs(got - want), allowed)
  np.testing.assert_array_equal(got[want == 0], 0.0)
  # float32: the matrices themselves are rounded, which moves any angle by ~eps32 rad.
  got32 = np.asarray(losses.geodesic_angle(jnp.float32(r1), jnp.float32(r2)))
  close(got32, want, rtol=RTOL32_FLOOR, atol=8 * EPS32, err_msg=str(ref["names"]))


def test_geodesic_clamped_matches_pi3(fx):
  ref, arrays = fx[0]["geodesic_rotation"], fx[1]
  r1, r2 = arrays["geo_R1"], arrays["geo_R2"]
  want = np.asarray(ref["pi3_rot_ang_loss_clamped_float64"])
  with jax.enable_x64(True):
    got = np.asarray(losses.geodesic_angle_clamped(jnp.float64(r1), jnp.float64(r2)))
  close(got, want, rtol=RTOL64)
  close(got.mean(), ref["pi3_rot_ang_loss_batch_mean_float64"], rtol=RTOL64)
  got32 = np.asarray(losses.geodesic_angle_clamped(jnp.float32(r1), jnp.float32(r2)))
  # The clamp at 1 - 1e-6 is itself rounded in float32: per-case tolerance from the peer's float32.
  for i, name in enumerate(ref["names"]):
    rtol = _f32_rtol(want[i], ref["pi3_rot_ang_loss_clamped_float32"][i])
    close(got32[i], want[i], rtol=rtol, err_msg=name)


def _rot(axis, angle):
  axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
  k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
  return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def test_geodesic_gradients_finite_at_0_and_pi():
  grad = jax.grad(lambda a, b: losses.geodesic_angle(a, b), argnums=(0, 1))
  r = jnp.float32(_rot([0.3, -1.0, 0.5], 0.7))
  axis = [0.2, 0.9, -0.4]
  for other, angle in ((r, 0.0),
                       (r @ jnp.float32(_rot([1, 0, 0], math.pi)), math.pi),
                       (r @ jnp.float32(_rot(axis, math.pi)), math.pi),
                       (r @ jnp.float32(_rot(axis, math.pi - 1e-4)), math.pi - 1e-4),
                       (r @ jnp.float32(_rot(axis, 1e-5)), 1e-5)):
    close(float(losses.geodesic_angle(r, other)), angle, atol=8 * EPS32 * 4)
    for g in grad(r, other):
      assert np.all(np.isfinite(np.asarray(g))), angle
  # The clamped Pi3 form is also finite there (its gradient is 0 under the clamp).
  for g in jax.grad(lambda a: losses.geodesic_angle_clamped(a, r))(r):
    assert np.all(np.isfinite(np.asarray(g)))
  # Away from the ends the gradient is the true one: d/dt angle(R, R Rz(0.5 + t)) = 1.
  def rz(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
  d = jax.grad(lambda t: losses.geodesic_angle(r, r @ rz(0.5 + t)))(0.0)
  close(float(d), 1.0, rtol=1e-3)


def test_rotation_loss_composes_c_r():
  c = jnp.asarray(_rot([0, 0, 1], 0.3), jnp.float32)[None]  # (1, 3, 3)
  t = jnp.stack([jnp.float32(_rot([1, 2, 3], a)) for a in (0.1, 1.0)])[None]  # (1, 2, 3, 3)
  close(np.asarray(losses.rotation_loss(c, t, c[:, None] @ t)), 0.0, atol=1e-6)
  close(np.asarray(losses.rotation_loss(c, t, t)), 0.3, atol=1e-5)
  with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
    losses.geodesic_angle(jnp.ones((2, 3, 4)), jnp.ones((2, 3, 3)))


# --------------------------------------------------------------------------------------------------
# Huber and translation


def test_huber_vs_reference(fx):
  expected, arrays = fx
  pred, target = arrays["huber_pred"], arrays["huber_target"]
  keys = [k for k in expected["huber"] if k.startswith("delta_")]
  assert keys
  for key in keys:
    ref, delta = expected["huber"][key], float(key[len("delta_"):])
    r32 = jnp.asarray(pred) - jnp.asarray(target)
    per = np.asarray(losses.huber(r32, delta, "none"))
    # No float32 peer entry: README's float32 rtol, plus an absolute float32 ulp of the residual.
    close(per, ref["per_element"], rtol=RTOL32_FLOOR, atol=EPS32 * delta, err_msg=key)
    for reduction in ("mean", "sum"):
      close(float(losses.huber(r32, delta, reduction)), ref[reduction], rtol=RTOL32_FLOOR,
            err_msg=key)
    with jax.enable_x64(True):
      r64 = jnp.asarray(pred, jnp.float64) - jnp.asarray(target, jnp.float64)
      close(np.asarray(losses.huber(r64, delta, "none")), ref["per_element"],
                                 rtol=RTOL64, atol=1e-300, err_msg=key)
      close(float(losses.huber(r64, delta)), ref["mean"], rtol=RTOL64, err_msg=key)
  with pytest.raises(ValueError, match="reduction"):
    losses.huber(jnp.ones(3), 1.0, "max")


def test_huber_gradients_at_the_seams():
  r = jnp.array([0.0, 0.1, -0.1, 5.0, -5.0])
  g = jax.vmap(jax.grad(lambda r: losses.huber(r, 0.1, "sum")))(r)
  # torch's huber: r inside |r| < delta, else delta sign(r) (continuous at |r| = delta).
  close(np.asarray(g), [0.0, 0.1, -0.1, 0.1, -0.1], rtol=1e-6)


def test_translation_loss_uses_beta_hat_and_optional_c_r():
  t_t = jnp.array([[[0.0, 0.0, 0.0], [1.0, 2.0, -0.5]]])  # (1, 2, 3)
  c_t = jnp.array([[3.0, -1.0, 0.2]])
  c_r = jnp.asarray(_rot([0, 0, 1], 0.4), jnp.float32)[None]
  bh = jnp.array([2.5])
  p_lit = bh[:, None, None] * t_t + c_t[:, None]  # the paper's eq. (1)
  p_rig = jnp.einsum("bij,bnj->bni", c_r, bh[:, None, None] * t_t) + c_t[:, None]
  close(np.asarray(losses.translation_loss(t_t, c_t, bh, p_lit)), 0.0, atol=1e-6)
  close(np.asarray(losses.translation_loss(t_t, c_t, bh, p_rig, c_r=c_r)), 0.0, atol=1e-6)
  # They differ only where T_t != 0.
  lit = np.asarray(losses.translation_loss(t_t, c_t, bh, p_rig))
  assert lit[0, 0] < 1e-6 < lit[0, 1]
  r = bh[:, None, None] * t_t + c_t[:, None] - p_rig
  close(lit, np.asarray(losses.huber(r, 1.0, "none")).mean(-1), rtol=1e-6)


# --------------------------------------------------------------------------------------------------
# Triplet


def test_triplet_vs_reference(fx):
  expected, arrays = fx
  ref = expected["soft_margin_triplet"]
  dist, sim, pos = arrays["trip_distance"], arrays["trip_similarity"], arrays["trip_pos_hw"]
  assert dist.shape == sim.shape == (ref["B"], ref["H"], ref["W"])
  np.testing.assert_array_equal(pos, ref["pos_hw"])
  alpha, hw = ref["alpha"], ref["H"] * ref["W"]

  def run(corr, kind, a=alpha, incl=False):
    # float64 inside jax.enable_x64 (the stored maps are float32 numbers), else float32.
    c = jnp.asarray(corr, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    return np.asarray(losses.triplet_loss(c, jnp.asarray(pos), a, kind, incl))

  rtol32 = _f32_rtol(ref["shi_peer_exact_on_distance"], ref["shi_peer_exact_on_distance_float32"])
  cases = [  # (how to compute it, its key in the JSON)
      (lambda: run(dist, "distance", incl=True).mean(), "shi_peer_exact_on_distance"),
      (lambda: run(dist, "distance").mean(), "paper_formula_on_distance_excluding_pos"),
      (lambda: run(dist, "distance"), "paper_formula_on_distance_excluding_pos_per_batch"),
      (lambda: run(sim, "similarity").mean(), "similarity_standard_form_alpha10"),
      (lambda: run(sim, "similarity"), "similarity_standard_form_alpha10_per_batch"),
      (lambda: run(dist, "distance", incl=True).mean() - run(dist, "distance").mean(),
       "identity_check_peer_minus_paper"),
      (lambda: run(sim, "distance").mean(), "paper_sign_literally_on_similarity_alpha10_WRONG"),
  ]
  for fn, key in cases:
    got32 = fn()
    # Differences of two near-equal sums lose relative precision: absolute tolerance there.
    atol = 4 * EPS32 * ref["shi_peer_exact_on_distance"] if key.startswith("identity") else 0
    close(got32, ref[key], rtol=rtol32, atol=atol, err_msg=key)
    with jax.enable_x64(True):
      close(fn(), ref[key], rtol=RTOL64, err_msg=key)
  close(ref["identity_check_peer_minus_paper"], math.log(2) / (hw - 1), rtol=RTOL64)
  # alpha on a distance 2 - 2 s is 2 alpha on s; the stored D is float32-rounded, so float32 rtol.
  got = run(sim, "similarity", a=2 * alpha).mean()
  close(got, ref["similarity_standard_form_alpha20_equals_distance_alpha10"], rtol=rtol32)
  close(got, ref["paper_formula_on_distance_excluding_pos"], rtol=rtol32)
  # The right sign is small at the ground-truth cell; the literal paper sign on a similarity is not.
  assert run(sim, "similarity").mean() < run(sim, "distance").mean()


def test_triplet_gradients_and_errors(fx):
  dist, pos = fx[1]["trip_distance"], fx[1]["trip_pos_hw"]
  g = jax.grad(lambda c: losses.triplet_loss(c, jnp.asarray(pos)).sum())(jnp.asarray(dist))
  assert np.all(np.isfinite(np.asarray(g)))
  # Lowering the positive's distance lowers the loss; lowering a negative's raises it.
  b, r, c = 0, *pos[0]
  assert float(g[b, r, c]) > 0 and float(np.asarray(g).sum() - g[b, r, c]) < 0
  with pytest.raises(ValueError, match=r"\(B, H, W\)"):
    losses.triplet_loss(jnp.ones((4, 4)), jnp.zeros((4, 2), jnp.int32))
  with pytest.raises(ValueError, match="kind"):
    losses.triplet_loss(jnp.ones((1, 4, 4)), jnp.zeros((1, 2), jnp.int32), kind="cosine")


# --------------------------------------------------------------------------------------------------
# Pi3's training loss


def _pi3_inputs(fx, dtype):
  a = fx[1]
  to_bn = lambda k: np.swapaxes(a[k], 0, 1)  # the fixture stores GT per view: (N, B, ...)
  return (jnp.asarray(a["pi3loss_pred_local_points"], dtype),
          jnp.asarray(a["pi3loss_pred_c2w"], dtype),
          jnp.asarray(to_bn("pi3loss_gt_pts3d_world"), dtype),
          jnp.asarray(to_bn("pi3loss_gt_valid_mask")),
          jnp.asarray(to_bn("pi3loss_gt_c2w"), dtype))


def test_pi3_loss_vs_reference(fx):
  ref = fx[0]["pi3_loss"]
  normal = jnp.asarray([name in losses.PI3_NORMAL_LOSS_DATASETS for name in ref["dataset_names"]])

  def flat(r):
    out = {k: v for k, v in r.items() if k not in ("details", "total_loss_dtype")}
    return {**out, **r["details"]}

  want, peer32 = flat(ref["float64"]), flat(ref["float32"])
  pi3_loss = jax.jit(losses.pi3_loss, static_argnames="align_res")  # as the train step runs it
  total32, d32 = pi3_loss(*_pi3_inputs(fx, jnp.float32), normal)
  got32 = {**{k: np.asarray(v) for k, v in d32.items()}, "total_loss": np.asarray(total32)}
  with jax.enable_x64(True):
    total64, d64 = pi3_loss(*_pi3_inputs(fx, jnp.float64), normal)
    got64 = {**{k: np.asarray(v) for k, v in d64.items()}, "total_loss": np.asarray(total64)}
  assert set(want) <= set(got64), set(want) - set(got64)
  for key in want:
    # float64: README rtol 1e-6, since the peer casts parts of the loss to float32 internally.
    close(got64[key], want[key], rtol=1e-6, err_msg=key)
    rtol32 = _f32_rtol(want[key], peer32[key], floor=1e-5)  # README float32: 1e-5
    close(got32[key], want[key], rtol=rtol32, err_msg=key)


def test_pi3_loss_one_view_is_finite_and_has_no_camera_term(fx):
  # With one view there is no camera pair: the camera loss is 0, not the mean of an empty set.
  pred, pred_c2w, gt, valid, gt_c2w = _pi3_inputs(fx, jnp.float32)
  normal = jnp.ones(pred.shape[0], bool)
  total, d = losses.pi3_loss(pred[:, :1], pred_c2w[:, :1], gt[:, :1], valid[:, :1], gt_c2w[:, :1],
                             normal)
  assert np.isfinite(float(total))
  assert float(d["camera_loss"]) == 0.0 and float(d["point_loss"]) > 0


def test_pi3_loss_padded_views_change_nothing(fx):
  # A padded view (view_mask False) holding garbage gives the loss of the batch without it.
  pred, pred_c2w, gt, valid, gt_c2w = _pi3_inputs(fx, jnp.float32)
  n = pred.shape[1]
  assert n >= 2, "the fixture needs two views for this test"
  normal = jnp.ones(pred.shape[0], bool)
  want_total, want = losses.pi3_loss(pred[:, :n - 1], pred_c2w[:, :n - 1], gt[:, :n - 1],
                                     valid[:, :n - 1], gt_c2w[:, :n - 1], normal)
  garbage = lambda a: a.at[:, n - 1].set(jnp.asarray(37.0, a.dtype) if a.dtype != bool else True)
  mask = jnp.arange(n)[None].repeat(pred.shape[0], 0) < n - 1
  got_total, got = losses.pi3_loss(garbage(pred), garbage(pred_c2w), garbage(gt), garbage(valid),
                                   garbage(gt_c2w), normal, view_mask=mask)
  close(float(got_total), float(want_total), rtol=1e-5)
  for key in ("local_pts_loss", "normal_loss", "trans_loss", "rot_loss"):
    close(float(got[key]), float(want[key]), rtol=1e-5, atol=1e-7, err_msg=key)


def test_pi3_loss_a_padded_sample_changes_nothing_not_even_the_gradients(fx):
  # A padded sample (the trainer's view_mask is False on all its views) holds no valid pixel: the
  # loss, and every gradient, must be those of the batch without it. Its prediction's mean norm
  # is 0 / 0: a NaN of it, times the masks' zero cotangents, would reach every weight of Pi3.
  pred, pred_c2w, gt, valid, gt_c2w = _pi3_inputs(fx, jnp.float32)
  b, n = pred.shape[:2]
  extra = lambda a: jnp.concatenate([a, a[:1]])  # one more sample, a copy of the first
  vm = jnp.ones((b + 1, n), bool).at[b].set(False)

  def loss(p, c, args):
    return losses.pi3_loss(p, c, *args)

  want_args = (gt, valid, gt_c2w, jnp.ones(b, bool))
  args = (extra(gt), extra(valid), extra(gt_c2w), jnp.ones(b + 1, bool), 4096, vm)
  want_total, want = loss(pred, pred_c2w, want_args)
  got_total, got = loss(extra(pred), extra(pred_c2w), args)
  close(float(got_total), float(want_total), rtol=1e-5)
  for key in ("local_pts_loss", "normal_loss", "trans_loss", "rot_loss"):
    close(float(got[key]), float(want[key]), rtol=1e-5, atol=1e-7, err_msg=key)
  grad = lambda p, c, a: jax.grad(lambda p, c: loss(p, c, a)[0], argnums=(0, 1))(p, c)
  want_grads = grad(pred, pred_c2w, want_args)
  got_grads = grad(extra(pred), extra(pred_c2w), args)
  for name, g, w in zip(("points", "poses"), got_grads, want_grads):
    assert np.isfinite(np.asarray(g)).all(), name
    close(np.asarray(g[:b]), np.asarray(w), rtol=1e-4, atol=1e-8, err_msg=name)
    assert not np.asarray(g[b:]).any(), name
  # A real sample without depth (its views real, no valid pixel): finite too, value and gradient,
  # and no translation term (no scale relates its prediction to metres); its rotations count.
  no_depth = (extra(gt), extra(valid).at[b].set(False), extra(gt_c2w), jnp.ones(b + 1, bool))
  total, terms = loss(extra(pred), extra(pred_c2w), no_depth)
  assert np.isfinite(float(total))
  close(float(terms["trans_loss"]), float(want["trans_loss"]), rtol=1e-5, atol=1e-7)
  _, with_depth = loss(extra(pred), extra(pred_c2w), args[:4])
  close(float(terms["rot_loss"]), float(with_depth["rot_loss"]), rtol=1e-6)
  for name, g in zip(("points", "poses"), grad(extra(pred), extra(pred_c2w), no_depth)):
    assert np.isfinite(np.asarray(g)).all(), name


def test_pi3_loss_gradients_are_finite_with_invalid_pixels(fx):
  # Invalid pixels hold GT points at 0, so their normals are 0: the masked terms must not send a
  # NaN gradient back (jnp's norm has one at 0; torch's does not).
  pred, pred_c2w, gt, valid, gt_c2w = _pi3_inputs(fx, jnp.float32)
  gt = jnp.where(valid[..., None], gt, 0.0)
  normal = jnp.ones(pred.shape[0], bool)
  grads = jax.grad(lambda p, c: losses.pi3_loss(p, c, gt, valid, gt_c2w, normal)[0],
                   argnums=(0, 1))(pred, pred_c2w)
  for g in grads:
    assert np.all(np.isfinite(np.asarray(g)))
  assert float(jnp.abs(grads[0]).max()) > 0


def test_pi3_confidence_term_targets_small_errors_and_the_sky(fx):
  # Pi3's confidence term: BCE towards "weighted point error < threshold" on valid pixels and
  # towards 0 on the sky; it adds 0.05 of itself to the total and no gradient to the points.
  pred, pred_c2w, gt, valid, gt_c2w = _pi3_inputs(fx, jnp.float32)
  normal = jnp.ones(pred.shape[0], bool)
  plain_total, plain = losses.pi3_loss(pred, pred_c2w, gt, valid, gt_c2w, normal)
  sky = ~valid
  assert sky.any(), "the fixture needs invalid pixels for this test"
  with_conf = lambda conf, thr: losses.pi3_loss(pred, pred_c2w, gt, valid, gt_c2w, normal,
                                                conf=conf, sky=sky, conf_threshold=thr)
  zero = jnp.zeros(pred.shape[:-1] + (1,))
  _, d = with_conf(zero, 1e9)
  assert float(d["conf_positive"]) == 1.0
  np.testing.assert_allclose(float(d["conf_loss"]), 2 * np.log(2), rtol=1e-5)  # logit 0: log 2 each
  thr = 0.05  # both targets occur on the fixture
  total, d = with_conf(zero, thr)
  frac = float(d["conf_positive"])
  assert 0 < frac < 1, frac
  close(float(total), float(plain_total) + 0.05 * float(d["conf_loss"]), rtol=1e-6)
  grad_points = lambda loss: jax.grad(lambda p: loss(p)[0])(pred)
  g_plain = grad_points(lambda p: losses.pi3_loss(p, pred_c2w, gt, valid, gt_c2w, normal))
  g_conf = grad_points(lambda p: losses.pi3_loss(p, pred_c2w, gt, valid, gt_c2w, normal,
                                                 conf=zero, sky=sky, conf_threshold=thr))
  np.testing.assert_allclose(g_conf, g_plain, rtol=1e-6, atol=1e-9)
  conf_grad = jax.grad(lambda c: with_conf(c, thr)[1]["conf_loss"])(zero)
  # At logit 0 the BCE gradient is sigmoid(0) - target = 0.5 - target: its sign gives the target.
  target = np.asarray(conf_grad[..., 0] < 0)
  assert not target[np.asarray(sky)].any()  # the sky's target is 0
  np.testing.assert_allclose(target[np.asarray(valid)].mean(), frac, rtol=1e-6)
  # Logits at +-20 that agree with the targets make the term vanish; the sky at +20 costs 20.
  agree = jnp.where(jnp.asarray(target)[..., None], 20.0, -20.0)
  _, d = with_conf(agree, thr)
  assert float(d["conf_loss"]) < 1e-7
  _, d = with_conf(jnp.where(sky[..., None], 20.0, agree), thr)
  np.testing.assert_allclose(float(d["conf_loss"]), 20.0, rtol=1e-6)
