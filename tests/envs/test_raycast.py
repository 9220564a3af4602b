"""The mjx.ray renderer (envs/raycast.py) against MuJoCo's OpenGL renderer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax import GeomPoses, raycaster, sample_moving_pose
from kpnerf_jax._mjx import mujoco
from kpnerf_jax.config import CameraConfig
from kpnerf_jax.data.rollout import fixed_camera
from kpnerf_jax.envs import camera as cam_lib

from _helpers import take

# One worker for the modules of MJX programs (`sims`, the tiny datasets): they compile once.
XDIST_GROUP = "mjx"

SIZE = 48


def _mujoco_images(m, d, camera, size, scene_option=None):
  """(depth, geom id) from mujoco.Renderer; background id -1."""
  r = mujoco.Renderer(m, size, size)
  try:
    r.enable_depth_rendering()
    r.update_scene(d, camera=camera, scene_option=scene_option)
    depth = r.render().copy()
    r.disable_depth_rendering()
    r.enable_segmentation_rendering()
    r.update_scene(d, camera=camera, scene_option=scene_option)
    seg = r.render().copy()
  finally:
    r.close()
  geom = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
  return depth, geom


@pytest.fixture(scope="module")
def renderers(sims):
  out = {}
  for name, sim in sims.items():
    rc = raycaster(sim.env)
    out[name] = (rc, jax.jit(lambda p, c, rc=rc: rc.render(p, c, SIZE, SIZE)))
  return out


@pytest.mark.parametrize("name", ["block", "door"])
@pytest.mark.parametrize("camera", ["fixed", "moving"])
@pytest.mark.parametrize("seed", [0, 1])
def test_matches_mujoco_renderer(sims, renderers, name, camera, seed):
  sim = sims[name]
  m = sim.env.mj_model
  state = sim.reset(jax.random.PRNGKey(seed))
  d = mujoco.MjData(m)
  d.qpos[:] = np.asarray(state.data.qpos)
  if camera == "moving":  # pose MuJoCo's "moving" camera where our sampler puts it
    pose = sample_moving_pose(jax.random.PRNGKey(10 + seed), CameraConfig())
    cid = m.camera("moving").id
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(pose.xmat, np.float64).ravel())
    m.cam_pos[cid], m.cam_quat[cid] = np.asarray(pose.pos), quat
  mujoco.mj_forward(m, d)
  cam = jax.tree.map(jnp.asarray, cam_lib.named_camera(m, d, camera))
  _, render = renderers[name]
  img = render(GeomPoses.of(state.data), cam)
  depth, geom = _mujoco_images(m, d, camera, SIZE)
  ours_seg, ours_depth = np.asarray(img.seg), np.asarray(img.depth)
  seg_agree = np.mean(ours_seg == geom)
  both = (geom >= 0) & (ours_seg >= 0)
  depth_agree = np.mean(
    np.where(both, np.abs(depth - ours_depth) < 0.01, (geom < 0) & (ours_seg < 0))
  )
  assert seg_agree >= 0.98, seg_agree
  assert depth_agree >= 0.99, depth_agree
  assert 0.02 < np.mean(geom < 0) < 0.9  # the view holds both scene and background
  rgb = np.asarray(img.rgb)
  assert rgb.min() >= 0 and rgb.max() <= 1
  np.testing.assert_allclose(
    rgb[ours_seg < 0],
    np.broadcast_to(renderers[name][0].background, rgb[ours_seg < 0].shape),
    atol=1e-6,
  )


def _interior(geom, rgb):
  """Pixels whose 3x3 neighbourhood shows one geom in one colour: no silhouette or face edge, where
  MuJoCo's multisampling blends neighbours."""
  from scipy import ndimage

  one_geom = ndimage.minimum_filter(geom, 3) == ndimage.maximum_filter(geom, 3)
  flat = (
    np.stack(
      [
        ndimage.maximum_filter(rgb[..., c], 3) - ndimage.minimum_filter(rgb[..., c], 3)
        for c in range(3)
      ],
      -1,
    ).max(-1)
    < 0.01
  )
  return one_geom & flat


