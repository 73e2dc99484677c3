"""Ensembles of panes: ``vmap`` over states and parameters, ``jax.sharding`` over devices.

An ensemble is an ordinary :class:`~dropsim.types.State` whose every array has an
extra leading **batch axis** of size B (one pane per row: its own key, drops and
grids), advanced by ``vmap``-ped :func:`dropsim.rollout` (or, often faster on CPUs,
``lax.map``-ped: ``method="map"``). The parameters may be
shared by all members (plain :class:`~dropsim.types.Params`, scalar fields) or
differ per member (every field of shape (B,), see :func:`stack_params`); a mix is
allowed, field by field.

Going past one device is JAX's own sharding, not a scheduler: the batch axis is laid
out over a 1-D device mesh (``jax.make_mesh((n,), ("batch",))``) with
``jax.sharding.NamedSharding``, and :func:`sharded_rollout` runs each device's
B / n members where they live (``jax.shard_map`` under ``jax.jit``: no
communication between devices). The same code runs

* on one CPU or GPU (a mesh of one device),
* on several GPUs of one host (``jax.devices()`` lists them),
* on several hosts: call ``jax.distributed.initialize()`` in every process first;
  ``jax.devices()`` then lists the devices of all hosts, :func:`sharded_init` builds
  each member on the device that holds it, and the results are global
  ``jax.Array``\\ s of which each process reads its own shards
  (``x.addressable_shards``),
* on CPU cores pretending to be devices (tests):
  ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` or
  ``jax.config.update("jax_num_cpu_devices", 4)`` before jax is first used.

B must be a multiple of the number of devices on the mesh axis; the functions here
say so, with both numbers, when it is not.

Example::

    config = dropsim.SimConfig(height=256, width=256, capacity=512)
    params = dropsim.stack_params([dropsim.Params(spawn_rate=r) for r in (50., 100., 200., 400.)])
    keys = jax.random.split(jax.random.key(0), 4)
    states = dropsim.sharded_init(config, params, keys)          # (4, ...) over all devices
    states, live = dropsim.sharded_rollout(config, params, states, 1000, dropsim.live_count)
    # live: (4, 1000) int32, sharded like states
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from dropsim import _util
from dropsim.pipeline import rollout, run_steps
from dropsim.state import init
from dropsim.types import Params, SimConfig, State

Array = jax.Array
BATCH = "batch"


# Batches ---------------------------------------------------------------------------

def batch_size(tree: Any) -> int:
  """The size B of the leading axis shared by every array of ``tree``.

  Raises ValueError if ``tree`` has no arrays, a scalar leaf, or leading axes of
  different sizes.
  """
  leaves = jax.tree.leaves(tree)
  if not leaves:
    raise ValueError("batch_size: the tree has no arrays")
  sizes = {jnp.shape(x)[0] if jnp.ndim(x) else None for x in leaves}
  if None in sizes or len(sizes) != 1:
    raise ValueError("batch_size: every array must share one leading batch axis, got "
                     f"leading sizes {sorted(s for s in sizes if s is not None)}"
                     + (" and scalars" if None in sizes else ""))
  return sizes.pop()


def stack_params(params: Sequence[Params]) -> Params:
  """Stacks B :class:`Params` into one whose every field has shape (B,)."""
  params = list(params)
  if not params:
    raise ValueError("stack_params: need at least one Params")
  return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x, jnp.float32) for x in xs]),
                      *params)


def broadcast_params(params: Params, batch: int) -> Params:
  """Params with every field of shape (batch,): shared (scalar) fields are
  repeated, per-member fields (leading axis ``batch``) are kept.

  Raises ValueError naming the field whose leading axis is not ``batch``.
  """
  def one(path, x):
    x = jnp.asarray(x)
    if x.ndim == 0:
      return jnp.broadcast_to(x, (batch,))
    if x.shape[0] != batch:
      name = jax.tree_util.keystr(path)
      raise ValueError(f"Params{name} has leading axis {x.shape[0]}, but the ensemble "
                       f"has {batch} members: give each field shape () (shared) or "
                       f"({batch},) (one value per member)")
    return x
  return jax.tree_util.tree_map_with_path(one, params)


def _keys_batch(keys) -> int:
  keys = jnp.asarray(keys) if not isinstance(keys, jax.Array) else keys
  typed = jnp.issubdtype(keys.dtype, jax.dtypes.prng_key)
  if (typed and keys.ndim != 1) or (not typed and (keys.ndim != 2 or keys.shape[1] != 2)):
    raise ValueError("keys must be B typed keys (jax.random.split(jax.random.key(s), B)) "
                     f"or (B, 2) uint32 raw keys, got shape {keys.shape} {keys.dtype}")
  return keys.shape[0]


def init_ensemble(config: SimConfig, params: Params, keys: Array) -> State:
  """B dry panes, one per key: ``vmap(dropsim.init)``.

  Args:
    config: static configuration, shared by every member (it fixes the shapes).
    params: shared :class:`Params` or per-member ones (fields of shape (B,)).
    keys: (B,) typed keys (``jax.random.split(jax.random.key(seed), B)``) or (B, 2)
      uint32 raw keys; member b is ``dropsim.init(config, params_b, keys[b])``.

  Returns:
    A :class:`State` whose arrays have a leading axis B: ``height`` (B, height,
    width), ``particles.pos`` (B, capacity, 2), ``step`` (B,), ...
  """
  _keys_batch(keys)
  return _init_ensemble(config, params, keys)


@functools.partial(jax.jit, static_argnums=0, inline=True)
def _init_ensemble(config: SimConfig, params: Params, keys: Array) -> State:
  params = broadcast_params(params, keys.shape[0])
  return jax.vmap(init, in_axes=(None, 0, 0))(config, params, keys)


METHODS = ("auto", "vmap", "map")


def resolve_method(method: str, devices: int = 1, platform: str | None = None) -> str:
  """The method ``"auto"`` stands for: ``"map"`` for an ensemble split over several
  CPU devices, else ``"vmap"``; other methods unchanged.

  From ``benchmarks/ensemble.py`` at 256^2 (benchmarks/README.md, "Ensembles"): on
  one CPU device vmap ran 1962 / 2424 / 2391 pane-steps/s at B = 4 / 16 / 64
  against 1679 / 1656 / 1542 for map; over 2 forced CPU devices map ran 2293 /
  2855 / 3114 against 2215 / 2786 / 2669. On GPUs one batched program (vmap) is the
  usual choice (not measured here: no GPU was lent).

  Args:
    method: "auto", "vmap" or "map".
    devices: devices the batch is split over.
    platform: the devices' platform (default: ``jax.default_backend()``).
  """
  if method not in METHODS:
    raise ValueError(f"method must be one of {METHODS}, got {method!r}")
  if method != "auto":
    return method
  platform = jax.default_backend() if platform is None else platform
  return "map" if platform == "cpu" and devices > 1 else "vmap"


def _members_rollout(config, num_steps, observe, method, batch_chunk):
  """(params, states) -> rollout of every member, by ``method``. ``num_steps``: a
  static int, or (``observe`` None) a traced int32 bound shared by the members
  (:func:`dropsim.pipeline.run_steps`)."""
  if isinstance(num_steps, int):
    one = lambda p, s: rollout(config, p, s, num_steps, observe)
  else:
    one = lambda p, s: (run_steps(config, p, s, num_steps), None)
  if method == "vmap":
    return jax.vmap(one)
  if method == "map":
    return lambda params, states: jax.lax.map(lambda ps: one(*ps), (params, states),
                                              batch_size=batch_chunk)
  raise ValueError(f"method must be one of {METHODS}, got {method!r}")


def ensemble_rollout(config: SimConfig, params: Params, states: State, num_steps: int,
                     observe: Callable[[State], Any] | None = None, *,
                     method: str = "auto", batch_chunk: int | None = None
                     ) -> tuple[State, Any]:
  """Runs every member ``num_steps`` steps.

  Member b equals ``dropsim.rollout(config, params_b, states_b, num_steps, observe)``
  (to float32 rounding). Pure; jitted where it is defined (config, num_steps,
  observe, method and batch_chunk static; ``observe`` compared as by
  :func:`dropsim.rollout`), so eager calls reuse one executable, and inlined under
  a user's ``jit``. Called eagerly without ``observe``, the step count is a traced
  loop bound (:func:`dropsim.pipeline.run_steps`): one executable for every count.

  Args:
    config: static configuration.
    params: shared :class:`Params` or per-member ones (fields of shape (B,)).
    states: an ensemble State (leading axis B), e.g. from :func:`init_ensemble`.
    num_steps: static int.
    observe: ``observe(state)`` of one member after each step, or None.
    method: ``"auto"`` (default): :func:`resolve_method` (``"vmap"`` on one
      device). ``"vmap"``: one batched program for all members, the choice for
      wide devices (GPUs). Under ``vmap`` a ``lax.cond`` of the step runs both
      branches and a ``while_loop`` runs until every member is done, so on CPUs
      ``"map"`` (``lax.map``: the members one after another, each with the
      unbatched step) is often faster; see benchmarks/README.md.
    batch_chunk: with ``"map"``, members vmapped together per iteration
      (``lax.map``'s ``batch_size``); None: one at a time.

  Returns:
    (final states, observations): the observations have shape (B, num_steps, ...)
    per leaf, or None.
  """
  method = resolve_method(method)
  batch_size(states)
  num_steps = _util.static_steps("ensemble_rollout", num_steps)
  count = _util.eager_count(num_steps, observe, (params, states))
  if count is not None:
    return _ensemble_steps(config, params, states, count, method, batch_chunk), None
  return _ensemble_rollout(config, params, states, num_steps,
                           None if observe is None else _util.StaticCallable(observe),
                           method, batch_chunk)


@functools.partial(jax.jit, static_argnums=(0, 3, 4, 5, 6), inline=True)
def _ensemble_rollout(config, params, states, num_steps, observe, method, batch_chunk):
  params = broadcast_params(params, batch_size(states))
  return _members_rollout(config, num_steps, observe, method, batch_chunk)(params, states)


@functools.partial(jax.jit, static_argnums=(0, 4, 5))
def _ensemble_steps(config, params, states, num_steps, method, batch_chunk):
  """``ensemble_rollout`` called eagerly without ``observe``: the step count is a
  traced loop bound, so one executable serves every count (the same bits)."""
  params = broadcast_params(params, batch_size(states))
  return _members_rollout(config, num_steps, observe=None, method=method,
                          batch_chunk=batch_chunk)(params, states)[0]


# Devices ---------------------------------------------------------------------------

def ensemble_mesh(devices: Sequence[jax.Device] | None = None, axis: str = BATCH) -> Mesh:
  """A 1-D mesh named ``axis`` over ``devices`` (default ``jax.devices()``: all
  devices of all processes). Its axis type is Auto (classic sharding propagation)."""
  devices = list(jax.devices() if devices is None else devices)
  return jax.make_mesh((len(devices),), (axis,), axis_types=(jax.sharding.AxisType.Auto,),
                       devices=devices)


def _mesh_size(mesh: Mesh, axis: str) -> int:
  if axis not in mesh.shape:
    raise ValueError(f"the mesh has axes {tuple(mesh.axis_names)}, not {axis!r}")
  return mesh.shape[axis]


def _check_divisible(batch: int, mesh: Mesh, axis: str) -> None:
  n = _mesh_size(mesh, axis)
  if batch % n:
    raise ValueError(f"an ensemble of {batch} panes cannot be split evenly over the {n} "
                     f"devices of mesh axis {axis!r}: use a batch size that is a "
                     f"multiple of {n}")


def batch_sharding(mesh: Mesh | None = None, axis: str = BATCH) -> NamedSharding:
  """``NamedSharding(mesh, PartitionSpec(axis))``: leading axis split over ``axis``,
  other axes whole on each device."""
  mesh = ensemble_mesh(axis=axis) if mesh is None else mesh
  _mesh_size(mesh, axis)
  return NamedSharding(mesh, PartitionSpec(axis))


def shard_ensemble(tree: Any, mesh: Mesh | None = None, axis: str = BATCH) -> Any:
  """Places ``tree`` on ``mesh`` with its leading (batch) axis split over ``axis``.

  Arrays with a leading axis are split along it (each of the n devices holds B / n
  members, whole); scalars are replicated. ``mesh`` defaults to
  :func:`ensemble_mesh` over all devices.

  Raises ValueError if a leading axis is not a multiple of the number of devices.
  """
  mesh = ensemble_mesh(axis=axis) if mesh is None else mesh
  split, whole = batch_sharding(mesh, axis), NamedSharding(mesh, PartitionSpec())

  def place(x):
    if jnp.ndim(x) == 0:
      return jax.device_put(x, whole)
    _check_divisible(jnp.shape(x)[0], mesh, axis)
    return jax.device_put(x, split)
  return jax.tree.map(place, tree)


@functools.lru_cache(maxsize=64)
def _sharded_init_fn(config: SimConfig, mesh: Mesh, axis: str):
  sharding = batch_sharding(mesh, axis)
  return jax.jit(lambda params, keys: init_ensemble(config, params, keys),
                 in_shardings=sharding, out_shardings=sharding)


def sharded_init(config: SimConfig, params: Params, keys: Array, mesh: Mesh | None = None,
                 axis: str = BATCH) -> State:
  """:func:`init_ensemble` with the result laid out over ``mesh`` along the batch
  axis; each device builds only its own members (nothing is built on one host and
  then copied, which matters on several hosts)."""
  mesh = ensemble_mesh(axis=axis) if mesh is None else mesh
  batch = _keys_batch(keys)
  _check_divisible(batch, mesh, axis)
  params = shard_ensemble(broadcast_params(params, batch), mesh, axis)
  keys = shard_ensemble(keys, mesh, axis)
  return _sharded_init_fn(config, mesh, axis)(params, keys)


@functools.lru_cache(maxsize=64)
def _sharded_rollout_fn(config: SimConfig, num_steps: int, observe, mesh: Mesh, axis: str,
                        method: str, batch_chunk: int | None):
  """The jitted sharded rollout; ``num_steps`` None: (params, states, count) ->
  final states, the count an int32 input (one executable for every count)."""
  spec = PartitionSpec(axis)
  sharding = NamedSharding(mesh, spec)
  # Members are independent, so each device runs its own and nothing crosses devices.
  if num_steps is None:
    local = lambda p, s, n: _members_rollout(config, n, None, method, batch_chunk)(p, s)[0]
    replicated = NamedSharding(mesh, PartitionSpec())
    mapped = jax.shard_map(local, mesh=mesh, in_specs=(spec, spec, PartitionSpec()),
                           out_specs=spec, check_vma=False)
    return jax.jit(mapped, in_shardings=(sharding, sharding, replicated),
                   out_shardings=sharding)
  local = _members_rollout(config, num_steps, observe, method, batch_chunk)  # B / n members
  mapped = jax.shard_map(local, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
  return jax.jit(mapped, in_shardings=sharding, out_shardings=sharding)


def sharded_rollout(config: SimConfig, params: Params, states: State, num_steps: int,
                    observe: Callable[[State], Any] | None = None,
                    mesh: Mesh | None = None, axis: str = BATCH, *, method: str = "auto",
                    batch_chunk: int | None = None) -> tuple[State, Any]:
  """:func:`ensemble_rollout` over the devices of ``mesh``, split along the batch.

  Each of the n devices of mesh axis ``axis`` runs B / n members
  (``jax.shard_map`` of the ensemble rollout of those members, by ``method`` as in
  :func:`ensemble_rollout`; ``"auto"``: ``"map"`` over several CPU devices, see
  :func:`resolve_method`; jitted with ``NamedSharding`` in and out shardings). Inputs not yet laid out that way are moved there first
  (:func:`shard_ensemble`); outputs stay sharded: final states (B, ...) and
  observations (B, num_steps, ...), each split along the batch over the devices.
  Results equal :func:`ensemble_rollout`'s. The jitted function is cached per
  (config, num_steps, observe, mesh, axis, method, batch_chunk), ``observe``
  compared as by :func:`dropsim.rollout` (the same lambda written again hits it);
  called eagerly without ``observe``, one serves every ``num_steps``.

  On several hosts, call ``jax.distributed.initialize()`` first in every process
  and build ``states`` with :func:`sharded_init`.

  Raises ValueError if B is not a multiple of the number of devices.
  """
  mesh = ensemble_mesh(axis=axis) if mesh is None else mesh
  batch = batch_size(states)
  _check_divisible(batch, mesh, axis)
  params = shard_ensemble(broadcast_params(params, batch), mesh, axis)
  states = shard_ensemble(states, mesh, axis)
  method = resolve_method(method, _mesh_size(mesh, axis), mesh.devices.flat[0].platform)
  num_steps = _util.static_steps("sharded_rollout", num_steps)
  count = _util.eager_count(num_steps, observe, (params, states))
  if count is not None:
    return _sharded_rollout_fn(config, None, None, mesh, axis, method,
                               batch_chunk)(params, states, count), None
  observe = None if observe is None else _util.StaticCallable(observe)
  return _sharded_rollout_fn(config, num_steps, observe, mesh, axis, method,
                             batch_chunk)(params, states)
