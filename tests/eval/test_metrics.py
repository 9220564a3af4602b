"""Image metrics against independent numpy re-derivations."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from kpnerf_jax.eval import metrics


def _ssim_numpy(a, b, size=11, sigma=1.5, k1=0.01, k2=0.03):
  """Wang et al. (2004), eq. (13), on 'valid' Gaussian-window statistics, per channel, then the
  mean over pixels and channels: a separable window of `size` taps by scipy."""
  x = np.arange(size) - (size - 1) / 2
  g = np.exp(-(x**2) / (2 * sigma**2))
  g /= g.sum()
  half = size // 2

  def blur(im):  # (H, W) -> valid (H - size + 1, W - size + 1)
    out = ndimage.correlate1d(
      ndimage.correlate1d(im, g, axis=0, mode="constant"), g, axis=1, mode="constant"
    )
    return out[half : im.shape[0] - (size - 1 - half), half : im.shape[1] - (size - 1 - half)]

  c1, c2 = k1**2, k2**2
  vals = []
  for c in range(a.shape[-1]):
    p, q = a[..., c].astype(np.float64), b[..., c].astype(np.float64)
    mp, mq = blur(p), blur(q)
    spp, sqq, spq = blur(p * p) - mp**2, blur(q * q) - mq**2, blur(p * q) - mp * mq
    vals.append((2 * mp * mq + c1) * (2 * spq + c2) / ((mp**2 + mq**2 + c1) * (spp + sqq + c2)))
  return float(np.mean(vals))


@pytest.mark.parametrize("size", [16, 32, 48])
@pytest.mark.parametrize("noise", [0.02, 0.2])
def test_ssim_matches_numpy_reference(size, noise):
  rng = np.random.default_rng(size)
  a = rng.uniform(size=(2, size, size, 3)).astype(np.float32)
  b = np.clip(a + noise * rng.normal(size=a.shape), 0, 1).astype(np.float32)
  got = np.asarray(metrics.ssim(jnp.asarray(a), jnp.asarray(b)))
  want = [_ssim_numpy(a[i], b[i]) for i in range(2)]
  np.testing.assert_allclose(got, want, atol=1e-5)


def test_ssim_of_an_image_with_itself_is_one_and_falls_with_noise():
  rng = np.random.default_rng(0)
  a = jnp.asarray(rng.uniform(size=(24, 24, 3)), jnp.float32)
  assert float(metrics.ssim(a, a)) == pytest.approx(1.0, abs=1e-6)
  noisy = [
    float(metrics.ssim(a, jnp.clip(a + s * jnp.asarray(rng.normal(size=a.shape)), 0, 1)))
    for s in (0.05, 0.2, 0.5)
  ]
  assert noisy[0] > noisy[1] > noisy[2]


def test_ssim_window_is_cut_to_small_images():
  """An 8-pixel image takes an 8-tap window (the numpy reference with size 8)."""
  rng = np.random.default_rng(1)
  a = rng.uniform(size=(8, 8, 3)).astype(np.float32)
  b = np.clip(a + 0.1 * rng.normal(size=a.shape), 0, 1).astype(np.float32)
  got = float(metrics.ssim(jnp.asarray(a), jnp.asarray(b)))
  assert got == pytest.approx(_ssim_numpy(a, b, size=8), abs=1e-5)


def test_keypoint_binding_matches_a_loop_and_splits_moving_from_resting_steps():
  """Two episodes; a block that moves on a few steps only, one keypoint on it that jitters while
  it rests, one that sits still, one that moves opposite. The correlations against a step-by-step
  re-derivation; `while_moving` finds the block's keypoint at correlation 1 where the overall
  figure is pulled down by the resting steps' jitter."""
  rng = np.random.default_rng(3)
  N, k = 30, 3
  episode = np.repeat([0, 1], N // 2)
  block = np.zeros((N, 1, 3))
  moves = np.zeros(N, bool)
  moves[[4, 5, 6, 20, 21]] = True  # the step into frame t moves
  for t in range(1, N):
    block[t] = block[t - 1] + (rng.normal(scale=0.02, size=3) if moves[t] else 0.0)
  kp = np.zeros((N, k, 3))
  still = ~(moves | np.roll(moves, -1))  # frames on no moving step: the keypoint jitters there
  kp[:, 0] = block[:, 0] + np.where(still[:, None], rng.normal(scale=0.012, size=(N, 3)), 0.0)
  kp[:, 1] = 0.3
  kp[:, 2] = -block[:, 0]
  res = metrics.keypoint_binding(kp, block, episode, ["block"])
  same = episode[1:] == episode[:-1]
  for j, want_sign in ((0, 1), (2, -1)):
    num = den_k = den_b = 0.0
    for t in range(1, N):
      if not same[t - 1]:
        continue
      a, b = kp[t, j] - kp[t - 1, j], block[t, 0] - block[t - 1, 0]
      num, den_k, den_b = num + a @ b, den_k + a @ a, den_b + b @ b
    want = num / np.sqrt(den_k * den_b)
    assert np.sign(want) == want_sign
    np.testing.assert_allclose(res["keypoints"][j]["corr"]["block"], want, rtol=1e-6)
  assert res["keypoints"][1]["corr"]["block"] == 0.0  # a still keypoint: 0, not a division by 0
  overall = res["best_corr_per_body"]["block"]
  wm = res["while_moving"]["block"]
  assert 0.2 < overall < 0.9 and wm["keypoint"] == 0 and wm["best_corr"] == pytest.approx(1.0)
  # the step across the episodes' boundary (frame 15) is not counted
  assert wm["moving_steps"] == int(moves[1:][same].sum()) and wm["resting_steps"] == same.sum() - 5
  assert wm["keypoint_step_cm_resting"] > 0 and wm["keypoint_step_cm_moving"] > 1.0


def test_unoccluded_rest_leaves_out_only_the_resting_steps_the_robot_may_hide():
  """The same block as above, its keypoint jumping only on frames marked occluded: with those
  resting steps left out its correlation is 1, every moving step kept (an occluded moving step
  too), and `robot_borders` marks a body the robot touches or hides, not one apart from it."""
  rng = np.random.default_rng(4)
  N = 24
  episode = np.zeros(N, int)
  block = np.zeros((N, 1, 3))
  moves = np.zeros(N, bool)
  moves[[3, 4, 5, 15]] = True
  for t in range(1, N):
    block[t] = block[t - 1] + (rng.normal(scale=0.02, size=3) if moves[t] else 0.0)
  occluded = np.zeros((N, 1), bool)
  occluded[[10, 11, 5], 0] = True  # two resting frames, and the frame a moving step ends on
  kp = block.copy()
  # the keypoint jumps while the block is hidden
  kp[10:12, 0] += rng.normal(scale=0.05, size=(2, 3))
  res = metrics.keypoint_binding(kp, block, episode, ["block"], occluded=occluded)
  seen = res["unoccluded_rest"]["block"]
  assert res["best_corr_per_body"]["block"] < 0.8
  assert seen["best_corr"] == pytest.approx(1.0) and seen["keypoint"] == 0
  # steps 9-10, 10-11, 11-12 and the resting 5-6; the moving step 4-5 into frame 5 stays
  assert seen["steps_left_out"] == 4
  assert "unoccluded_rest" not in metrics.keypoint_binding(kp, block, episode, ["block"])
  seg = np.zeros((3, 10, 10), int)  # 0 floor, 1 robot, 2 a block
  seg[:, 4:6, 4:6] = 2
  seg[0, 0:2, 0:2] = 1  # far from the block
  seg[1, 4:6, 7:9] = 1  # two pixels from it
  seg[2, 4:6, 4:6] = 1  # hiding it entirely
  got = metrics.robot_borders(seg, np.array([2]), seg == 1, reach=2)
  np.testing.assert_array_equal(got[:, 0], [False, True, True])


def test_hold_covered_keeps_a_hidden_keypoint_where_it_was_and_nothing_else():
  """A keypoint whose pixel the robot covers keeps its last uncovered position (carried over two
  covered frames), an uncovered one is untouched, and a new episode starts from its own frame;
  holding the jumps a covered block's keypoint makes brings its correlation back to 1."""
  rng = np.random.default_rng(5)
  N, S = 8, 10
  episode = np.array([0, 0, 0, 0, 0, 1, 1, 1])
  kp = rng.normal(size=(N, 2, 3))
  uv = np.full((N, 2, 2), 7.5)
  uv[:, 0] = [2.3, 3.9]  # keypoint 0 sits on pixel (row 3, column 2)
  robot = np.zeros((N, S, S), bool)
  robot[[2, 3, 5], 3, 2] = True  # covered in frames 2, 3 (carried) and 5 (an episode's first)
  robot[4, 3, 3] = True  # a neighbouring pixel: not its own
  held, covered = metrics.hold_covered(kp, uv, robot, episode)
  np.testing.assert_array_equal(covered[:, 0], [0, 0, 1, 1, 0, 1, 0, 0])
  assert not covered[:, 1].any()
  np.testing.assert_array_equal(held[:, 1], kp[:, 1])
  want = kp[:, 0].copy()
  want[2] = want[3] = kp[1, 0]
  np.testing.assert_array_equal(held[:, 0], want)
  # a resting block whose keypoint jumps where the robot hides it, then moves uncovered
  block = np.zeros((N, 1, 3))
  block[6:] += np.array([0.03, 0.01, 0.0])
  block[7:] += np.array([0.02, -0.01, 0.0])
  kb = block.copy()
  kb[[2, 3]] += rng.normal(scale=0.05, size=(2, 1, 3))
  before = metrics.keypoint_binding(kb, block, episode, ["block"])["best_corr_per_body"]["block"]
  fixed, _ = metrics.hold_covered(kb, uv[:, :1], robot, episode)
  after = metrics.keypoint_binding(fixed, block, episode, ["block"])["best_corr_per_body"]["block"]
  assert before < 0.8 and after == pytest.approx(1.0)


def test_dilate_grows_a_mask_by_its_reach_without_wrapping():
  """Against a direct re-derivation: a pixel is set where some pixel within the square of
  `reach` is; a pixel at the border does not wrap to the far side."""
  rng = np.random.default_rng(3)
  m = rng.random((2, 7, 9)) < 0.08
  m[0, 0, 0] = True
  for reach in (0, 1, 2):
    want = np.zeros_like(m)
    for n, y, x in zip(*np.nonzero(m)):
      want[n, max(y - reach, 0) : y + reach + 1, max(x - reach, 0) : x + reach + 1] = True
    np.testing.assert_array_equal(metrics.dilate(m, reach), want)
  edge = np.zeros((1, 3, 9), bool)
  edge[..., 0] = True
  np.testing.assert_array_equal(metrics.dilate(edge, 1)[0, 0], [1, 1, 0, 0, 0, 0, 0, 0, 0])


def test_track_changed_moves_a_keypoint_only_where_the_image_changes_near_it():
  """Keypoint 0 sits where a patch of the image changes in frames 2 and 3: it takes those frames'
  positions (the pixel it was last taken at decides); keypoint 1, far from any change, keeps its
  first position through the episode's jitter; a change on the robot's pixels moves nothing; a
  new episode starts from its own frame. A resting block's keypoint that jitters and jumps, and
  moves only with the block, scores 1 once tracked."""
  rng = np.random.default_rng(7)
  N, S = 8, 12
  episode = np.array([0, 0, 0, 0, 0, 1, 1, 1])
  images = np.zeros((N, S, S, 3), np.uint8)
  images[2:, 2:4, 2:4] = 200  # changes at frame 2 near keypoint 0's pixel (row 3, column 3)
  images[3:, 4:5, 4:5] = 90  # frame 3: within 2 pixels of where keypoint 0 was taken at frame 2
  robot = np.zeros((N, S, S), bool)
  images[4:, 9:11, 0:2] = 255  # frame 4: a change near keypoint 1, but on robot pixels
  robot[4, 9:11, 0:2] = True
  uv = np.zeros((N, 2, 2))
  uv[:, 0] = [3.5, 3.5]
  uv[2:, 0] = [4.2, 3.6]
  uv[:, 1] = [1.5, 9.5] + rng.normal(scale=0.3, size=(N, 2))
  kp = rng.normal(size=(N, 2, 3))
  out, took = metrics.track_changed(kp, uv, images, robot, episode)
  np.testing.assert_array_equal(took[:, 0], [1, 0, 1, 1, 0, 1, 0, 0])
  np.testing.assert_array_equal(took[:, 1], [1, 0, 0, 0, 0, 1, 0, 0])
  want = kp.copy()
  want[1] = kp[0]
  want[4, 0] = kp[3, 0]
  want[2:5, 1] = kp[0, 1]
  want[6:] = kp[5]
  np.testing.assert_array_equal(out, want)
  # floats in [0, 1] read the same as uint8
  out_f, _ = metrics.track_changed(kp, uv, images / 255.0, robot, episode)
  np.testing.assert_array_equal(out_f, out)
  # a block that rests, then moves (its pixels change): the keypoint's jitter at rest is held
  block = np.zeros((N, 1, 3))
  block[3:5] += np.array([0.03, 0.01, 0.0])
  kb = block + rng.normal(scale=0.01, size=(N, 1, 3)) * (np.arange(N) % 3 != 0)[:, None, None]
  kb[[2, 3]] = block[[2, 3]]  # the frames where the image changes near it are seen exactly
  before = metrics.keypoint_binding(kb, block, episode, ["block"])["best_corr_per_body"]["block"]
  fixed, _ = metrics.track_changed(kb, uv[:, :1], images, robot, episode)
  after = metrics.keypoint_binding(fixed, block, episode, ["block"])["best_corr_per_body"]["block"]
  assert before < 0.8 and after == pytest.approx(1.0)


def test_unsure_where_and_the_sure_gate_inside_the_tracker():
  """`unsure_where` marks a keypoint's frames whose heatmap spread exceeds factor x its reference
  (strictly); `track_changed(hold=...)` keeps such a keypoint where it was even where the image
  changed near it, and with no frame held it is the plain tracker. A block's keypoint that jumps
  in the frames its heatmap spreads (the hand over the block, pixels changing) follows the block
  again once gated, where the change-gated tracker alone takes the jumps."""
  spread = np.array([[0.02, 0.10], [0.061, 0.10], [0.06, 0.31]])
  np.testing.assert_array_equal(
    metrics.unsure_where(spread, np.array([0.02, 0.1]), 3.0), [[0, 0], [1, 0], [0, 1]]
  )
  rng = np.random.default_rng(3)
  N, S = 10, 12
  episode = np.zeros(N, int)
  images = rng.integers(0, 255, size=(N, S, S, 3)).astype(np.uint8)  # every pixel changes
  robot = np.zeros((N, S, S), bool)
  block = np.zeros((N, 1, 3))
  block[6:] = np.cumsum(rng.normal(scale=0.03, size=(4, 1, 3)), axis=0)  # rests, then is pushed
  kp = block.copy()
  jumps = np.array([2, 3, 5])
  kp[jumps] += rng.normal(scale=0.2, size=(len(jumps), 1, 3))  # 20 cm off: the hand over it
  uv = np.full((N, 1, 2), 6.5)
  hold = np.zeros((N, 1), bool)
  plain, took = metrics.track_changed(kp, uv, images, robot, episode)
  none_held, took0 = metrics.track_changed(kp, uv, images, robot, episode, hold=hold)
  np.testing.assert_array_equal(none_held, plain)
  np.testing.assert_array_equal(took0, took)
  assert took.all()  # the tracker alone takes every frame: the image changes everywhere
  hold[jumps] = True
  gated, took_g = metrics.track_changed(kp, uv, images, robot, episode, hold=hold)
  np.testing.assert_array_equal(took_g[:, 0], ~hold[:, 0])
  np.testing.assert_array_equal(gated[[2, 3]], kp[[1, 1]])  # held through both frames
  np.testing.assert_array_equal(gated[5], kp[4])
  score = lambda k: metrics.keypoint_binding(k, block, episode, ["block"])["best_corr_per_body"]
  assert score(plain)["block"] < 0.5 and score(gated)["block"] == pytest.approx(1.0)


def test_track_changed_reads_the_last_taken_pixel_both_robot_frames_and_levels():
  """The gate reads the pixel a keypoint was last taken at (not its jittering pixel of the frame
  before), as (row v, column u); a change where the robot was in the frame before does not count
  (it uncovers what it hid); a uint8 change of 20 levels (0.08) stays under the 0.1 threshold."""
  N, S = 6, 16
  episode = np.zeros(N, int)
  images = np.zeros((N, S, S, 3), np.uint8)
  robot = np.zeros((N, S, S), bool)
  uv = np.zeros((N, 1, 2))
  uv[:, 0] = [2.5, 12.5]  # column 2, row 12: taken at frame 0
  uv[1:3, 0] = [12.5, 2.5]  # held frames 1-2 with the pixel swapped: must not be read
  images[2:, 2, 12] = 255  # frame 2: a change at (row 2, column 12), frame 1's swapped pixel
  images[2:, 12, 3] = 20  # frame 2: 20 levels beside the last-taken pixel: under the threshold
  robot[2, 11, 2] = True  # frame 3: the robot leaves (row 11, column 2), which changes
  images[3:, 11, 2] = 255
  images[4:, 13, 1] = 255  # frame 4: a change within 2 pixels of (row 12, column 2)
  kp = np.arange(N * 3, dtype=float).reshape(N, 1, 3)
  _, took = metrics.track_changed(kp, uv, images, robot, episode)
  np.testing.assert_array_equal(took[:, 0], [1, 0, 0, 0, 1, 0])