@pytest.mark.parametrize("name", ["block", "door"])
@pytest.mark.parametrize("seed", [0, 1])
def test_rgb_matches_mujoco_renderer_on_object_pixels(sims, name, seed):
  """Colour, not only depth and ids: on the moving bodies' pixels (away from edges) our Lambertian
  shading equals MuJoCo's OpenGL image to about one uint8 level (MuJoCo casts no shadow here:
  the scenes' light has castshadow off, so ours is off too)."""
  from kpnerf_jax.config import RenderConfig

  sim = sims[name]
  m = sim.env.mj_model
  state = sim.reset(jax.random.PRNGKey(seed))
  d = mujoco.MjData(m)
  d.qpos[:] = np.asarray(state.data.qpos)
  mujoco.mj_forward(m, d)
  cam = jax.tree.map(jnp.asarray, cam_lib.named_camera(m, d, "fixed"))
  rc = raycaster(sim.env, RenderConfig(shadows=False))
  img = jax.jit(lambda p, c: rc.render(p, c, 64, 64))(GeomPoses.of(state.data), cam)
  r = mujoco.Renderer(m, 64, 64)
  try:
    r.update_scene(d, camera="fixed")
    ref = r.render().astype(np.float32) / 255.0
  finally:
    r.close()
  _, geom = _mujoco_images(m, d, "fixed", 64)
  ours, seg = np.asarray(img.rgb), np.asarray(img.seg)
  moving = np.nonzero(m.geom_bodyid != 0)[0]
  mask = np.isin(geom, moving) & (seg == geom) & _interior(geom, ours)
  assert mask.sum() >= 30, mask.sum()
  err = np.abs(ours - ref).max(-1)[mask]
  assert np.mean(err < 0.01) >= 0.99, np.percentile(err, [50, 99, 100])


def _dot_precisions(lowered) -> list[str]:
  """The precision of every matrix product (dot_general) of a lowered function, 'DEFAULT' where
  none is set."""
  import re

  dots = re.findall(r"stablehlo\.dot_general[^\n]*", lowered.as_text())
  return [(re.search(r"precision = \[(\w+)", d) or [None, "DEFAULT"])[1] for d in dots]


def test_geometry_and_physics_are_traced_at_full_precision(sims):
  """Under a low default matmul precision (TensorFloat32 on a GPU is the default there), the
  renderer's and MJX's products stay at full float32 (MJX sets HIGH itself in one collision
  routine), while a learned field's keep the default: the guard is scoped."""
  from kpnerf_jax.models.fields import Field

  sim = sims["block"]
  env = sim.env
  state = sim.reset(jax.random.PRNGKey(0))
  rc = raycaster(env)
  cam = fixed_camera(env)
  with jax.default_matmul_precision("bfloat16"):
    lowered = {
      "render": jax.jit(lambda p, c: rc.render(p, c, 8, 8)).lower(GeomPoses.of(state.data), cam),
      "step": jax.jit(env.step).lower(state, jnp.zeros(3)),
      "reset": jax.jit(env.reset).lower(jax.random.PRNGKey(0)),
      "goal_state": jax.jit(env.goal_state).lower(state, jnp.zeros(3)),
      "tracked_positions": jax.jit(env.tracked_positions).lower(state.data),
    }
    field = Field(width=8, depth=2)
    x = jnp.zeros((4, 3))
    params = field.init(jax.random.PRNGKey(0), x, x, jnp.zeros((6, 3)))
    field_dots = _dot_precisions(jax.jit(field.apply).lower(params, x, x, jnp.zeros((6, 3))))
  for name, low in lowered.items():
    got = _dot_precisions(low)
    assert got and set(got) <= {"HIGHEST", "HIGH"}, (name, sorted(set(got)))
  assert field_dots and set(field_dots) == {"DEFAULT"}, field_dots


