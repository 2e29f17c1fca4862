"""LIBERO episodes of many worlds in one jitted program: physics, rendering, policy, success checks.

    run = make_rollout(env, act, protocol)           # env: svla_jax.sim.Env built with num_worlds=W
    out = run(params, init_indices)                  # jit(...)(params, int32 [W]) -> RolloutOutput

The protocol (SPEC section 4): `wait_steps` control steps of [0, 0, 0, 0, 0, 0, -1] (the objects settle),
then up to `max_steps` control steps in which the policy is queried every `exec_steps` steps and its chunk
executed open loop. A world succeeds at the first control step whose end state satisfies the task's BDDL
goal, checked after every step; LIBERO ends that episode there, so success is latched (what the world does
afterwards, while the others finish, is not counted).

Layout: `lax.scan` over policy queries, each `env.render` + the policy on the whole batch, then an inner
`lax.scan` over the chunk of `vmap(env.step)`; never vmap over scan (MJX-warp's renderer and contact
buffer take the whole batch). `params` is an argument of the jitted function, not a constant.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

WAIT_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)  # LIBERO's no-op with the gripper open


@dataclasses.dataclass(frozen=True)
class Protocol:
    max_steps: int  # control steps after the wait (SPEC section 4: spatial 220, object 280, goal 300, 10 520)
    exec_steps: int  # chunk steps executed per policy query (the whole chunk, K, in the protocol)
    wait_steps: int = 10
    video_worlds: int | tuple[int, ...] = 0  # agentview frames at every policy query, for the report: of
    # the first N worlds, or of the worlds listed (one program over several tasks records each task's first)

    @property
    def num_queries(self) -> int:
        return math.ceil(self.max_steps / self.exec_steps)


class RolloutOutput(NamedTuple):
    success: jax.Array  # bool [W]
    success_step: jax.Array  # int32 [W]: control steps (after the wait) to success, -1 if never
    final_frames: jax.Array  # uint8 [W, H, W, 3]: agentview at each world's success (or at the end)
    video: jax.Array  # uint8 [queries, len(video worlds), H, W, 3]: agentview at every policy query
    bad_action: jax.Array  # bool [W]: the policy produced a non-finite action
    buffer_overflow: jax.Array  # bool [W]: the world outgrew its constraint or contact buffer (Env.buffer_overflow)


def make_rollout(env, act: Callable, protocol: Protocol, progress: Callable[[int], None] | None = None,
                 prepare: Callable | None = None) -> Callable:
    """jit-compiled (params, init_indices int32 [W]) -> RolloutOutput. `progress(query_index)` is called
    from the device after each policy query (a host callback; None for none). `prepare(params, W)`, if
    given, runs once before the first query and its result is passed to every `act(params, images,
    proprio, context)` (policy_io.make_instruction_fn: the instruction, encoded once per rollout)."""
    if protocol.exec_steps < 1:
        raise ValueError(f"exec_steps must be >= 1, got {protocol.exec_steps}")
    if protocol.max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {protocol.max_steps}")
    env.renderer()  # builds the render context (BVHs, textures) outside the trace
    # jitted, so that each is traced once although called in two places (the wait and the chunk scans; each
    # query and the end): a jitted function's trace is reused for the same input types, and XLA inlines the
    # calls. That took 2 s off the 6 s trace of a short rollout on the CPU (docs/BENCHMARKS.md, "Evaluation").
    step_batch = jax.jit(jax.vmap(env.step))
    render = jax.jit(env.render)
    wait_action = jnp.asarray(WAIT_ACTION, jnp.float32)
    if isinstance(protocol.video_worlds, int):
        video_ids = tuple(range(min(protocol.video_worlds, env.num_worlds)))
    else:
        video_ids = tuple(protocol.video_worlds)
        if any(not 0 <= w < env.num_worlds for w in video_ids):
            raise ValueError(f"video_worlds {video_ids} are not all worlds of the env's {env.num_worlds}")
    video_ids = np.asarray(video_ids, np.int32)

    def run(params, init_indices):
        worlds = init_indices.shape[0]
        if worlds != env.num_worlds:
            raise ValueError(f"{worlds} initial states for an env built with num_worlds={env.num_worlds}")
        states = jax.vmap(env.reset)(init_indices)
        context = prepare(params, worlds) if prepare is not None else None
        states, _ = jax.lax.scan(
            lambda s, _: (step_batch(s, jnp.broadcast_to(wait_action, (worlds, 7))), None), states, None,
            length=protocol.wait_steps)

        def query(carry, query_index):
            states, success, success_step, final_frames, framed = carry
            images = render(states)  # [W, V, R, R, 3], policy orientation
            proprio = jax.vmap(env.observe)(states)["proprio"]
            chunk = (act(params, images, proprio) if prepare is None  # [W, K, 7]
                     else act(params, images, proprio, context))
            # the frame after the chunk in which a world succeeded is its final frame (`framed`: the
            # world had succeeded before the previous chunk, so its frame is already set)
            final_frames = jnp.where(framed[:, None, None, None], final_frames, images[:, 0])
            framed = success

            def control(inner, k):
                states, success, success_step = inner
                t = query_index * protocol.exec_steps + k
                states = step_batch(states, chunk[:, k])
                now = env.success(states) & (t < protocol.max_steps) & ~success
                return (states, success | now, jnp.where(now, t + 1, success_step)), None

            (states, success, success_step), _ = jax.lax.scan(
                control, (states, success, success_step), jnp.arange(protocol.exec_steps))
            if progress is not None:
                jax.debug.callback(progress, query_index)
            return (states, success, success_step, final_frames, framed), images[video_ids, 0]

        size = env.image_size
        carry = (states, jnp.zeros(worlds, bool), jnp.full(worlds, -1, jnp.int32),
                 jnp.zeros((worlds, size, size, 3), jnp.uint8), jnp.zeros(worlds, bool))
        (states, success, success_step, final_frames, framed), video = jax.lax.scan(
            query, carry, jnp.arange(protocol.num_queries))
        final_frames = jnp.where(framed[:, None, None, None], final_frames, render(states)[:, 0])
        return RolloutOutput(success, success_step, final_frames, video, states.bad_action,
                             env.buffer_overflow(states))

    return jax.jit(run)
