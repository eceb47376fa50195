"""The Meta-World environment shared by the recorder and the evaluation: lerobot's own `MetaworldEnv`.

`MetaworldSim` subclasses lerobot 0.4.4's `lerobot.envs.metaworld.MetaworldEnv` and changes only:

- the render size (lerobot always renders 480 x 480; the camera, its placement and the flip stay
  lerobot's code),
- seeded resets: `reset(seed=s)` draws the task's initial object and goal positions from a
  generator seeded with `s` (lerobot's env ignores the seed and draws from numpy's global RNG),
- the OpenGL context is made current before every render (with several envs in one process,
  OSMesa otherwise renders black frames once another env's context is freed),
- `render_gripper()`: the gripper-mounted `gripperPOV` view, for the recorder's second camera.
"""

from __future__ import annotations

import os

if "MUJOCO_GL" not in os.environ:  # must be set before mujoco is imported
    import torch

    os.environ["MUJOCO_GL"] = "egl" if torch.cuda.is_available() else "osmesa"

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from lerobot.envs.metaworld import MetaworldEnv  # noqa: E402
from lerobot.utils.constants import OBS_IMAGE, OBS_STATE  # noqa: E402

from phrvla.errors import PhrvlaError  # noqa: E402
from phrvla.metaworld import TASK_DESCRIPTIONS, TIERS, resolve_tasks, tier_of  # noqa: E402, F401  (re-exported)

IMAGE_KEY = OBS_IMAGE  # "observation.image": the corner2 view, the policy's camera in lerobot-eval
STATE_KEY = OBS_STATE  # "observation.state": agent_pos, the first 4 entries of the raw observation
GRIPPER_KEY = "observation.images.gripper"  # gripperPOV: a source of targets only, not a policy input
GRIPPER_CAMERA = "gripperPOV"
MAX_STEPS = 500  # Meta-World's max_path_length: stepping further raises inside metaworld
TIER_NAMES = {"easy": "Easy", "medium": "Medium", "hard": "Hard", "very_hard": "Very Hard"}


RECORD_MIN_SIZE = 32  # lerobot's AV1 encoder (SVT-AV1) crashed on 16-24 px videos (measured, session 19)


def check_image_size(image_size: int, low: int = 16) -> None:
    """`low`: 16 for rendering alone, `RECORD_MIN_SIZE` for frames that are encoded to video."""
    if not low <= image_size <= 480:  # 480: lerobot's size, and the height of Meta-World's offscreen buffer
        why = " (the video encoder fails on smaller frames)" if low > 16 else ""
        raise PhrvlaError(f"--image-size {image_size} is out of range; use {low} to 480 pixels{why} (lerobot uses 480)")


def check_seed(seed: int) -> None:
    """gymnasium refuses a negative reset seed, and lerobot's `set_seed` (numpy's) one of 2^32 or more."""
    if not 0 <= seed < 2**32:
        raise PhrvlaError(f"--seed {seed} is out of range; use 0 to 2^32 - 1 (numpy's and gymnasium's seeds)")


def check_max_steps(max_steps: int) -> None:
    if not 1 <= max_steps <= MAX_STEPS:
        raise PhrvlaError(f"--max-steps {max_steps} is out of range; use 1 to {MAX_STEPS} (Meta-World's episode limit)")


class MetaworldSim(MetaworldEnv):
    """lerobot's `MetaworldEnv` (`pixels_agent_pos`, corner2) at `image_size`, with seeded resets.

    Args:
        task: a Meta-World task name, e.g. "reach-v3".
        image_size: render height and width in pixels (lerobot: 480).
        max_steps: episode limit read by lerobot's rollout (`_max_episode_steps`).
    """

    def __init__(self, task: str, *, image_size: int = 480, max_steps: int = MAX_STEPS):
        super().__init__(
            task=task, obs_type="pixels_agent_pos", observation_width=image_size, observation_height=image_size
        )
        inner, renderer = self._env, self._env.mujoco_renderer
        if renderer._viewers:
            raise RuntimeError("Meta-World rendered before its size was set")  # would keep 480 x 480
        inner.width = inner.height = renderer.width = renderer.height = image_size
        self._max_episode_steps = max_steps
        self._gripper_id = mujoco.mj_name2id(inner.model, mujoco.mjtObj.mjOBJ_CAMERA, GRIPPER_CAMERA)
        self.raw_obs: np.ndarray | None = None  # the latest raw 39-dim observation (the expert policy's input)

    def _viewer(self):
        viewer = self._env.mujoco_renderer._get_viewer("rgb_array")
        viewer.make_context_current()
        return viewer

    def _format_raw_obs(self, raw_obs: np.ndarray):
        self.raw_obs = raw_obs
        self._viewer()
        return super()._format_raw_obs(raw_obs)  # lerobot's render, flip and agent_pos

    def render(self) -> np.ndarray:
        self._viewer()
        return super().render()

    def render_gripper(self) -> np.ndarray:
        """The gripperPOV view (H, W, 3) uint8, as MuJoCo renders it (not flipped)."""
        return self._viewer().render("rgb_array", camera_id=self._gripper_id).copy()

    def close(self):
        super().close()
        renderer = self._env.mujoco_renderer
        renderer._viewers.clear()  # free the GL contexts now, not at interpreter exit (noisy tracebacks)
        renderer.viewer = None

    def reset(self, seed: int | None = None, **kwargs):
        if seed is not None:
            self._env.seeded_rand_vec = True  # Meta-World then draws the reset from its own np_random
            self._env.seed(seed)
        return super().reset(seed=seed, **kwargs)


def make_env(task: str, *, image_size: int = 480, max_steps: int = MAX_STEPS) -> MetaworldSim:
    """One Meta-World environment as the recorder and the evaluation use it."""
    return MetaworldSim(task, image_size=image_size, max_steps=max_steps)
