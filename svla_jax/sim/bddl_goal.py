"""LIBERO's BDDL goal predicates, compiled once from the live LIBERO scene and evaluated in JAX.

`compile_goal(env)` turns a task's goal (a conjunction from its BDDL file, as LIBERO parsed it)
into a JSON-able list of clauses that name only model indices and numbers. `goal_satisfied`
evaluates them on MJX data, batched or not. The clause semantics are LIBERO's
(libero/envs/object_states/base_object_states.py, objects/site_object.py):

- On(a, b), b an object: b.z <= a.z, b and a in contact, |xy(a) - xy(b)| < 0.03.
- On(a, s), s a site region with `under`: size_z - 0.005 < (R_s (a - s))_z < size_z + 0.10 and
  |(R_s (a - s))_xy| < size_xy, and (if the site has a parent object) parent and a in contact.
- In(a, s), s a site region: a's body position strictly inside s.pos +- |R_s size|, the lower z
  bound lowered by 0.01.
- Open / TurnOn: any of the object's joints past its open / turn-on threshold.
- Close / TurnOff: all of the object's joints past its close / turn-off threshold.

Joint thresholds and comparison directions differ per LIBERO object class; they are read off the
class's own is_open / is_close / turn_on / turn_off by probing, and checked on a grid.
"""
from __future__ import annotations

import operator

import jax.numpy as jnp
import numpy as np

