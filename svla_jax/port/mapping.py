"""Declarative key mappings (maxtext-style): source key template -> Flax path template + transform.

A table is a tuple of `Rule`s and `Ignore`s. Templates use `{name}` fields: `{i}`, `{j}` match a
layer index (digits), any other field a word (`[A-Za-z0-9_]+`). A rule may read several source
keys (fusing q/k/v) and write several Flax paths (splitting an in_proj); its FIRST source template
triggers it, the others are its companions and must be present.

`plan` checks a whole checkpoint against a table before any tensor is read: every source key is
consumed by exactly one rule or intentionally ignored, and every Flax leaf the model expects is
produced, with its shape (shapes are propagated through the transforms abstractly). `apply` then
reads the tensors one rule at a time. `export` runs the inverse transforms (Flax -> PyTorch layout).
"""
from __future__ import annotations

import dataclasses
import re
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

# ---- transforms --------------------------------------------------------------------------------
# A transform maps source arrays (PyTorch layout) to target arrays (Flax layout) with array ops from
# `xp` (numpy for real tensors, jax.numpy for shape propagation). `inverse` maps back, or is None.


@dataclasses.dataclass(frozen=True)
class Transform:
    name: str
    forward: Callable  # (xp, *sources) -> tuple of targets
    inverse: Callable | None = None  # (xp, *targets) -> tuple of sources

    def __repr__(self):
        return self.name


def _one(fn):
    return lambda xp, *arrays: (fn(xp, *arrays),)


IDENTITY = Transform("identity", _one(lambda xp, a: a), _one(lambda xp, a: a))
# torch Linear weight [out, in] -> Flax kernel [in, out]
LINEAR = Transform("transpose", _one(lambda xp, w: xp.transpose(w)), _one(lambda xp, k: xp.transpose(k)))
# torch Conv2d weight [out, in, kh, kw] -> Flax Conv kernel [kh, kw, in, out]
CONV = Transform("conv_oihw_to_hwio", _one(lambda xp, w: xp.transpose(w, (2, 3, 1, 0))),
                 _one(lambda xp, k: xp.transpose(k, (3, 2, 0, 1))))
# [N, D] -> [1, N, D] (HF position embedding tables -> timm-style pos_embed)
ADD_BATCH_AXIS = Transform("add_batch_axis", _one(lambda xp, a: a[None]), _one(lambda xp, a: a[0]))
# [1, D] or [D] per-layer vectors kept as they are, named for readability in tables
VECTOR = IDENTITY


def _fuse_linears(xp, *weights):
    """n torch weights [out_k, in] -> one kernel [in, sum out_k] (outputs in source order)."""
    return (xp.concatenate([xp.transpose(w) for w in weights], axis=1),)


def _split_linear_kernel(parts: int):
    def inverse(xp, kernel):
        return tuple(xp.transpose(k) for k in xp.split(kernel, parts, axis=1))
    return inverse


def fused_linear(parts: int) -> Transform:
    """q, k, v weights [D, in] each -> qkv kernel [in, parts * D] (inverse: equal split)."""
    return Transform(f"fuse_{parts}_linears", _fuse_linears, _split_linear_kernel(parts))


def fused_bias(parts: int) -> Transform:
    """q, k, v biases [D] each -> [parts * D]."""
    return Transform(f"fuse_{parts}_biases", lambda xp, *b: (xp.concatenate(b, axis=0),),
                     lambda xp, b: tuple(xp.split(b, parts, axis=0)))


def split_linear(groups: Sequence[int]) -> Transform:
    """One torch weight [sum(groups) * D, in] -> kernels [in, g * D] per group (nn.MultiheadAttention
    in_proj [3D, D] with groups (1, 2) -> q kernel [D, D], kv kernel [D, 2D])."""
    total = sum(groups)

    def forward(xp, weight):
        chunk = weight.shape[0] // total
        bounds = np.cumsum((0,) + tuple(groups)) * chunk
        return tuple(xp.transpose(weight[bounds[g]:bounds[g + 1]]) for g in range(len(groups)))

    def inverse(xp, *kernels):
        return (xp.concatenate([xp.transpose(k) for k in kernels], axis=0),)

    return Transform(f"split_linear{tuple(groups)}", forward, inverse)