def test_render_vmaps_over_scenes_and_cameras(sims, renderers):
  sim = sims["block"]
  rc, _ = renderers["block"]
  states = take(
    sim.reset_batch(jax.random.split(jax.random.PRNGKey(0), 64)), slice(0, 3)
  )  # the envs tests' shape
  cams = jax.vmap(lambda k: sample_moving_pose(k, CameraConfig()))(
    jax.random.split(jax.random.PRNGKey(1), 2)
  )
  fn = jax.jit(jax.vmap(jax.vmap(lambda p, c: rc.render(p, c, 16, 16), (None, 0)), (0, None)))
  img = fn(GeomPoses.of(states.data), cams)
  assert img.rgb.shape == (3, 2, 16, 16, 3) and img.seg.shape == (3, 2, 16, 16)
  single = jax.jit(lambda p, c: rc.render(p, c, 16, 16))(
    GeomPoses.of(take(states.data, 1)), take(cams, 0)
  )
  np.testing.assert_allclose(img.rgb[1, 0], single.rgb, atol=1e-5)
  np.testing.assert_array_equal(img.seg[1, 0], single.seg)


def test_shadow_ray_darkens_some_pixels(sims):
  from kpnerf_jax.config import RenderConfig

  sim = sims["block"]
  state = sim.reset(jax.random.PRNGKey(0))
  cam = fixed_camera(sim.env)
  lit = raycaster(sim.env, RenderConfig(shadows=False)).render(
    GeomPoses.of(state.data), cam, 24, 24
  )
  shaded = raycaster(sim.env, RenderConfig(shadows=True)).render(
    GeomPoses.of(state.data), cam, 24, 24
  )
  diff = np.asarray(lit.rgb - shaded.rgb)
  assert diff.min() >= -1e-6 and (diff.max(axis=-1) > 0.05).mean() > 0.005
  np.testing.assert_array_equal(lit.seg, shaded.seg)


def test_hidden_geoms_vanish_as_in_mujoco_with_their_group_off(sims, renderers):
  import copy

  from kpnerf_jax import KpnerfError
  from kpnerf_jax.config import RenderConfig

  sim = sims["block"]
  names = ("arm", "hand", "finger")
  m = copy.deepcopy(sim.env.mj_model)
  ids = [m.geom(n).id for n in names]
  state = sim.reset(jax.random.PRNGKey(2))
  d = mujoco.MjData(m)
  d.qpos[:] = np.asarray(state.data.qpos)
  mujoco.mj_forward(m, d)
  cam = jax.tree.map(jnp.asarray, cam_lib.named_camera(m, d, "fixed"))
  rc = raycaster(sim.env, RenderConfig(hidden=names))
  img = jax.jit(lambda p, c: rc.render(p, c, SIZE, SIZE))(GeomPoses.of(state.data), cam)
  full = renderers["block"][1](GeomPoses.of(state.data), cam)
  seg, full_seg = np.asarray(img.seg), np.asarray(full.seg)
  assert np.isin(full_seg, ids).mean() > 0.005 and not np.isin(seg, ids).any()
  m.geom_group[ids] = 3  # a group MuJoCo's default scene option leaves out
  _, geom = _mujoco_images(m, d, "fixed", SIZE, mujoco.MjvOption())
  assert np.mean(seg == geom) >= 0.98, np.mean(seg == geom)
  # Their shadows go too: where both images show the same geom, none is darker without them.
  same = (seg == full_seg) & (seg >= 0)
  diff = np.asarray(img.rgb - full.rgb)[same]
  assert diff.min() >= -1e-6 and (diff.max(axis=-1) > 0.05).any()
  for bad in ("nope", ""):  # an empty name would pick whichever geom has none
    with pytest.raises(KpnerfError, match="cannot hide unknown geom"):
      raycaster(sim.env, RenderConfig(hidden=(bad,)))
