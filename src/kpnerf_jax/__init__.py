"""kpnerf-jax: Keypoint-conditioned NeRF (KP-NeRF), keypoint dynamics and image-goal MPC in JAX.

The public API a notebook uses:

  Environments (pure, unbatched; vmap outside):
    env = make_env("block")                     # or "door"; preset "tiny" | "paper"
    state = env.reset(key); state = env.step(state, action)    # action in [-1, 1]^3
    goal = env.sample_goal(key, state); env.success(state, goal)
    goal_scene = env.goal_state(state, goal)    # render it for a goal image

  Renderer (mjx.ray per pixel, vmapped):
    rc = Raycaster(env.mj_model)
    img = rc.render(GeomPoses.of(state.data), camera, width, height)   # rgb, depth, seg
    K, c2w = camera_matrices(camera, width, height)

  Datasets:
    meta = generate(data_config("block", "tiny"), "data/block")
    ds = load_dataset("data/block"); ds["fixed_rgb"], ds.split("train")

  Scene models, dynamics, control (each a pure core with a host loop around it):
    train_render(render_config("kpnerf", "tiny"), "data/block", "runs/kp")
    evaluate_render("runs/kp", "data/block")              # PSNR, SSIM, keypoint binding
    train_dyn(dyn_config("tiny"), "runs/kp", "data/block_single", "runs/kp_dyn")
    evaluate_video("runs/kp", "runs/kp_dyn", "data/block", horizon=8)
    evaluate_mpc("block", "kpnerf", mpc_config("tiny"), "data/block_single", run="runs/kp", dyn="runs/kp_dyn")
    plan = cem(cost_fn, key, jnp.zeros((H, 3)), CEMConfig())   # any cost of an (H, 3) action plan

  Curves (every trainer's metrics rows are also TensorBoard events: tensorboard --logdir runs):
    plot_run("runs/kp")                         # runs/kp/curves.png, one panel per quantity
"""

from kpnerf_jax import _xla

_xla.use_small_cholesky_on_cpu()  # jaxlib 0.10's CPU LAPACK batches can deadlock (see _xla)

from kpnerf_jax.config import (
  CEMConfig,
  DataConfig,
  DynConfig,
  EnvConfig,
  MPCConfig,
  RenderTrainConfig,
  VAEConfig,
  data_config,
  dyn_config,
  env_config,
  mpc_config,
  render_config,
  vae_config,
)
from kpnerf_jax.control.cem import cem
from kpnerf_jax.control.mpc import evaluate_mpc
from kpnerf_jax.data.generate import ensure as ensure_dataset
from kpnerf_jax.data.generate import generate
from kpnerf_jax.data.store import Dataset
from kpnerf_jax.data.store import load as load_dataset
from kpnerf_jax.envs import (
  Camera,
  Env,
  GeomPoses,
  Image,
  Raycaster,
  State,
  camera_matrices,
  raycaster,
  make_env,
  sample_moving_pose,
)
from kpnerf_jax.errors import KpnerfError
from kpnerf_jax.eval.curves import plot_run
from kpnerf_jax.eval.render_eval import evaluate_render
from kpnerf_jax.eval.video import evaluate_video
from kpnerf_jax.train.dynamics import encode_dataset, load_dyn, train_dyn
from kpnerf_jax.train.render import load_run, train_render
from kpnerf_jax.train.vae import load_vae, train_vae

__version__ = "0.1.0"

__all__ = [
  "CEMConfig",
  "Camera",
  "DataConfig",
  "Dataset",
  "DynConfig",
  "Env",
  "EnvConfig",
  "GeomPoses",
  "Image",
  "KpnerfError",
  "MPCConfig",
  "Raycaster",
  "RenderTrainConfig",
  "State",
  "VAEConfig",
  "camera_matrices",
  "cem",
  "data_config",
  "dyn_config",
  "encode_dataset",
  "ensure_dataset",
  "env_config",
  "evaluate_mpc",
  "evaluate_render",
  "evaluate_video",
  "generate",
  "load_dataset",
  "load_dyn",
  "load_run",
  "load_vae",
  "make_env",
  "mpc_config",
  "plot_run",
  "raycaster",
  "render_config",
  "sample_moving_pose",
  "train_dyn",
  "train_render",
  "train_vae",
  "vae_config",
]
