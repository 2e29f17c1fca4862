"""Camera images of a batch of worlds from MJX-warp's batch ray-tracing renderer, as LIBERO's policy sees them.

LIBERO's evaluation reads robosuite's `agentview_image` / `robot0_eye_in_hand_image` observations
(OpenGL row order: bottom row first) and flips them 180 degrees (`img[::-1, ::-1]`) before the policy.
MJX-warp renders top row first, so robosuite's observation is `upright[::-1]` and the policy image is
`upright[::-1][::-1, ::-1]`. `CameraRenderer.render` returns exactly that (or robosuite's raw
observation with `protocol_flip=False`).

Scene content follows robosuite's offscreen renderer: geom groups 1 and 2 (visual meshes; the
group-0 collision geoms are hidden, as robosuite's `vopt.geomgroup[0] = 0` hides them), textures on.

The warp render context fixes the number of worlds when it is created, so `render` takes the whole
batch of `mjx.Data` (leading axis = num_worlds) and must not be vmapped; inside a jitted
`lax.scan`, call it on the batch after `vmap(env.step)`.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

# robosuite's offscreen render context hides group 0 (collision geoms).
VISUAL_GEOM_GROUPS = (1, 2)


class CameraRenderer:
    """RGB images of named cameras for a fixed batch of worlds.

    mj_model: the scene's mujoco.MjModel; mx: its mjx.Model (impl='warp');
    num_worlds: B, the leading axis of every Data given to `render`; image_size: H = W in pixels.
    """

    def __init__(self, mj_model, mx, num_worlds: int, image_size: int,
                 cameras: Sequence[str] = ("agentview", "robot0_eye_in_hand"), protocol_flip: bool = True,
                 use_shadows: bool = False):
        import mujoco

        if int(image_size) < 1:
            raise ValueError(f"image_size must be a positive pixel count, got {image_size}")
        if int(num_worlds) < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        names = [mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(mj_model.ncam)]
        missing = [c for c in cameras if c not in names]
        if missing or not cameras:
            raise ValueError(f"cameras {list(cameras)}: {missing or 'none given'} not in the scene; "
                             f"the scene's cameras are {names}")
        self.mx = mx
        self.num_worlds, self.image_size = int(num_worlds), int(image_size)
        self.cameras, self.protocol_flip = tuple(cameras), bool(protocol_flip)
        self.context = mjx.create_render_context(
            mj_model, nworld=self.num_worlds, cam_res=(self.image_size, self.image_size), render_rgb=True,
            render_depth=False, render_seg=False, use_textures=True, use_shadows=use_shadows,
            enabled_geom_groups=list(VISUAL_GEOM_GROUPS), cam_active=list(self.cameras))
        self._pytree = self.context.pytree()
        from mujoco.mjx.warp import render_context

        warp_context = render_context.get(self._pytree)
        # with cam_active given, the packed buffer holds the active cameras in the order listed
        self._rgb_offsets = [int(a) for a in warp_context.rgb_adr.numpy()]
        resolutions = warp_context.cam_res.numpy()
        if len(self._rgb_offsets) != len(self.cameras) or not all(
                tuple(int(v) for v in r) == (self.image_size, self.image_size) for r in resolutions):
            raise RuntimeError(f"MJX render context has offsets {self._rgb_offsets} and resolutions "
                               f"{resolutions.tolist()} for cameras {self.cameras}; expected one "
                               f"{self.image_size}x{self.image_size} image each")

    def render(self, data: mjx.Data) -> jnp.ndarray:
        """data: batched mjx.Data, leading axis num_worlds, kinematics current (forwarded); with
        num_worlds == 1 also a single unbatched Data.

        Returns uint8 [num_worlds, n_cameras, H, W, 3] ([n_cameras, H, W, 3] for unbatched data),
        cameras in `self.cameras` order, flipped as LIBERO's evaluation flips robosuite's
        observations (see module docstring). Jittable.
        """
        batch = data.qpos.shape[:-1]
        if batch == () and self.num_worlds == 1:
            data = mjx.refit_bvh(self.mx, data, self._pytree)
            packed, _, _ = mjx.render(self.mx, data, self._pytree)
            return self._images(packed.reshape(1, -1))[0]  # (nworld=1, pixels)
        if batch != (self.num_worlds,):
            raise ValueError(f"render takes the whole batch: data.qpos has batch shape {batch}, but the render "
                             f"context was created for ({self.num_worlds},) worlds; build the env with "
                             f"num_worlds={batch[0] if batch else 1} (and vmap step, not render)")
        data = jax.vmap(mjx.refit_bvh, in_axes=(None, 0, None))(self.mx, data, self._pytree)
        packed, _, _ = jax.vmap(mjx.render, in_axes=(None, 0, None))(self.mx, data, self._pytree)
        return self._images(packed)

    def _images(self, packed: jnp.ndarray) -> jnp.ndarray:
        """packed (B, total_pixels) uint32 0xAARRGGBB -> uint8 (B, n_cameras, H, W, 3), flipped."""
        n = self.image_size * self.image_size
        images = []
        for offset in self._rgb_offsets:
            pixels = jax.lax.dynamic_slice_in_dim(packed, offset, n, axis=1)  # (B, H*W)
            rgb = jnp.stack([(pixels >> 16) & 0xFF, (pixels >> 8) & 0xFF, pixels & 0xFF], axis=-1)
            images.append(rgb.astype(jnp.uint8).reshape(-1, self.image_size, self.image_size, 3))
        upright = jnp.stack(images, axis=1)  # (B, C, H, W, 3), top row first
        robosuite_obs = upright[:, :, ::-1]  # OpenGL row order, as robosuite returns camera observations
        return robosuite_obs[:, :, ::-1, ::-1] if self.protocol_flip else robosuite_obs