_COMPARATORS = {"<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge}
_JNP_COMPARATORS = {"<": jnp.less, "<=": jnp.less_equal, ">": jnp.greater, ">=": jnp.greater_equal}
_ON_OBJECT_XY_TOLERANCE = 0.03
_UNDER_Z_SLACK, _UNDER_OBJECT_HEIGHT = 0.005, 0.10
_IN_BOX_Z_SLACK = 0.01


# ----------------------------------------------------------------------------- compile (build time)

def _geom_ids(sim, mujoco_object) -> list[int]:
    return sorted(int(sim.model.geom_name2id(name)) for name in mujoco_object.contact_geoms)


def _numbers(tree) -> list[float]:
    if isinstance(tree, dict):
        return [x for v in tree.values() for x in _numbers(v)]
    if isinstance(tree, (list, tuple)):
        return [x for v in tree for x in _numbers(v)]
    return [float(tree)] if isinstance(tree, (int, float)) and not isinstance(tree, bool) else []


def _threshold_rule(fn, object_properties) -> tuple[float, str]:
    """(threshold, comparator) with fn(q) == q <comparator> threshold, probed from LIBERO's method."""
    candidates = sorted(set(_numbers(object_properties.get("articulation", {}))))
    grid = np.linspace(-3.2, 3.2, 641)
    for threshold in candidates:
        probe = np.concatenate([grid, [threshold, threshold - 1e-6, threshold + 1e-6]])
        for name, op in _COMPARATORS.items():
            if all(bool(fn(q)) == op(q, threshold) for q in probe):
                return float(threshold), name
    raise ValueError(f"could not express {fn.__qualname__} as a joint threshold (candidates {candidates})")


def _joint_clause(env, state, kind: str) -> dict:
    """Clause for Open/Close/TurnOn/TurnOff on an object or a site region of an articulated object."""
    from libero.libero.envs.object_states.base_object_states import SiteObjectState

    sim = env.sim
    if isinstance(state, SiteObjectState):
        joints = env.object_sites_dict[state.object_name].joints
        owner = env.get_object(state.parent_name)
    else:
        owner = env.get_object(state.object_name)
        joints = owner.joints
    method = getattr(owner, {"open": "is_open", "close": "is_close", "turnon": "turn_on", "turnoff": "turn_off"}[kind])
    threshold, comparator = _threshold_rule(method, owner.object_properties)
    return {
        "kind": kind,
        "qpos_adr": [int(sim.model.get_joint_qpos_addr(j)) for j in joints],
        "threshold": threshold,
        "comparator": comparator,
        "reduce": "any" if kind in ("open", "turnon") else "all",
    }


def _site_fields(env, state) -> dict:
    site = env.object_sites_dict[state.object_name]
    return {"site_id": int(env.sim.model.site_name2id(state.object_name)), "size": [float(x) for x in site.size]}


def _clause(env, predicate: list[str]) -> dict:
    from libero.libero.envs.object_states.base_object_states import ObjectState, SiteObjectState

    name, *args = [p.lower() for p in predicate]
    states = [env.object_states_dict[a] for a in args]
    sim = env.sim
    if name in ("open", "close", "turnon", "turnoff") and len(states) == 1:
        return _joint_clause(env, states[0], name)
    if name in ("on", "in") and len(states) == 2 and isinstance(states[0], ObjectState):
        top, base = states
        body = int(env.obj_body_id[top.object_name])
        if name == "on" and isinstance(base, ObjectState):
            return {"kind": "on_object", "body": body, "base_body": int(env.obj_body_id[base.object_name]),
                    "contact": [_geom_ids(sim, env.get_object(base.object_name)),
                                _geom_ids(sim, env.get_object(top.object_name))]}
        if name == "on" and isinstance(base, SiteObjectState):
            site = env.object_sites_dict[base.object_name]
            if not hasattr(site, "under"):
                return {"kind": "true"}
            parent = env.get_object(base.parent_name)
            contact = None if parent is None else [_geom_ids(sim, parent), _geom_ids(sim, env.get_object(top.object_name))]
            return {"kind": "on_site", "body": body, "contact": contact, **_site_fields(env, base)}
        if name == "in" and isinstance(base, SiteObjectState):
            return {"kind": "in_site", "body": body, **_site_fields(env, base)}
    raise ValueError(f"BDDL goal predicate {predicate} is not one the LIBERO suites use; supported: "
                     "On(object, object|site), In(object, site), Open, Close, TurnOn, TurnOff")


def compile_goal(env) -> list[dict]:
    """The task's goal conjunction as clauses; `env` is LIBERO's robosuite env (`ControlEnv.env`)."""
    return [_clause(env, list(state)) for state in env.parsed_problem["goal_state"]]


# ----------------------------------------------------------------------------- evaluate (JAX)

def _contact_pairs(data, pairs: list[list[list[int]]], ngeom: int, nworld: int) -> jnp.ndarray:
    """(nworld, len(pairs)) bool: any active contact between geom set A and geom set B of each pair.

    MJX-warp keeps one contact buffer for all worlds (contact__worldid says whose), so this runs on
    the whole batch, outside vmap.
    """
    impl = data._impl
    geom = impl.contact__geom  # (naconmax, 2)
    world = impl.contact__worldid  # (naconmax,)
    active = jnp.arange(geom.shape[0]) < jnp.reshape(impl.nacon, (-1,))[0]
    masks = np.zeros((len(pairs), 2, ngeom), bool)
    for k, (a, b) in enumerate(pairs):
        masks[k, 0, a] = True
        masks[k, 1, b] = True
    masks = jnp.asarray(masks)
    g1, g2 = geom[:, 0], geom[:, 1]
    hit = (masks[:, 0, g1] & masks[:, 1, g2]) | (masks[:, 0, g2] & masks[:, 1, g1])  # (pairs, naconmax)
    hit = hit & active[None]
    per_world = jnp.zeros((nworld, len(pairs)), bool)
    return per_world.at[jnp.clip(world, 0, nworld - 1)].max(hit.T)


def clause_values(clauses: list[dict], data, ngeom: int) -> jnp.ndarray:
    """(..., n_clauses) bool per clause on MJX data `data` with optional leading batch dims."""
    batch_shape = data.qpos.shape[:-1]
    nworld = int(np.prod(batch_shape)) if batch_shape else 1
    flat = lambda x, tail: jnp.reshape(x, (nworld,) + tail)  # noqa: E731
    qpos = flat(data.qpos, data.qpos.shape[-1:])
    xpos = flat(data.xpos, data.xpos.shape[-2:])
    site_xpos = flat(data.site_xpos, data.site_xpos.shape[-2:])
    site_xmat = flat(data.site_xmat, data.site_xmat.shape[-3:])

    pairs = [c["contact"] for c in clauses if c.get("contact")]
    contact = _contact_pairs(data, pairs, ngeom, nworld) if pairs else None
    values, pair_index = [], 0
    for c in clauses:
        kind = c["kind"]
        if kind == "true":
            v = jnp.ones((nworld,), bool)
        elif kind in ("open", "close", "turnon", "turnoff"):
            past = _JNP_COMPARATORS[c["comparator"]](qpos[:, c["qpos_adr"]], c["threshold"])
            v = jnp.any(past, -1) if c["reduce"] == "any" else jnp.all(past, -1)
        elif kind == "on_object":
            top, base = xpos[:, c["body"]], xpos[:, c["base_body"]]
            v = (base[:, 2] <= top[:, 2]) & (jnp.linalg.norm(top[:, :2] - base[:, :2], axis=-1) < _ON_OBJECT_XY_TOLERANCE)
            v = v & contact[:, pair_index]
            pair_index += 1
        elif kind == "on_site":
            size = jnp.asarray(c["size"])
            rel = jnp.einsum("wij,wj->wi", site_xmat[:, c["site_id"]], xpos[:, c["body"]] - site_xpos[:, c["site_id"]])
            v = ((size[2] - _UNDER_Z_SLACK < rel[:, 2]) & (rel[:, 2] < size[2] + _UNDER_OBJECT_HEIGHT)
                 & jnp.all(jnp.abs(rel[:, :2]) < size[:2], -1))
            if c["contact"]:
                v = v & contact[:, pair_index]
                pair_index += 1
        elif kind == "in_site":
            half = jnp.abs(jnp.einsum("wij,j->wi", site_xmat[:, c["site_id"]], jnp.asarray(c["size"])))
            center, p = site_xpos[:, c["site_id"]], xpos[:, c["body"]]
            lower = (center - half).at[:, 2].add(-_IN_BOX_Z_SLACK)
            v = jnp.all(p > lower, -1) & jnp.all(p < center + half, -1)
        else:
            raise ValueError(f"unknown goal clause kind {kind!r}; rebuild the scene cache")
        values.append(v)
    return jnp.reshape(jnp.stack(values, -1), batch_shape + (len(clauses),))


def goal_satisfied(clauses: list[dict], data, ngeom: int) -> jnp.ndarray:
    """(...) bool: the task's goal conjunction holds."""
    return jnp.all(clause_values(clauses, data, ngeom), -1)
