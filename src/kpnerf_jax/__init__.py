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
"""

from kpnerf_jax.config import DataConfig, EnvConfig, data_config, env_config
from kpnerf_jax.data.generate import generate
from kpnerf_jax.data.store import Dataset
from kpnerf_jax.data.store import load as load_dataset
from kpnerf_jax.envs import (Camera, Env, GeomPoses, Image, Raycaster, State, camera_matrices, raycaster,
                             make_env, sample_moving_pose)
from kpnerf_jax.errors import KpnerfError

__version__ = "0.1.0"

__all__ = ["Camera", "DataConfig", "Dataset", "Env", "EnvConfig", "GeomPoses", "Image",
           "KpnerfError", "Raycaster", "State", "camera_matrices", "raycaster", "data_config", "env_config",
           "generate", "load_dataset", "make_env", "sample_moving_pose"]
