"""MuJoCo's two-phase step (mj_step1 / mj_step2) for MJX-warp data, as JAX functions.

Why: a robosuite substep is forward -> controller -> mj_step, and mj_step runs a full forward again
(collision, constraint build, solve) before integrating. The controller (OSC) reads only position
and velocity stage quantities (site pose, jacobians, mass matrix, qfrc_bias), so the same substep is
`step1` (kinematics, collision, constraints, mass matrix and its factorisation, bias forces,
sensors of position/velocity) -> set ctrl -> `step2` (actuation, smooth acceleration, constraint
solve, integration), with one constraint pipeline per substep instead of two.

MJX exposes only `forward` and `step` of mujoco_warp as JAX FFI calls (mujoco/mjx/warp/forward.py,
generated). Its `_step_shim` takes every mujoco_warp Data field as an aliased in/out buffer and
ends in `mjwarp.step(_m, _d)`. We clone that function with `types.FunctionType` under a copy of
its module globals in which `mjwarp` is a namespace whose `.step` is mujoco_warp's `step1` (or
`step2`), and clone `_step_jax_impl` so it wraps the new shim; every Data field stays an in/out
buffer, so fields a phase does not write keep their values. The FFI registries
(`ffi.jax_callable_variadic_tuple`, `warp.jax_callable`) key on the shim function object, so each
phase gets its own target. vmap goes through the same `custom_vmap` + `ffi.marshal_custom_vmap`
plumbing as `mjx.step`.

Equivalence with forward + step (mujoco_warp `_src/forward.py`): `forward` runs
fwd_position(factorize=False) and factorises M in fwd_acceleration(factorize=True); `step1` runs
fwd_position(factorize=True) and `step2` fwd_acceleration(factorize=False), which solves with that
qLD: one factorisation either way, and M (crb) is valid after step1 for the controller. The solver
warm start (qacc_warmstart) is written only when integrating, so the extra forward of the old path
does not change it. With sleep enabled, `forward` first wakes the trees a user change disturbed
(`sleep.wake`, then `sleep.update_sleep`) and `step1` does not, so our step1 phase runs those two first;
in a rollout they change nothing (only a reset or an edit of qvel or applied forces disturbs a sleeping
tree), so the phases still match forward + step. Refused by `unsupported_reason`: RK4 models, which
`step2` integrates with Euler.

Checked against mujoco / mujoco-mjx 3.17.0 (warp-lang 1.18.0). Relies on private names of
mujoco.mjx.warp.forward (`_step_shim.__wrapped__`, `_step_jax_impl`, the global `mjwarp`) and of
mujoco.mjx.warp.ffi (`marshal_jax_warp_callable`, `marshal_custom_vmap`); if they are missing,
`available()` is False, `step1`/`step2` raise naming the installed mujoco version, and `Env` falls
back to forward + step.
"""
from __future__ import annotations

import types

import mujoco

MUJOCO_VERSION = mujoco.__version__
CHECKED_VERSIONS = ("3.17.0",)

_IMPORT_ERROR: str | None = None


def _clone(fn, globals_update: dict, name: str):
    """`fn` with the same code, defaults and annotations under a copy of its globals, updated."""
    g = dict(fn.__globals__)
    g.update(globals_update)
    new = types.FunctionType(fn.__code__, g, name, fn.__defaults__, fn.__closure__)
    new.__kwdefaults__ = fn.__kwdefaults__
    new.__annotations__ = dict(fn.__annotations__)
    new.__qualname__ = name
    new.__doc__ = fn.__doc__
    return new


def _build():
    import jax
    from mujoco.mjx.warp import ffi
    from mujoco.mjx.warp import forward as mjxw_forward
    import mujoco.mjx.third_party.mujoco_warp as mjwarp

    shim = mjxw_forward._step_shim
    raw_shim = getattr(shim, "__wrapped__", None)
    impl = mjxw_forward._step_jax_impl
    if raw_shim is None or "mjwarp" not in raw_shim.__code__.co_names or "mjwarp" not in raw_shim.__globals__:
        raise AttributeError("mujoco.mjx.warp.forward._step_shim is no longer a wrapped function calling mjwarp.step")
    if "_step_shim" not in impl.__code__.co_names:
        raise AttributeError("mujoco.mjx.warp.forward._step_jax_impl no longer calls _step_shim")
    for fn in ("step1", "step2"):
        if not callable(getattr(mjwarp, fn, None)):
            raise AttributeError(f"mujoco_warp has no {fn}")
    from mujoco.mjx.third_party.mujoco_warp._src import sleep as mjw_sleep
    from mujoco.mjx.third_party.mujoco_warp._src.types import DisableBit, EnableBit

    def step1_waking(m, d):
        # what forward does before its position stage and step1 does not (module docstring)
        if m.opt.enableflags & EnableBit.SLEEP and not m.opt.disableflags & DisableBit.ISLAND:
            mjw_sleep.wake(m, d)
            mjw_sleep.update_sleep(m, d)
        mjwarp.step1(m, d)

    phases = {"step1": step1_waking, "step2": mjwarp.step2}

    def make(phase: str):
        proxy = types.SimpleNamespace(step=phases[phase])
        new_shim = ffi.format_args_for_warp(_clone(raw_shim, {"mjwarp": proxy}, f"_{phase}_shim"))
        new_impl = _clone(impl, {"_step_shim": new_shim}, f"_{phase}_jax_impl")

        @jax.custom_batching.custom_vmap
        @ffi.marshal_jax_warp_callable
        def run(m, d):
            return new_impl(m, d)

        @run.def_vmap
        @ffi.marshal_custom_vmap
        def run_vmap(unused_axis_size, is_batched, m, d):
            return run(m, d), is_batched[1]

        return run

    return make("step1"), make("step2")


try:
    _step1_ffi, _step2_ffi = _build()
except (ImportError, AttributeError, TypeError) as e:  # private MJX-warp layout changed, or no warp
    _IMPORT_ERROR = f"{type(e).__name__}: {e}"
    _step1_ffi = _step2_ffi = None


def available() -> bool:
    """True if the MJX-warp step1/step2 bridge could be built for the installed mujoco."""
    return _IMPORT_ERROR is None


def unavailable_reason() -> str | None:
    """Why the bridge is unavailable (None if it is available)."""
    if _IMPORT_ERROR is None:
        return None
    return (f"svla_jax.sim.split_step: cannot build MJX-warp step1/step2 on mujoco {MUJOCO_VERSION} "
            f"(checked against {', '.join(CHECKED_VERSIONS)}): {_IMPORT_ERROR}")


def unsupported_reason(mj_model) -> str | None:
    """Why step1 -> ctrl -> step2 would differ from forward -> ctrl -> step for this model, or None."""
    opt = mj_model.opt
    if opt.integrator == mujoco.mjtIntegrator.mjINT_RK4:
        return "RK4 integrator (mujoco_warp's step2 integrates it with Euler)"
    return None


def _check():
    if _IMPORT_ERROR is not None:
        raise RuntimeError(unavailable_reason())


def step1(m, d):
    """mj_step1 on MJX-warp data: position and velocity stages at d.qpos / d.qvel (vmappable)."""
    _check()
    return _step1_ffi(m, d)


def step2(m, d):
    """mj_step2 on MJX-warp data after step1 and setting d.ctrl: actuation, acceleration, constraint
    solve, integration (vmappable)."""
    _check()
    return _step2_ffi(m, d)