def split_bias(groups: Sequence[int]) -> Transform:
    total = sum(groups)

    def forward(xp, bias):
        chunk = bias.shape[0] // total
        bounds = np.cumsum((0,) + tuple(groups)) * chunk
        return tuple(bias[bounds[g]:bounds[g + 1]] for g in range(len(groups)))

    return Transform(f"split_bias{tuple(groups)}", forward, lambda xp, *b: (xp.concatenate(b, axis=0),))


# ---- tables ------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Rule:
    """source template(s) -> target template(s), through `transform`."""

    source: str | tuple[str, ...]
    target: str | tuple[str, ...]
    transform: Transform = IDENTITY

    @property
    def sources(self) -> tuple[str, ...]:
        return (self.source,) if isinstance(self.source, str) else tuple(self.source)

    @property
    def targets(self) -> tuple[str, ...]:
        return (self.target,) if isinstance(self.target, str) else tuple(self.target)


@dataclasses.dataclass(frozen=True)
class Ignore:
    """Source keys that are intentionally not ported, and why."""

    source: str
    reason: str


Table = tuple  # of Rule | Ignore


def prefixed(table: Sequence, source_prefix: str = "", target_prefix: str = "") -> Table:
    """The same table under a source key prefix ('vision_backbone.featurizer.') and Flax prefix ('dino/')."""
    out = []
    for entry in table:
        if isinstance(entry, Rule):
            out.append(Rule(tuple(source_prefix + s for s in entry.sources),
                            tuple(target_prefix + t for t in entry.targets), entry.transform))
        else:
            out.append(Ignore(source_prefix + entry.source, entry.reason))
    return tuple(out)


_FIELD = re.compile(r"\{(\w+)\}")


def template_regex(template: str) -> re.Pattern:
    """'blocks.{i}.attn.qkv.weight' -> regex with named groups (digits for i/j, words otherwise)."""
    parts, last = [], 0
    seen = set()
    for m in _FIELD.finditer(template):
        parts.append(re.escape(template[last:m.start()]))
        name = m.group(1)
        if name in seen:
            parts.append(f"(?P={name})")
        else:
            parts.append(f"(?P<{name}>\\d+)" if name in ("i", "j") else f"(?P<{name}>[A-Za-z0-9_]+)")
            seen.add(name)
        last = m.end()
    parts.append(re.escape(template[last:]))
    return re.compile("".join(parts))


# ---- planning ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Step:
    """One rule instance: read `sources`, write `targets` (with the expected target shapes)."""

    rule: Rule
    sources: tuple[str, ...]
    targets: tuple[str, ...]
    target_shapes: tuple[tuple[int, ...], ...]


class PortError(ValueError):
    pass


@dataclasses.dataclass
class Plan:
    steps: list[Step]
    ignored: dict[str, str]  # source key -> reason
    unfilled: list[str]  # expected Flax leaves deliberately left to the initialiser


def plan(source_shapes: Mapping[str, tuple[int, ...]], table: Sequence,
         expected: Mapping[str, tuple[int, ...]] | None, allow_unfilled: Sequence[str] = (), where: str = "") -> Plan:
    """Checks the checkpoint (key -> shape) against `table` and the Flax leaves `expected` (path -> shape).

    `expected=None` accepts whatever the rules produce (checked later against the model by merge_into).
    Raises PortError naming every unmapped source key, every missing companion, every Flax leaf no rule
    fills (unless matched by a regex in `allow_unfilled`), and every shape mismatch (both shapes).
    """
    rules = [(e, template_regex(e.sources[0])) for e in table if isinstance(e, Rule)]
    ignores = [(e, template_regex(e.source)) for e in table if isinstance(e, Ignore)]
    steps, consumed, errors = [], {}, []
    for key in sorted(source_shapes):
        for rule, regex in rules:
            m = regex.fullmatch(key)
            if not m:
                continue
            fields = m.groupdict()
            sources = tuple(t.format(**fields) for t in rule.sources)
            targets = tuple(t.format(**fields) for t in rule.targets)
            absent = [s for s in sources if s not in source_shapes]
            if absent:
                errors.append(f"{key} needs {absent} as well (rule {rule.sources} -> {rule.targets}), "
                              f"which the checkpoint lacks")
                break
            for s in sources:
                if s in consumed:
                    errors.append(f"{s} is read by two rules: {consumed[s]} and {rule.sources}")
                consumed[s] = rule.sources
            try:
                shapes = _propagate(rule.transform, [source_shapes[s] for s in sources])
            except (TypeError, ValueError) as e:
                errors.append(f"{rule.transform} cannot combine {sources} of shapes "
                              f"{[source_shapes[s] for s in sources]}: {e}")
                break
            for target, shape in zip(targets, shapes):
                if expected is None:
                    continue
                if target not in expected:
                    errors.append(f"{'+'.join(sources)} maps to Flax path {target!r}, which the model does not "
                                  f"have (the config does not match the checkpoint: check sizes and sub-models)")
                elif tuple(expected[target]) != tuple(shape):
                    errors.append(f"shape mismatch: {'+'.join(sources)} {[source_shapes[s] for s in sources]} "
                                  f"-> {target} {tuple(shape)}, but the model expects {tuple(expected[target])}")
            steps.append(Step(rule, sources, targets,
                              tuple(tuple((expected or {}).get(t, s)) for t, s in zip(targets, shapes))))
            break
    ignored = {}
    for key in source_shapes:
        if key in consumed:
            continue
        for entry, regex in ignores:
            if regex.fullmatch(key):
                ignored[key] = entry.reason
                break
    unmapped = sorted(k for k in source_shapes if k not in consumed and k not in ignored)
    if unmapped:
        errors.append(f"{len(unmapped)} source key(s) match no rule of the table and are not listed as ignored: "
                      f"{unmapped[:20]}{' ...' if len(unmapped) > 20 else ''} (wrong --format, or a layout the "
                      f"porter does not know)")
    produced = {t for step in steps for t in step.targets}
    expected = {t: s for step in steps for t, s in zip(step.targets, step.target_shapes)} if expected is None \
        else expected
    allowed = [re.compile(p) for p in allow_unfilled]
    unfilled = sorted(p for p in expected if p not in produced and any(a.fullmatch(p) for a in allowed))
    missing = sorted(p for p in expected if p not in produced and p not in unfilled)
    if missing:
        errors.append(f"{len(missing)} Flax parameter(s) are not filled by any source key: {missing[:20]}"
                      f"{' ...' if len(missing) > 20 else ''} (the checkpoint lacks them, or the config has more "
                      f"layers / sub-modules than the checkpoint)")
    if errors:
        raise PortError(f"cannot port {where}:\n  " + "\n  ".join(errors))
    return Plan(steps, ignored, unfilled)


def _propagate(transform: Transform, sources: list[tuple[int, ...]]) -> list[tuple[int, ...]]:
    """Target shapes of `transform` applied to source shapes, without touching data."""
    if hasattr(transform, "shapes"):
        return transform.shapes(sources)
    structs = [jax.ShapeDtypeStruct(shape, jnp.float32) for shape in sources]
    outs = jax.eval_shape(lambda *a: transform.forward(jnp, *a), *structs)
    return [o.shape for o in outs]


def apply(the_plan: Plan, read: Callable[[str], np.ndarray], order: Callable[[str], tuple] | None = None,
          on_step: Callable[[Step], None] | None = None) -> dict[str, np.ndarray]:
    """Reads each step's sources, transforms them, returns {flax path: contiguous numpy array}.

    Only one step's source tensors are alive at a time beside the growing output.
    """
    steps = sorted(the_plan.steps, key=lambda s: order(s.sources[0])) if order else the_plan.steps
    out = {}
    for step in steps:
        arrays = [read(s) for s in step.sources]
        results = step.rule.transform.forward(np, *arrays)
        del arrays
        for target, shape, array in zip(step.targets, step.target_shapes, results):
            array = np.ascontiguousarray(array)
            if array.shape != tuple(shape):
                raise PortError(f"shape mismatch: {step.sources} produced {target} of shape {array.shape}, "
                                f"the model expects {tuple(shape)}")
            out[target] = array
        del results
        if on_step:
            on_step(step)
    return out


def export(the_plan: Plan, flat_params: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Flax leaves -> PyTorch state dict with the source's keys, through each rule's inverse."""
    out = {}
    for step in the_plan.steps:
        if step.rule.transform.inverse is None:
            raise PortError(f"the transform {step.rule.transform} of {step.sources} has no exact inverse; "
                            f"export from this format is not supported")
        arrays = step.rule.transform.inverse(np, *[np.asarray(flat_params[t]) for t in step.targets])
        for key, array in zip(step.sources, arrays):
            out[key] = np.ascontiguousarray(array)
    return out
